"""Tests for affordance_ros.core.picks: the patch top-K (best cells at their centre pixels)
and the pixel picks of the full-resolution heatmap (what the planner gets)."""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np
import pytest

from affordance_ros.core.geometry import plan_geometry
from affordance_ros.core.heatmap import heatmap, no_picks_reason, normalise
from affordance_ros.core.picks import pixel_picks, top_k

ODD_SIZES = [(37, 53), (481, 641), (200, 1000), (1000, 200)]
MODES_SIZES = list(itertools.product(("crop", "full"), (224, 448)))
GEO = plan_geometry(240, 320, "full", 224)     # cells of 20 x 15 pixels


def distinct_scores(rng, rows, cols):
    return rng.permutation(rows * cols).reshape(rows, cols).astype(np.float32) / 7.0


def _zero_scores() -> np.ndarray:
    return np.zeros(GEO.grid)


# -- top-K ----------------------------------------------------------------------------------
@pytest.mark.parametrize(("height", "width"), ODD_SIZES)
@pytest.mark.parametrize(("mode", "input_size"), MODES_SIZES)
def test_top_k_best_first_and_distinct(rng, height, width, mode, input_size):
    geo = plan_geometry(height, width, mode, input_size)
    scores = distinct_scores(rng, *geo.grid)
    picks = top_k(scores, geo, 7)
    assert len(picks) == 7
    raw = [p.raw_score for p in picks]
    np.testing.assert_allclose(raw, np.sort(scores, axis=None)[::-1][:7])
    assert len({(p.row, p.col) for p in picks}) == 7
    norm = normalise(scores)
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
    picks = top_k(scores, geo, 6, min_separation_px=separation)
    assert picks and picks[0].raw_score == scores.max()
    _check_separated_greedy(scores, geo, picks, separation)


def test_top_k_larger_than_grid(rng):
    geo = plan_geometry(37, 53, "crop", 224)
    scores = distinct_scores(rng, *geo.grid)
    picks = top_k(scores, geo, 1000)
    assert len(picks) == 256 and len({(p.row, p.col) for p in picks}) == 256
    assert [p.raw_score for p in picks] == sorted((p.raw_score for p in picks), reverse=True)
    spaced = top_k(scores, geo, 1000, min_separation_px=10.0)
    assert 1 < len(spaced) < 256
    _check_separated_greedy(scores, geo, spaced, 10.0)


def test_top_k_zero_and_maps_with_nothing_to_pick(rng):
    """A constant or non-finite map (a head with NaN or infinite weights) has no best cell:
    picks from it were the top row with score 0, sent on as grasps."""
    geo = plan_geometry(200, 1000, "full", 224)
    scores = distinct_scores(rng, 16, 16)
    assert top_k(scores, geo, 0) == [] and no_picks_reason(scores) == ""
    one_nan, one_inf = scores.copy(), scores.copy()
    one_nan[3, 4], one_inf[5, 6] = np.nan, -np.inf
    for grid, reason in ((np.ones((16, 16), np.float32), "constant scores"),
                         (np.full((16, 16), np.nan, np.float32), "non-finite scores"),
                         (np.full((16, 16), np.inf, np.float32), "non-finite scores"),
                         (one_nan, "non-finite scores"), (one_inf, "non-finite scores")):
        assert top_k(grid, geo, 3) == [] and no_picks_reason(grid) == reason
        assert not heatmap(grid, geo).any()


# -- picks -------------------------------------------------------------------------------------
def test_picks_sit_on_the_pixel_maximum_not_the_patch_centre():
    heat = np.zeros((240, 320), np.float32)
    heat[57, 101] = 1.0
    heat = cv2.GaussianBlur(heat, (0, 0), 3)
    scores = np.arange(GEO.grid[0] * GEO.grid[1], dtype=float).reshape(GEO.grid)
    (pick,) = pixel_picks(heat, scores, GEO, 1)
    assert (pick.u, pick.v) == (101, 57)
    row, col, _ = GEO.pixel_to_patch(101, 57)
    assert (pick.row, pick.col) == (row, col) == (3, 5)
    assert pick.raw_score == scores[3, 5]
    assert pick.score == pytest.approx(float(heat.max()))
    centre = top_k(scores, GEO, 1)[0]   # the grid's own best cell: elsewhere
    assert (centre.u, centre.v) != (101, 57)


def test_picks_keep_their_distance_best_first():
    rng = np.random.default_rng(0)
    heat = cv2.GaussianBlur(rng.random((240, 320)).astype(np.float32), (0, 0), 8)
    picks = pixel_picks(heat, _zero_scores(), GEO, 8, 30.0)
    assert len(picks) == 8
    assert [p.score for p in picks] == sorted((p.score for p in picks), reverse=True)
    for i, p in enumerate(picks):
        for q in picks[:i]:
            assert math.hypot(p.u - q.u, p.v - q.v) >= 30.0
    # without a separation, the k best pixels themselves
    best = pixel_picks(heat, _zero_scores(), GEO, 4)
    assert sorted(heat[p.v, p.u] for p in best) == sorted(np.sort(heat, axis=None)[-4:])


def test_picks_end_when_the_separation_leaves_no_pixel():
    heat = np.random.default_rng(1).random((240, 320)).astype(np.float32)
    assert len(pixel_picks(heat, _zero_scores(), GEO, 10, 500.0)) == 1
    assert pixel_picks(heat, _zero_scores(), GEO, 0) == []
    assert pixel_picks(np.full_like(heat, -np.inf), _zero_scores(), GEO, 3) == []
    with pytest.raises(ValueError, match="heatmap is"):
        pixel_picks(heat[:100], _zero_scores(), GEO, 1)
    with pytest.raises(ValueError, match="scores are"):
        pixel_picks(heat, np.zeros((3, 3)), GEO, 1)
