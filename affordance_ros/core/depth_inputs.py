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
from dataclasses import dataclass, replace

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
#: The RANSAC's seed, its entropy mixed once (``default_rng(0)`` mixes it on every call).
_SEED = np.random.SeedSequence(0)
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
    chosen = np.random.Generator(np.random.PCG64(_SEED)).integers(0, len(z), (_HYPOTHESES, 3))
    systems = design[chosen]
    usable = np.abs(np.linalg.det(systems)) > 1e-9
    if not usable.any():
        return None
    planes = np.linalg.solve(systems[usable], inverse[chosen[usable]][..., None])[..., 0]
    scored = max(1, -(-len(z) // _SCORED_POINTS))
    hits = _inliers(u[::scored], v[::scored], z[::scored], planes).sum(1)
    keep = _inliers(u, v, z, planes[int(np.argmax(hits))])
    for _ in range(2):   # least squares on the inliers, then on the refit's inliers
        if np.count_nonzero(keep) < 3:
            return None
        # np.compress picks the rows without a boolean-index copy (bench/head_cost.py)
        plane = np.linalg.lstsq(np.compress(keep, design, axis=0), inverse[keep],
                                rcond=None)[0]
        keep = _inliers(u, v, z, plane)
    return plane if np.count_nonzero(keep) / len(keep) >= MIN_PLANE_SHARE else None


def _inliers(u: np.ndarray, v: np.ndarray, z: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Whether each point (u, v, z) lies within :data:`PLANE_TOLERANCE_M` of each plane: (n,)
    for one plane (a, b, c), (planes, n) for a (planes, 3) array (the hypotheses), in one
    buffer reused in place rather than a temporary per step."""
    a, b, c = (planes[..., i, None] for i in range(3))
    predicted = a * u
    predicted += b * v
    predicted += c
    ahead = predicted > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(1.0, predicted, out=predicted)
    predicted -= z
    np.abs(predicted, out=predicted)
    return np.logical_and(ahead, predicted < PLANE_TOLERANCE_M, out=ahead)


@dataclass(frozen=True)
class _Samples:
    """The pixels sampled about :data:`_SAMPLES_PER_PATCH_SIDE` times across each patch of
    one frame size (every pixel would cost far more for the same means,
    ``bench/head_cost.py``): a strided grid of the frame, kept where it falls inside the
    patch grid.
    Computed once per frame size and shared by its frames, so frozen."""

    rows: slice
    cols: slice
    #: which of the strided grid's samples (row-major) fall inside the patch grid; None: all
    inside: np.ndarray | None
    u: np.ndarray        # float64 pixel column of each kept sample
    v: np.ndarray        # float64 pixel row
    cell: np.ndarray     # its patch, row * cols + col
    #: float64 samples per patch (rows * cols,)
    total: np.ndarray

    def depth(self, depth_m: np.ndarray) -> np.ndarray:
        """The depth at each sample, float64 (a strided view and a mask, not a gather)."""
        z = np.asarray(depth_m[self.rows, self.cols], np.float64).ravel()
        return z if self.inside is None else z[self.inside]


@functools.lru_cache(maxsize=8)
def _samples(geometry: FrameGeometry) -> _Samples:
    """The :class:`_Samples` of frames of this geometry."""
    stride = max(1, int(geometry.cell_size // _SAMPLES_PER_PATCH_SIDE))
    first = stride // 2
    rows, cols = slice(first, geometry.height, stride), slice(first, geometry.width, stride)
    vv, uu = np.mgrid[rows, cols]
    row, col, inside = geometry.pixel_to_patch(uu.ravel(), vv.ravel())
    cell = (row * geometry.grid[1] + col)[inside]
    total = np.bincount(cell, minlength=geometry.grid[0] * geometry.grid[1]
                        ).astype(np.float64)
    arrays = [inside, uu.ravel()[inside].astype(np.float64),
              vv.ravel()[inside].astype(np.float64), cell, total]
    for array in arrays:
        array.flags.writeable = False
    return _Samples(rows, cols, None if inside.all() else arrays[0], *arrays[1:])


def _percentile(values: np.ndarray, q: float) -> float:
    """``np.percentile(values, q)`` of finite values, to the bit (numpy's default linear
    interpolation, the same operations in the same order), from one partition at the two
    order statistics it needs (numpy's own call also checks for NaN and sorts more;
    ``bench/head_cost.py`` times the depth inputs)."""
    position = (len(values) - 1) * (q / 100)
    low = int(position)
    high = min(low + 1, len(values) - 1)
    ordered = np.partition(values, (low, high))
    below, above = ordered[low], ordered[high]
    gamma = position - low
    if gamma >= 0.5:
        return float(above - (above - below) * (1 - gamma))
    return float(below + (above - below) * gamma)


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
    samples = _samples(geometry)
    z = samples.depth(depth_m)
    valid = np.isfinite(z) & (z > 0)
    share = np.count_nonzero(valid) / valid.size if valid.size else 0.0
    if share < MIN_DEPTH_SHARE:
        raise DepthInputError(f"depth covers {100 * share:.0f}% of the frame (a depth head "
                              f"needs {100 * MIN_DEPTH_SHARE:.0f}%)")
    uu, vv, cell, z = samples.u[valid], samples.v[valid], samples.cell[valid], z[valid]
    plane = inverse_depth_plane(uu, vv, z)
    if plane is None:
        raise DepthInputError(f"no support plane in the depth (fewer than "
                              f"{100 * MIN_PLANE_SHARE:.0f}% of it on one plane)")
    size = rows * cols
    height = plane[0] * uu
    height += plane[1] * vv
    height += plane[2]
    np.divide(1.0, height, out=height)
    height -= z
    np.clip(height, *HEIGHT_RANGE_M, out=height)
    # a patch without valid samples has zero sums, so its mean and spread come out 0
    count = np.bincount(cell, minlength=size).astype(np.float64)
    per_sample = np.maximum(count, 1)
    mean = np.bincount(cell, height, minlength=size) / per_sample
    squares = np.bincount(cell, height * height, minlength=size) / per_sample
    spread = np.sqrt(np.clip(squares - mean ** 2, 0, None))
    top = max(_percentile(height, _TOP_PERCENTILE), _MIN_TOP_M)
    have = (count / np.maximum(samples.total, 1)).reshape(rows, cols)
    mean_grid = mean.reshape(rows, cols)
    weight = (count > 0).reshape(rows, cols).astype(np.float32)
    # the valid patches' weights and weighted heights, as two channels of one grid
    channels = np.dstack([weight, mean_grid * weight]).astype(np.float32)

    def around(radius: int) -> np.ndarray:
        """The mean height of the valid patches of each one's neighbourhood (window sums
        of the two channels: OpenCV's box filter, a tenth of numpy's)."""
        side = 2 * radius + 1
        sums = cv2.boxFilter(channels, -1, (side, side), normalize=False,
                             borderType=cv2.BORDER_CONSTANT)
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
