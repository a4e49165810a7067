"""Pixel-precise picks and parallel-jaw grasp proposals from a full-resolution heatmap.

Numpy and OpenCV only (core: no rclpy, no torch). One grasp per pick:

- 2D, always: the high-score region around the pick (pixels of the window around it at or
  above half way from the window's lowest score to the pick's, connected to the pick) gives
  the closing direction, across the region (its minor axis: fingers close across a handle),
  the opening width in pixels (the region's extent along that direction through the pick)
  and the grasp centre (the middle of that extent);
- 3D, with depth and intrinsics: the position is a robust depth read at the centre (median
  of the valid depths of a small window that lie near its front, so holes give no NaN and a
  window over an edge does not read the background), the surface normal a plane fitted to
  the points around it on that surface, the approach the inward normal (away from the
  camera), the closing axis the 2D direction lifted onto the plane perpendicular to the
  approach, the width the region's extent along it in metres plus a margin, clipped to the
  gripper's maximum opening.

Grasp frame (camera optical frame, metres): z = approach, x = closing direction (finger
motion), y = z x x, origin at the surface point at the grasp centre; right-handed, unit
quaternion (x, y, z, w) with w >= 0. This is Contact-GraspNet's rotation (approach z,
baseline x); GraspNet-1Billion's API orders the same axes as x = approach, y = closing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import FrameGeometry, Intrinsics
from .heatmap import GraspPoint

#: Widest opening of the gripper (m): a Franka Hand's 80 mm.
GRIPPER_MAX_WIDTH = 0.08
#: Added to the measured width (m), for both fingers together, so they clear the surface.
WIDTH_MARGIN = 0.01
#: Half-side of the square window around a pick whose region is measured, in patch cells.
WINDOW_CELLS = 1.5
#: The region holds the window's pixels scoring at least this far from its lowest score to
#: the pick's (0.5: the half-maximum contour).
REGION_LEVEL = 0.5
#: Depths (m) within this of the window's front count as the surface at the pick.
DEPTH_BAND = 0.015
#: Fewest surface points a plane is fitted to; with fewer the normal faces the camera.
_MIN_PLANE_POINTS = 6
#: A ray meeting the fitted plane at a smaller cosine than this is grazing: lifted at the
#: read depth instead.
_MIN_RAY_COSINE = 0.15
_NAN3 = (math.nan, math.nan, math.nan)
_NAN4 = (math.nan, math.nan, math.nan, math.nan)


@dataclass(frozen=True)
class Grasp:
    """A parallel-jaw grasp for one pick. 2D fields always; 3D fields (camera optical frame,
    metres) NaN without depth, intrinsics or valid depth near the pick."""

    pick: GraspPoint
    u: float              # grasp centre, pixel coordinates (pick.u, pick.v's units)
    v: float
    angle: float          # closing direction in the image: radians from +u towards +v,
    #                       in (-pi/2, pi/2]
    width_px: float       # opening: the region's extent along the closing direction
    elongation: float     # the region's principal-axis ratio (>= 1; 1 = round)
    score: float          # the heatmap's value at the pick
    position: tuple[float, float, float] = _NAN3
    approach: tuple[float, float, float] = _NAN3   # frame z, unit
    closing: tuple[float, float, float] = _NAN3    # frame x, unit
    quaternion: tuple[float, float, float, float] = _NAN4  # (x, y, z, w) of the frame
    width: float = math.nan  # metres, margin included, at most the gripper's opening

    @property
    def has_3d(self) -> bool:
        return math.isfinite(self.width)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) grasp frame: columns x = closing, y = z x x, z = approach."""
        return frame_rotation(np.array(self.approach), np.array(self.closing))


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
    moments = cv2.moments(np.asarray(region, dtype=np.uint8), binaryImage=True)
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
    height, width = heat.shape
    work = np.array(heat, dtype=np.float32)
    reach = max(0, math.ceil(min_separation_px) - 1)
    dy, dx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
    disc = dx * dx + dy * dy < max(min_separation_px, 1.0) ** 2  # the pick itself at least
    picks: list[GraspPoint] = []
    while len(picks) < k:
        index = int(np.argmax(work))
        v, u = divmod(index, width)
        if work[v, u] == -np.inf:
            break
        row, col, _ = geo.pixel_to_patch(u, v)
        picks.append(GraspPoint(float(heat[v, u]), float(scores[row, col]), int(row),
                                int(col), u, v))
        v0, v1 = max(0, v - reach), min(height, v + reach + 1)
        u0, u1 = max(0, u - reach), min(width, u + reach + 1)
        window = work[v0:v1, u0:u1]
        window[disc[v0 - v + reach:v1 - v + reach, u0 - u + reach:u1 - u + reach]] = -np.inf
    return picks


def propose(heat: np.ndarray, picks: list[GraspPoint], geo: FrameGeometry,
            depth_m: np.ndarray | None = None, intrinsics: Intrinsics | None = None, *,
            gripper_max_width: float = GRIPPER_MAX_WIDTH, margin: float = WIDTH_MARGIN,
            window_cells: float = WINDOW_CELLS) -> list[Grasp]:
    """One grasp per pick (see the module text). ``depth_m`` (H, W) metres along the optical
    axis, NaN or <= 0 where there is none; 3D fields stay NaN without it, without
    ``intrinsics``, when its size differs from the heatmap's, or with no valid depth near a
    pick."""
    if heat.shape != (geo.height, geo.width):
        raise ValueError(f"heatmap is {heat.shape}, frame is {(geo.height, geo.width)}")
    if gripper_max_width <= 0:
        raise ValueError(f"gripper_max_width must be positive, got {gripper_max_width:g}")
    use_depth = (depth_m is not None and intrinsics is not None
                 and depth_m.shape[:2] == heat.shape)
    half = max(2, round(window_cells * geo.cell_size))
    out = []
    for pick in picks:
        grasp = _grasp_2d(heat, pick, half)
        if use_depth:
            grasp = _lift(grasp, depth_m, intrinsics, geo.cell_size, gripper_max_width,
                          margin)
        out.append(grasp)
    return out


def _window(shape: tuple[int, ...], u: int, v: int, half: int) -> tuple[slice, slice]:
    """The rows and columns of the square of half-side ``half`` around (u, v), in frame."""
    return (slice(max(0, v - half), min(shape[0], v + half + 1)),
            slice(max(0, u - half), min(shape[1], u + half + 1)))


def _grasp_2d(heat: np.ndarray, pick: GraspPoint, half: int) -> Grasp:
    rows, cols = _window(heat.shape, pick.u, pick.v, half)
    crop = heat[rows, cols]
    pu, pv = pick.u - cols.start, pick.v - rows.start
    peak = float(heat[pick.v, pick.u])
    floor = float(crop.min())
    above = (crop >= floor + REGION_LEVEL * (peak - floor)).astype(np.uint8)
    _, labels = cv2.connectedComponents(above, connectivity=8)
    region = labels == labels[pv, pu]
    shape = region_shape(region)
    angle = shape.minor_angle
    cos, sin = math.cos(angle), math.sin(angle)
    ys, xs = np.nonzero(region)
    xs, ys = xs - pu, ys - pv
    across = xs * cos + ys * sin
    on_line = np.abs(ys * cos - xs * sin) <= 0.75   # the pixels of the line through the pick
    low, high = float(across[on_line].min()), float(across[on_line].max())
    middle = (low + high) / 2
    return Grasp(pick, pick.u + middle * cos, pick.v + middle * sin, angle,
                 high - low + 1.0, shape.elongation, pick.score)


def _lift(grasp: Grasp, depth_m: np.ndarray, intrinsics: Intrinsics, cell: float,
          gripper_max_width: float, margin: float) -> Grasp:
    """``grasp`` with its 3D fields, or unchanged where no valid depth is near it."""
    height, width = depth_m.shape[:2]
    cu = min(max(round(grasp.u), 0), width - 1)
    cv = min(max(round(grasp.v), 0), height - 1)
    z0 = _surface_depth(depth_m[_window(depth_m.shape, cu, cv, max(2, round(cell / 4)))])
    if z0 is None:
        z0 = _surface_depth(depth_m[_window(depth_m.shape, cu, cv, max(3, round(cell)))])
    if z0 is None:
        return grasp
    ray = np.array([(grasp.u - intrinsics.cx) / intrinsics.fx,
                    (grasp.v - intrinsics.cy) / intrinsics.fy, 1.0])
    position = ray * z0
    normal = _surface_normal(depth_m, intrinsics, cu, cv, max(3, round(cell / 2)), z0, ray)
    approach = -normal
    direction = np.array([math.cos(grasp.angle), math.sin(grasp.angle)])
    half_px = max(grasp.width_px, 1.0) / 2
    ends = [_on_plane(grasp.u + s * half_px * direction[0], grasp.v + s * half_px * direction[1],
                      intrinsics, position, normal, z0) for s in (-1.0, 1.0)]
    span = ends[1] - ends[0]
    rotation = frame_rotation(approach, span)
    width_m = min(abs(float(span @ rotation[:, 0])) + margin, gripper_max_width)
    return Grasp(grasp.pick, grasp.u, grasp.v, grasp.angle, grasp.width_px, grasp.elongation,
                 grasp.score, _tuple(position), _tuple(rotation[:, 2]),
                 _tuple(rotation[:, 0]), rotation_to_quaternion(rotation), width_m)


def _surface_depth(window: np.ndarray) -> float | None:
    """Median of the valid depths of ``window`` near its front (within DEPTH_BAND of the
    nearest quarter), or None when none is valid."""
    z = window[np.isfinite(window) & (window > 0)]
    if not z.size:
        return None
    front = float(np.percentile(z, 25))
    return float(np.median(z[z <= front + DEPTH_BAND]))


def _surface_normal(depth_m: np.ndarray, intrinsics: Intrinsics, u: int, v: int, half: int,
                    z0: float, ray: np.ndarray) -> np.ndarray:
    """Unit normal, facing the camera, of a plane fitted to the points of the window around
    (u, v) within DEPTH_BAND of ``z0``; facing straight back along the ray when they are too
    few or on one line."""
    rows, cols = _window(depth_m.shape, u, v, half)
    z = depth_m[rows, cols].astype(np.float64)
    ok = np.isfinite(z) & (z > 0) & (np.abs(z - z0) <= DEPTH_BAND)
    back = -ray / np.linalg.norm(ray)
    if int(ok.sum()) < _MIN_PLANE_POINTS:
        return back
    vv, uu = np.nonzero(ok)
    zs = z[ok]
    points = np.stack([(uu + cols.start - intrinsics.cx) * zs / intrinsics.fx,
                       (vv + rows.start - intrinsics.cy) * zs / intrinsics.fy, zs], axis=1)
    centred = points - points.mean(axis=0)
    values, vectors = np.linalg.eigh(centred.T @ centred)
    if values[1] <= 1e-6 * max(values[2], 1e-300):  # all on one line: no plane
        return back
    normal = vectors[:, 0]
    return -normal if normal @ ray > 0 else normal


def _on_plane(u: float, v: float, intrinsics: Intrinsics, origin: np.ndarray,
              normal: np.ndarray, z0: float) -> np.ndarray:
    """Where the ray of pixel (u, v) meets the plane through ``origin`` with ``normal``; at
    depth ``z0`` where it meets the plane at a grazing angle."""
    ray = np.array([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy,
                    1.0])
    facing = float(normal @ ray)
    if abs(facing) < _MIN_RAY_COSINE * float(np.linalg.norm(ray)):
        return ray * z0
    return ray * (float(normal @ origin) / facing)


def frame_rotation(approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
    """The right-handed grasp frame as a rotation matrix: z = ``approach`` (normalised), x =
    ``closing`` made perpendicular to it (any perpendicular when it is parallel), y = z x x."""
    z = np.asarray(approach, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.asarray(closing, dtype=np.float64)
    x = x - (x @ z) * z
    norm = float(np.linalg.norm(x))
    if norm < 1e-9:
        helper = np.eye(3)[int(np.argmin(np.abs(z)))]
        x = np.cross(helper, z)
        norm = float(np.linalg.norm(x))
    x = x / norm
    return np.column_stack([x, np.cross(z, x), z])


def rotation_to_quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method: the
    largest of w, x, y, z is found first, so no branch divides by a small number)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 1e-300))
        q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 1e-300))
        q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 1e-300))
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
    quat = np.array(q)
    quat /= np.linalg.norm(quat)
    if quat[3] < 0:
        quat = -quat
    return _tuple(quat)


def _tuple(values: np.ndarray) -> tuple:
    return tuple(float(x) for x in values)
