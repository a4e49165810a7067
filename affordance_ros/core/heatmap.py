"""Patch-grid scores -> the dense heatmap on the original frame, and the rule for a map with
nothing to pick. Picks are :mod:`.picks`, drawing :mod:`.draw`."""

from __future__ import annotations

import cv2
import numpy as np

from .geometry import FrameGeometry

#: A score map whose values span less than this is constant: nothing in it stands out.
FLAT_SPAN = 1e-12


def normalise(scores: np.ndarray) -> np.ndarray:
    """Min-max to [0, 1]; a constant or non-finite map becomes all zeros (nothing stands out)."""
    scores = np.asarray(scores, dtype=np.float32)
    low, high = float(np.min(scores)), float(np.max(scores))
    if not np.isfinite(low) or not np.isfinite(high) or high - low < FLAT_SPAN:
        return np.zeros_like(scores)
    return (scores - low) / (high - low)


def no_picks_reason(grid_scores: np.ndarray) -> str:
    """Why a score map has nothing to pick, or "" when it has: any non-finite score (a broken
    head) or one value everywhere. Picks from such a map would be whichever cells sort first
    (the top row), sent to a planner as if they were grasps."""
    scores = np.asarray(grid_scores)
    if not np.isfinite(scores).all():
        return "non-finite scores"
    if scores.size == 0 or float(scores.max()) - float(scores.min()) < FLAT_SPAN:
        return "constant scores"
    return ""


def upsample(grid_scores: np.ndarray, geo: FrameGeometry,
             size: tuple[int, int] | None = None) -> np.ndarray:
    """Bilinear map of grid values onto every original pixel (crop undone; outside the crop
    the border values extend). One affine warp: original pixel -> grid coordinate. With
    ``size`` (width, height), onto the pixels of the frame resized to that size instead (the
    refinement's shrunk copy), as a resize of the full-size map would sample them."""
    rows, cols = geo.grid
    if grid_scores.shape != (rows, cols):
        raise ValueError(f"scores are {grid_scores.shape}, grid is {(rows, cols)}")
    width, height = size or (geo.width, geo.height)
    # An output pixel spans (width of the frame / width of the output) original pixels.
    sx, sy = geo.scale_x * geo.width / width, geo.scale_y * geo.height / height
    p = geo.patch_size
    # Grid cell centres sit at input pixel p*(i + 0.5); output pixel centre u + 0.5.
    matrix = np.array([
        [sx / p, 0.0, (0.5 * sx - geo.offset_x) / p - 0.5],
        [0.0, sy / p, (0.5 * sy - geo.offset_y) / p - 0.5],
    ])
    return cv2.warpAffine(np.ascontiguousarray(grid_scores, np.float32), matrix,
                          (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def heatmap(grid_scores: np.ndarray, geo: FrameGeometry) -> np.ndarray:
    """Dense (H, W) float32 heatmap in [0, 1] for the original frame."""
    heat = upsample(normalise(grid_scores), geo)
    return np.clip(heat, 0.0, 1.0, out=heat)  # bilinear of [0, 1] values: rounding only
