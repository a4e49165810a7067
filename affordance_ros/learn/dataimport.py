"""New objects into a data directory, all or nothing: the one writer of every importer.

An import stages each new file (the image and its partners: ``depth/``, ``camera_info/``,
``masks/``, ``regions/``, named after the image) and the new CSV rows in a hidden directory
inside the data directory (``.import-<random>/``) while it reads and checks its input, so nothing
the data directory shows changes before :meth:`DataImport.commit`. The commit writes a
journal (``COMMIT`` in the staging directory), then moves the files into place and merges
the rows into the CSVs, in an order where every step leaves a readable directory
(partners, ``preprocessing.json`` and ``task.json``, ``object_split.csv``, images, patch
labels, ``imports.csv``), and removes the staging directory. An exception during the commit undoes
it; a crash during it (power loss, kill -9) leaves the journal, and the next import into the
directory finishes it before anything else. An import that fails or is interrupted before
its commit leaves the directory as it was (a crash leaves only its hidden staging
directory, which the next import removes).

An import adds new objects: an object id the directory has already is refused, unless the
import appends to it (:meth:`DataImport.append_to`: the node's ``~/snapshot`` adds each
frame as the next view of its object), which keeps the object's split and refuses another.

``imports.csv`` (``source,image_path``) says where each imported image came from; a source
already in it is refused (a bag frame imported twice, into train and eval, say). Patch
labels record the preprocessing they follow in ``preprocessing.json`` (and their task, when
the importer names one, in ``task.json``); an import without labels records nothing, so its
images can still be painted at any input size.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import tempfile
from collections import defaultdict
from collections.abc import Mapping
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.atomic import BusyError, exclusive, write_bytes, write_text
from ..core.geometry import plan_geometry
from ..core.tasks import DEFAULT_TASK
from .csvfiles import LABEL_COLUMNS, SPLIT_COLUMNS, decode_csv, whole_lines
from .datadir import LABELS_FILE, PREPROCESSING_FILE, SPLIT_FILE, TASK_FILE, DataDir, grid_for
from .records import SPLITS, DataError, parse_object_id, parse_view

IMPORTS_FILE = "imports.csv"
IMPORT_COLUMNS = ("source", "image_path")
STAGING_PREFIX = ".import-"
JOURNAL = "COMMIT"
#: The staged files' folder and the staged rows' folder inside a staging directory.
FILES, ROWS = "files", "rows"
#: CSV -> (columns of the rows an import adds, the columns that name a row): merging skips a
#: row already present, so a commit finished again after a crash adds nothing twice.
MERGED: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    SPLIT_FILE: (SPLIT_COLUMNS, ("object_id",)),
    LABELS_FILE: (LABEL_COLUMNS, ("image_path", "row", "col", "rater_id")),
    IMPORTS_FILE: (IMPORT_COLUMNS, ("image_path",)),
}


@dataclass
class ImportReport:
    """What an import did: per imported object its split, and the skipped objects."""

    destination: Path
    splits: dict[str, str] = field(default_factory=dict)
    images: int = 0
    labels: int = 0
    positives: int = 0
    task: str = DEFAULT_TASK   # what a positive label marks
    skipped: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    #: (source, image_path) of every imported image, in import order.
    mapping: list[tuple[str, str]] = field(default_factory=list)

    def summary(self) -> str:
        counts = {s: sum(v == s for v in self.splits.values()) for s in SPLITS}
        labels = (f", {self.labels} patch labels ({self.positives} {self.task})"
                  if self.labels else "")
        lines = [f"imported {len(self.splits)} objects ({counts['train']} train, "
                 f"{counts['eval']} eval), {self.images} images{labels} into "
                 f"{self.destination}"]
        by_reason: dict[str, list[str]] = defaultdict(list)
        for obj, why in sorted(self.skipped.items()):
            by_reason[why].append(obj)
        lines += [f"skipped {len(objs)} ({why}): {', '.join(objs)}"
                  for why, objs in by_reason.items()]
        lines += self.notes
        return "\n".join(lines)


def check_mode_and_size(mode: str, input_size: int) -> None:
    """Refuse a mode or input size no backbone can run, as a DataError."""
    try:
        plan_geometry(input_size, input_size, mode, input_size)
    except ValueError as exc:
        raise DataError(str(exc)) from None


def check_object_id(object_id: str, what: str) -> str:
    """``object_id`` if it is a ``<category>_<id>`` the image names can carry."""
    try:
        parsed = parse_object_id(f"{object_id}_view0.jpg")
    except DataError:
        parsed = None
    if parsed != object_id:
        raise DataError(f"{what} {object_id!r} is not <category>_<id> (letters, digits and "
                        "'-', parts joined by '_', such as mug_01 or kitchen-bin_03)")
    return object_id


def _place(staged: Path, target: Path) -> None:
    """Move one staged file into the data directory (a test injects failures here)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    os.replace(staged, target)


def _read_csv(path: Path, columns: tuple[str, ...], *, adding: bool = False
              ) -> tuple[list[str] | None, list[dict[str, str]]]:
    """(header, rows) of a CSV file that has ``columns``; (None, []) where there is none.
    ``adding``: the file is about to be rewritten with more rows, so a torn last line is
    dropped (:func:`~.csvfiles.whole_lines`) rather than kept as a whole row. Decoded as
    every reader decodes (:func:`~.csvfiles.decode_csv`: a spreadsheet's byte order mark
    skipped, bytes that are not UTF-8 a DataError naming the line)."""
    if not path.is_file() or path.stat().st_size == 0:
        return None, []
    data = path.read_bytes()
    with io.StringIO(decode_csv(path, whole_lines(path, data) if adding else data),
                     newline="") as handle:
        reader = csv.DictReader(handle)
        header = list(reader.fieldnames or [])
        missing = [c for c in columns if c not in header]
        if missing:
            raise DataError(f"{path}:1: missing column(s) {', '.join(missing)}")
        rows = []
        for row in reader:
            if None in row or None in row.values():
                raise DataError(f"{path}:{reader.line_num}: expected {len(header)} fields")
            rows.append(row)
    return header, rows


def _csv_bytes(header: list[str], rows: list[dict[str, str]]) -> bytes:
    out = io.StringIO()
    writer = csv.DictWriter(out, header, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue().encode("utf-8")


class _Commit:
    """Applies a staging directory to its data directory, remembering what it changed so
    that an exception can undo it (:meth:`undo`)."""

    def __init__(self, root: Path, staging: Path) -> None:
        self.root, self.staging = root, staging
        self.moved: list[tuple[Path, Path]] = []              # (staged, target)
        self.rewritten: list[tuple[Path, bytes | None]] = []  # (target, previous bytes)

    def _move_tree(self, relative: str) -> None:
        source = self.staging / FILES / relative
        if not source.exists():
            return
        for staged in sorted(p for p in source.rglob("*") if p.is_file()):
            target = self.root / staged.relative_to(self.staging / FILES)
            _place(staged, target)
            self.moved.append((staged, target))

    def _merge(self, name: str) -> None:
        staged = self.staging / ROWS / name
        if not staged.is_file():
            return
        columns, key = MERGED[name]
        target = self.root / name
        header, rows = _read_csv(target, columns, adding=True)
        have = {tuple(r[c].strip() for c in key) for r in rows}
        _, new = _read_csv(staged, columns)
        added = [r for r in new if tuple(r[c] for c in key) not in have]
        if not added:
            return
        previous = target.read_bytes() if target.exists() else None
        write_bytes(target, _csv_bytes(header or list(columns), rows + added))
        self.rewritten.append((target, previous))

    def apply(self) -> None:
        """Every step skips what is already in place, so a crashed commit can run again."""
        files = self.staging / FILES
        folders = sorted(p.name for p in files.iterdir() if p.is_dir()) \
            if files.is_dir() else []
        for folder in folders:
            if folder != "images":
                self._move_tree(folder)
        for name, what in ((PREPROCESSING_FILE, "preprocessing"), (TASK_FILE, "task")):
            record = files / name
            if record.is_file():
                target = self.root / name
                if target.is_file() and target.read_bytes() != record.read_bytes():
                    raise DataError(f"{target}: another {what} was recorded meanwhile")
                _place(record, target)
                self.moved.append((record, target))
        self._merge(SPLIT_FILE)
        self._move_tree("images")
        self._merge(LABELS_FILE)
        self._merge(IMPORTS_FILE)

    def undo(self) -> None:
        for target, previous in reversed(self.rewritten):
            if previous is None:
                target.unlink(missing_ok=True)
            else:
                write_bytes(target, previous)
        for staged, target in reversed(self.moved):
            os.replace(target, staged)


def recover(root: Path) -> list[str]:
    """Finish the imports a crash interrupted during their commit, and remove the staging
    directories of those it interrupted before; the caller holds the import lock. Returns
    one line per directory, saying which."""
    lines = []
    for staging in sorted(root.glob(f"{STAGING_PREFIX}*")):
        if not staging.is_dir():
            continue
        if (staging / JOURNAL).is_file():
            with exclusive(root / LABELS_FILE):
                _Commit(root, staging).apply()
            lines.append(f"finished an import that was interrupted while committing "
                         f"({staging.name})")
        else:
            lines.append(f"removed an import that was interrupted before committing "
                         f"({staging.name})")
        shutil.rmtree(staging)
    return lines


class DataImport:
    """New objects into the data directory ``root``; use as a context manager.

    Entering takes the import lock (``.import.lock``: one import at a time), finishes or
    removes what a crash left (:func:`recover`) and reads what is there already; leaving
    without :meth:`commit` (an error, Ctrl-C) removes everything staged. Call
    :meth:`check_new` for each new object (or :meth:`append_to` for one that may be there
    already), :meth:`add_view` (and :meth:`add_labels`) for each view, then :meth:`commit`
    with the splits. ``wait=False``: refuse at once (a DataError) while another import
    holds the lock, for a caller that must answer soon (the node's ``~/snapshot``).
    """

    def __init__(self, root: str | Path, mode: str, input_size: int,
                 task: str | None = None, wait: bool = True) -> None:
        check_mode_and_size(mode, input_size)
        self.wait = wait
        self.data = DataDir(root, grid_for(input_size))
        self.mode, self.input_size, self.task = mode, int(input_size), task
        self.data.check_preprocessing(mode, input_size)
        if task is not None:
            self.data.check_task(task)
        self.notes: list[str] = []
        self.existing: set[str] = set()          # object ids there already (read on entry)
        self.existing_splits: dict[str, str] = {}  # their rows of object_split.csv
        self._appending: dict[str, str] = {}     # object -> split, of append_to's objects
        self.imported: dict[str, str] = {}       # source -> image path, from imports.csv
        self.mapping: list[tuple[str, str]] = []
        self._labels: list[tuple[str, str, np.ndarray, str]] = []
        self._views: dict[str, set[int]] = defaultdict(set)
        self._stack = ExitStack()
        self._created_root = False
        self._staging: Path | None = None

    # -- the transaction -------------------------------------------------------------------
    def __enter__(self) -> DataImport:
        root = self.data.root
        if root.exists() and not root.is_dir():
            raise DataError(f"{root}: not a directory")
        self._created_root = not root.exists()
        root.mkdir(parents=True, exist_ok=True)
        try:
            try:
                self._stack.enter_context(exclusive(root / ".import", wait=self.wait))
            except BusyError:
                raise DataError(f"{root}: another import is writing into it; try again once "
                                "it has ended") from None
            self.notes += recover(root)
            self.existing = self._existing_objects()
            self._staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=root))
        except BaseException:
            self._close(committed=False)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self._close(committed=False)
        return False

    def _close(self, committed: bool) -> None:
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)
            self._staging = None
        self._stack.close()
        if self._created_root and not committed:  # a directory this import made goes too
            shutil.rmtree(self.data.root, ignore_errors=True)
        self._created_root = False

    def _existing_objects(self) -> set[str]:
        """Objects already in the directory, after checking its CSVs are readable (a broken
        one is refused now, not after the input was read)."""
        data = self.data
        splits = data.splits() if data.split_path.is_file() else {}
        self.existing_splits = splits
        if data.labels_path.is_file():
            data.labels()
        _, imported = _read_csv(data.root / IMPORTS_FILE, IMPORT_COLUMNS)
        self.imported = {row["source"]: row["image_path"] for row in imported}
        return set(splits) | {parse_object_id(p) for p in data.image_paths()}

    # -- staging ---------------------------------------------------------------------------
    def check_new(self, object_id: str, where: str | Path) -> None:
        """Refuse an object id the directory already has (``where`` names the input), unless
        this import appends to it."""
        if object_id in self.existing and object_id not in self._appending:
            raise DataError(f"{where}: object {object_id!r} is already in {self.data.root}")

    def append_to(self, object_id: str, split: str, where: str | Path) -> int:
        """Let this import add views to ``object_id`` whether or not the directory has it;
        returns the first free view number (after every view it has and every one staged).
        An object there already keeps its split: ``split`` must be it."""
        if split not in SPLITS:
            raise DataError(f"{where}: split {split!r} is not one of {', '.join(SPLITS)}")
        self._check_split(object_id, split, where)
        self._appending[object_id] = split
        views = {view for obj, view in map(parse_view, self.data.image_paths())
                 if obj == object_id} | self._views[object_id]
        return max(views, default=-1) + 1

    def _check_split(self, object_id: str, split: str, where: str | Path) -> None:
        """Refuse appending to an object in another split, or to one without a split."""
        if object_id not in self.existing:
            return
        there = self.existing_splits.get(object_id)
        if there is None:
            raise DataError(f"{where}: object {object_id!r} has images in {self.data.root} "
                            f"but no row in {SPLIT_FILE}")
        if there != split:
            raise DataError(f"{where}: object {object_id!r} is in the {there} split of "
                            f"{self.data.root}, not {split}")

    def add_view(self, object_id: str, view: int, content: bytes | Path, suffix: str,
                 source: str, partners: Mapping[str, tuple[bytes | Path, str]] | None = None
                 ) -> str:
        """Stage view ``view`` of a new object: ``images/<object>_view<k><suffix>`` and each
        partner ``folder -> (content, suffix)`` as ``<folder>/<object>_view<k><suffix>``.
        Returns the image path (``images/...``)."""
        assert self._staging is not None, "add_view outside the with block"
        self.check_new(object_id, source)
        try:   # imports.csv is UTF-8: a file name that is not (kept as surrogates) cannot go in
            source.encode("utf-8")
        except UnicodeEncodeError:
            raise DataError(f"{source.encode('utf-8', 'backslashreplace').decode()}: the file "
                            "name is not UTF-8; rename it") from None
        if source in self.imported:
            raise DataError(f"{source}: already imported as {self.imported[source]}")
        if view in self._views[object_id]:
            raise DataError(f"{source}: view {view} of {object_id!r} is staged twice")
        self._views[object_id].add(view)
        stem = f"{object_id}_view{view}"
        files = {"images": (content, suffix), **(partners or {})}
        for folder, (data, ext) in files.items():
            relative = f"{folder}/{stem}{ext}"
            if (self.data.root / relative).exists():
                raise DataError(f"{source}: {self.data.root / relative} exists already")
            staged = self._staging / FILES / relative
            staged.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(data, Path):
                shutil.copyfile(data, staged)
            else:
                staged.write_bytes(data)
        image_path = f"images/{stem}{suffix}"
        self.mapping.append((source, image_path))
        return image_path

    def add_labels(self, image_path: str, grid: np.ndarray, rater_id: str) -> None:
        """Patch labels (0/1 on the directory's grid) of a staged image."""
        if tuple(grid.shape) != self.data.grid:
            raise DataError(f"{image_path}: label grid {grid.shape} is not "
                            f"{self.data.grid}")
        self._labels.append((image_path, parse_object_id(image_path), grid, rater_id))

    def commit(self, splits: Mapping[str, str]) -> ImportReport:
        """Put everything staged in place (see the module docstring); ``splits`` gives each
        new object's split. Returns the report (the importers add their notes)."""
        assert self._staging is not None, "commit outside the with block"
        staged = {obj for obj, views in self._views.items() if views}
        if set(splits) != staged:
            raise DataError(f"splits name {sorted(splits)}, the staged objects are "
                            f"{sorted(staged)}")
        for obj, split in self._appending.items():
            if obj in splits and splits[obj] != split:
                raise DataError(f"object {obj!r} was appended to as {split}, committed as "
                                f"{splits[obj]}")
        report = ImportReport(self.data.root, dict(splits), notes=list(self.notes),
                              mapping=list(self.mapping), task=self.task or DEFAULT_TASK)
        report.images = len(self.mapping)
        rows = self._staging / ROWS
        rows.mkdir()
        split_rows = [{"object_id": o, "split": s} for o, s in sorted(splits.items())]
        (rows / SPLIT_FILE).write_bytes(_csv_bytes(list(MERGED[SPLIT_FILE][0]), split_rows))
        label_rows = [{"image_path": path, "object_id": obj, "split": splits[obj],
                       "row": str(r), "col": str(c), "label": str(int(grid[r, c])),
                       "rater_id": rater}
                      for path, obj, grid, rater in self._labels
                      for r in range(grid.shape[0]) for c in range(grid.shape[1])]
        if label_rows:
            (rows / LABELS_FILE).write_bytes(_csv_bytes(list(MERGED[LABELS_FILE][0]),
                                                        label_rows))
            report.labels = len(label_rows)
            report.positives = sum(row["label"] == "1" for row in label_rows)
            if self.data.preprocessing() is None:
                (self._staging / FILES / PREPROCESSING_FILE).write_text(json.dumps(
                    {"mode": self.mode, "input_size": self.input_size}))
            if self.task is not None and not self.data.task_path.is_file():
                (self._staging / FILES / TASK_FILE).write_text(json.dumps({"task": self.task}))
        (rows / IMPORTS_FILE).write_bytes(_csv_bytes(
            list(IMPORT_COLUMNS), [{"source": s, "image_path": p} for s, p in self.mapping]))
        with exclusive(self.data.labels_path):  # a painter rewrites the labels under it
            self.existing = self._existing_objects()  # what another writer added meanwhile
            for obj in sorted(splits):
                self.check_new(obj, "import")
                if obj in self._appending:
                    self._check_split(obj, splits[obj], "import")
            write_text(self._staging / JOURNAL, "moving into place\n")
            commit = _Commit(self.data.root, self._staging)
            try:
                commit.apply()
            except BaseException:
                try:
                    commit.undo()
                except BaseException:
                    self._staging = None  # keep the journal: the next import finishes it
                    raise
                (self._staging / JOURNAL).unlink()
                raise
        self._close(committed=True)
        return report
