"""Patch-grid scores -> dense heatmaps on the original frame, colour overlays with picks or
grasps drawn, patch top-K picks."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .geometry import FrameGeometry

if TYPE_CHECKING:   # grasps.py builds on this module
    from .grasps import Grasp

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


def overlay(rgb: np.ndarray, heat: np.ndarray, alpha: float = 0.5,
            picks: Sequence[GraspPoint] = (), grasps: Sequence[Grasp] = ()) -> np.ndarray:
    """RGB uint8 blend of the frame with a jet colour map (red = high, blue = low), with
    ``picks`` marked as rings and ``grasps`` drawn as grippers (:func:`draw_grasps`);
    blended and drawn in the colour map's own new array (no copies: the node computes this
    per frame while someone subscribes)."""
    if rgb.shape[:2] != heat.shape:
        raise ValueError(f"frame is {rgb.shape[:2]}, heatmap is {heat.shape}")
    levels = cv2.convertScaleAbs(cv2.max(heat, 0.0), alpha=255.0)  # clip to [0, 1] -> uint8
    colours = cv2.applyColorMap(levels, _JET_RGB)
    cv2.addWeighted(rgb, 1.0 - alpha, colours, alpha, 0.0, dst=colours)
    return draw_grasps(_mark(colours, picks), grasps)


def score_colour(score: float) -> tuple[int, int, int]:
    """RGB of a grasp score in [0, 1]: red (0) through yellow to green (1)."""
    s = min(max(float(score), 0.0), 1.0) if math.isfinite(score) else 0.0
    return (255, round(510 * s), 0) if s < 0.5 else (round(510 * (1 - s)), 255, 0)


#: Sub-pixel bits of the points cv2.line draws grippers with.
_SHIFT = 4


def draw_grasps(image: np.ndarray, grasps: Sequence[Grasp], scale: float = 1.0) -> np.ndarray:
    """Draw each grasp on ``image`` (RGB uint8) itself as a parallel-jaw gripper seen along
    its approach: a finger at each end of the opening (``width_px`` apart along the closing
    direction ``angle``, around the centre ``u``, ``v``), the palm line joining them and the
    wrist behind it, coloured by score (:func:`score_colour`) over a black outline, with
    the rank number at the wrist; ``scale``: ``image`` is the grasps' frame resized by this
    factor. Returns ``image``."""
    side = min(image.shape[:2])
    thickness = max(1, round(side / 240))
    subpixel = 1 << _SHIFT
    for rank, grasp in enumerate(grasps, start=1):
        cos, sin = math.cos(grasp.angle), math.sin(grasp.angle)
        half = max(float(grasp.width_px) * scale, 2.0) / 2
        finger = max(6.0, side / 24, half * 2 / 3)
        u, v = (grasp.u + 0.5) * scale - 0.5, (grasp.v + 0.5) * scale - 0.5
        lines = []
        for end in (-half, half):   # the fingers, across the closing direction
            x, y = u + end * cos, v + end * sin
            lines.append(((x + finger / 2 * sin, y - finger / 2 * cos),
                          (x - finger / 2 * sin, y + finger / 2 * cos)))
        palm = (lines[0][0], lines[1][0])
        middle = ((palm[0][0] + palm[1][0]) / 2, (palm[0][1] + palm[1][1]) / 2)
        wrist = (middle[0] + finger / 2 * sin, middle[1] - finger / 2 * cos)
        lines += [palm, (middle, wrist)]
        for width, colour in ((thickness + 2, (0, 0, 0)), (thickness, score_colour(grasp.score))):
            for a, b in lines:
                cv2.line(image, (round(a[0] * subpixel), round(a[1] * subpixel)),
                         (round(b[0] * subpixel), round(b[1] * subpixel)), colour, width,
                         cv2.LINE_AA, _SHIFT)
        at = (round(wrist[0]) + 2, round(wrist[1]) + 4)
        for width, colour in ((3, (0, 0, 0)), (1, (255, 255, 255))):
            cv2.putText(image, str(rank), at, cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, width,
                        cv2.LINE_AA)
    return image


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
