"""The pick and grasp metrics of affordance_ros.learn.metrics on hand-made regions and parts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from affordance_ros.learn.metrics import (
    Rod,
    closing_axis_ok,
    grasp_part_checks,
    pick_hits,
    pixel_auroc,
    pixel_pick_metrics,
    top_hit_rate,
)


def _bars() -> np.ndarray:
    """A horizontal bar (60 x 6) and, apart from it, a vertical one (6 x 40)."""
    region = np.zeros((100, 120), bool)
    region[20:26, 10:70] = True
    region[40:80, 100:106] = True
    return region


def test_pick_hits_and_hit_rates():
    region = _bars()
    picks = [(30, 22), (5, 5), (102, 50), (-1, 22), (200, 50), (11, 21)]
    assert pick_hits(picks, region).tolist() == [True, False, True, False, False, True]
    assert top_hit_rate(picks, region, 1) == 1.0
    assert top_hit_rate(picks, region, 5) == pytest.approx(2 / 5)
    assert top_hit_rate(picks[1:3], region, 5) == pytest.approx(1 / 2)   # fewer than 5
    assert math.isnan(top_hit_rate([], region, 5))
    assert math.isnan(top_hit_rate(picks, np.zeros_like(region), 1))   # no ground truth


def test_pixel_auroc_over_every_pixel():
    region = _bars()
    assert pixel_auroc(region.astype(np.float32), region) == 1.0
    assert pixel_auroc(1.0 - region, region) == 0.0
    heat = np.zeros(region.shape)
    heat[20:26, 10:40] = 1.0      # half the first bar above everything else, ties elsewhere
    positives, negatives = int(region.sum()), int((~region).sum())
    expected = (180 * negatives + (positives - 180) * negatives * 0.5) / (positives * negatives)
    assert pixel_auroc(heat, region) == pytest.approx(expected)
    with pytest.raises(ValueError, match="region is"):
        pixel_auroc(heat[:50], region)


@pytest.mark.parametrize("u, v, angle_deg, expected", [
    (30, 22, 90.0, 1.0),    # across the horizontal bar
    (30, 22, -90.0, 1.0),   # the same direction
    (30, 22, 65.0, 1.0),    # 25 degrees off
    (30, 22, 55.0, 0.0),    # 35 degrees off
    (30, 22, 0.0, 0.0),     # along the bar
    (102, 50, 0.0, 1.0),    # the vertical bar: its own minor axis
    (102, 50, 90.0, 0.0),
    (5, 5, 90.0, None),     # outside the region
])
def test_closing_axis_against_the_region_part_holding_the_pick(u, v, angle_deg, expected):
    value = closing_axis_ok(u, v, math.radians(angle_deg), _bars())
    assert math.isnan(value) if expected is None else value == expected


def test_no_axis_to_check_in_a_round_region():
    region = np.zeros((50, 50), bool)
    region[10:30, 10:30] = True
    assert math.isnan(closing_axis_ok(20, 20, 0.0, region))
    assert closing_axis_ok(20, 20, 0.0, region, min_ratio=1.0) in (0.0, 1.0)


def test_pixel_pick_metrics_of_one_image():
    region = _bars()
    metrics = pixel_pick_metrics(region.astype(float), [(30, 22), (5, 5)], math.pi / 2, region)
    assert metrics == {"top1_hit": 1.0, "top1_within": 1.0, "top5_hit": 0.5, "pixel_auroc": 1.0,
                       "axis_ok": 1.0}
    empty = pixel_pick_metrics(region.astype(float), [], 0.0, region)
    assert math.isnan(empty["top1_hit"]) and math.isnan(empty["axis_ok"])
    assert math.isnan(empty["top1_within"])


# -- 3D ----------------------------------------------------------------------------------------
ROD = Rod((-0.05, 0.0, 0.5), (0.05, 0.0, 0.5), 0.015)   # along camera x, 50 cm away
TOP = (0.01, 0.0, 0.485)                                  # its surface facing the camera


def test_a_good_grasp_passes_every_check():
    checks = grasp_part_checks(TOP, (0, 0, 1), (0, 1, 0), 0.04, [ROD], 0.08)
    assert checks == {"on_part": 1.0, "axis_ok": 1.0, "width_ok": 1.0, "approach_ok": 1.0}


@pytest.mark.parametrize("change, failed", [
    ({"closing": (1, 0, 0)}, "axis_ok"),                              # along the rod
    ({"closing": (math.sin(math.radians(35)), math.cos(math.radians(35)), 0)}, "axis_ok"),
    ({"width": 0.025}, "width_ok"),                                   # under the diameter
    ({"width": 0.09}, "width_ok"),                                    # over the gripper
    ({"approach": (0, math.sin(math.radians(40)), math.cos(math.radians(40)))}, "approach_ok"),
    ({"approach": (0, 0, -1)}, "approach_ok"),                        # from behind
])
def test_each_check_fails_on_its_own(change, failed):
    grasp = {"position": TOP, "approach": (0, 0, 1), "closing": (0, 1, 0), "width": 0.04,
             **change}
    checks = grasp_part_checks(**grasp, parts=[ROD], gripper_max_width=0.08)
    assert checks[failed] == 0.0
    assert all(value == 1.0 for name, value in checks.items() if name != failed)


def test_off_the_part_or_without_3d():
    off = grasp_part_checks((0.0, 0.0, 0.44), (0, 0, 1), (0, 1, 0), 0.04, [ROD], 0.08)
    assert off["on_part"] == 0.0
    assert all(math.isnan(off[name]) for name in ("axis_ok", "width_ok", "approach_ok"))
    nan3 = (math.nan,) * 3
    missing = grasp_part_checks(nan3, nan3, nan3, math.nan, [ROD], 0.08)
    assert all(math.isnan(value) for value in missing.values())
    assert all(math.isnan(v) for v in grasp_part_checks(TOP, (0, 0, 1), (0, 1, 0), 0.04, [],
                                                        0.08).values())


def test_the_nearest_part_is_the_one_checked():
    upright = Rod((0.2, -0.05, 0.6), (0.2, 0.05, 0.6), 0.01)   # along camera y
    near_upright = (0.2, 0.0, 0.59)
    checks = grasp_part_checks(near_upright, (0, 0, 1), (1, 0, 0), 0.03, [ROD, upright], 0.08)
    assert checks == {"on_part": 1.0, "axis_ok": 1.0, "width_ok": 1.0, "approach_ok": 1.0}
    assert ROD.axis() == pytest.approx([1.0, 0.0, 0.0])


def test_a_tapered_rod_has_its_radius_and_normal_at_each_point():
    """A bottle neck: a cone frustum along camera y, radius 2 cm at a, 1 cm at b."""
    neck = Rod((0.0, 0.0, 0.5), (0.0, 0.1, 0.5), 0.02, 0.01)
    side = (0.0, 0.05, 0.485)                        # halfway, on the side facing the camera
    assert neck.radius_at(side) == pytest.approx(0.015)
    assert neck.surface_gap(side) == pytest.approx(0.0, abs=1e-12)
    assert neck.surface_gap((0.0, 0.05, 0.5)) == pytest.approx(-0.015 / math.sqrt(1.01))
    inward = neck.inward_normal(side)                # tilted towards b, where it narrows
    np.testing.assert_allclose(inward, np.array([0.0, -0.1, 1.0]) / math.sqrt(1.01))
    np.testing.assert_allclose(neck.inward_normal((0.0, 0.12, 0.5)), [0.0, -1.0, 0.0])
    assert neck.inward_normal((0.0, 0.03, 0.5)) is None      # on the axis
    assert grasp_part_checks(side, (0, 0, 1), (1, 0, 0), 0.035, [neck], 0.08) == \
        {"on_part": 1.0, "axis_ok": 1.0, "width_ok": 1.0, "approach_ok": 1.0}
    narrow = grasp_part_checks(side, (0, 0, 1), (1, 0, 0), 0.025, [neck], 0.08)
    assert narrow["width_ok"] == 0.0                 # under the diameter there (3 cm)
    on_axis = grasp_part_checks((0.0, 0.03, 0.5), (0, 0, 1), (1, 0, 0), 0.05, [neck], 0.08)
    assert on_axis["on_part"] == 1.0 and math.isnan(on_axis["approach_ok"])
