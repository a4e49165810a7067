"""3-vectors as plain float tuples (per pick, a few numpy calls cost more than the
arithmetic) and the grasp frame's rotation built from them: the matrix of an approach and a
closing direction (z and x; see :mod:`.grasps`) and its unit quaternion."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from .geometry import Intrinsics

#: A direction from a cross product shorter than this (vectors within ~6 degrees of
#: parallel) is noise, not a direction.
MIN_DIRECTION = 0.1

Vec3 = tuple[float, float, float]


def pixel_ray(u: float, v: float, intrinsics: Intrinsics) -> Vec3:
    """The ray of pixel coordinates (u, v) scaled to unit depth."""
    return (u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, 1.0


def dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def add(a: Vec3, b: Vec3) -> Vec3:
    return a[0] + b[0], a[1] + b[1], a[2] + b[2]


def sub(a: Vec3, b: Vec3) -> Vec3:
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


def scaled(a: Vec3, k: float) -> Vec3:
    return a[0] * k, a[1] * k, a[2] * k


def unit(a: Vec3) -> Vec3 | None:
    """``a`` scaled to unit length; None when it is too short to give a direction
    (MIN_DIRECTION: a cross product of nearly parallel vectors)."""
    norm = math.sqrt(dot(a, a))
    return scaled(a, 1.0 / norm) if norm > MIN_DIRECTION else None


def cross(a: Vec3, b: Vec3) -> Vec3:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def frame_rotation(approach: ArrayLike, closing: ArrayLike) -> np.ndarray:
    """The right-handed grasp frame as a rotation matrix: z = ``approach`` (normalised), x =
    ``closing`` made perpendicular to it (any perpendicular when it is parallel), y = z x x."""
    return np.array(frame_rows(tuple(float(c) for c in np.ravel(approach)),
                               tuple(float(c) for c in np.ravel(closing))))


def frame_rows(approach: Vec3, closing: Vec3) -> tuple[Vec3, Vec3, Vec3]:
    """:func:`frame_rotation`'s matrix as rows of plain floats (a grasp's lift reads its
    columns and quaternion without a numpy round trip)."""
    length = math.sqrt(dot(approach, approach))
    if not length > 0:
        raise ValueError(f"approach must be a non-zero vector, got {approach}")
    z = approach[0] / length, approach[1] / length, approach[2] / length
    x = sub(closing, scaled(z, dot(closing, z)))
    norm = math.sqrt(dot(x, x))
    if not norm > 1e-9 * math.sqrt(dot(closing, closing)):
        # parallel (or no closing direction): the camera axis least along z, crossed with it
        helper = [0.0, 0.0, 0.0]
        helper[int(np.argmin(np.abs(z)))] = 1.0
        x = cross(helper, z)
        norm = math.sqrt(dot(x, x))
    x = x[0] / norm, x[1] / norm, x[2] / norm
    y = cross(z, x)
    return (x[0], y[0], z[0]), (x[1], y[1], z[1]), (x[2], y[2], z[2])


def rotation_to_quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method: the
    largest of w, x, y, z is found first, so no branch divides by a small number)."""
    m = np.asarray(rotation, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"a rotation matrix is 3x3, got {m.shape}")
    return rows_to_quaternion(m.tolist())


def rows_to_quaternion(m: Sequence[Sequence[float]]) -> tuple[float, float, float, float]:
    """:func:`rotation_to_quaternion` of a matrix given as rows of plain floats."""
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s, s / 4)
    elif m[0][0] >= m[1][1] and m[0][0] >= m[2][2]:
        s = 2.0 * math.sqrt(max(1.0 + m[0][0] - m[1][1] - m[2][2], 1e-300))
        q = (s / 4, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s, (m[2][1] - m[1][2]) / s)
    elif m[1][1] >= m[2][2]:
        s = 2.0 * math.sqrt(max(1.0 + m[1][1] - m[0][0] - m[2][2], 1e-300))
        q = ((m[0][1] + m[1][0]) / s, s / 4, (m[1][2] + m[2][1]) / s, (m[0][2] - m[2][0]) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + m[2][2] - m[0][0] - m[1][1], 1e-300))
        q = ((m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, s / 4, (m[1][0] - m[0][1]) / s)
    norm = math.sqrt(sum(c * c for c in q)) * (1.0 if q[3] >= 0 else -1.0)
    return (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
