"""Tests for affordance_ros.core.heatmap: upsampling onto the original frame, overlay, top-K."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from affordance_ros.core import heatmap as hm
from affordance_ros.core.geometry import plan_geometry

ODD_SIZES = [(37, 53), (481, 641), (200, 1000), (1000, 200)]
MODES_SIZES = list(itertools.product(("crop", "full"), (224, 448)))


def distinct_scores(rng, rows, cols):
    return rng.permutation(rows * cols).reshape(rows, cols).astype(np.float32) / 7.0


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


# -- overlay --------------------------------------------------------------------------------
@pytest.mark.parametrize(("height", "width"), ODD_SIZES)
def test_overlay_shape_dtype_and_colours(height, width):
    rgb = np.full((height, width, 3), 128, np.uint8)
    heat = np.zeros((height, width), np.float32)
    heat[:, : width // 2] = 1.0
    out = hm.overlay(rgb, heat, alpha=0.5)
    assert out.shape == (height, width, 3) and out.dtype == np.uint8
    high, low = out[:, : width // 2].astype(int), out[:, width // 2:].astype(int)
    assert (high[..., 0] > high[..., 2] + 50).all()   # red where high
    assert (low[..., 2] > low[..., 0] + 50).all()     # blue where low


def test_overlay_alpha_extremes(rng):
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    heat = rng.random((37, 53)).astype(np.float32)
    np.testing.assert_array_equal(hm.overlay(rgb, heat, alpha=0.0), rgb)
    pure = hm.overlay(rgb, np.ones_like(heat), alpha=1.0)
    assert (pure[..., 0] > 100).all() and (pure[..., 1:] == 0).all()


def test_overlay_rejects_size_mismatch():
    with pytest.raises(ValueError, match=r"\(37, 53\).*\(53, 37\)"):
        hm.overlay(np.zeros((37, 53, 3), np.uint8), np.zeros((53, 37), np.float32))


def test_overlay_marks_the_picks_and_leaves_the_frame_alone(rng):
    rgb = np.zeros((481, 641, 3), np.uint8)
    geo = plan_geometry(481, 641, "full", 224)
    picks = hm.top_k(distinct_scores(rng, *geo.grid), geo, 3)
    out = hm.overlay(rgb, np.zeros((481, 641), np.float32), alpha=0.0, picks=picks)
    assert out.shape == rgb.shape and out.dtype == np.uint8 and not rgb.any()
    marked = np.zeros(rgb.shape[:2], bool)
    for pick in picks:
        box = np.s_[max(0, pick.v - 24): pick.v + 24, max(0, pick.u - 24): pick.u + 24]
        assert out[box].any()
        marked[box] = True
    assert not out[~marked].any()  # nothing but the marks on the black frame


def _grasp(u: float, v: float, angle_deg: float, width_px: float, score: float):
    from affordance_ros.core.grasps import Grasp

    pick = hm.GraspPoint(score, 0.0, 0, 0, round(u), round(v))
    return Grasp(pick, u, v, np.deg2rad(angle_deg), width_px, 3.0, score)


@pytest.mark.parametrize("angle_deg", [0.0, 90.0, 30.0])
def test_grasps_are_drawn_as_grippers_at_their_opening(angle_deg):
    """Two fingers at the ends of the opening, across the closing direction, joined behind
    by the palm: nothing between the fingers at the centre, nothing far away."""
    rgb = np.zeros((160, 200, 3), np.uint8)
    out = hm.overlay(rgb, np.zeros((160, 200), np.float32), alpha=0.0,
                     grasps=[_grasp(100, 80, angle_deg, 40, 1.0)])
    assert not rgb.any()
    c, s = np.cos(np.deg2rad(angle_deg)), np.sin(np.deg2rad(angle_deg))
    for end in (-20, 20):
        u, v = round(100 + end * c), round(80 + end * s)
        assert out[v - 1:v + 2, u - 1:u + 2].any(), end
    assert not out[79:82, 99:102].any()
    assert not out[:, :40].any() and not out[:, 160:].any()
    drawn = out.reshape(-1, 3)[out.reshape(-1, 3).any(axis=1)].astype(int)
    assert (drawn[:, 1] >= drawn[:, 0]).all()   # score 1: green over black, white rank


def test_grasps_drawn_on_a_resized_frame_sit_where_they_do_on_the_frame():
    grasp = _grasp(49.5, 39.5, 0.0, 20, 1.0)
    small = hm.draw_grasps(np.zeros((80, 100, 3), np.uint8), [grasp])
    big = hm.draw_grasps(np.zeros((160, 200, 3), np.uint8), [grasp], scale=2.0)
    assert small[39:41, 38:41].any() and big[79:81, 79:82].any()   # the left finger
    assert not big[78:82, 98:102].any() and big[:, 120:].any() and not big[:, 130:].any()


def test_grasp_colours_follow_the_score():
    assert hm.score_colour(0.0) == (255, 0, 0)
    assert hm.score_colour(0.5) == (255, 255, 0)
    assert hm.score_colour(1.0) == (0, 255, 0)
    assert hm.score_colour(float("nan")) == (255, 0, 0)
    low = hm.overlay(np.zeros((160, 200, 3), np.uint8), np.zeros((160, 200), np.float32), 0.0,
                     grasps=[_grasp(100, 80, 0.0, 40, 0.0)])
    assert (low[..., 0].astype(int) >= low[..., 1]).all()   # red, yellow only where blended


# -- top-K ----------------------------------------------------------------------------------
@pytest.mark.parametrize(("height", "width"), ODD_SIZES)
@pytest.mark.parametrize(("mode", "input_size"), MODES_SIZES)
def test_top_k_best_first_and_distinct(rng, height, width, mode, input_size):
    geo = plan_geometry(height, width, mode, input_size)
    scores = distinct_scores(rng, *geo.grid)
    picks = hm.top_k(scores, geo, 7)
    assert len(picks) == 7
    raw = [p.raw_score for p in picks]
    np.testing.assert_allclose(raw, np.sort(scores, axis=None)[::-1][:7])
    assert len({(p.row, p.col) for p in picks}) == 7
    norm = hm.normalise(scores)
    assert picks[0].score == pytest.approx(1.0)
    for pick in picks:
        assert scores[pick.row, pick.col] == pytest.approx(pick.raw_score)
        assert pick.score == pytest.approx(norm[pick.row, pick.col])
        assert (pick.u, pick.v) == tuple(int(a) for a in geo.patch_centre(pick.row, pick.col))
        assert 0 <= pick.u < width and 0 <= pick.v < height


def _check_separated_greedy(scores, geo, picks, separation):
    """Picks are >= separation apart, and every better cell left out is too close to a pick
    made before it (greedy in score order)."""
    for a, b in itertools.combinations(picks, 2):
        assert np.hypot(a.u - b.u, a.v - b.v) >= separation
    chosen = {(p.row, p.col) for p in picks}
    for rank, pick in enumerate(picks):
        better = np.argwhere(scores > pick.raw_score)
        for row, col in better:
            if (row, col) in chosen:
                continue
            u, v = geo.patch_centre(row, col)
            assert any(np.hypot(u - p.u, v - p.v) < separation for p in picks[:rank]), (row, col)


@pytest.mark.parametrize(("height", "width"), ODD_SIZES)
@pytest.mark.parametrize("separation", (30.0, 90.0))
def test_top_k_min_separation(rng, height, width, separation):
    geo = plan_geometry(height, width, "full", 224)
    scores = distinct_scores(rng, *geo.grid)
    picks = hm.top_k(scores, geo, 6, min_separation_px=separation)
    assert picks and picks[0].raw_score == scores.max()
    _check_separated_greedy(scores, geo, picks, separation)


def test_top_k_larger_than_grid(rng):
    geo = plan_geometry(37, 53, "crop", 224)
    scores = distinct_scores(rng, *geo.grid)
    picks = hm.top_k(scores, geo, 1000)
    assert len(picks) == 256 and len({(p.row, p.col) for p in picks}) == 256
    assert [p.raw_score for p in picks] == sorted((p.raw_score for p in picks), reverse=True)
    spaced = hm.top_k(scores, geo, 1000, min_separation_px=10.0)
    assert 1 < len(spaced) < 256
    _check_separated_greedy(scores, geo, spaced, 10.0)


def test_top_k_zero_and_maps_with_nothing_to_pick(rng):
    """A constant or non-finite map (a head with NaN or infinite weights) has no best cell:
    picks from it were the top row with score 0, sent on as grasps."""
    geo = plan_geometry(200, 1000, "full", 224)
    scores = distinct_scores(rng, 16, 16)
    assert hm.top_k(scores, geo, 0) == [] and hm.no_picks_reason(scores) == ""
    one_nan, one_inf = scores.copy(), scores.copy()
    one_nan[3, 4], one_inf[5, 6] = np.nan, -np.inf
    for grid, reason in ((np.ones((16, 16), np.float32), "constant scores"),
                         (np.full((16, 16), np.nan, np.float32), "non-finite scores"),
                         (np.full((16, 16), np.inf, np.float32), "non-finite scores"),
                         (one_nan, "non-finite scores"), (one_inf, "non-finite scores")):
        assert hm.top_k(grid, geo, 3) == [] and hm.no_picks_reason(grid) == reason
        assert not hm.heatmap(grid, geo).any()
