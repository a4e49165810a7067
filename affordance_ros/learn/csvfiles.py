"""The CSV files of a data directory (paper appendix A): their columns, validated readers,
and writers that lose nothing.

A preferences CSV holds one row per answered pair (PREFERENCE_COLUMNS, then optionally
CROSS_COLUMNS), a labels CSV one row per painted patch (LABEL_COLUMNS), a split CSV one row
per object (SPLIT_COLUMNS). The CSVs store PATCH-GRID coordinates (row, col); readers take
the grid of the preprocessing in use and reject coordinates outside it.

The two CROSS_COLUMNS (patch j's image and object in a cross-image pair) come after the
paper's columns and only into a file that holds a cross-image row: a file without them is
read and appended to as before (every pair within one image), and the first cross-image row
appended rewrites its header atomically (:class:`CsvAppender`).

Readers reject bad input with a one-line :class:`~.records.DataError`
``"<file>:<line>: <what>"``. Writers never leave a half-written file
(:func:`write_csv_atomic`), and annotation logs append, flush and fsync row by row
(:class:`CsvAppender`, :class:`SharedAppender` for many sessions at once) so a crash loses
no answer.
"""

from __future__ import annotations

import codecs
import csv
import dataclasses
import io
import logging
import math
import os
import re
import threading
import unicodedata
from collections.abc import Iterable, Iterator
from contextlib import ExitStack
from pathlib import Path

from ..core.atomic import BusyError, atomic_open, exclusive
from .records import SPLITS, DataError, PatchLabel, Preference, error_at, parse_object_id

PREFERENCE_COLUMNS = ("image_path", "object_id", "row_i", "col_i", "row_j", "col_j", "label",
                      "rater_id", "query_index", "pair_uncertainty", "pool_mean_uncertainty")
#: Optional last columns of a preferences CSV: patch j's image and object when it is not
#: ``image_path`` (empty cells: the same image).
CROSS_COLUMNS = ("image_path_j", "object_id_j")
LABEL_COLUMNS = ("image_path", "object_id", "split", "row", "col", "label", "rater_id")
SPLIT_COLUMNS = ("object_id", "split")
#: The optional last columns a CSV format may grow (a file holds them all or none).
OPTIONAL_COLUMNS: dict[tuple[str, ...], tuple[str, ...]] = {PREFERENCE_COLUMNS: CROSS_COLUMNS}

_log = logging.getLogger(__name__)


# -- reading ---------------------------------------------------------------------------------
def decode_csv(path: Path, data: bytes) -> str:
    """A CSV file's text: UTF-8, after the byte order mark that spreadsheet programs write
    (which would otherwise become part of the first column's name). Bytes that are not
    UTF-8 are a DataError naming the line and the bytes."""
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8):]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise error_at(path, line, f"bytes {data[exc.start:exc.end]!r} are not UTF-8 (save "
                                   "the file as UTF-8)") from None


def _rows(path: Path, columns: tuple[str, ...], optional: tuple[str, ...] = ()
          ) -> Iterator[tuple[int, dict[str, str]]]:
    """(line number, row) pairs of a CSV after checking its header names ``columns``; the
    ``optional`` columns come all or none, an empty cell for each in a file without them."""
    if not path.is_file():
        raise error_at(path, None, "no such file")
    with io.StringIO(decode_csv(path, path.read_bytes()), newline="") as handle:
        reader = csv.DictReader(handle)
        header = reader.fieldnames
        if not header:
            raise error_at(path, 1, f"empty file; expected header {','.join(columns)}")
        missing = [c for c in columns if c not in header]
        if missing:
            raise error_at(path, 1, f"missing column(s) {', '.join(missing)}")
        present = [c for c in optional if c in header]
        if present and len(present) < len(optional):
            raise error_at(path, 1, f"column(s) {', '.join(present)} without "
                                    f"{', '.join(c for c in optional if c not in header)}")
        blank = {c: "" for c in optional if c not in header}
        for row in reader:
            # DictReader files extra fields under None and fills missing ones with None:
            # either is a row of the wrong length, even where the column is not required.
            if None in row or None in row.values():
                got = len(header) + len(row.get(None, ())) - list(row.values()).count(None)
                raise error_at(path, reader.line_num,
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
        raise error_at(path, line, f"{column} {row[column]!r} is not an integer")
    return value


def _float(path: Path, line: int, row: dict[str, str], column: str) -> float:
    text = row[column]
    if text == "" or text.lower() == "nan":
        return math.nan
    if not _ASCII_FLOAT.fullmatch(text):
        raise error_at(path, line, f"{column} {text!r} is not a number")
    return float(text)


def _check_cell(path: Path, line: int, names: tuple[str, str], cell: tuple[int, int],
                grid: tuple[int, int]) -> None:
    rows, cols = grid
    if not (0 <= cell[0] < rows and 0 <= cell[1] < cols):
        raise error_at(path, line, f"patch ({names[0]},{names[1]})=({cell[0]},{cell[1]}) is "
                                   f"outside the {rows}x{cols} grid")


def _check_label(path: Path, line: int, text: str) -> int:
    if text not in ("0", "1"):
        raise error_at(path, line, f"label {text!r} is not 0 or 1")
    return int(text)


def _check_image(path: Path, line: int, row: dict[str, str],
                 known_images: set[str] | None,
                 columns: tuple[str, str] = ("image_path", "object_id")) -> None:
    """The row's image (the ``columns`` image and object cells) is known and named after
    the object the row gives."""
    image_column, object_column = columns
    image = row[image_column]
    if known_images is not None and image not in known_images:
        raise error_at(path, line, f"unknown {image_column} {image!r} (not in images/)")
    try:
        parsed = parse_object_id(image)
    except DataError as exc:
        raise error_at(path, line, str(exc)) from None
    if row[object_column] != parsed:
        raise error_at(path, line, f"{object_column} {row[object_column]!r} does not match "
                                   f"{image_column} {image!r} (object {parsed!r})")


def _check_image_j(path: Path, line: int, row: dict[str, str],
                   known_images: set[str] | None, splits: dict[str, str] | None) -> None:
    """A cross-image row's patch j: a known image, its object's, in the split of patch i's
    (a pair across the splits would train on an eval object)."""
    if not row["image_path_j"]:
        if row["object_id_j"]:
            raise error_at(path, line, f"object_id_j {row['object_id_j']!r} without "
                                       "image_path_j")
        return
    _check_image(path, line, row, known_images, CROSS_COLUMNS)
    if splits is None:
        return
    split_i, split_j = splits.get(row["object_id"]), splits.get(row["object_id_j"])
    if split_i is not None and split_j is not None and split_i != split_j:
        raise error_at(path, line, f"image_path_j {row['image_path_j']!r} is in the {split_j} "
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
                raise error_at(path, line, f"object_id_j {row['object_id_j']!r} does not match "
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
            raise error_at(path, line, "pair compares a patch with itself")
        label = _check_label(path, line, row["label"])
        if problem := rater_problem(row["rater_id"]):
            raise error_at(path, line, problem)
        key = (row["rater_id"], ints["query_index"])
        if key in seen:
            raise error_at(path, line, f"duplicate row: rater {key[0]!r} query_index {key[1]} "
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
            raise error_at(path, line, f"split {row['split']!r} is not train or eval")
        cell = (_int(path, line, row, "row"), _int(path, line, row, "col"))
        _check_cell(path, line, ("row", "col"), cell, grid)
        label = _check_label(path, line, row["label"])
        if problem := rater_problem(row["rater_id"]):
            raise error_at(path, line, problem)
        key = (row["image_path"], cell[0], cell[1], row["rater_id"])
        if key in seen:
            raise error_at(path, line, f"duplicate row: patch ({cell[0]},{cell[1]}) of "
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
            raise error_at(path, line, "empty object_id")
        if split not in SPLITS:
            raise error_at(path, line, f"split {split!r} is not train or eval")
        if object_id in out:
            raise error_at(path, line, f"duplicate row: object {object_id!r} already on line "
                                       f"{lines[object_id]}")
        out[object_id] = split
        lines[object_id] = line
    return out


# -- writing ---------------------------------------------------------------------------------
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
            raise error_at(self.path, None, "another collect or serve is writing it: one at "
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
            first = decode_csv(self.path, data[:cut] if cut else tail).split("\n", 1)[0]
            header = tuple(h.strip() for h in next(csv.reader([first]), []))
            allowed = (self.columns, self.columns + self.optional)
            if header not in allowed:
                if cut == 0 and len(header) not in map(len, allowed):
                    raise error_at(self.path, 1, "header line is incomplete")
                wanted = " or ".join(",".join(a) for a in dict.fromkeys(allowed))
                raise error_at(self.path, 1, f"header {','.join(header)} is not {wanted}")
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
        text = decode_csv(self.path, self.path.read_bytes())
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



class SharedAppender(CsvAppender):
    """``preferences_train.csv`` for every rater's session: one file handle and one lock, so
    answers arriving together are written one whole row after the other. A session closes
    its log when it ends; this one stays open for the other raters until
    :meth:`close_shared`."""

    def __init__(self, path: str | Path, columns: Iterable[str]) -> None:
        super().__init__(path, columns)
        self.lock = threading.Lock()

    def append(self, row: dict | object) -> None:
        with self.lock:
            super().append(row)

    def close(self) -> None:
        """One session ended: the file stays open for the others."""

    def close_shared(self) -> None:
        with self.lock:
            super().close()
