"""What a depth head sees of each patch's geometry: heights over the support plane, from a
depth image aligned with the colour frame, with no camera intrinsics.

UMD-i crops have depth but no K, and a camera has K; so that training on one and running
on the other give the same inputs, nothing here uses K:

- the support plane (the table the objects stand on) is fitted as 1/z affine in the pixel
  coordinates, 1/z = a u + b v + c, which is exact for a plane under a pinhole camera
  whatever its K: RANSAC on a sparse grid of the valid depths, refitted by least squares
  to the inliers;
- a pixel's height is the plane's depth there minus its own (m, positive towards the
  camera): a depth difference along the ray, not a perpendicular height (which needs K).

Per patch of the (rows, cols) grid (:class:`~.geometry.FrameGeometry` maps pixels to
patches), :data:`DEPTH_WIDTH` values, in :data:`DEPTH_NAMES` order, lengths in cm (a linear
head's Adam steps move each weight by about lr, so inputs of about unit size train in the
paper's 100 epochs where metres would not):

- ``valid``: the share of the patch's sampled pixels with depth (in range: 0 and NaN are
  none): missing depth is this input, never a silent zero height;
- ``height_cm``: the mean height of its valid pixels (0 where ``valid`` is 0), each
  clipped to :data:`HEIGHT_RANGE_M`;
- ``height_share``: that height over the frame's object top (the 98th percentile of every
  valid height, at least 1 cm): which part is the tall one, whatever the object's size;
- ``relief_cm``: the standard deviation of its valid heights (an edge, a rim, a handle's
  side);
- ``prominence_cm`` / ``curvature_cm``: its height minus the mean height of the valid
  patches of its 5x5 / 3x3 neighbourhood (a ridge or a top is positive, a trough negative).

A frame whose depth covers less than :data:`MIN_DEPTH_SHARE` of the grid's sampled pixels,
or shows no support plane, has no depth inputs: :func:`patch_depth` raises a
:class:`DepthInputError` saying which, so a caller refuses (or falls back), never scores
on zeros.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import cv2
import numpy as np

from ..errors import AffordanceError
from .backbone import Features
from .geometry import FrameGeometry

DEPTH_NAMES = ("valid", "height_cm", "height_share", "relief_cm", "prominence_cm",
               "curvature_cm")
DEPTH_WIDTH = len(DEPTH_NAMES)
#: Below this share of the grid's sampled pixels with depth, a frame has no depth inputs.
MIN_DEPTH_SHARE = 0.25
#: A depth within this of the plane (m) is on it: a few times a Kinect's noise at 1 m.
PLANE_TOLERANCE_M = 0.006
#: At least this share of the valid samples must lie on the plane for it to be the support.
MIN_PLANE_SHARE = 0.2
_SAMPLES_PER_PATCH_SIDE = 4
_PLANE_POINTS = 1500
_HYPOTHESES = 64
_SCORED_POINTS = 300
_TOP_PERCENTILE = 98
_MIN_TOP_M = 0.01
#: Heights are clipped to this range (m): below the table (its edge, the floor beyond)
#: is only "not on it", and a linear head must not see metres of it as a score.
HEIGHT_RANGE_M = (-0.02, 0.3)


class DepthInputError(AffordanceError, ValueError):
    """A frame without usable depth for a depth head (none, too little, no plane)."""


def inverse_depth_plane(u: np.ndarray, v: np.ndarray, z: np.ndarray
                        ) -> np.ndarray | None:
    """(a, b, c) of the dominant plane 1/z = a u + b v + c through the points (u, v, z) (z
    in metres, all valid), or None when fewer than :data:`MIN_PLANE_SHARE` of them lie within
    :data:`PLANE_TOLERANCE_M` of any plane tried. Deterministic (a seeded RANSAC, its
    hypotheses scored on a sparser subset, elementwise: a tiny matrix product may wake
    BLAS threads on busy cores; ``bench/head_cost.py`` times it)."""
    n = len(z)
    if n < 3:
        return None
    step = max(1, -(-n // _PLANE_POINTS))
    u, v, z = (np.asarray(x, np.float64)[::step] for x in (u, v, z))
    design = np.stack([u, v, np.ones_like(u)], axis=1)
    inverse = 1.0 / z
    chosen = np.random.default_rng(0).integers(0, len(z), (_HYPOTHESES, 3))
    systems = design[chosen]
    usable = np.abs(np.linalg.det(systems)) > 1e-9
    if not usable.any():
        return None
    planes = np.linalg.solve(systems[usable], inverse[chosen[usable]][..., None])[..., 0]
    scored = max(1, -(-len(z) // _SCORED_POINTS))
    su, sv, sz = u[::scored, None], v[::scored, None], z[::scored, None]
    predicted = su * planes[:, 0] + sv * planes[:, 1] + planes[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        hits = ((predicted > 0) & (np.abs(1.0 / predicted - sz) < PLANE_TOLERANCE_M)).sum(0)
    keep = _inliers(design, z, planes[int(np.argmax(hits))])
    for _ in range(2):   # least squares on the inliers, then on the refit's inliers
        if keep.sum() < 3:
            return None
        plane = np.linalg.lstsq(design[keep], inverse[keep], rcond=None)[0]
        keep = _inliers(design, z, plane)
    return plane if keep.mean() >= MIN_PLANE_SHARE else None


def _inliers(design: np.ndarray, z: np.ndarray, plane: np.ndarray) -> np.ndarray:
    predicted = design[:, 0] * plane[0] + design[:, 1] * plane[1] + plane[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return (predicted > 0) & (np.abs(1.0 / predicted - z) < PLANE_TOLERANCE_M)


@functools.lru_cache(maxsize=8)
def _samples(geometry: FrameGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel indices (u, v) sampled about :data:`_SAMPLES_PER_PATCH_SIDE` times across each
    patch (a 640x480 frame's 307 200 pixels would cost milliseconds for the same means),
    those inside the grid, and each one's cell (row * cols + col); one per frame size."""
    stride = max(1, int(geometry.cell_size // _SAMPLES_PER_PATCH_SIDE))
    first = stride // 2
    vv, uu = np.mgrid[first:geometry.height:stride, first:geometry.width:stride]
    row, col, inside = geometry.pixel_to_patch(uu.ravel(), vv.ravel())
    cell = (row * geometry.grid[1] + col)[inside]
    u, v = uu.ravel()[inside], vv.ravel()[inside]
    for array in (u, v, cell):   # shared by every frame of this size
        array.flags.writeable = False
    return u, v, cell


def patch_depth(depth_m: np.ndarray | None, geometry: FrameGeometry) -> np.ndarray:
    """The (rows, cols, :data:`DEPTH_WIDTH`) float32 depth inputs of a frame's patches from
    its (H, W) depth in metres (0, NaN or inf: none); a :class:`DepthInputError` naming why
    when there are none (see the module text)."""
    if depth_m is None:
        raise DepthInputError("the frame has no depth")
    if depth_m.shape[:2] != (geometry.height, geometry.width):
        raise DepthInputError(f"depth is {depth_m.shape[1]}x{depth_m.shape[0]}, the frame "
                              f"{geometry.width}x{geometry.height}")
    rows, cols = geometry.grid
    uu, vv, cell = _samples(geometry)
    z = np.asarray(depth_m[vv, uu], np.float64)
    valid = np.isfinite(z) & (z > 0)
    share = valid.mean() if valid.size else 0.0
    if share < MIN_DEPTH_SHARE:
        raise DepthInputError(f"depth covers {100 * share:.0f}% of the frame (a depth head "
                              f"needs {100 * MIN_DEPTH_SHARE:.0f}%)")
    plane = inverse_depth_plane(uu[valid], vv[valid], z[valid])
    if plane is None:
        raise DepthInputError(f"no support plane in the depth (fewer than "
                              f"{100 * MIN_PLANE_SHARE:.0f}% of it on one plane)")
    size = rows * cols
    total = np.bincount(cell, minlength=size).astype(np.float64)
    uu, vv, cell, z = uu[valid], vv[valid], cell[valid], z[valid]
    height = np.clip(1.0 / (plane[0] * uu + plane[1] * vv + plane[2]) - z, *HEIGHT_RANGE_M)
    count = np.bincount(cell, minlength=size).astype(np.float64)
    sums = np.bincount(cell, height, minlength=size)
    squares = np.bincount(cell, height * height, minlength=size)
    seen = count > 0
    mean = np.where(seen, sums / np.maximum(count, 1), 0.0)
    spread = np.sqrt(np.clip(np.where(seen, squares / np.maximum(count, 1), 0.0) - mean ** 2,
                             0, None))
    top = max(float(np.percentile(height, _TOP_PERCENTILE)), _MIN_TOP_M)
    have = np.where(total > 0, count / np.maximum(total, 1), 0.0).reshape(rows, cols)
    mean_grid = mean.reshape(rows, cols)
    weight = seen.reshape(rows, cols).astype(np.float32)

    def around(radius: int) -> np.ndarray:
        """The mean height of the valid patches of each one's neighbourhood (window sums
        of two channels of a 16x16 grid: OpenCV's box filter, a tenth of numpy's)."""
        side = 2 * radius + 1
        sums = cv2.boxFilter(np.dstack([weight, mean_grid * weight]).astype(np.float32), -1,
                             (side, side), normalize=False, borderType=cv2.BORDER_CONSTANT)
        weights, means = sums[..., 0], sums[..., 1]
        return np.where(weights > 0, means / np.maximum(weights, 1e-12), 0.0)

    centimetres = 100.0 * weight
    out = np.stack([have, 100.0 * mean_grid, mean_grid / top,
                    100.0 * spread.reshape(rows, cols),
                    centimetres * (mean_grid - around(2)),
                    centimetres * (mean_grid - around(1))], axis=-1)
    return out.astype(np.float32)


def with_depth(features: Features, depth_m: np.ndarray | None) -> Features:
    """``features`` carrying their frame's depth inputs (:func:`patch_depth`), for a depth
    head; a :class:`DepthInputError` when the frame has none."""
    return replace(features, depth=patch_depth(depth_m, features.geometry))
