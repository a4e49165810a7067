"""Tests for affordance_ros.core.region: the shape of known pixel regions and the angles of
undirected image directions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from affordance_ros.core.region import axis_difference, region_shape, wrap_angle


def test_region_shape_of_known_regions():
    bar = np.zeros((50, 80), bool)
    bar[20:26, 10:70] = True
    shape = region_shape(bar)
    assert shape.angle == pytest.approx(0.0)
    assert shape.minor_angle == pytest.approx(math.pi / 2)
    assert shape.elongation == pytest.approx(60 / 6, rel=0.01)
    assert (shape.u, shape.v) == pytest.approx((39.5, 22.5))
    dot = np.zeros((5, 5), bool)
    dot[2, 2] = True
    assert region_shape(dot).elongation == pytest.approx(1.0)
    with pytest.raises(ValueError, match="empty"):
        region_shape(np.zeros((5, 5), bool))


def test_undirected_angles_wrap_into_a_half_turn():
    assert wrap_angle(0.0) == 0.0
    assert wrap_angle(-math.pi / 2) == math.pi / 2          # the open end maps to the closed
    assert wrap_angle(3 * math.pi / 4) == pytest.approx(-math.pi / 4)
    assert wrap_angle(math.pi + 0.1) == pytest.approx(0.1)
    assert axis_difference(0.1, math.pi + 0.1) == pytest.approx(0.0, abs=1e-12)
    assert axis_difference(0.0, math.pi / 2) == pytest.approx(math.pi / 2)
    assert axis_difference(math.radians(170), math.radians(10)) == pytest.approx(
        math.radians(20))


def test_a_diagonal_bar_has_its_direction():
    bar = np.zeros((60, 60), np.uint8)
    for i in range(10, 50):
        bar[i, i - 1:i + 2] = 1
    shape = region_shape(bar.astype(bool))
    assert shape.angle == pytest.approx(math.pi / 4, abs=0.01)   # (the ends are not symmetric)
    assert shape.minor_angle == pytest.approx(-math.pi / 4, abs=0.01)
    assert shape.elongation > 5
