"""Drawing on a frame: the heatmap as a jet colour overlay, picks as rings, grasps as
grippers coloured by a score ramp (the same ramp ``~/grasp_markers`` colours RViz markers
with)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from .grasps import Grasp
    from .picks import GraspPoint

#: OpenCV's jet colour map as a 256-entry RGB lookup table (red = high, blue = low).
_JET_RGB = cv2.cvtColor(cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(256, 1),
                                          cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)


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


def score_rgb(score: float) -> tuple[float, float, float]:
    """The score ramp: RGB in [0, 1] (RViz's colour form) of a grasp score in [0, 1]
    (clipped; non-finite: 0), red (0) through yellow to green (1)."""
    s = min(max(float(score), 0.0), 1.0) if math.isfinite(score) else 0.0
    return min(1.0, 2 * (1 - s)), min(1.0, 2 * s), 0.0


def score_colour(score: float) -> tuple[int, int, int]:
    """:func:`score_rgb` as 8-bit RGB, for drawing on images."""
    r, g, b = score_rgb(score)
    return round(255 * r), round(255 * g), round(255 * b)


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


def _mark(out: np.ndarray, picks: Sequence[GraspPoint]) -> np.ndarray:
    """Mark the picks on ``out`` itself (white ring, rank number)."""
    radius = max(3, min(out.shape[:2]) // 60)
    for rank, pick in enumerate(picks, start=1):
        cv2.circle(out, (pick.u, pick.v), radius, (255, 255, 255), 2, cv2.LINE_AA)
        cv2.putText(out, str(rank), (pick.u + radius, pick.v - radius),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out

