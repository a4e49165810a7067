"""The second-moment shape of a pixel region (centroid, major axis, elongation) and the
arithmetic of undirected image directions: what a grasp's closing direction is read from
(:mod:`.grasps`) and checked against (``learn.metrics``' axis_ok)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class RegionShape:
    """Second-moment shape of a pixel region: centroid, major-axis angle (radians from +u
    towards +v, in (-pi/2, pi/2]) and principal-axis ratio (>= 1)."""

    u: float
    v: float
    angle: float
    elongation: float

    @property
    def minor_angle(self) -> float:
        return wrap_angle(self.angle + math.pi / 2)


def wrap_angle(angle: float) -> float:
    """An undirected image direction as its angle in (-pi/2, pi/2]."""
    wrapped = math.remainder(angle, math.pi)
    return math.pi / 2 if wrapped == -math.pi / 2 else wrapped


def axis_difference(a: float, b: float) -> float:
    """Angle (radians, 0 .. pi/2) between two undirected image directions."""
    return abs(math.remainder(a - b, math.pi))


def region_shape(region: np.ndarray) -> RegionShape:
    """The shape of the true pixels of ``region`` (2D); each pixel counts as a unit square
    (variance 1/12 added per axis), so one pixel or a one-pixel line has a finite ratio."""
    region = np.asarray(region)
    moments = cv2.moments(region.view(np.uint8) if region.dtype == bool
                          else region.astype(np.uint8), binaryImage=True)
    area = moments["m00"]
    if area <= 0:
        raise ValueError("region_shape: the region is empty")
    c20 = moments["mu20"] / area + 1 / 12
    c02 = moments["mu02"] / area + 1 / 12
    c11 = moments["mu11"] / area
    spread = math.hypot((c20 - c02) / 2, c11)
    major, minor = (c20 + c02) / 2 + spread, (c20 + c02) / 2 - spread
    return RegionShape(moments["m10"] / area, moments["m01"] / area,
                       wrap_angle(0.5 * math.atan2(2 * c11, c20 - c02)),
                       math.sqrt(major / max(minor, 1e-12)))
