"""Tests for affordance_ros.core.rotation: the 3-vector helpers, the grasp frame's rotation
matrix (right-handed, x made perpendicular) and its quaternion (each branch of Shepperd's
method, known rotations, random ones)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from quaternions import quaternion_matrix

from affordance_ros.core import rotation as rot
from affordance_ros.core.geometry import Intrinsics
from affordance_ros.core.rotation import (
    frame_rotation,
    frame_rows,
    rotation_to_quaternion,
    rows_to_quaternion,
)


def test_vector_helpers_on_known_vectors():
    a, b = (1.0, 2.0, 3.0), (-2.0, 0.5, 4.0)
    assert rot.dot(a, b) == 11.0
    assert rot.add(a, b) == (-1.0, 2.5, 7.0) and rot.sub(a, b) == (3.0, 1.5, -1.0)
    assert rot.scaled(a, -2.0) == (-2.0, -4.0, -6.0)
    assert rot.cross((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)) == (0.0, 0.0, 1.0)
    np.testing.assert_allclose(rot.cross(a, b), np.cross(a, b))
    assert rot.unit((0.0, 3.0, 4.0)) == pytest.approx((0.0, 0.6, 0.8))
    assert rot.unit((0.05, 0.0, 0.0)) is None   # a near-parallel cross product: no direction
    intrinsics = Intrinsics(300.0, 200.0, 160.0, 120.0)
    assert rot.pixel_ray(160.0, 120.0, intrinsics) == (0.0, 0.0, 1.0)
    assert rot.pixel_ray(460.0, 20.0, intrinsics) == (1.0, -0.5, 1.0)


def test_frame_rotation_of_a_known_grasp():
    """Approach straight down the optical axis, closing along the camera's y: x = y_cam,
    y = z x x = -x_cam; a quarter turn about z, quaternion (0, 0, sin 45, cos 45)."""
    rotation = frame_rotation((0.0, 0.0, 2.0), (0.0, 5.0, 0.0))
    np.testing.assert_allclose(rotation, [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
                               atol=1e-15)
    half = math.sqrt(0.5)
    assert rotation_to_quaternion(rotation) == pytest.approx((0.0, 0.0, half, half))
    rows = frame_rows((0.0, 0.0, 2.0), (0.0, 5.0, 0.0))
    assert rows_to_quaternion(rows) == rotation_to_quaternion(np.array(rows))
    # a half turn about x: w = 0, the x branch
    assert rotation_to_quaternion(np.diag([1.0, -1.0, -1.0])) == pytest.approx((1, 0, 0, 0))
    with pytest.raises(ValueError, match="non-zero"):
        frame_rotation((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="3x3"):
        rotation_to_quaternion(np.eye(4))


# -- the frame convention ----------------------------------------------------------------------
def test_frame_rotation_is_right_handed_with_x_made_perpendicular():
    approach = np.array([0.2, -0.1, 1.0])
    rotation = frame_rotation(approach, np.array([1.0, 0.0, 0.3]))
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation[:, 2], approach / np.linalg.norm(approach))
    np.testing.assert_allclose(rotation[:, 1], np.cross(rotation[:, 2], rotation[:, 0]))
    assert rotation[:, 0] @ [1.0, 0.0, 0.3] > 0       # the closing side kept
    parallel = frame_rotation(approach, 3 * approach)   # no closing direction left: any
    np.testing.assert_allclose(parallel.T @ parallel, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("rotation", [
    np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
    np.diag([-1.0, -1.0, 1.0]),                     # each branch of Shepperd's method
    frame_rotation(np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])),
])
def test_quaternions_of_every_branch(rotation):
    q = rotation_to_quaternion(rotation)
    assert np.linalg.norm(q) == pytest.approx(1.0) and q[3] >= 0
    np.testing.assert_allclose(quaternion_matrix(q), rotation, atol=1e-12)


def test_quaternions_of_random_rotations():
    rng = np.random.default_rng(3)
    for _ in range(200):
        rotation = frame_rotation(rng.normal(size=3), rng.normal(size=3))
        q = rotation_to_quaternion(rotation)
        assert np.linalg.norm(q) == pytest.approx(1.0) and q[3] >= 0
        np.testing.assert_allclose(quaternion_matrix(q), rotation, atol=1e-12)
