"""Tests for affordance_ros.learn.datadir: the layout, the directory's checks across its files."""

from __future__ import annotations

import math
import os

import pytest
from data_rows import GRID, IMAGES, cross_dir, label, make_dir, pref, write

from affordance_ros.learn.cache import named_images
from affordance_ros.learn.csvfiles import (
    CROSS_COLUMNS,
    LABEL_COLUMNS,
    PREFERENCE_COLUMNS,
    SPLIT_COLUMNS,
    read_splits,
)
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.records import DataError, PatchLabel, Preference


def test_object_id_and_image_listing(tmp_path):
    assert DataDir.object_id("images/mug_01_view0.jpg") == "mug_01"
    data = make_dir(tmp_path)
    assert data.image_paths() == sorted(IMAGES)
    assert data.splits() == {"mug_01": "train", "knife_02": "eval"}
    assert data.split_of("images/knife_02_view0.jpg") == "eval"
    assert DataDir(tmp_path / "nothing").image_paths() == []


def test_round_trip_preferences_and_labels(tmp_path):
    data = make_dir(tmp_path)
    rows = [pref(), pref(query_index=1, label=0, pair_uncertainty=math.nan,
                         pool_mean_uncertainty=math.nan),
            pref(rater_id="bob", image_path="images/knife_02_view0.jpg", object_id="knife_02")]
    write(data.preferences_path, PREFERENCE_COLUMNS, rows)
    prefs = data.preferences()
    assert prefs[0] == Preference(**pref())
    assert math.isnan(prefs[1].pair_uncertainty) and prefs[1].label == 0
    assert [p.rater_id for p in data.preferences({"bob"})] == ["bob"]
    write(data.labels_path, LABEL_COLUMNS, [label(), label(row=5, col=6, label=0)])
    assert data.labels()[1] == PatchLabel(**label(row=5, col=6, label=0))


def test_split_rule_and_label_split_consistency(tmp_path):
    path = write(tmp_path / "s.csv", SPLIT_COLUMNS, [{"object_id": "mug_01", "split": "val"}])
    with pytest.raises(DataError, match=r"s.csv:2: split 'val' is not train or eval"):
        read_splits(path)
    data = make_dir(tmp_path / "d")
    write(data.labels_path, LABEL_COLUMNS, [label(split="eval")])
    with pytest.raises(DataError, match=r"split 'eval' disagrees with object_split.csv"):
        data.labels()


def test_label_grid_merges_raters_by_majority(tmp_path):
    data = make_dir(tmp_path)
    rows = [label(rater_id=r, label=v) for r, v in (("a", 1), ("b", 1), ("c", 0))]
    rows += [label(row=1, rater_id="a", label=1), label(row=1, rater_id="b", label=0)]
    rows += [label(row=2, rater_id="a", label=0)]
    write(data.labels_path, LABEL_COLUMNS, rows)
    grid = data.label_grid("images/mug_01_view0.jpg")
    assert grid.shape == GRID and grid.dtype.kind == "i"
    assert grid[0, 0] == 1 and grid[1, 0] == -1 and grid[2, 0] == 0
    assert (grid[3:] == -1).all()
    assert data.label_grid("images/knife_02_view0.jpg") is None
    write(data.labels_path, LABEL_COLUMNS, [label(row=4, label=0)])   # re-read on change
    os.utime(data.labels_path, ns=(1, 1))
    assert data.label_grid("images/mug_01_view0.jpg")[4, 0] == 0


def test_preprocessing_record(tmp_path):
    data = DataDir(tmp_path / "d")
    assert data.preprocessing() is None
    data.check_preprocessing("crop", 448)   # nothing recorded: anything goes
    data.record_preprocessing("full", 224)
    assert DataDir(data.root).preprocessing() == {"mode": "full", "input_size": 224}
    data.record_preprocessing("full", 224)
    with pytest.raises(DataError, match=r"preprocessing.json: data was annotated with full "
                                        r"224px, not crop 224px"):
        data.check_preprocessing("crop", 224)
    with pytest.raises(DataError, match="not full 448px"):
        data.record_preprocessing("full", 448)


def test_partly_labelled_images_are_listed_per_rater(tmp_path):
    data = make_dir(tmp_path / "d")
    full = [label(row=r, col=c, label=0) for r in range(16) for c in range(16)]
    knife = dict(image_path="images/knife_02_view0.jpg", object_id="knife_02", split="eval")
    cut = [label(**knife, row=r, col=c) for r in range(16) for c in range(16)][:206]
    write(data.labels_path, LABEL_COLUMNS, [*full, label(rater_id="bob"), *cut])
    assert data.partly_labelled() == [("images/knife_02_view0.jpg", "ann", 206),
                                      ("images/mug_01_view0.jpg", "bob", 1)]


def test_the_images_a_data_directory_names_include_patch_js(tmp_path):
    data = cross_dir(tmp_path)
    write(data.preferences_path, PREFERENCE_COLUMNS + CROSS_COLUMNS,
          [pref(image_path_j="images/knife_03_view0.jpg", object_id_j="knife_03")])
    assert named_images(data) == ["images/knife_03_view0.jpg", "images/mug_01_view0.jpg"]
