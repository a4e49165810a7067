"""Tests for affordance_ros.learn.records: object ids from image names, the pair key."""

from __future__ import annotations

import pytest
from data_rows import cross, pref

from affordance_ros.learn.records import DataError, Preference, parse_object_id


def test_object_id_parsing():
    assert parse_object_id("images/mug_01_view0.jpg") == "mug_01"
    assert parse_object_id("wrap_grasp_tool_07_view12.png") == "wrap_grasp_tool_07"
    for bad in ("mug_view0.jpg", "mug_01.jpg", "mug_01_view.jpg", "mug_01_view0.gif"):
        with pytest.raises(DataError, match="<category>_<id>_view<k>"):
            parse_object_id(bad)


def test_cross_image_pairs_are_one_key_whichever_patch_came_first(tmp_path):
    a = cross()
    b = cross(image_path="images/knife_03_view0.jpg", object_id="knife_03", row_i=3,
              col_i=4, row_j=1, col_j=2, image_path_j="images/mug_01_view0.jpg",
              object_id_j="mug_01", label=0)
    assert a.unordered_pair == b.unordered_pair
    assert a.prefers_smaller == b.prefers_smaller
    same_cells = cross(row_j=1, col_j=2)   # patch (1,2) of two images: a pair, not a self
    assert same_cells.unordered_pair != Preference(**pref()).unordered_pair
    assert Preference(**pref(image_path_j="images/mug_01_view0.jpg",
                             object_id_j="mug_01")) == Preference(**pref())
