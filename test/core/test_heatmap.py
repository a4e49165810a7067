"""Tests for affordance_ros.core.heatmap: normalising and upsampling onto the original frame
(maps with nothing to pick: test_picks.py, with the picks they refuse)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from affordance_ros.core import heatmap as hm
from affordance_ros.core.geometry import plan_geometry

ODD_SIZES = [(37, 53), (481, 641), (200, 1000), (1000, 200)]
MODES_SIZES = list(itertools.product(("crop", "full"), (224, 448)))


def centre_pixel_floor(geo) -> float:
    """Bilinear value at the patch-centre pixel of a one-hot cell: that pixel's centre is at
    most half a pixel from the cell centre, i.e. 0.5 * scale / patch of a cell per axis."""
    return (1 - 0.5 * geo.scale_x / geo.patch_size) * (1 - 0.5 * geo.scale_y / geo.patch_size) \
        - 0.02


# -- normalise / upsample / heatmap ---------------------------------------------------------
def test_normalise_range_and_constant_map(rng):
    norm = hm.normalise(rng.normal(size=(16, 16)) * 5 + 3)
    assert norm.dtype == np.float32 and norm.min() == 0.0 and norm.max() == pytest.approx(1.0)
    for constant in (np.zeros((16, 16)), np.full((4, 9), 3.5)):
        out = hm.normalise(constant)
        assert out.shape == constant.shape and not out.any()


@pytest.mark.parametrize(("height", "width"), ODD_SIZES)
@pytest.mark.parametrize("mode", ("crop", "full"))
def test_one_hot_cell_peaks_at_its_patch_centre(height, width, mode):
    geo = plan_geometry(height, width, mode, 224)
    rows, cols = geo.grid
    for row, col in ((1, 1), (7, 11), (12, 3), (rows - 2, cols - 2)):
        grid = np.zeros((rows, cols), np.float32)
        grid[row, col] = 1.0
        dense = hm.upsample(grid, geo)
        assert dense.shape == (height, width) and dense.dtype == np.float32
        v, u = np.unravel_index(np.argmax(dense), dense.shape)
        cu, cv = geo.patch_centre(row, col)
        assert abs(int(u) - int(cu)) <= 1 and abs(int(v) - int(cv)) <= 1, \
            (row, col, (u, v), (cu, cv))
        assert dense[cv, cu] >= centre_pixel_floor(geo)


@pytest.mark.parametrize(("height", "width"), ODD_SIZES)
@pytest.mark.parametrize("mode", ("crop", "full"))
def test_border_cells_extend_outwards(height, width, mode):
    """A hot corner cell is at full value at its centre and towards the frame's corner."""
    geo = plan_geometry(height, width, mode, 224)
    grid = np.zeros(geo.grid, np.float32)
    grid[0, 0] = 1.0
    dense = hm.upsample(grid, geo)
    cu, cv = geo.patch_centre(0, 0)
    assert cu > 0 and cv > 0
    assert dense[cv, cu] >= centre_pixel_floor(geo)
    np.testing.assert_allclose(dense[:cv, :cu], 1.0, atol=0.01)  # before the cell centre
    assert dense[-1, -1] == 0.0


@pytest.mark.parametrize(("height", "width"), [(37, 53), (481, 641)])
@pytest.mark.parametrize(("mode", "input_size"), MODES_SIZES)
def test_upsample_is_the_exact_affine_map(height, width, mode, input_size):
    """A grid holding its own column index upsamples to each pixel's grid coordinate."""
    geo = plan_geometry(height, width, mode, input_size)
    rows, cols = geo.grid
    grid_cols = np.tile(np.arange(cols, dtype=np.float32), (rows, 1))
    grid_rows = np.tile(np.arange(rows, dtype=np.float32)[:, None], (1, cols))
    uu, vv = np.meshgrid(np.arange(width), np.arange(height))
    x, y = geo.original_to_input(uu + 0.5, vv + 0.5)
    expected_col = np.clip(x / geo.patch_size - 0.5, 0, cols - 1)
    expected_row = np.clip(y / geo.patch_size - 0.5, 0, rows - 1)
    np.testing.assert_allclose(hm.upsample(grid_cols, geo), expected_col, atol=0.05)
    np.testing.assert_allclose(hm.upsample(grid_rows, geo), expected_row, atol=0.05)


def test_upsample_rejects_wrong_grid():
    geo = plan_geometry(37, 53, "full", 224)
    with pytest.raises(ValueError, match=r"\(32, 32\).*\(16, 16\)"):
        hm.upsample(np.zeros((32, 32)), geo)


@pytest.mark.parametrize(("height", "width"), ODD_SIZES)
def test_heatmap_range_and_peak(rng, height, width):
    geo = plan_geometry(height, width, "full", 448)
    scores = rng.normal(size=geo.grid)
    heat = hm.heatmap(scores, geo)
    assert heat.shape == (height, width) and heat.dtype == np.float32
    assert heat.min() >= 0.0 and heat.max() <= 1.0
    row, col = np.unravel_index(np.argmax(scores), scores.shape)
    u, v = geo.patch_centre(row, col)
    assert heat[v, u] >= centre_pixel_floor(geo)
    assert not hm.heatmap(np.full(geo.grid, 2.0), geo).any()
