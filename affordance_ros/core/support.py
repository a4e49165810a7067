"""The support plane: the surface the objects stand on (a table, a bin's floor), the frame's
dominant plane, found once per frame by RANSAC on a sparse grid of its depths. With it the
plane fit in depth that refines it (and fits the local surface a grasp approaches) and the
camera x/y of a depth grid's samples, which both read."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import Intrinsics
from .rotation import Vec3, dot

#: A ray meeting the fitted plane at a smaller cosine than this is grazing: lifted at the
#: read depth instead.
MIN_RAY_COSINE = 0.15
#: Points within this height (m) of the support plane are the support itself, not a part
#: on it (the grasp proposal and the collision check alike).
SUPPORT_BAND = 0.004
#: Support plane: pixels sampled across the frame's shorter side, points its hypotheses are
#: scored on, hypotheses (three points each, from a fixed seed: the same frame gives the
#: same plane), inlier distance (m) and the fewest inliers, as a share of the valid samples,
#: for the dominant plane to count as the surface objects stand on.
_SUPPORT_SIDE = 32
_SUPPORT_SCORED = 256
_SUPPORT_HYPOTHESES = 128
_SUPPORT_TOLERANCE = 0.005
_MIN_SUPPORT_SHARE = 0.25


@dataclass(frozen=True)
class SupportPlane:
    """The plane the objects stand on, camera optical frame: unit normal ``up``, out of it
    towards the camera, and ``offset`` = up . p for its points p (m)."""

    up: Vec3
    offset: float

    def height(self, point: Vec3) -> float:
        """How far (m) ``point`` stands above the plane (negative: below)."""
        return dot(self.up, point) - self.offset


def support_plane(depth_m: np.ndarray, intrinsics: Intrinsics) -> SupportPlane | None:
    """The frame's dominant plane, taken for the surface the objects stand on (a table, a
    bin's floor): RANSAC over a sparse grid of its valid depths, refitted by least squares
    in depth to its inliers; None when it holds fewer than _MIN_SUPPORT_SHARE of them or the
    camera sees it edge-on (grasps then approach along the local surface normal)."""
    height, width = depth_m.shape[:2]
    stride = max(1, min(height, width) // _SUPPORT_SIDE)
    first = stride // 2
    z = depth_m[first::stride, first::stride]
    vv, uu = np.nonzero((z > 0) & (z < np.inf))   # NaN compares false
    if vv.size < _SUPPORT_SIDE:
        return None
    zs = z[vv, uu].astype(np.float64)
    xs, ys = camera_xy(uu, vv, zs, first, first, stride, intrinsics)
    # elementwise throughout (a tiny matrix product may start BLAS threads)
    chosen = np.random.default_rng(0).integers(0, len(zs), (_SUPPORT_HYPOTHESES, 3))
    px, py, pz = xs[chosen], ys[chosen], zs[chosen]
    ax, ay, az = px[:, 1] - px[:, 0], py[:, 1] - py[:, 0], pz[:, 1] - pz[:, 0]
    bx, by, bz = px[:, 2] - px[:, 0], py[:, 2] - py[:, 0], pz[:, 2] - pz[:, 0]
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    lengths = np.sqrt(nx * nx + ny * ny + nz * nz)
    usable = lengths > 1e-12
    lengths[~usable] = 1.0
    nx, ny, nz = nx / lengths, ny / lengths, nz / lengths
    offsets = nx * px[:, 0] + ny * py[:, 0] + nz * pz[:, 0]
    step = max(1, -(-len(zs) // _SUPPORT_SCORED))
    sx, sy, sz = xs[::step, None], ys[::step, None], zs[::step, None]
    distances = sx * nx   # |sx nx + sy ny + sz nz - offsets|, in place
    distances += sy * ny
    distances += sz * nz
    distances -= offsets
    votes = np.count_nonzero(np.abs(distances, out=distances) <= _SUPPORT_TOLERANCE, axis=0)
    best = int(np.argmax(np.where(usable, votes, -1)))
    inliers = (np.abs(xs * nx[best] + ys * ny[best] + zs * nz[best] - offsets[best])
               <= _SUPPORT_TOLERANCE)
    if np.count_nonzero(inliers) < _MIN_SUPPORT_SHARE * len(zs):
        return None
    fit = depth_plane(xs[inliers], ys[inliers], zs[inliers])
    if fit is None:
        return None
    up, centroid = fit   # out of the plane towards the camera, at the origin
    offset = dot(up, centroid)
    if -offset < MIN_RAY_COSINE * math.sqrt(dot(centroid, centroid)):   # edge-on
        return None
    return SupportPlane(up, offset)


def camera_xy(uu: np.ndarray, vv: np.ndarray, zs: np.ndarray, first_row: int, first_col: int,
              stride: int, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame x and y (m) at depths ``zs`` of the samples (vv, uu) of a depth grid
    taken every ``stride`` pixels from pixel row ``first_row``, column ``first_col``."""
    return ((uu * stride + (first_col - intrinsics.cx)) * (zs / intrinsics.fx),
            (vv * stride + (first_row - intrinsics.cy)) * (zs / intrinsics.fy))


def depth_plane(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> tuple[Vec3, Vec3] | None:
    """The plane z = a x + b y + c fitted by least squares in depth (the sensor's noise is
    along z; a surface the camera sees is a function of x, y) to the points xs, ys, zs: its
    unit normal facing the camera (z < 0) and the points' centroid; None when they are on
    one line."""
    count = xs.size   # the means as ndarray.mean computes them, without its wrapper
    centroid = (float(xs.sum()) / count, float(ys.sum()) / count, float(zs.sum()) / count)
    xs, ys, zs = xs - centroid[0], ys - centroid[1], zs - centroid[2]
    sxx, syy, sxy = float(xs @ xs), float(ys @ ys), float(xs @ ys)
    sxz, syz = float(xs @ zs), float(ys @ zs)
    det = sxx * syy - sxy * sxy
    if not det > 1e-9 * (sxx + syy) ** 2:   # on one line (or one point): no plane
        return None
    a, b = (sxz * syy - syz * sxy) / det, (syz * sxx - sxz * sxy) / det
    norm = math.sqrt(a * a + b * b + 1.0)
    return (a / norm, b / norm, -1.0 / norm), centroid
