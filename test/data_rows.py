"""Rows and a small data directory for the tests of the data directory's records, CSV files
and layout (test/learn/test_records.py, test_csvfiles.py, test_datadir.py)."""

from __future__ import annotations

from pathlib import Path

from affordance_ros.learn.csvfiles import SPLIT_COLUMNS, write_csv_atomic
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.records import Preference

GRID = (16, 16)
IMAGES = {"images/mug_01_view0.jpg", "images/knife_02_view0.jpg"}


def pref(**changes) -> dict:
    row = dict(image_path="images/mug_01_view0.jpg", object_id="mug_01", row_i=1, col_i=2,
               row_j=3, col_j=4, label=1, rater_id="ann", query_index=0,
               pair_uncertainty=0.5, pool_mean_uncertainty=0.25)
    row.update(changes)
    return row


def label(**changes) -> dict:
    row = dict(image_path="images/mug_01_view0.jpg", object_id="mug_01", split="train",
               row=0, col=0, label=1, rater_id="ann")
    row.update(changes)
    return row


def write(path: Path, columns, rows) -> Path:
    return write_csv_atomic(path, columns, rows)


def make_dir(root: Path) -> DataDir:
    (root / "images").mkdir(parents=True)
    for name in IMAGES:
        (root / name).write_bytes(b"not decoded by datadir.py")
    (root / "images" / ".hidden.jpg").write_bytes(b"")
    (root / "images" / "notes.txt").write_text("ignored")
    write(root / "object_split.csv", SPLIT_COLUMNS,
          [{"object_id": "mug_01", "split": "train"}, {"object_id": "knife_02", "split": "eval"}])
    return DataDir(root)


def cross_dir(root: Path) -> DataDir:
    """make_dir's directory with a second train object, knife_03."""
    data = make_dir(root)
    (root / "images" / "knife_03_view0.jpg").write_bytes(b"")
    write(data.split_path, SPLIT_COLUMNS, [{"object_id": o, "split": s} for o, s in
                                           (("mug_01", "train"), ("knife_02", "eval"),
                                            ("knife_03", "train"))])
    return data


def cross(**changes) -> Preference:
    row = pref(image_path_j="images/knife_03_view0.jpg", object_id_j="knife_03")
    row.update(changes)
    return Preference(**row)
