"""Picks: the best cells of a patch-grid score map (:func:`top_k`) or the best pixels of the
full-resolution heatmap (:func:`pixel_picks`, what the planner gets), as :class:`GraspPoint`."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import FrameGeometry
from .heatmap import no_picks_reason, normalise


@dataclass(frozen=True)
class GraspPoint:
    """One pick: normalised score in [0, 1], raw head score, grid cell and pixel centre."""

    score: float
    raw_score: float
    row: int
    col: int
    u: int
    v: int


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


def pixel_picks(heat: np.ndarray, scores: np.ndarray, geo: FrameGeometry, k: int,
                min_separation_px: float = 0.0) -> list[GraspPoint]:
    """The k best pixels of the full-resolution heatmap ``heat``, best first: the highest
    pixel, then the highest outside ``min_separation_px`` of it, and so on (fewer only when
    the separation leaves no pixel). Each reports its heatmap value, the raw score of the
    grid cell covering it (``scores``, the grid) and that cell's row and col."""
    if heat.shape != (geo.height, geo.width):
        raise ValueError(f"heatmap is {heat.shape}, frame is {(geo.height, geo.width)}")
    if scores.shape != geo.grid:
        raise ValueError(f"scores are {scores.shape}, grid is {geo.grid}")
    if k <= 0:
        return []
    # Greedy, through each column's best pixel outside the discs taken so far: a pick
    # rescans only the columns its disc covers, never the whole map, and copies nothing
    # bigger than those columns.
    heat = np.asarray(heat, dtype=np.float32)
    reach, disc = _disc(float(min_separation_px))
    found: list[tuple[int, int]] = []
    col_max = heat.max(axis=0)
    while True:
        u = int(np.argmax(col_max))
        if col_max[u] == -np.inf:
            break
        v = int(np.argmax(_outside(heat, u, u + 1, found, reach, disc)))
        found.append((u, v))
        if len(found) == k:
            break
        u0, u1 = max(0, u - reach), min(heat.shape[1], u + reach + 1)
        # (OpenCV's column reduce is a few times faster than numpy's on a narrow block)
        col_max[u0:u1] = cv2.reduce(_outside(heat, u0, u1, found, reach, disc), 0,
                                    cv2.REDUCE_MAX).ravel()
    if not found:   # a map of -inf only
        return []
    us, vs = (np.array(c, dtype=int) for c in zip(*found, strict=True))
    rows, cols, _ = geo.pixel_to_patch(us, vs)
    return [GraspPoint(float(heat[v, u]), float(scores[r, c]), int(r), int(c), u, v)
            for (u, v), r, c in zip(found, rows.tolist(), cols.tolist(), strict=True)]


def _outside(heat: np.ndarray, u0: int, u1: int, found: list[tuple[int, int]], reach: int,
             disc: np.ndarray) -> np.ndarray:
    """A copy of the columns u0 .. u1 - 1 of ``heat`` with the discs around the picks
    ``found`` at -inf."""
    block = heat[:, u0:u1].copy()
    for u, v in found:
        c0, c1 = max(u0, u - reach), min(u1, u + reach + 1)
        if c0 >= c1:
            continue
        r0, r1 = max(0, v - reach), min(heat.shape[0], v + reach + 1)
        block[r0:r1, c0 - u0:c1 - u0][disc[r0 - v + reach:r1 - v + reach,
                                           c0 - u + reach:c1 - u + reach]] = -np.inf
    return block


@functools.lru_cache(maxsize=8)
def _disc(separation: float) -> tuple[int, np.ndarray]:
    """Half-side and mask of the pixels closer than ``separation`` to a pick (the pick
    itself at least), which the next picks skip."""
    reach = max(0, math.ceil(separation) - 1)
    dy, dx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
    disc = dx * dx + dy * dy < max(separation, 1.0) ** 2
    disc.flags.writeable = False
    return reach, disc
