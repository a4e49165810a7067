"""Tests for affordance_ros.core.geometry: pixel <-> patch mapping and depth deprojection."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from affordance_ros.core.geometry import Intrinsics, deproject, plan_geometry

ODD_SIZES = [(37, 53), (481, 641), (200, 1000), (1000, 200)]
MODES_SIZES = list(itertools.product(("crop", "full"), (224, 448)))


@pytest.mark.parametrize(("height", "width"), ODD_SIZES)
@pytest.mark.parametrize(("mode", "input_size"), MODES_SIZES)
def test_patch_centre_round_trips_to_its_patch(height, width, mode, input_size):
    geo = plan_geometry(height, width, mode, input_size)
    rows, cols = geo.grid
    assert (rows, cols) == (input_size // 14, input_size // 14)
    rr, cc = np.mgrid[0:rows, 0:cols]
    u, v = geo.patch_centre(rr, cc)
    assert u.min() >= 0 and u.max() < width and v.min() >= 0 and v.max() < height
    row, col, inside = geo.pixel_to_patch(u, v)
    assert inside.all()
    np.testing.assert_array_equal(row, rr)
    np.testing.assert_array_equal(col, cc)


@pytest.mark.parametrize(("height", "width"), ODD_SIZES)
@pytest.mark.parametrize("input_size", (224, 448))
def test_crop_keeps_aspect_and_centres(height, width, input_size):
    geo = plan_geometry(height, width, "crop", input_size)
    short = round(input_size * 256 / 224)
    assert min(geo.resized_size) == short
    assert geo.scale_x == pytest.approx(geo.scale_y, rel=0.02)  # rounding only
    new_h, new_w = geo.resized_size
    assert abs((new_w - input_size) - 2 * geo.offset_x) <= 1
    assert abs((new_h - input_size) - 2 * geo.offset_y) <= 1


def test_full_mode_covers_every_pixel():
    geo = plan_geometry(481, 641, "full", 224)
    vv, uu = np.mgrid[0:481, 0:641]
    row, col, inside = geo.pixel_to_patch(uu, vv)
    assert inside.all()
    assert (row.min(), row.max(), col.min(), col.max()) == (0, 15, 0, 15)


def test_pixels_cut_away_by_the_crop_are_outside():
    # 480x640 -> 256x341, crop x from 58: original columns below 58/0.533 ~ 109 are cut away.
    geo = plan_geometry(480, 640, "crop", 224)
    assert geo.offset_x == 58 and geo.offset_y == 16
    _, _, inside = geo.pixel_to_patch(np.array([0, 100, 639, 320, 320, 320]),
                                      np.array([240, 240, 240, 0, 240, 479]))
    assert inside.tolist() == [False, False, False, False, True, False]
    # Every pixel's patch is inside exactly when its model-input coordinate is in the crop.
    vv, uu = np.mgrid[0:480, 0:640]
    x, y = geo.original_to_input(uu + 0.5, vv + 0.5)
    _, _, inside = geo.pixel_to_patch(uu, vv)
    np.testing.assert_array_equal(inside, (x >= 0) & (x < 224) & (y >= 0) & (y < 224))
    # The kept columns are a centred band.
    kept = inside.any(axis=0).nonzero()[0]
    assert abs(kept[0] - (639 - kept[-1])) <= 2


def test_patch_pixel_fraction_by_hand_full_mode():
    # 448x448 -> 224 full: each patch is exactly 28x28 original pixels.
    geo = plan_geometry(448, 448, "full", 224)
    mask = np.zeros((448, 448), bool)
    mask[0:14, 0:28] = True          # top half of patch (0, 0): 0.5
    mask[28:56, 28:56] = True        # all of patch (1, 1): 1.0
    mask[100, 300] = True            # one pixel of patch (3, 10): 1/784
    expected = np.zeros((16, 16))
    expected[0, 0], expected[1, 1], expected[3, 10] = 0.5, 1.0, 1 / 784
    np.testing.assert_allclose(geo.patch_pixel_fraction(mask), expected)


def test_patch_pixel_fraction_by_hand_upsampled():
    # 32x32 -> 224 full (scale 7): each patch is 2x2 original pixels.
    geo = plan_geometry(32, 32, "full", 224)
    mask = np.zeros((32, 32), np.uint8)
    mask[0, 0] = 1                    # patch (0, 0): 1 of 4
    mask[4:6, 6] = 1                  # patch (2, 3): 2 of 4
    expected = np.zeros((16, 16))
    expected[0, 0], expected[2, 3] = 0.25, 0.5
    np.testing.assert_allclose(geo.patch_pixel_fraction(mask.astype(bool)), expected)


def test_patch_pixel_fraction_ignores_cropped_pixels():
    geo = plan_geometry(480, 640, "crop", 224)
    vv, uu = np.mgrid[0:480, 0:640]
    _, _, inside = geo.pixel_to_patch(uu, vv)
    assert geo.patch_pixel_fraction(~inside).max() == 0.0
    np.testing.assert_allclose(geo.patch_pixel_fraction(np.ones((480, 640), bool)), 1.0)


def test_patch_pixel_fraction_rejects_wrong_mask_size():
    geo = plan_geometry(37, 53, "full", 224)
    with pytest.raises(ValueError, match=r"\(53, 37\).*\(37, 53\)"):
        geo.patch_pixel_fraction(np.zeros((53, 37), bool))


@pytest.mark.parametrize(("kwargs", "match"), [
    (dict(mode="zoom", input_size=224), "mode"),
    (dict(mode="crop", input_size=230), "multiple of 14"),
    (dict(mode="full", input_size=0), "multiple of 14"),
])
def test_plan_geometry_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        plan_geometry(100, 100, **kwargs)


def test_plan_geometry_rejects_empty_frame():
    with pytest.raises(ValueError, match="0x5"):
        plan_geometry(0, 5, "full", 224)


INTR = Intrinsics(fx=500.0, fy=400.0, cx=320.0, cy=240.0)


def test_deproject_by_hand():
    depth = np.full((480, 640), np.nan, np.float32)
    depth[140, 420] = 2.0    # 100 px right, 100 px up of the principal point
    depth[240, 320] = 1.5    # on the optical axis
    depth[479, 0] = 0.8
    points = deproject(np.array([420, 320, 0]), np.array([140, 240, 479]), depth, INTR,
                       (480, 640))
    expected = np.array([[100 * 2.0 / 500, -100 * 2.0 / 400, 2.0],
                         [0.0, 0.0, 1.5],
                         [-320 * 0.8 / 500, 239 * 0.8 / 400, 0.8]])
    assert points.dtype == np.float32 and points.shape == (3, 3)
    np.testing.assert_allclose(points, expected, rtol=1e-6)


def test_deproject_invalid_depth_is_nan():
    depth = np.array([[0.0, -1.0, np.nan, np.inf, 1.0]], np.float32)
    points = deproject(np.arange(5), np.zeros(5, int), depth, INTR, (1, 5))
    assert np.isnan(points[:4]).all()
    np.testing.assert_allclose(points[4], [(4 - 320) / 500, -240 / 400, 1.0], rtol=1e-6)


@pytest.mark.parametrize("depth", [None, np.ones((240, 320), np.float32)])
def test_deproject_without_matching_depth_is_nan(depth):
    points = deproject(np.array([1, 2]), np.array([3, 4]), depth, INTR, (480, 640))
    assert points.shape == (2, 3) and np.isnan(points).all()


def test_deproject_without_intrinsics_is_nan():
    points = deproject(np.array([1]), np.array([1]), np.ones((4, 4)), None, (4, 4))
    assert np.isnan(points).all()


def test_intrinsics_from_k():
    k = [500.0, 0.0, 320.0, 0.0, 400.0, 240.0, 0.0, 0.0, 1.0]
    assert Intrinsics.from_k(k) == INTR
    for bad in ([0.0] * 9, k[:8]):
        with pytest.raises(ValueError, match="K must be 9 values"):
            Intrinsics.from_k(bad)


@pytest.mark.parametrize("index, value", [(0, float("nan")), (4, float("inf")), (0, -500.0),
                                          (4, 0.0), (2, float("nan")), (5, float("-inf"))])
def test_intrinsics_refuse_a_non_finite_or_non_positive_focal_length(index, value):
    """A NaN fx (or a negative one, which mirrors x) is refused as a zero K is, by the one
    rule every door (node, replay, import-bag) reads camera_info through."""
    k = [500.0, 0.0, 320.0, 0.0, 400.0, 240.0, 0.0, 0.0, 1.0]
    k[index] = value
    with pytest.raises(ValueError, match="K must be 9 values with finite positive fx, fy and "
                                         "finite cx, cy, got fx="):
        Intrinsics.from_k(k)
    with pytest.raises(ValueError, match="finite positive fx"):
        Intrinsics(k[0], k[4], k[2], k[5])
