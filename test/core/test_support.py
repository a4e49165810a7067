"""Tests for affordance_ros.core.support: the support plane of a known tilted depth (with and
without objects on it), of a ray-cast table scene, none where there is no plane; the plane
fit in depth and the camera x/y of a depth grid's samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from affordance_ros.core.geometry import Intrinsics
from affordance_ros.core.support import SupportPlane, camera_xy, depth_plane, support_plane
from affordance_ros.synthetic import scenes

INTRINSICS = Intrinsics(300.0, 300.0, 160.0, 120.0)


def _plane_depth(up: np.ndarray, offset: float, shape=(240, 320)) -> np.ndarray:
    """The depth (m) of the plane up . p = offset at every pixel: z = offset / (up . ray)."""
    vv, uu = np.mgrid[:shape[0], :shape[1]].astype(np.float64)
    facing = (up[0] * (uu - INTRINSICS.cx) / INTRINSICS.fx
              + up[1] * (vv - INTRINSICS.cy) / INTRINSICS.fy + up[2])
    return (offset / facing).astype(np.float32)


@pytest.mark.parametrize("tilt", [0.0, 25.0, 50.0])
def test_the_plane_of_a_known_tilted_depth(tilt):
    """A plane tilted ``tilt`` degrees about the camera's x axis, 0.8 m away along the optical
    axis: its normal (towards the camera) and offset; boxes standing on a fifth of it (nearer
    by 5 cm) do not move it, and they stand 5 cm-ish above it."""
    t = math.radians(tilt)
    up = np.array([0.0, -math.sin(t), -math.cos(t)])
    offset = float(up @ [0.0, 0.0, 0.8])
    depth = _plane_depth(up, offset)
    plane = support_plane(depth, INTRINSICS)
    assert isinstance(plane, SupportPlane)
    np.testing.assert_allclose(plane.up, up, atol=1e-5)
    assert plane.offset == pytest.approx(offset, abs=1e-5)
    assert plane.height((0.0, 0.0, 0.8)) == pytest.approx(0.0, abs=1e-5)
    assert plane.height((0.0, 0.0, 0.7)) > 0 > plane.height((0.0, 0.0, 0.9))   # nearer: above
    cluttered = depth.copy()
    cluttered[40:100, 60:140] -= 0.05
    cluttered[150:200, 200:260] -= 0.05
    again = support_plane(cluttered, INTRINSICS)
    np.testing.assert_allclose(again.up, up, atol=1e-4)
    assert again.offset == pytest.approx(offset, abs=1e-4)


def test_the_support_plane_is_the_table_under_the_objects():
    """The ray-cast table (world z = 0) whatever stands on it; a frame with no plane, or
    too little depth, has none."""
    part = scenes.Part(scenes.Frustum(0.02, 0.30, 0.0, 0.12, 0.04, 0.04),
                       scenes.plain((150, 100, 60)), True)
    scene = scenes.Scene(("cup",), (part,), scenes.plain((220, 214, 196)), (0,))
    camera = scenes.make_camera(320, 240)
    frame = scenes.render(scene, camera, scenes.Lighting(np.array([0.3, 0.2, 1.0])),
                          np.random.default_rng(0), supersample=1)
    intrinsics = Intrinsics.from_k(camera.k)
    plane = support_plane(frame.depth_mm.astype(np.float32) / 1000.0, intrinsics)
    table_up = camera.rotation @ np.array([0.0, 0.0, 1.0])
    assert math.degrees(math.acos(min(1.0, float(np.dot(plane.up, table_up))))) < 0.5
    table = camera.rotation @ (np.array([-0.1, 0.45, 0.0]) - camera.centre)
    assert plane.height(tuple(table)) == pytest.approx(0.0, abs=0.002)
    rim = camera.rotation @ (np.array([0.02, 0.26, 0.12]) - camera.centre)
    assert plane.height(tuple(rim)) == pytest.approx(0.12, abs=0.003)
    rng = np.random.default_rng(0)
    assert support_plane(rng.uniform(0.3, 1.0, (240, 320)).astype(np.float32),
                         intrinsics) is None
    assert support_plane(np.zeros((240, 320), np.float32), intrinsics) is None


def test_depth_plane_of_known_points():
    """Points on z = 0.2 x - 0.1 y + 1: the unit normal (0.2, -0.1, -1) facing the camera and
    the centroid; points on one line give none."""
    rng = np.random.default_rng(0)
    xs, ys = rng.uniform(-0.2, 0.2, 50), rng.uniform(-0.2, 0.2, 50)
    zs = 0.2 * xs - 0.1 * ys + 1.0
    normal, centroid = depth_plane(xs, ys, zs)
    expected = np.array([0.2, -0.1, -1.0])
    np.testing.assert_allclose(normal, expected / np.linalg.norm(expected), atol=1e-12)
    np.testing.assert_allclose(centroid, (xs.mean(), ys.mean(), zs.mean()), atol=1e-12)
    line = np.linspace(-0.1, 0.1, 20)
    assert depth_plane(line, 2 * line, line + 1.0) is None


def test_camera_xy_of_a_strided_grid():
    """Sample (row 2, col 1) of a grid taken every 4th pixel from pixel (row 5, col 3) is pixel
    (13, 7): at depth 2 m, x = (7 - cx) 2 / fx, y = (13 - cy) 2 / fy."""
    xs, ys = camera_xy(np.array([1]), np.array([2]), np.array([2.0]), 5, 3, 4, INTRINSICS)
    assert (xs[0], ys[0]) == pytest.approx(((7 - 160) * 2 / 300, (13 - 120) * 2 / 300))
