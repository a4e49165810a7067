"""Tests for affordance_ros.core.draw: the colour overlay, picks and grippers drawn on it, the
score ramp (8-bit for images, 0-1 floats for RViz)."""

from __future__ import annotations

import numpy as np
import pytest

from affordance_ros.core import draw
from affordance_ros.core.geometry import plan_geometry
from affordance_ros.core.grasps import Grasp
from affordance_ros.core.picks import GraspPoint, top_k

ODD_SIZES = [(37, 53), (481, 641), (200, 1000), (1000, 200)]


# -- overlay --------------------------------------------------------------------------------
@pytest.mark.parametrize(("height", "width"), ODD_SIZES)
def test_overlay_shape_dtype_and_colours(height, width):
    rgb = np.full((height, width, 3), 128, np.uint8)
    heat = np.zeros((height, width), np.float32)
    heat[:, : width // 2] = 1.0
    out = draw.overlay(rgb, heat, alpha=0.5)
    assert out.shape == (height, width, 3) and out.dtype == np.uint8
    high, low = out[:, : width // 2].astype(int), out[:, width // 2:].astype(int)
    assert (high[..., 0] > high[..., 2] + 50).all()   # red where high
    assert (low[..., 2] > low[..., 0] + 50).all()     # blue where low


def test_overlay_alpha_extremes(rng):
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    heat = rng.random((37, 53)).astype(np.float32)
    np.testing.assert_array_equal(draw.overlay(rgb, heat, alpha=0.0), rgb)
    pure = draw.overlay(rgb, np.ones_like(heat), alpha=1.0)
    assert (pure[..., 0] > 100).all() and (pure[..., 1:] == 0).all()


def test_overlay_rejects_size_mismatch():
    with pytest.raises(ValueError, match=r"\(37, 53\).*\(53, 37\)"):
        draw.overlay(np.zeros((37, 53, 3), np.uint8), np.zeros((53, 37), np.float32))


def test_overlay_marks_the_picks_and_leaves_the_frame_alone(rng):
    rgb = np.zeros((481, 641, 3), np.uint8)
    geo = plan_geometry(481, 641, "full", 224)
    scores = rng.permutation(geo.grid[0] * geo.grid[1]).reshape(geo.grid) / 7.0
    picks = top_k(scores.astype(np.float32), geo, 3)
    out = draw.overlay(rgb, np.zeros((481, 641), np.float32), alpha=0.0, picks=picks)
    assert out.shape == rgb.shape and out.dtype == np.uint8 and not rgb.any()
    marked = np.zeros(rgb.shape[:2], bool)
    for pick in picks:
        box = np.s_[max(0, pick.v - 24): pick.v + 24, max(0, pick.u - 24): pick.u + 24]
        assert out[box].any()
        marked[box] = True
    assert not out[~marked].any()  # nothing but the marks on the black frame


def _grasp(u: float, v: float, angle_deg: float, width_px: float, score: float):
    pick = GraspPoint(score, 0.0, 0, 0, round(u), round(v))
    return Grasp(pick, u, v, np.deg2rad(angle_deg), width_px, 3.0, score)


@pytest.mark.parametrize("angle_deg", [0.0, 90.0, 30.0])
def test_grasps_are_drawn_as_grippers_at_their_opening(angle_deg):
    """Two fingers at the ends of the opening, across the closing direction, joined behind
    by the palm: nothing between the fingers at the centre, nothing far away."""
    rgb = np.zeros((160, 200, 3), np.uint8)
    out = draw.overlay(rgb, np.zeros((160, 200), np.float32), alpha=0.0,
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
    small = draw.draw_grasps(np.zeros((80, 100, 3), np.uint8), [grasp])
    big = draw.draw_grasps(np.zeros((160, 200, 3), np.uint8), [grasp], scale=2.0)
    assert small[39:41, 38:41].any() and big[79:81, 79:82].any()   # the left finger
    assert not big[78:82, 98:102].any() and big[:, 120:].any() and not big[:, 130:].any()


def test_grasp_colours_follow_the_score():
    assert draw.score_colour(0.0) == (255, 0, 0)
    assert draw.score_colour(0.5) == (255, 255, 0)
    assert draw.score_colour(1.0) == (0, 255, 0)
    assert draw.score_colour(float("nan")) == (255, 0, 0)
    low = draw.overlay(np.zeros((160, 200, 3), np.uint8), np.zeros((160, 200), np.float32), 0.0,
                     grasps=[_grasp(100, 80, 0.0, 40, 0.0)])
    assert (low[..., 0].astype(int) >= low[..., 1]).all()   # red, yellow only where blended


def test_the_score_ramp_in_rviz_floats_and_image_bytes_is_one_ramp():
    """``~/grasp_markers`` (0-1 floats) and the drawn grippers (bytes) colour a score alike:
    red at 0, yellow at 0.5, green at 1, linear between, clipped, non-finite as 0."""
    assert draw.score_rgb(0.0) == (1.0, 0.0, 0.0)
    assert draw.score_rgb(0.25) == (1.0, 0.5, 0.0)
    assert draw.score_rgb(0.5) == (1.0, 1.0, 0.0)
    assert draw.score_rgb(0.75) == (0.5, 1.0, 0.0)
    assert draw.score_rgb(1.0) == draw.score_rgb(7.0) == (0.0, 1.0, 0.0)
    assert draw.score_rgb(-1.0) == draw.score_rgb(float("inf")) == (1.0, 0.0, 0.0)
    for score in np.linspace(0.0, 1.0, 101):
        rgb = draw.score_rgb(score)
        assert draw.score_colour(score) == tuple(round(255 * c) for c in rgb)
        assert draw.score_colour(score) == ((255, round(510 * score), 0) if score < 0.5
                                            else (round(510 * (1 - score)), 255, 0))
