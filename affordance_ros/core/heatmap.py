"""Patch-grid scores -> dense heatmaps on the original frame, colour overlays, top-K picks."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import FrameGeometry

#: OpenCV's jet colour map as a 256-entry RGB lookup table (red = high, blue = low).
_JET_RGB = cv2.cvtColor(cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(256, 1),
                                          cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class GraspPoint:
    """One pick: normalised score in [0, 1], raw head score, grid cell and pixel centre."""

    score: float
    raw_score: float
    row: int
    col: int
    u: int
    v: int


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


def upsample(grid_scores: np.ndarray, geo: FrameGeometry) -> np.ndarray:
    """Bilinear map of grid values onto every original pixel (crop undone; outside the crop
    the border values extend). One affine warp: original pixel -> grid coordinate."""
    rows, cols = geo.grid
    if grid_scores.shape != (rows, cols):
        raise ValueError(f"scores are {grid_scores.shape}, grid is {(rows, cols)}")
    p = geo.patch_size
    # Grid cell centres sit at input pixel p*(i + 0.5); original pixel centre u + 0.5.
    matrix = np.array([
        [geo.scale_x / p, 0.0, (0.5 * geo.scale_x - geo.offset_x) / p - 0.5],
        [0.0, geo.scale_y / p, (0.5 * geo.scale_y - geo.offset_y) / p - 0.5],
    ])
    return cv2.warpAffine(np.ascontiguousarray(grid_scores, np.float32), matrix,
                          (geo.width, geo.height),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def heatmap(grid_scores: np.ndarray, geo: FrameGeometry) -> np.ndarray:
    """Dense (H, W) float32 heatmap in [0, 1] for the original frame."""
    heat = upsample(normalise(grid_scores), geo)
    return np.clip(heat, 0.0, 1.0, out=heat)  # bilinear of [0, 1] values: rounding only


def overlay(rgb: np.ndarray, heat: np.ndarray, alpha: float = 0.5,
            picks: Sequence[GraspPoint] = ()) -> np.ndarray:
    """RGB uint8 blend of the frame with a jet colour map (red = high, blue = low), with
    ``picks`` marked; blended and marked in the colour map's own new array (no copies: the
    node computes this per frame while someone subscribes)."""
    if rgb.shape[:2] != heat.shape:
        raise ValueError(f"frame is {rgb.shape[:2]}, heatmap is {heat.shape}")
    levels = cv2.convertScaleAbs(cv2.max(heat, 0.0), alpha=255.0)  # clip to [0, 1] -> uint8
    colours = cv2.applyColorMap(levels, _JET_RGB)
    cv2.addWeighted(rgb, 1.0 - alpha, colours, alpha, 0.0, dst=colours)
    return _mark(colours, picks)


def top_k(grid_scores: np.ndarray, geo: FrameGeometry, k: int,
          min_separation_px: float = 0.0) -> list[GraspPoint]:
    """The k best patches, best first; with a separation, greedily skip picks whose pixel
    centre lies closer than ``min_separation_px`` to an earlier pick. None from a map that
    :func:`no_picks_reason` refuses."""
    if k <= 0 or no_picks_reason(grid_scores):
        return []
    norm = normalise(grid_scores)
    order = np.argsort(-grid_scores, axis=None, kind="stable")
    rows_idx, cols_idx = np.unravel_index(order, grid_scores.shape)
    us, vs = geo.patch_centre(rows_idx, cols_idx)
    picks: list[GraspPoint] = []
    for r, c, u, v in zip(rows_idx, cols_idx, us, vs, strict=True):
        if min_separation_px > 0 and any(
                (u - p.u) ** 2 + (v - p.v) ** 2 < min_separation_px ** 2 for p in picks):
            continue
        picks.append(GraspPoint(float(norm[r, c]), float(grid_scores[r, c]),
                                int(r), int(c), int(u), int(v)))
        if len(picks) == k:
            break
    return picks


def scored_overlay(rgb: np.ndarray, scores: np.ndarray, geo: FrameGeometry, k: int,
                   min_separation_px: float = 0.0, alpha: float = 0.5) -> np.ndarray:
    """One scorer's heatmap over the frame with its own top-K picks (comparison panels)."""
    return overlay(rgb, heatmap(scores, geo), alpha, top_k(scores, geo, k, min_separation_px))


def _mark(out: np.ndarray, picks: Sequence[GraspPoint]) -> np.ndarray:
    """Mark the picks on ``out`` itself (white ring, rank number)."""
    radius = max(3, min(out.shape[:2]) // 60)
    for rank, pick in enumerate(picks, start=1):
        cv2.circle(out, (pick.u, pick.v), radius, (255, 255, 255), 2, cv2.LINE_AA)
        cv2.putText(out, str(rank), (pick.u + radius, pick.v - radius),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out
