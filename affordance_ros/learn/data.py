"""The data directory and its CSV formats (paper appendix A): validated readers, safe writers.

A data directory holds::

    images/<category>_<id>_view<k>.jpg   object id '<category>_<id>' parsed from the name
    object_split.csv                     object_id,split (train|eval); every view inherits it
    preferences_train.csv                one row per answered pair (PREFERENCE_COLUMNS,
                                         then optionally CROSS_COLUMNS)
    affordance_eval_allobjects.csv       one row per painted patch (LABEL_COLUMNS)
    regions/<image stem>.png             optional: the graspable pixels (255), import-umd

The CSVs store PATCH-GRID coordinates (row, col), so a data directory is tied to one grid:
the grid of the preprocessing it was annotated with (16x16 for crop or full at 224 px,
32x32 at 448). Nothing in the files records it; callers pass the grid of the preprocessing
in use, and readers reject coordinates outside it. Tools that know the preprocessing
(``import-umd``) also record it in ``preprocessing.json`` ({"mode", "input_size"}), which
:meth:`DataDir.check_preprocessing` compares with the one in use.

A data directory holds the labels and preferences of one task (``graspable``, ``cut``, ...:
one directory per task, so the CSVs keep the paper's columns); ``task.json`` ({"task"})
records it, and a directory without one is of the task ``graspable``, as every directory
from before tasks.

A preference compares two patches of one image, or (a cross-image pair: "which of these
two patches looks better to cut with?", a knife blade against a mug's rim) patch i of
``image_path`` with patch j of ``image_path_j``. The two CROSS_COLUMNS come after the paper's
columns and only into a file that holds a cross-image row: a file without them is read and
appended to as before (every pair within one image), and the first cross-image row appended
rewrites its header atomically (:class:`CsvAppender`).

Readers reject bad input with a one-line :class:`DataError` ``"<file>:<line>: <what>"``.
Writers never leave a half-written file (:func:`write_csv_atomic`), and annotation logs
append, flush and fsync row by row (:class:`CsvAppender`) so a crash loses no answer.
"""

from __future__ import annotations

import codecs
import csv
import dataclasses
import io
import json
import logging
import math
import os
import re
import unicodedata
from collections import Counter, defaultdict
from collections.abc import Container, Iterable, Iterator, Mapping
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.atomic import BusyError, atomic_open, exclusive, write_text
from ..core.tasks import DEFAULT_TASK, check_task
from ..errors import AffordanceError

if TYPE_CHECKING:
    from ..core.backbone import Features

PREFERENCE_COLUMNS = ("image_path", "object_id", "row_i", "col_i", "row_j", "col_j", "label",
                      "rater_id", "query_index", "pair_uncertainty", "pool_mean_uncertainty")
#: Optional last columns of a preferences CSV: patch j's image and object when it is not
#: ``image_path`` (empty cells: the same image).
CROSS_COLUMNS = ("image_path_j", "object_id_j")
LABEL_COLUMNS = ("image_path", "object_id", "split", "row", "col", "label", "rater_id")
SPLIT_COLUMNS = ("object_id", "split")
SPLITS = ("train", "eval")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
IMAGES_DIR = "images"
SPLIT_FILE = "object_split.csv"
PREFERENCES_FILE = "preferences_train.csv"
LABELS_FILE = "affordance_eval_allobjects.csv"
#: Optional record of the preprocessing the grid coordinates refer to (written by import-umd).
PREPROCESSING_FILE = "preprocessing.json"
#: Optional record of the task the labels and preferences are of (absent: graspable).
TASK_FILE = "task.json"
#: Optional pixel-level ground truth: ``regions/<image stem>.png``, 255 where the image is
#: graspable (written by import-umd), scored against by evaluate's pixel metrics.
REGIONS_DIR = "regions"
#: The grid of the default preprocessing (224 px input, patch 14); pass yours otherwise.
DEFAULT_GRID = (16, 16)
UNLABELLED = -1

_log = logging.getLogger(__name__)

_IMAGE_NAME = re.compile(r"^(?P<object>[A-Za-z0-9-]+(?:_[A-Za-z0-9-]+)*_[0-9A-Za-z-]+)"
                         r"_view(?P<view>\d+)\.(?:jpg|jpeg|png)$", re.IGNORECASE)


class DataError(AffordanceError, ValueError):
    """Bad data-directory content; the message is one line, ``<file>:<line>: <what>``."""


def _error(path: Path | str, line: int | None, what: str) -> DataError:
    where = f"{path}:{line}" if line is not None else f"{path}"
    return DataError(f"{where}: {what}")


#: A pair of patches whichever is shown first: its two (image, row, col), sorted.
Pair = tuple[tuple[str, int, int], tuple[str, int, int]]


def unordered_pair(image_i: str, cell_i: tuple[int, int], image_j: str,
                   cell_j: tuple[int, int]) -> Pair:
    """The dedupe and matching key of a pair: the same whichever patch was shown first,
    and a pair within one image sorts its patches by (row, col)."""
    a, b = sorted([(image_i, int(cell_i[0]), int(cell_i[1])),
                   (image_j, int(cell_j[0]), int(cell_j[1]))])
    return a, b


class PatchPair:
    """What a pair to show (``sampling.Query``) and an answered one (:class:`Preference`)
    share: patch i at (row_i, col_i) of ``image_path`` and patch j at (row_j, col_j) of
    ``image_path_j``, empty for the same image."""

    image_path: str
    row_i: int
    col_i: int
    row_j: int
    col_j: int
    image_path_j: str

    def _same_image_is_empty(self, *also: str) -> None:
        """A frozen dataclass's ``__post_init__``: an ``image_path_j`` equal to
        ``image_path`` (and with it the fields ``also``) becomes empty."""
        if self.image_path_j == self.image_path:
            for name in ("image_path_j", *also):
                object.__setattr__(self, name, "")

    @property
    def image_j(self) -> str:
        """The image of patch j."""
        return self.image_path_j or self.image_path

    @property
    def images(self) -> tuple[str, ...]:
        """The pair's images: its one image, or image i then image j across two."""
        return (self.image_path, self.image_path_j) if self.image_path_j else \
            (self.image_path,)

    def on(self, images: Container[str]) -> bool:
        """Whether both patches are on images of ``images``."""
        return all(image in images for image in self.images)

    @property
    def unordered_pair(self) -> Pair:
        """The pair whichever patch is shown first: the dedupe key of the samplers and the
        match of two raters' answers (:func:`unordered_pair`)."""
        return unordered_pair(self.image_path, (self.row_i, self.col_i), self.image_j,
                              (self.row_j, self.col_j))

    def tokens(self, features_by_image: Mapping[str, Features]
               ) -> tuple[np.ndarray, np.ndarray]:
        """The features of patch i and patch j."""
        return (features_by_image[self.image_path].tokens[self.row_i, self.col_i],
                features_by_image[self.image_j].tokens[self.row_j, self.col_j])


@dataclass(frozen=True)
class Preference(PatchPair):
    """One answered pair; ``label`` 1 = patch i judged more graspable than patch j.

    The two uncertainties are NaN where the sampler had no score (written as empty cells).
    ``image_path_j`` / ``object_id_j`` are patch j's image and object in a cross-image pair,
    empty when patch j is on ``image_path`` (a j equal to ``image_path`` becomes empty).
    """

    image_path: str
    object_id: str
    row_i: int
    col_i: int
    row_j: int
    col_j: int
    label: int
    rater_id: str
    query_index: int
    pair_uncertainty: float
    pool_mean_uncertainty: float
    image_path_j: str = ""
    object_id_j: str = ""

    def __post_init__(self) -> None:
        self._same_image_is_empty("object_id_j")

    @property
    def object_j(self) -> str:
        """The object of patch j."""
        return self.object_id_j or self.object_id

    @property
    def prefers_smaller(self) -> int:
        """1 when the rater preferred the patch that sorts first in :attr:`unordered_pair`."""
        i_first = self.unordered_pair[0] == (self.image_path, self.row_i, self.col_i)
        return int(self.label == 1) if i_first else int(self.label == 0)


def pair_images(preferences: Iterable[Preference]) -> set[str]:
    """Every image a patch of the preferences is on."""
    return {image for p in preferences for image in p.images}


@dataclass(frozen=True)
class PatchLabel:
    """One painted patch: ``label`` 1 = graspable, 0 = not."""

    image_path: str
    object_id: str
    split: str
    row: int
    col: int
    label: int
    rater_id: str


def grid_for(input_size: int, patch_size: int = 14) -> tuple[int, int]:
    """The square patch grid of a preprocessing (crop and full both give a square input)."""
    return input_size // patch_size, input_size // patch_size


def category_of(object_id: str) -> str:
    """``mug_01`` -> ``mug``; ``wrap_tool_03`` -> ``wrap_tool``."""
    return object_id.rsplit("_", 1)[0]


def parse_view(image_path: str) -> tuple[str, int]:
    """``images/mug_01_view3.jpg`` -> (``mug_01``, 3); a name not in the layout is a
    DataError."""
    name = Path(image_path).name
    match = _IMAGE_NAME.match(name)
    if not match:
        raise DataError(f"{image_path}: image name is not <category>_<id>_view<k>.jpg")
    return match.group("object"), int(match.group("view"))


def parse_object_id(image_path: str) -> str:
    """``images/mug_01_view0.jpg`` -> ``mug_01``; a name not in the layout is a DataError."""
    return parse_view(image_path)[0]


# -- reading ---------------------------------------------------------------------------------
def _decode(path: Path, data: bytes) -> str:
    """A CSV file's text: UTF-8, after the byte order mark that spreadsheet programs write
    (which would otherwise become part of the first column's name). Bytes that are not
    UTF-8 are a DataError naming the line and the bytes."""
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8):]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise _error(path, line, f"bytes {data[exc.start:exc.end]!r} are not UTF-8 (save "
                                 "the file as UTF-8)") from None


def _rows(path: Path, columns: tuple[str, ...], optional: tuple[str, ...] = ()
          ) -> Iterator[tuple[int, dict[str, str]]]:
    """(line number, row) pairs of a CSV after checking its header names ``columns``; the
    ``optional`` columns come all or none, an empty cell for each in a file without them."""
    if not path.is_file():
        raise _error(path, None, "no such file")
    with io.StringIO(_decode(path, path.read_bytes()), newline="") as handle:
        reader = csv.DictReader(handle)
        header = reader.fieldnames
        if not header:
            raise _error(path, 1, f"empty file; expected header {','.join(columns)}")
        missing = [c for c in columns if c not in header]
        if missing:
            raise _error(path, 1, f"missing column(s) {', '.join(missing)}")
        present = [c for c in optional if c in header]
        if present and len(present) < len(optional):
            raise _error(path, 1, f"column(s) {', '.join(present)} without "
                                  f"{', '.join(c for c in optional if c not in header)}")
        blank = {c: "" for c in optional if c not in header}
        for row in reader:
            # DictReader files extra fields under None and fills missing ones with None:
            # either is a row of the wrong length, even where the column is not required.
            if None in row or None in row.values():
                got = len(header) + len(row.get(None, ())) - list(row.values()).count(None)
                raise _error(path, reader.line_num,
                             f"expected {len(header)} fields, got {got}")
            yield reader.line_num, {**blank, **{k: v.strip() for k, v in row.items()}}


#: ASCII digits only: Python's int() and float() also take '1_0' (10) and Arabic-Indic or
#: other Unicode digits ('٣': 3), which no writer here writes.
_ASCII_INT = re.compile(r"-?[0-9]+")
_ASCII_FLOAT = re.compile(r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")


def ascii_int(text: str) -> int | None:
    """``text`` as an integer if it is ASCII digits (after an optional '-'), else None: the
    one rule of the CSV readers and the web endpoints' numbers."""
    return int(text) if _ASCII_INT.fullmatch(text) else None


def rater_problem(rater_id: str) -> str | None:
    """Why ``rater_id`` cannot be a rater id (empty, or a control or format character: a
    newline inside a quoted CSV cell, say), or None."""
    if not rater_id:
        return "empty rater_id"
    bad = next((c for c in rater_id if unicodedata.category(c).startswith("C")), None)
    return None if bad is None else f"rater_id {rater_id!r} has the control character {bad!r}"


def _int(path: Path, line: int, row: dict[str, str], column: str) -> int:
    value = ascii_int(row[column])
    if value is None:
        raise _error(path, line, f"{column} {row[column]!r} is not an integer")
    return value


def _float(path: Path, line: int, row: dict[str, str], column: str) -> float:
    text = row[column]
    if text == "" or text.lower() == "nan":
        return math.nan
    if not _ASCII_FLOAT.fullmatch(text):
        raise _error(path, line, f"{column} {text!r} is not a number")
    return float(text)


def _check_cell(path: Path, line: int, names: tuple[str, str], cell: tuple[int, int],
                grid: tuple[int, int]) -> None:
    rows, cols = grid
    if not (0 <= cell[0] < rows and 0 <= cell[1] < cols):
        raise _error(path, line, f"patch ({names[0]},{names[1]})=({cell[0]},{cell[1]}) is "
                                 f"outside the {rows}x{cols} grid")


def _check_label(path: Path, line: int, text: str) -> int:
    if text not in ("0", "1"):
        raise _error(path, line, f"label {text!r} is not 0 or 1")
    return int(text)


def _check_image(path: Path, line: int, row: dict[str, str],
                 known_images: set[str] | None,
                 columns: tuple[str, str] = ("image_path", "object_id")) -> None:
    """The row's image (the ``columns`` image and object cells) is known and named after
    the object the row gives."""
    image_column, object_column = columns
    image = row[image_column]
    if known_images is not None and image not in known_images:
        raise _error(path, line, f"unknown {image_column} {image!r} (not in images/)")
    try:
        parsed = parse_object_id(image)
    except DataError as exc:
        raise _error(path, line, str(exc)) from None
    if row[object_column] != parsed:
        raise _error(path, line, f"{object_column} {row[object_column]!r} does not match "
                                 f"{image_column} {image!r} (object {parsed!r})")


def _check_image_j(path: Path, line: int, row: dict[str, str],
                   known_images: set[str] | None, splits: dict[str, str] | None) -> None:
    """A cross-image row's patch j: a known image, its object's, in the split of patch i's
    (a pair across the splits would train on an eval object)."""
    if not row["image_path_j"]:
        if row["object_id_j"]:
            raise _error(path, line, f"object_id_j {row['object_id_j']!r} without "
                                     "image_path_j")
        return
    _check_image(path, line, row, known_images, CROSS_COLUMNS)
    if splits is None:
        return
    split_i, split_j = splits.get(row["object_id"]), splits.get(row["object_id_j"])
    if split_i is not None and split_j is not None and split_i != split_j:
        raise _error(path, line, f"image_path_j {row['image_path_j']!r} is in the {split_j} "
                                 f"split, image_path in the {split_i} split: a pair stays in "
                                 "one split")


def read_preferences(path: str | Path, grid: tuple[int, int],
                     known_images: set[str] | None = None,
                     splits: dict[str, str] | None = None) -> list[Preference]:
    """All rows of a preferences CSV, validated; ``known_images`` None skips that check,
    ``splits`` (object -> split) None the check that a cross-image pair stays in one split.

    A duplicate is a second row with the same (rater_id, query_index): each rater's
    query_index counts that rater's answers, so it names one answer.
    """
    path = Path(path)
    out: list[Preference] = []
    seen: dict[tuple[str, int], int] = {}
    for line, row in _rows(path, PREFERENCE_COLUMNS, optional=CROSS_COLUMNS):
        _check_image(path, line, row, known_images)
        if row["image_path_j"] == row["image_path"]:
            if row["object_id_j"] not in ("", row["object_id"]):
                raise _error(path, line, f"object_id_j {row['object_id_j']!r} does not match "
                                         f"image_path_j {row['image_path_j']!r} (object "
                                         f"{row['object_id']!r})")
            row["image_path_j"] = row["object_id_j"] = ""   # the same image, in full
        _check_image_j(path, line, row, known_images, splits)
        ints = {c: _int(path, line, row, c)
                for c in ("row_i", "col_i", "row_j", "col_j", "query_index")}
        _check_cell(path, line, ("row_i", "col_i"), (ints["row_i"], ints["col_i"]), grid)
        _check_cell(path, line, ("row_j", "col_j"), (ints["row_j"], ints["col_j"]), grid)
        if not row["image_path_j"] and \
                (ints["row_i"], ints["col_i"]) == (ints["row_j"], ints["col_j"]):
            raise _error(path, line, "pair compares a patch with itself")
        label = _check_label(path, line, row["label"])
        if problem := rater_problem(row["rater_id"]):
            raise _error(path, line, problem)
        key = (row["rater_id"], ints["query_index"])
        if key in seen:
            raise _error(path, line, f"duplicate row: rater {key[0]!r} query_index {key[1]} "
                                     f"already on line {seen[key]}")
        seen[key] = line
        out.append(Preference(row["image_path"], row["object_id"], ints["row_i"],
                              ints["col_i"], ints["row_j"], ints["col_j"], label,
                              row["rater_id"], ints["query_index"],
                              _float(path, line, row, "pair_uncertainty"),
                              _float(path, line, row, "pool_mean_uncertainty"),
                              row["image_path_j"], row["object_id_j"]))
    return out


def read_labels(path: str | Path, grid: tuple[int, int],
                known_images: set[str] | None = None) -> list[PatchLabel]:
    """All rows of a patch-label CSV, validated; a duplicate is a second row for the same
    (image, row, col, rater_id)."""
    path = Path(path)
    out: list[PatchLabel] = []
    seen: dict[tuple[str, int, int, str], int] = {}
    for line, row in _rows(path, LABEL_COLUMNS):
        _check_image(path, line, row, known_images)
        if row["split"] not in SPLITS:
            raise _error(path, line, f"split {row['split']!r} is not train or eval")
        cell = (_int(path, line, row, "row"), _int(path, line, row, "col"))
        _check_cell(path, line, ("row", "col"), cell, grid)
        label = _check_label(path, line, row["label"])
        if problem := rater_problem(row["rater_id"]):
            raise _error(path, line, problem)
        key = (row["image_path"], cell[0], cell[1], row["rater_id"])
        if key in seen:
            raise _error(path, line, f"duplicate row: patch ({cell[0]},{cell[1]}) of "
                                     f"{key[0]!r} by {key[3]!r} already on line {seen[key]}")
        seen[key] = line
        out.append(PatchLabel(row["image_path"], row["object_id"], row["split"], cell[0],
                              cell[1], label, row["rater_id"]))
    return out


def read_splits(path: str | Path) -> dict[str, str]:
    """object_id -> 'train' | 'eval', validated (one row per object)."""
    path = Path(path)
    out: dict[str, str] = {}
    lines: dict[str, int] = {}
    for line, row in _rows(path, SPLIT_COLUMNS):
        object_id, split = row["object_id"], row["split"]
        if not object_id:
            raise _error(path, line, "empty object_id")
        if split not in SPLITS:
            raise _error(path, line, f"split {split!r} is not train or eval")
        if object_id in out:
            raise _error(path, line, f"duplicate row: object {object_id!r} already on line "
                                     f"{lines[object_id]}")
        out[object_id] = split
        lines[object_id] = line
    return out


# -- the directory ---------------------------------------------------------------------------
class DataDir:
    """A data directory (see the module docstring) read with one patch grid.

    Nothing needs to exist yet: the collector and the painter create the files.
    """

    def __init__(self, root: str | Path, grid: tuple[int, int] = DEFAULT_GRID) -> None:
        self.root = Path(root)
        self.grid = (int(grid[0]), int(grid[1]))
        self.images_dir = self.root / IMAGES_DIR
        self.split_path = self.root / SPLIT_FILE
        self.preferences_path = self.root / PREFERENCES_FILE
        self.labels_path = self.root / LABELS_FILE
        self.preprocessing_path = self.root / PREPROCESSING_FILE
        self.task_path = self.root / TASK_FILE
        self._label_memo: tuple[tuple, dict[str, list[PatchLabel]]] | None = None

    object_id = staticmethod(parse_object_id)

    def image_paths(self) -> list[str]:
        """``images/<file>`` paths (relative to the root) of every image file, sorted."""
        if not self.images_dir.is_dir():
            return []
        return sorted(f"{IMAGES_DIR}/{p.name}" for p in self.images_dir.iterdir()
                      if p.is_file() and not p.name.startswith(".")
                      and p.suffix.lower() in IMAGE_SUFFIXES)

    def image_file(self, image_path: str) -> Path:
        """The file of a relative ``images/...`` path."""
        return self.root / image_path

    def region_file(self, image_path: str) -> Path:
        """Where the pixel-level graspable region of ``image_path`` is kept (it may not be)."""
        return self.root / REGIONS_DIR / f"{Path(image_path).stem}.png"

    def region(self, image_path: str, shape: tuple[int, int]) -> np.ndarray | None:
        """The graspable region of ``image_path`` (H x W bool, >= 128 in its PNG), None when
        it has none; a DataError when the file is unreadable or not ``shape`` (the image's
        height and width)."""
        import cv2

        path = self.region_file(image_path)
        if not path.is_file():
            return None
        mask = cv2.imdecode(np.fromfile(str(path), np.uint8), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise DataError(f"{path}: not a readable PNG region")
        if mask.shape != tuple(shape):
            raise DataError(f"{path}: region is {mask.shape[1]}x{mask.shape[0]}, its image "
                            f"{image_path} is {shape[1]}x{shape[0]}")
        return mask >= 128

    def splits(self) -> dict[str, str]:
        return read_splits(self.split_path)

    def preprocessing(self) -> dict | None:
        """The recorded {"mode", "input_size"}, or None when nothing is recorded."""
        if not self.preprocessing_path.is_file():
            return None
        try:
            data = json.loads(self.preprocessing_path.read_text())
            return {"mode": str(data["mode"]), "input_size": int(data["input_size"])}
        except (ValueError, KeyError, TypeError) as exc:
            raise _error(self.preprocessing_path, None, f"unreadable ({exc})") from None

    def check_preprocessing(self, mode: str, input_size: int) -> None:
        """Refuse a preprocessing other than the recorded one (the grid would not match)."""
        recorded = self.preprocessing()
        if recorded and (recorded["mode"], recorded["input_size"]) != (mode, int(input_size)):
            raise _error(self.preprocessing_path, None,
                         f"data was annotated with {recorded['mode']} "
                         f"{recorded['input_size']}px, not {mode} {input_size}px")

    def record_preprocessing(self, mode: str, input_size: int) -> None:
        """Record the preprocessing (atomically); a different recorded one is an error."""
        self.check_preprocessing(mode, input_size)
        write_text(self.preprocessing_path,
                   json.dumps({"mode": mode, "input_size": int(input_size)}))

    def task(self) -> str:
        """The task of the labels and preferences: the recorded one, else graspable."""
        if not self.task_path.is_file():
            return DEFAULT_TASK
        try:
            return check_task(json.loads(self.task_path.read_text())["task"])
        except (ValueError, KeyError, TypeError) as exc:
            raise _error(self.task_path, None, f"unreadable ({exc})") from None

    def check_task(self, task: str) -> None:
        """Refuse labels of ``task`` in a directory whose task is another one (recorded, or
        graspable for labels or preferences from before tasks)."""
        has_task = any(p.is_file() for p in (self.task_path, self.labels_path,
                                             self.preferences_path))
        if has_task and self.task() != task:
            raise _error(self.task_path if self.task_path.is_file() else self.root, None,
                         f"the data is of the task {self.task()!r}, not {task!r} (one data "
                         "directory per task)")

    def resolve_task(self, task: str | None = None) -> str:
        """The task to train or evaluate this directory's data as: ``task``, else the
        directory's. A task other than the one it records is a DataError (one directory per
        task); a directory that records none (painted by hand) takes any."""
        if task is None:
            return self.task()
        try:
            check_task(task)
        except ValueError as exc:
            raise DataError(str(exc)) from None
        if self.task_path.is_file() and self.task() != task:
            raise _error(self.task_path, None, f"the data is of the task {self.task()!r}, "
                                               f"not {task!r}")
        return task

    def split_of(self, image_path: str) -> str:
        """The split of an image's object; an object missing from object_split.csv is an
        error naming both."""
        object_id = parse_object_id(image_path)
        split = self.splits().get(object_id)
        if split is None:
            raise _error(self.split_path, None, f"object {object_id!r} of {image_path!r} has "
                                                "no split")
        return split

    def preferences(self, raters: set[str] | None = None,
                    path: str | Path | None = None) -> list[Preference]:
        """The validated preferences (of ``raters`` only, when given); ``path`` reads another
        preferences CSV against this directory's images and grid."""
        splits = self.splits() if self.split_path.is_file() else None
        rows = read_preferences(path or self.preferences_path, self.grid,
                                set(self.image_paths()), splits)
        return rows if raters is None else [p for p in rows if p.rater_id in raters]

    def labels(self) -> list[PatchLabel]:
        """The validated patch labels; a label's split must agree with object_split.csv."""
        rows = read_labels(self.labels_path, self.grid, set(self.image_paths()))
        if self.split_path.is_file():
            splits = self.splits()
            for label in rows:
                split = splits.get(label.object_id)
                if split is not None and split != label.split:
                    raise _error(self.labels_path, None,
                                 f"{label.image_path}: split {label.split!r} disagrees with "
                                 f"{SPLIT_FILE} ({split!r})")
        return rows

    def labels_by_image(self) -> dict[str, list[PatchLabel]]:
        """Labels grouped by image, re-read only when the file changes."""
        stat = self.labels_path.stat() if self.labels_path.is_file() else None
        key = (stat.st_mtime_ns, stat.st_size) if stat else None
        if self._label_memo is None or self._label_memo[0] != key:
            grouped: dict[str, list[PatchLabel]] = defaultdict(list)
            if stat is not None:
                for label in self.labels():
                    grouped[label.image_path].append(label)
            self._label_memo = (key, dict(grouped))
        return self._label_memo[1]

    def partly_labelled(self) -> list[tuple[str, str, int]]:
        """(image, rater_id, patches labelled) for each image a rater labelled in part: the
        painter and import-umd write a row for every patch of an image, so fewer rows mean
        a cut or hand-edited file, and metrics on the rest would pass for the image's."""
        counts = Counter((label.image_path, label.rater_id)
                         for labels in self.labels_by_image().values() for label in labels)
        patches = self.grid[0] * self.grid[1]
        return sorted((image, rater, n) for (image, rater), n in counts.items() if n < patches)

    def label_grid(self, image_path: str,
                   grid: tuple[int, int] | None = None) -> np.ndarray | None:
        """(rows, cols) int array: 1 graspable, 0 not, -1 unlabelled; None when the image has
        no labels. Several raters merge by majority; a tie stays -1 (undecided)."""
        rows, cols = grid or self.grid
        labels = self.labels_by_image().get(image_path)
        if not labels:
            return None
        votes = np.zeros((rows, cols), int)
        counts = np.zeros((rows, cols), int)
        for label in labels:
            if not (0 <= label.row < rows and 0 <= label.col < cols):
                raise _error(self.labels_path, None, f"{image_path}: patch ({label.row},"
                                                     f"{label.col}) outside {rows}x{cols}")
            votes[label.row, label.col] += 1 if label.label else -1
            counts[label.row, label.col] += 1
        out = np.full((rows, cols), UNLABELLED, int)
        out[(counts > 0) & (votes > 0)] = 1
        out[(counts > 0) & (votes < 0)] = 0
        return out


# -- writing ---------------------------------------------------------------------------------
#: The optional last columns a CSV format may grow (a file holds them all or none).
OPTIONAL_COLUMNS: dict[tuple[str, ...], tuple[str, ...]] = {PREFERENCE_COLUMNS: CROSS_COLUMNS}


def _as_row(row: dict | object, columns: tuple[str, ...],
            optional: tuple[str, ...] = ()) -> list[str]:
    """The cells of ``columns`` then ``optional`` (empty where the row has none). A row with
    a value for a field that is neither is refused: writing it would drop that value."""
    data = dataclasses.asdict(row) if dataclasses.is_dataclass(row) else dict(row)
    missing = [c for c in columns if c not in data]
    if missing:
        raise DataError(f"row lacks column(s) {', '.join(missing)}")
    dropped = [k for k, v in data.items() if k not in columns + optional and v not in ("", None)]
    if dropped and dataclasses.is_dataclass(row):
        raise DataError(f"row has {', '.join(dropped)}, which the file has no column for")
    return ["" if isinstance(data.get(c), float) and math.isnan(data[c]) else
            str(data.get(c, "")) for c in columns + optional]


def whole_lines(path: Path, data: bytes) -> bytes:
    """``data`` up to its last newline, the rule of every writer that adds to a CSV (the
    preferences appender, an import's labels, imports and splits): each writes whole lines,
    so a last line without its newline is a write a crash cut short, even one with every
    field (``...,images/mug_03_view0.jpg,mug_``: its last value cut); it is dropped with a
    warning naming the file, line and bytes. A file of one line (a header) is kept."""
    cut = data.rfind(b"\n") + 1
    if cut in (0, len(data)):
        return data
    _log.warning("%s:%d: dropped an incomplete last line (%d bytes: %r); a whole row saved "
                 "without its newline must be added again", path, data.count(b"\n") + 1,
                 len(data) - cut, data[cut:])
    return data[:cut]


class CsvAppender:
    """Append rows to a CSV, flushing and fsyncing each row so a crash loses none.

    A new or empty file gets the header ``columns``; an existing file must have that header,
    or ``columns`` followed by the format's optional columns (``optional``, by default its
    :data:`OPTIONAL_COLUMNS`). A row with a value in an optional column, appended to a file
    without them, first rewrites the file atomically with them (empty in the rows so far),
    so an old file keeps every row and its readers' view of them, and a file gains the
    columns only once a row needs them. A last line without newline is cut off, with a
    warning (:func:`whole_lines`); a header alone gets its newline. One appender per file
    at a time, held
    by a lock for its life (``<file>.lock``): a second one would number its rater's queries
    from the same start, and its repair would cut off the row the first is writing.
    """

    def __init__(self, path: str | Path, columns: Iterable[str],
                 optional: Iterable[str] | None = None) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        self.optional = tuple(OPTIONAL_COLUMNS.get(self.columns, ()) if optional is None
                              else optional)
        self.header = self.columns   # the file's: columns, or columns + optional
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = ExitStack()
        try:
            self._lock.enter_context(exclusive(self.path, wait=False))
        except BusyError:
            raise _error(self.path, None, "another collect or serve is writing it: one at "
                                          "a time (serve takes many raters at once)") from None
        try:
            self._open()
        except BaseException:
            self._lock.close()
            raise

    def _open(self) -> None:
        fresh = not self.path.exists() or self.path.stat().st_size == 0
        if not fresh:
            self._check_and_repair()
        self._reopen()
        if fresh:
            self._write(list(self.columns))

    def _reopen(self) -> None:
        self._handle = open(self.path, "a", newline="", encoding="utf-8")
        self._writer = csv.writer(self._handle, lineterminator="\n")

    def _check_and_repair(self) -> None:
        """Check the header, then end the file with a newline: cut off a last line without
        one (:func:`whole_lines`), complete a header alone."""
        with open(self.path, "rb+") as handle:
            data = handle.read()
            cut = data.rfind(b"\n") + 1
            tail = data[cut:]   # empty when the file ends with a newline
            # The whole lines must be UTF-8; a tail cut by a crash may end inside a character.
            first = _decode(self.path, data[:cut] if cut else tail).split("\n", 1)[0]
            header = tuple(h.strip() for h in next(csv.reader([first]), []))
            allowed = (self.columns, self.columns + self.optional)
            if header not in allowed:
                if cut == 0 and len(header) not in map(len, allowed):
                    raise _error(self.path, 1, "header line is incomplete")
                wanted = " or ".join(",".join(a) for a in dict.fromkeys(allowed))
                raise _error(self.path, 1, f"header {','.join(header)} is not {wanted}")
            self.header = header
            kept = len(whole_lines(self.path, data))
            if kept < len(data):
                handle.truncate(kept)
            elif tail:
                handle.write(b"\n")   # read() left the position at the end

    def _add_optional_columns(self) -> None:
        """Rewrite the file (atomically, under the appender's lock) with the optional
        columns, empty in every row so far. The old file stays open until the new one is in
        place, so a rewrite that fails (a full disk) leaves the appender writing rows that
        do not need the columns, to the file as it was."""
        text = _decode(self.path, self.path.read_bytes())
        with atomic_open(self.path, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle, lineterminator="\n")
            rows = csv.reader(io.StringIO(text, newline=""))
            writer.writerow(self.columns + self.optional)
            next(rows)
            writer.writerows(fields + [""] * len(self.optional) for fields in rows if fields)
        self._handle.close()
        self.header = self.columns + self.optional
        self._reopen()

    def _write(self, values: list[str]) -> None:
        self._writer.writerow(values)
        self._handle.flush()
        os.fsync(self._handle.fileno())

    def append(self, row: dict | object) -> None:
        """One row (a dict or dataclass with every column), on disk before this returns."""
        values = _as_row(row, self.columns, self.optional)
        if len(self.header) < len(values) and any(values[len(self.header):]):
            self._add_optional_columns()
        self._write(values[:len(self.header)])

    def close(self) -> None:
        if not self._handle.closed:
            self._handle.close()
        self._lock.close()

    def __enter__(self) -> CsvAppender:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


def write_csv_atomic(path: str | Path, columns: Iterable[str], rows: Iterable[dict | object]
                     ) -> Path:
    """Write a whole CSV via a temp file in the same directory and ``os.replace``."""
    path = Path(path)
    columns = tuple(columns)
    with atomic_open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(columns)
        for row in rows:
            writer.writerow(_as_row(row, columns))
    return path


def next_query_index(path: str | Path, rater_id: str) -> int:
    """Where a rater's session resumes: max(query_index of that rater) + 1, 0 if none."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        return 0
    indices = [_int(path, line, row, "query_index")
               for line, row in _rows(path, ("rater_id", "query_index"))
               if row["rater_id"] == rater_id]
    return max(indices) + 1 if indices else 0

