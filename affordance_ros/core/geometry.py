"""Pixel <-> patch geometry and depth deprojection.

Preprocessing resizes (and in ``crop`` mode centre-crops) the camera frame before the ViT
sees it. ``FrameGeometry`` records exactly what was done, so a patch (row, col) maps to
pixels of the ORIGINAL image and back. Coordinates are continuous with pixel centres at
``index + 0.5``; integer pixel indices are ``floor`` of those.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

MODES = ("crop", "full")
#: A patch counts as graspable when this share of its pixels is in the graspable region.
GRASPABLE_FRACTION = 0.30


@dataclass(frozen=True)
class FrameGeometry:
    """How an original ``height x width`` frame became the model input.

    ``scale_x/y`` map original -> resized pixels; ``offset_x/y`` is the crop origin in the
    resized image; the model input is ``input_height x input_width`` = grid x patch size.
    """

    height: int
    width: int
    scale_x: float
    scale_y: float
    offset_x: int
    offset_y: int
    input_height: int
    input_width: int
    patch_size: int

    @property
    def grid(self) -> tuple[int, int]:
        return self.input_height // self.patch_size, self.input_width // self.patch_size

    @property
    def cell_size(self) -> float:
        """Side of one patch cell in original pixels (geometric mean of its width and
        height), the unit of the grasp and refinement windows."""
        return self.patch_size / float(np.sqrt(self.scale_x * self.scale_y))

    @property
    def resized_size(self) -> tuple[int, int]:
        """(height, width) of the resized image, before any crop."""
        return round(self.height * self.scale_y), round(self.width * self.scale_x)

    def input_to_original(self, x: np.ndarray | float, y: np.ndarray | float
                          ) -> tuple[np.ndarray, np.ndarray]:
        """Continuous model-input coordinates -> continuous original-image coordinates."""
        return (np.asarray(x) + self.offset_x) / self.scale_x, \
            (np.asarray(y) + self.offset_y) / self.scale_y

    def original_to_input(self, u: np.ndarray | float, v: np.ndarray | float
                          ) -> tuple[np.ndarray, np.ndarray]:
        """Continuous original-image coordinates -> continuous model-input coordinates."""
        return np.asarray(u) * self.scale_x - self.offset_x, \
            np.asarray(v) * self.scale_y - self.offset_y

    def patch_centre(self, row: ArrayLike, col: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Pixel index (u, v) in the original image of the centre of patch (row, col)."""
        half = self.patch_size / 2
        x, y = self.input_to_original(np.asarray(col) * self.patch_size + half,
                                      np.asarray(row) * self.patch_size + half)
        u = np.clip(np.floor(x), 0, self.width - 1).astype(int)
        v = np.clip(np.floor(y), 0, self.height - 1).astype(int)
        return u, v

    def pixel_to_patch(self, u: ArrayLike, v: ArrayLike
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Patch (row, col) that covers original pixel (u, v), and whether it is inside the grid."""
        x, y = self.original_to_input(np.asarray(u) + 0.5, np.asarray(v) + 0.5)
        col = np.floor(x / self.patch_size).astype(int)
        row = np.floor(y / self.patch_size).astype(int)
        rows, cols = self.grid
        inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        return np.clip(row, 0, rows - 1), np.clip(col, 0, cols - 1), inside

    def graspable_patches(self, mask: np.ndarray) -> np.ndarray:
        """(rows, cols) 0/1 patch labels from a pixel mask: 1 where at least
        ``GRASPABLE_FRACTION`` of the patch's original pixels are in it (the UMD-i import and
        the bag replay's ground truth use this one rule)."""
        return (self.patch_pixel_fraction(mask) >= GRASPABLE_FRACTION).astype(int)

    def patch_pixel_fraction(self, mask: np.ndarray) -> np.ndarray:
        """Fraction of each patch's original pixels for which ``mask`` is true (rows x cols)."""
        if mask.shape[:2] != (self.height, self.width):
            raise ValueError(f"mask is {mask.shape[:2]}, frame is {(self.height, self.width)}")
        flat, inside, total = _patch_index(self)
        rows, cols = self.grid
        hits = np.bincount(flat, weights=mask[inside].astype(float), minlength=rows * cols)
        return np.where(total > 0, hits / np.maximum(total, 1), 0.0).reshape(rows, cols)


@functools.lru_cache(maxsize=16)
def _patch_index(geo: FrameGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per geometry, once: each covered pixel's flat patch index, which pixels the grid
    covers, and each patch's pixel count (a stream of same-size frames reuses them)."""
    vv, uu = np.mgrid[0:geo.height, 0:geo.width]
    row, col, inside = geo.pixel_to_patch(uu, vv)
    rows, cols = geo.grid
    flat = (row * cols + col)[inside]
    total = np.bincount(flat, minlength=rows * cols).astype(float)
    for array in (flat, inside, total):
        array.flags.writeable = False  # shared between callers
    return flat, inside, total


def plan_geometry(height: int, width: int, mode: str, input_size: int,
                  patch_size: int = 14) -> FrameGeometry:
    """The resize/crop for a frame: ``crop`` = paper (short edge to 256/224 x input, centre
    crop ``input_size``); ``full`` = whole frame resized (anisotropically) to the input size."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if input_size <= 0 or input_size % patch_size:
        raise ValueError(f"input_size must be a positive multiple of {patch_size}, "
                         f"got {input_size}")
    if height <= 0 or width <= 0:
        raise ValueError(f"frame size must be positive, got {height}x{width}")
    if mode == "full":
        return FrameGeometry(height, width, input_size / width, input_size / height, 0, 0,
                             input_size, input_size, patch_size)
    short = round(input_size * 256 / 224)
    scale = short / min(height, width)
    new_h, new_w = max(short, round(height * scale)), max(short, round(width * scale))
    return FrameGeometry(height, width, new_w / width, new_h / height,
                         (new_w - input_size) // 2, (new_h - input_size) // 2,
                         input_size, input_size, patch_size)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (from sensor_msgs/CameraInfo ``k``) of the depth-aligned camera."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        """The one validity rule of every door (the node's camera_info, replay, import-bag):
        a NaN, infinite or non-positive focal length (a negative one mirrors the frame) or a
        non-finite principal point would turn every grasp into NaN or a mirror image."""
        if not (math.isfinite(self.fx) and self.fx > 0 and math.isfinite(self.fy)
                and self.fy > 0 and math.isfinite(self.cx) and math.isfinite(self.cy)):
            raise ValueError(f"camera_info K must be 9 values with finite positive fx, fy and "
                             f"finite cx, cy, got fx={self.fx:g} fy={self.fy:g} "
                             f"cx={self.cx:g} cy={self.cy:g}")

    @classmethod
    def from_k(cls, k: Sequence[float]) -> Intrinsics:
        k = list(k)
        if len(k) != 9:
            raise ValueError(f"camera_info K must be 9 values with finite positive fx, fy "
                             f"and finite cx, cy, got {len(k)} values")
        return cls(float(k[0]), float(k[4]), float(k[2]), float(k[5]))


def depth_in_range(depth_m: np.ndarray | None, depth_min: float, depth_max: float
                   ) -> np.ndarray | None:
    """``depth_m`` with every depth outside ``depth_min .. depth_max`` (the node parameters)
    NaN, as no depth: a driver's 'invalid' 65.535 m or a 1e30 would otherwise become a grasp
    that far away. The array itself when every depth is in range."""
    if depth_m is None:
        return None
    with np.errstate(invalid="ignore"):
        out = ~((depth_m >= depth_min) & (depth_m <= depth_max)) & ~np.isnan(depth_m)
    return np.where(out, np.float32(np.nan), depth_m).astype(depth_m.dtype, copy=False) \
        if out.any() else depth_m


def deproject(u: np.ndarray, v: np.ndarray, depth_m: np.ndarray | None,
              intrinsics: Intrinsics | None, image_size: tuple[int, int]) -> np.ndarray:
    """(N, 3) camera-frame points for pixels (u, v); NaN where depth is absent, invalid, or
    the depth image does not match the colour image's size."""
    u = np.asarray(u, dtype=int)
    v = np.asarray(v, dtype=int)
    points = np.full((u.size, 3), np.nan, dtype=np.float32)
    if depth_m is None or intrinsics is None or depth_m.shape[:2] != tuple(image_size):
        return points
    z = depth_m[v, u].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    points[ok, 0] = (u[ok] - intrinsics.cx) * z[ok] / intrinsics.fx
    points[ok, 1] = (v[ok] - intrinsics.cy) * z[ok] / intrinsics.fy
    points[ok, 2] = z[ok]
    return points


def patch_labels(mask: np.ndarray, mode: str, input_size: int) -> np.ndarray:
    """(rows, cols) 0/1 graspable patches of a frame-sized pixel ``mask`` under the
    backbone's preprocessing (:meth:`FrameGeometry.graspable_patches`)."""
    return plan_geometry(mask.shape[0], mask.shape[1], mode, input_size).graspable_patches(mask)
