"""DataImport's append mode: views added to an object a data directory has already (what
the node's ~/snapshot does per frame), its split kept, all or nothing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from import_data import directory_contents, rows

from affordance_ros.core.images import encode_png
from affordance_ros.learn import dataimport
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.dataimport import DataImport
from affordance_ros.learn.records import DataError

PIXELS = encode_png(np.zeros((4, 4, 3), np.uint8))


def _append(root: Path, object_id: str, split: str, source: str,
            partners: dict | None = None) -> str:
    with DataImport(root, "full", 224) as batch:
        view = batch.append_to(object_id, split, root)
        path = batch.add_view(object_id, view, PIXELS, ".png", source, partners)
        batch.commit({object_id: split})
    return path


def _import_new(root: Path, object_id: str, views: int, split: str = "train") -> None:
    with DataImport(root, "full", 224) as batch:
        batch.check_new(object_id, "test")
        for view in range(views):
            batch.add_view(object_id, view, PIXELS, ".png", f"new:{object_id}:{view}")
        batch.commit({object_id: split})


def test_appending_adds_the_next_view_and_keeps_one_split_row(tmp_path):
    root = tmp_path / "data"
    paths = [_append(root, "mug_02", "eval", f"cam@{i}",
                     {"depth": (PIXELS, ".png")} if i == 1 else None) for i in range(3)]
    assert paths == [f"images/mug_02_view{k}.png" for k in range(3)]
    assert DataDir(root).splits() == {"mug_02": "eval"}
    assert rows(root / "object_split.csv") == [{"object_id": "mug_02", "split": "eval"}]
    assert [r["image_path"] for r in rows(root / "imports.csv")] == paths
    assert sorted(p.name for p in (root / "depth").iterdir()) == ["mug_02_view1.png"]


def test_appending_goes_after_the_views_an_import_made_and_new_objects_stay_refused(tmp_path):
    root = tmp_path / "data"
    _import_new(root, "bin_01", 2)
    assert _append(root, "bin_01", "train", "cam@1") == "images/bin_01_view2.png"
    with pytest.raises(DataError, match="object 'bin_01' is already in"):
        _import_new(root, "bin_01", 1)  # an import that does not append still refuses it


@pytest.mark.parametrize("split_row, problem", [
    ("bin_01,train", "is in the train split of .*, not eval"),
    (None, "has images in .* but no row in object_split.csv"),
])
def test_appending_refuses_another_split_and_writes_nothing(tmp_path, split_row, problem):
    root = tmp_path / "data"
    _import_new(root, "bin_01", 1)
    if split_row is None:
        (root / "object_split.csv").write_text("object_id,split\n")
    before = directory_contents(root)
    with pytest.raises(DataError, match=problem):
        _append(root, "bin_01", "eval", "cam@1")
    with pytest.raises(DataError, match="split 'test' is not one of train, eval"):
        _append(root, "bin_01", "test", "cam@1")
    assert directory_contents(root) == before


def test_the_same_source_twice_is_refused(tmp_path):
    root = tmp_path / "data"
    _append(root, "mug_02", "train", "cam@1")
    with pytest.raises(DataError, match=r"cam@1: already imported as images/mug_02_view0\.png"):
        _append(root, "mug_02", "train", "cam@1")


def test_a_failed_append_leaves_the_directory_as_it_was(tmp_path, monkeypatch):
    root = tmp_path / "data"
    _append(root, "mug_02", "train", "cam@1")
    before = directory_contents(root)
    place = dataimport._place

    def failing(staged: Path, target: Path) -> None:
        if target.parent.name == "images":
            raise OSError("disk full")
        place(staged, target)

    monkeypatch.setattr(dataimport, "_place", failing)
    with pytest.raises(OSError, match="disk full"):
        _append(root, "mug_02", "train", "cam@2", {"depth": (PIXELS, ".png")})
    assert directory_contents(root) == before
    assert not list(root.glob(".import-*"))


def test_an_import_that_may_not_wait_is_refused_while_another_holds_the_directory(tmp_path):
    """``wait=False`` (the node's snapshot): a one-line refusal at once, nothing written; a
    waiting import (the CLI's) would queue behind the other instead."""
    root = tmp_path / "data"
    _append(root, "mug_02", "train", "cam@0")
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    with dataimport.exclusive(root / ".import"):   # another import, mid-way
        with pytest.raises(DataError, match=f"^{root}: another import is writing into it"):
            with DataImport(root, "full", 224, wait=False):
                pass
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before
    assert _append(root, "mug_02", "train", "cam@1") == "images/mug_02_view1.png"


def test_an_import_drops_a_torn_last_line_of_a_csv_it_adds_to(tmp_path, caplog):
    """imports.csv (and the labels and splits, merged the same way) ending in a line
    without newline: a torn write, dropped with a warning, not rewritten as a whole row."""
    root = tmp_path / "data"
    _append(root, "mug_02", "train", "cam@1")
    imports = root / "imports.csv"
    imports.write_bytes(imports.read_bytes() + b"cam@2,images/mug_02_vi")
    with caplog.at_level("WARNING", logger="affordance_ros.learn.csvfiles"):
        _append(root, "mug_02", "train", "cam@3")
    assert rows(imports) == [{"source": "cam@1", "image_path": "images/mug_02_view0.png"},
                             {"source": "cam@3", "image_path": "images/mug_02_view1.png"}]
    assert f"{imports}:3: dropped an incomplete last line (22 bytes" in caplog.text


def test_an_import_reads_the_csvs_it_adds_to_as_every_reader_does(tmp_path):
    """A byte order mark (a spreadsheet's save of object_split.csv) is skipped, as DataDir
    reads it; bytes that are not UTF-8 are one DataError naming the file and line, and the
    directory is left as it was."""
    root = tmp_path / "data"
    _import_new(root, "bin_01", 1)
    split = root / "object_split.csv"
    split.write_bytes(b"\xef\xbb\xbf" + split.read_bytes())
    assert DataDir(root).splits() == {"bin_01": "train"}
    _import_new(root, "bin_02", 1)
    assert DataDir(root).splits() == {"bin_01": "train", "bin_02": "train"}
    imports = root / "imports.csv"
    imports.write_bytes(imports.read_bytes() + b"caf\xf6,images/x.png\n")
    before = directory_contents(root)
    with pytest.raises(DataError, match=r"imports\.csv:4: bytes b'\\xf6' are not UTF-8"):
        _import_new(root, "bin_03", 1)
    assert directory_contents(root) == before
