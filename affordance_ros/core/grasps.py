"""Parallel-jaw grasp proposals for the pixel picks of a full-resolution heatmap.

Numpy and OpenCV only (core: no rclpy, no torch). One grasp per pick:

- 2D, always: the high-score region around the pick (pixels of the window around it at or
  above half way from the window's lowest score to the pick's, connected to the pick) gives
  the closing direction, across the region (its minor axis: fingers close across a handle),
  the opening width in pixels (the region's extent along that direction through the pick)
  and the grasp centre (the middle of that extent). With depth, only the surface the pick
  lies on counts: the region keeps the pixels reached from the pick without a depth jump
  (a score that spills from a handle onto the table behind it no longer turns the fingers
  along the handle), grown from the front-most surface pixel next to a pick on an edge or
  a hole, and the extent ends where the depth along the closing line jumps (half way
  through the holes an edge leaves). Where the frame has a support plane (:mod:`.support`) and the
  pick stands above it, only what stands above it counts, and the extent is the part's,
  not the score's (the fingers must clear all of it): a handle lying on a table meets it
  without a depth jump on its near side;
- 3D, with depth and intrinsics: the position is a robust depth read at the centre (median
  of the valid depths of a small window that lie near its front, so holes give no NaN and a
  window over an edge does not read the background), the surface normal a plane fitted to
  the points around it on that surface, the width the region's extent across it in metres
  plus a margin, clipped to the gripper's maximum opening. The approach and closing axis
  follow the support plane, the frame's dominant plane (RANSAC on a sparse grid of its
  depths, once per frame: the table or a bin's floor), and the part's direction (the line
  between its surface points either side of the centre along the region's major axis): an
  upright part (within 20 degrees of the plane's normal: a bottle's neck) from the side,
  horizontally along the ray into it, at the surface point; a sloping one (a mug handle's
  side) from above at right angles to it, at the surface point; anything else straight
  down the plane's normal, the origin at the top of the part between the fingers (where
  fingers coming from above meet it); the fingers close horizontally across the part.
  Without a support plane: the approach is the inward surface normal
  (away from the camera), the closing axis the 2D direction lifted onto the plane
  perpendicular to it, the origin the surface point.

Grasp frame (camera optical frame, metres): z = approach, x = closing direction (finger
motion), y = z x x, origin where the approach meets the part's surface at the grasp centre
(see above); right-handed, unit quaternion (x, y, z, w) with w >= 0. This is
Contact-GraspNet's rotation (approach z, baseline x); GraspNet-1Billion's API orders the
same axes as x = approach, y = closing.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import FrameGeometry, Intrinsics
from .picks import GraspPoint
from .region import region_shape
from .rotation import (
    Vec3,
    add,
    cross,
    dot,
    frame_rotation,
    frame_rows,
    pixel_ray,
    rows_to_quaternion,
    scaled,
    sub,
    unit,
)
from .support import (
    MIN_RAY_COSINE,
    SUPPORT_BAND,
    SupportPlane,
    camera_xy,
    depth_plane,
    support_plane,
)

#: Half-side of the square window around a pick whose region is measured, in patch cells.
WINDOW_CELLS = 1.5
#: The region holds the window's pixels scoring at least this far from its lowest score to
#: the pick's (0.5: the half-maximum contour).
REGION_LEVEL = 0.5
#: Depths (m) within this of the window's front count as the surface at the pick.
DEPTH_BAND = 0.015
#: Pixels across the window that the region's shape is measured on (the window's every
#: n-th pixel, n as large as keeps at least this many).
_SHAPE_SIDE = 40
#: Likewise for the plane fit's window: its every n-th pixel, n as large as keeps this many
#: across.
_PLANE_SIDE = 12
#: Fewest surface points a plane is fitted to; with fewer the normal faces the camera.
_MIN_PLANE_POINTS = 6
#: A part whose direction is closer to the support's normal than this cosine (20 degrees)
#: stands upright: grasped from the side.
_UPRIGHT_COSINE = math.cos(math.radians(20))
#: A part sloping less than this sine (20 degrees) is grasped straight down the support's
#: normal; a steeper one from above at right angles to it, where its region is at least
#: this elongated (a rounder one gives no trustworthy direction: straight down then).
_LYING_SINE = math.sin(math.radians(20))
_MIN_SLOPE_ELONGATION = 1.5
#: From above, the fingers straddle the points within this distance (m) of the grasp centre
#: along the part (about a pad's half width); points within ``support.SUPPORT_BAND`` of the
#: support are the support, not the part; the part's top is the mean of the points within
#: _TOP_BAND (m) of its highest. Pixels across the window they are read from, at most.
_STRIP = 0.01
_TOP_BAND = 0.003
_TOP_SIDE = 16
#: A pick on an edge or a hole grows its surface from the front-most surface pixel within
#: this many of the region's samples of it.
_SEED_REACH = 2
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
    #: the check against the depth (core/collision.py): "free", "collides" or "unknown"
    #: ("" without 3D fields), the free grasp's clearance (m; 0 colliding, NaN unknown or
    #: without 3D) and how far beyond the origin its fingertips reach (m)
    collision: str = ""
    clearance: float = math.nan
    depth: float = math.nan

    @property
    def has_3d(self) -> bool:
        return math.isfinite(self.width)

    @property
    def collision_free(self) -> bool:
        """A 3D grasp the check found free of the observed surface: what ``~/grasps``
        publishes."""
        return self.collision == "free"

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) grasp frame: columns x = closing, y = z x x, z = approach (NaN without
        3D)."""
        if not self.has_3d:
            return np.full((3, 3), np.nan)
        return frame_rotation(self.approach, self.closing)

    def to_dict(self) -> dict[str, object]:
        """Plain fields for JSON: the 2D ones, and the 3D ones (metres, camera optical
        frame) when the grasp has them."""
        out: dict[str, object] = {"u": self.u, "v": self.v, "angle": self.angle,
                                  "width_px": self.width_px, "elongation": self.elongation,
                                  "score": self.score}
        if self.has_3d:
            out.update(position=list(self.position), approach=list(self.approach),
                       closing=list(self.closing), quaternion=list(self.quaternion),
                       width=self.width, collision=self.collision, clearance=self.clearance,
                       depth=self.depth)
        return out


def propose(heat: np.ndarray, picks: list[GraspPoint], geo: FrameGeometry,
            depth_m: np.ndarray | None = None, intrinsics: Intrinsics | None = None, *,
            gripper_max_width: float, margin: float,
            window_cells: float = WINDOW_CELLS,
            support: SupportPlane | bool | None = True) -> list[Grasp]:
    """One grasp per pick (see the module text). ``depth_m`` (H, W) metres along the optical
    axis, NaN or <= 0 where there is none; 3D fields stay NaN without it, without
    ``intrinsics``, when its size differs from the heatmap's, or with no valid depth near a
    pick. ``gripper_max_width`` and ``margin`` (m): the node parameters
    ``gripper_max_width`` and ``grasp_margin``. ``support``: the frame's
    :func:`support_plane` where the caller has it already (True: found here)."""
    if heat.shape != (geo.height, geo.width):
        raise ValueError(f"heatmap is {heat.shape}, frame is {(geo.height, geo.width)}")
    if gripper_max_width <= 0:
        raise ValueError(f"gripper_max_width must be positive, got {gripper_max_width:g}")
    if margin < 0:
        raise ValueError(f"grasp margin must be >= 0, got {margin:g}")
    use_depth = (depth_m is not None and intrinsics is not None
                 and depth_m.shape[:2] == heat.shape)
    half = max(2, round(window_cells * geo.cell_size))
    if support is True:
        support = support_plane(depth_m, intrinsics) if use_depth and picks else None
    ground = None if support is None else (intrinsics, support)
    out = []
    for pick in picks:
        if use_depth:
            flat = _grasp_2d(heat, pick, half, depth_m, ground)
            try:
                grasp = _lift(flat, depth_m, intrinsics, geo.cell_size, gripper_max_width,
                              margin, support)
            except ValueError:   # no frame can be built: the pick keeps its 2D fields
                grasp = flat
        else:
            grasp = _grasp_2d(heat, pick, half)
        out.append(grasp)
    return out


#: The support plane and the intrinsics that place pixels above it.
Ground = tuple[Intrinsics, "SupportPlane"]


def _standing(z: np.ndarray, us: np.ndarray, vs: np.ndarray, ground: Ground) -> np.ndarray:
    """Where the depths ``z`` at pixel coordinates ``us``, ``vs`` (broadcast) stand more than
    SUPPORT_BAND above the support plane (NaN: not)."""
    intrinsics, support = ground
    up = support.up
    facing = (up[0] * (us - intrinsics.cx) / intrinsics.fx
              + up[1] * (vs - intrinsics.cy) / intrinsics.fy + up[2])
    return z * facing - support.offset > SUPPORT_BAND


def _smooth(depth_m: np.ndarray, rows: slice, cols: slice, stride: int, u: int, v: int,
            ground: Ground | None = None) -> tuple[np.ndarray, tuple[int, int], bool] | None:
    """Of the window's every ``stride``-th pixel (as the region's shape takes them, the
    pick's among them), those with valid depth and no jump of more than DEPTH_BAND to a
    neighbour: surfaces, two pixels apart where they meet, so no 8-connected path runs from
    one to another; with them, the (row, col) among them of the pixel the pick's surface
    grows from: (u, v)'s own, or where (u, v) lies on an edge or a hole, the front-most
    (least depth) within _SEED_REACH samples of it (a score peak on an edge belongs to the
    surface in front); None where there is none. With ``ground``, where that pixel stands
    above the support, only the pixels that stand above it too (a handle lying on a table
    meets it without a depth jump on its near side); the flag says whether it does."""
    first_row = rows.start + (v - rows.start) % stride
    first_col = cols.start + (u - cols.start) % stride
    z = depth_m[first_row:rows.stop:stride, first_col:cols.stop:stride]
    smooth = (z > 0) & (z < np.inf)   # NaN compares false
    flat_u = np.abs(z[:, 1:] - z[:, :-1]) <= DEPTH_BAND   # false at a hole: a jump too
    flat_v = np.abs(z[1:] - z[:-1]) <= DEPTH_BAND
    smooth[:, 1:] &= flat_u
    smooth[:, :-1] &= flat_u
    smooth[1:] &= flat_v
    smooth[:-1] &= flat_v
    at = (v - rows.start) // stride, (u - cols.start) // stride
    if not smooth[at]:
        r0, c0 = max(0, at[0] - _SEED_REACH), max(0, at[1] - _SEED_REACH)
        near = np.where(smooth[r0:at[0] + _SEED_REACH + 1, c0:at[1] + _SEED_REACH + 1],
                        z[r0:at[0] + _SEED_REACH + 1, c0:at[1] + _SEED_REACH + 1], np.inf)
        front = np.unravel_index(int(np.argmin(near)), near.shape)
        if not near[front] < np.inf:
            return None
        at = r0 + int(front[0]), c0 + int(front[1])
    # the seed's own test first, and the window's only where it stands (plain floats: the
    # same float64 arithmetic as the window's, whose pixel coordinates are integers)
    standing = ground is not None and bool(_standing(
        float(z[at]), first_col + at[1] * stride, first_row + at[0] * stride, ground))
    if standing:
        smooth &= _standing(z, np.arange(first_col, cols.stop, stride)[None, :],
                            np.arange(first_row, rows.stop, stride)[:, None], ground)
    return smooth, at, standing


def _surface_run(depth_m: np.ndarray, u: int, v: int, cos: float, sin: float, low: float,
                 high: float, half: int, ground: Ground | None = None) -> tuple[float, float]:
    """``low`` .. ``high`` (pixels from (u, v) along (cos, sin), within ``half``) cut to the
    surface (u, v) lies on: where the depth along the line jumps by more than DEPTH_BAND
    between neighbouring valid samples (holes skipped), and with ``ground``, where (u, v)
    stands above the support, where the line comes down onto it."""
    steps = _steps(half)
    us, vs = u + steps * cos, v + steps * sin
    z = cv2.remap(depth_m, us, vs, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=0.0).ravel()
    # (u, v)'s own test first, and the line's only where it stands (numpy float32 scalars:
    # the same float32 arithmetic as the line's under NumPy 2's promotion rules, NEP 50)
    standing = None
    if ground is not None and _standing(z[half], us[0, half], vs[0, half], ground):
        standing = _standing(z, us.ravel(), vs.ravel(), ground)
    # the valid samples and the jumps between neighbouring ones once for the whole line,
    # then each side's from (u, v) outwards as slices of them
    present = np.flatnonzero((z > 0) & (z < np.inf))   # ascending; NaN compares false
    on = z[present]
    jump = np.abs(on[1:] - on[:-1]) > DEPTH_BAND   # between present[k] and present[k + 1]
    before = int(np.searchsorted(present, half, side="right"))   # present[:before] <= half
    after = int(np.searchsorted(present, half))                  # present[after:] >= half
    sides = ((present[:before][::-1], jump[:max(before - 1, 0)][::-1]),
             (present[after:], jump[after:]))
    ends = [low, high]
    for side, (valid, jumped) in enumerate(sides):   # valid: the side's samples outwards
        cuts = []   # the last sample on the surface and the first off it
        if (jumps := np.flatnonzero(jumped)).size:   # jumped[j]: from valid[j] to valid[j + 1]
            cuts.append((int(valid[jumps[0]]), int(valid[jumps[0] + 1])))
        if standing is not None and (down := np.flatnonzero(~standing[valid])).size:
            cuts.append((int(valid[down[0] - 1]) if down[0] else half, int(valid[down[0]])))
        if cuts:   # the edge half way between them (through the holes an edge leaves)
            edge = sum(min(cuts, key=lambda cut: abs(cut[0] - half))) / 2 - half
            ends[side] = max(edge, low) if side == 0 else min(edge, high)
    return min(ends[0], 0.0), max(ends[1], 0.0)


def _window(shape: tuple[int, ...], u: int, v: int, half: int) -> tuple[slice, slice]:
    """The rows and columns of the square of half-side ``half`` around (u, v), in frame;
    empty where the square lies wholly outside (a stop below 0 would count from the end)."""
    return (slice(max(0, v - half), max(0, min(shape[0], v + half + 1))),
            slice(max(0, u - half), max(0, min(shape[1], u + half + 1))))


def _grasp_2d(heat: np.ndarray, pick: GraspPoint, half: int,
              depth_m: np.ndarray | None = None, ground: Ground | None = None) -> Grasp:
    """The 2D grasp of the module text; with ``depth_m``, within the surface the pick lies
    on (and with ``ground``, above the support where the pick stands above it)."""
    rows, cols = _window(heat.shape, pick.u, pick.v, half)
    crop = heat[rows, cols]
    pu, pv = pick.u - cols.start, pick.v - rows.start
    # the region's shape from every stride-th pixel (the pick's among them): a patch-sized
    # region keeps its shape at SHAPE_SIDE pixels across the window, at a fraction of the cost
    stride = max(1, (2 * half + 1) // _SHAPE_SIDE)
    coarse = crop[pv % stride::stride, pu % stride::stride]
    peak = float(heat[pick.v, pick.u])
    floor = float(coarse.min())
    level = floor + REGION_LEVEL * (peak - floor)
    high_score = coarse >= level
    seed, standing = (pv // stride, pu // stride), False
    surface = None if depth_m is None else _smooth(depth_m, rows, cols, stride, pick.u,
                                                   pick.v, ground)
    if surface is not None:   # only the surface the pick lies on, where it has depth
        smooth, seed, standing = surface
        high_score &= smooth
        high_score[seed] = True
    # (16-bit labels are enough: the samples are at most about 2 _SHAPE_SIDE across)
    _, labels = cv2.connectedComponents(high_score.view(np.uint8), connectivity=8,
                                        ltype=cv2.CV_16U)
    shape = region_shape(labels == labels[seed])
    angle = shape.minor_angle
    cos, sin = math.cos(angle), math.sin(angle)
    su, sv = pu % stride + seed[1] * stride, pv % stride + seed[0] * stride
    # on a part standing above the support the fingers must clear all of it: the extent is
    # the part's, not the score's
    low, high = (-half, half) if standing else _extent(crop, su, sv, cos, sin, level, half)
    if depth_m is not None:
        low, high = _surface_run(depth_m, cols.start + su, rows.start + sv, cos, sin, low,
                                 high, half, ground)
    middle = (low + high) / 2
    return Grasp(pick, cols.start + su + middle * cos, rows.start + sv + middle * sin, angle,
                 high - low, shape.elongation, pick.score)


def _extent(crop: np.ndarray, u: int, v: int, cos: float, sin: float, level: float,
            half: int) -> tuple[float, float]:
    """Where the line through (u, v) along (cos, sin) leaves the region at or above
    ``level`` on either side: its crossings of ``level`` in pixels from (u, v), read from
    the bilinear profile a pixel a step and interpolated between steps (outside ``crop``
    counts as below)."""
    steps = _steps(half)
    profile = cv2.remap(crop, u + steps * cos, v + steps * sin, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=level - 1.0).ravel()
    below = profile < level    # the pick itself (step 0) is not
    ends = []
    for side, run in ((-1, below[half - 1::-1]), (1, below[half + 1:])):
        first = int(run.argmax())
        if not run[first]:     # at or above the level to the window's edge
            ends.append(float(side * half))
            continue
        out = side * (first + 1)
        a, b = float(profile[out + half]), float(profile[out - side + half])
        ends.append(out - side * (level - a) / (b - a))   # a < level <= b
    return ends[0], ends[1]


@functools.lru_cache(maxsize=8)
def _steps(half: int) -> np.ndarray:
    """(1, 2 half + 1) steps -half .. half along a line, for cv2.remap."""
    steps = np.arange(-half, half + 1, dtype=np.float32).reshape(1, -1)
    steps.flags.writeable = False
    return steps


def _lift(grasp: Grasp, depth_m: np.ndarray, intrinsics: Intrinsics, cell: float,
          gripper_max_width: float, margin: float, support: SupportPlane | None) -> Grasp:
    """``grasp`` with its 3D fields, or unchanged where no valid depth is near it (3-vectors
    as plain floats: a few numpy calls per pick cost more than the arithmetic)."""
    height, width = depth_m.shape[:2]
    cu = min(max(round(grasp.u), 0), width - 1)
    cv = min(max(round(grasp.v), 0), height - 1)
    z0 = _surface_depth(depth_m[_window(depth_m.shape, cu, cv, max(2, round(cell / 4)))])
    if z0 is None:
        z0 = _surface_depth(depth_m[_window(depth_m.shape, cu, cv, max(3, round(cell)))])
    if z0 is None:
        return grasp
    ray = pixel_ray(grasp.u, grasp.v, intrinsics)
    position = (ray[0] * z0, ray[1] * z0, z0)
    normal = _surface_normal(depth_m, intrinsics, cu, cv, max(3, round(cell / 2)), z0, ray)
    offset = dot(normal, position)
    cos, sin = math.cos(grasp.angle), math.sin(grasp.angle)
    half_px = max(grasp.width_px, 1.0) / 2
    ends = []
    for side in (-1.0, 1.0):   # the extent's ends, where their rays meet the fitted plane
        end = pixel_ray(grasp.u + side * half_px * cos, grasp.v + side * half_px * sin, intrinsics)
        facing = dot(normal, end)
        grazing = abs(facing) < MIN_RAY_COSINE * math.sqrt(dot(end, end))
        scale = z0 if grazing else offset / facing
        ends.append((end[0] * scale, end[1] * scale, end[2] * scale))
    span = sub(ends[1], ends[0])
    across = sub(span, scaled(normal, dot(span, normal)))   # on the surface, across it
    width_m = min(math.sqrt(dot(across, across)) + margin, gripper_max_width)
    approach, closing = scaled(normal, -1.0), span
    if support is not None:
        approach, closing, position = _support_frame(
            depth_m, intrinsics, grasp, (cu, cv, max(3, round(cell / 2), math.ceil(half_px))),
            position, span, (width_m - margin) / 2, support)
    rows = frame_rows(approach, closing)
    return Grasp(grasp.pick, grasp.u, grasp.v, grasp.angle, grasp.width_px, grasp.elongation,
                 grasp.score, position, (rows[0][2], rows[1][2], rows[2][2]),
                 (rows[0][0], rows[1][0], rows[2][0]), rows_to_quaternion(rows), width_m)


def _support_frame(depth_m: np.ndarray, intrinsics: Intrinsics, grasp: Grasp,
                   window: tuple[int, int, int], position: Vec3, span: Vec3,
                   reach: float, support: SupportPlane) -> tuple[Vec3, Vec3, Vec3]:
    """Approach, closing direction and origin of a grasp of a part on ``support``. The
    part's direction is the line between its surface points on the region's major axis
    either side of the grasp centre (:func:`_part_direction`). An upright part (that line
    within 20 degrees of the support's normal) is grasped from the side, horizontally along
    the ray into it, closing horizontally, at the surface point. A sloping one (more than 20 degrees
    from flat, its region elongated enough to trust the line: a mug handle's side) from
    above at right angles to it, at the surface point (a search for its top along a tilted
    approach strays onto a curved handle's next segment). Anything else straight down the
    support's normal (so is a part whose line the depth does not give), at the top of the
    part between the fingers (:func:`_top`). The fingers close horizontally across the line
    (without it, across the major axis lifted onto the support)."""
    up = support.up
    line = _part_direction(depth_m, intrinsics, grasp, window[2], support)
    length = 0.0 if line is None else math.sqrt(dot(line, line))
    rise = dot(line, up) / length if length > 0 else None
    if rise is not None and abs(rise) > _UPRIGHT_COSINE:
        ray = pixel_ray(grasp.u, grasp.v, intrinsics)
        inward = sub(ray, scaled(up, dot(ray, up)))   # the ray, made horizontal
        flat = math.sqrt(dot(inward, inward))
        if flat > MIN_RAY_COSINE * math.sqrt(dot(ray, ray)):   # not looking straight down
            inward = scaled(inward, 1.0 / flat)
            return inward, cross(up, inward), position
    closing = None
    if rise is not None:
        along = scaled(line, 1.0 / length)
        closing = unit(cross(along, up))   # horizontal, across the part; None if upright
    if closing is None and (axis := _lifted_direction(
            grasp.u, grasp.v, grasp.angle + math.pi / 2, intrinsics, up)) is not None:
        closing = unit(cross(up, axis))
    if closing is None:   # the major axis' ray plane is the support's: across the extent,
        # else (no extent either) the camera's x axis laid on the support
        closing = (unit(sub(span, scaled(up, dot(span, up))))
                   or unit(sub((1.0, 0.0, 0.0), scaled(up, up[0])))
                   or cross(up, (0.0, 1.0, 0.0)))   # up is the x axis: unit already
    if dot(closing, span) < 0:
        closing = scaled(closing, -1.0)
    if (rise is not None and _LYING_SINE <= abs(rise) <= _UPRIGHT_COSINE
            and grasp.elongation >= _MIN_SLOPE_ELONGATION):
        toward = cross(closing, along)   # at right angles to the part and the fingers
        toward = scaled(toward, (1.0 if dot(toward, up) > 0 else -1.0)
                        / math.sqrt(dot(toward, toward)))
        return scaled(toward, -1.0), closing, position
    return (scaled(up, -1.0), closing,
            _top(depth_m, intrinsics, window, position, (closing, cross(up, closing), up),
                 reach, support))


def _part_direction(depth_m: np.ndarray, intrinsics: Intrinsics, grasp: Grasp, reach: int,
                    support: SupportPlane) -> Vec3 | None:
    """The line (not unit) between the part's surface points along the region's major axis
    either side of the grasp centre: where that axis, followed at most ``reach`` pixels,
    leaves the surface (:func:`_surface_run`), a quarter of the way back in, each a robust
    depth read (as the position's); None where the surface ends within a pixel or two of
    the centre or an end has no depth."""
    height, width = depth_m.shape[:2]
    cu = min(max(round(grasp.u), 0), width - 1)
    cv = min(max(round(grasp.v), 0), height - 1)
    major = grasp.angle + math.pi / 2
    cos, sin = math.cos(major), math.sin(major)
    ends = []
    for t in _surface_run(depth_m, cu, cv, cos, sin, -reach, reach, reach,
                          (intrinsics, support)):
        if abs(t) < 2.0:
            return None
        u, v = cu + 0.75 * t * cos, cv + 0.75 * t * sin
        z = _surface_depth(depth_m[_window(depth_m.shape, round(u), round(v), 1)])
        if z is None:
            return None
        ends.append(scaled(pixel_ray(u, v, intrinsics), z))
    return sub(ends[1], ends[0])


def _lifted_direction(u: float, v: float, angle: float, intrinsics: Intrinsics,
                      up: Vec3) -> Vec3 | None:
    """The direction on planes of normal ``up`` that the image shows at (u, v) along
    ``angle``: where the plane of rays through that image line meets them (the same at any
    height), unit; None when the two planes are parallel."""
    ray = pixel_ray(u, v, intrinsics)
    image = (math.cos(angle) / intrinsics.fx, math.sin(angle) / intrinsics.fy, 0.0)
    direction = cross(cross(ray, image), up)
    length = math.sqrt(dot(direction, direction))
    if not length > 1e-9 * math.sqrt(dot(ray, ray) * dot(image, image)):
        return None
    return scaled(direction, 1.0 / length)


def _top(depth_m: np.ndarray, intrinsics: Intrinsics, window: tuple[int, int, int],
         position: Vec3, frame: tuple[Vec3, Vec3, Vec3], reach: float, support: SupportPlane
         ) -> Vec3:
    """Where a grasp from above meets the part (``frame``: closing, the part's axis and the
    opposite of the approach, unit): of the window's points between the fingers (within
    ``reach`` of ``position`` along the closing direction, _STRIP along the axis) that stand
    above the support, the one furthest against the approach (within _TOP_BAND), centred
    across the part (their mean along the closing direction); ``position`` when there are
    none."""
    closing, axis, toward = frame
    u, v, half = window
    rows, cols = _window(depth_m.shape, u, v, half)
    stride = max(1, (2 * half + 1) // _TOP_SIDE)
    z = depth_m[rows, cols][::stride, ::stride]
    vv, uu = np.nonzero((z > 0) & (z < np.inf))   # NaN compares false
    if not vv.size:
        return position
    zs = z[vv, uu].astype(np.float64)
    # from the origin, elementwise (a tiny matrix product may start BLAS threads)
    dz = zs - position[2]
    xs, ys = camera_xy(uu, vv, zs, rows.start, cols.start, stride, intrinsics)
    dx, dy = xs - position[0], ys - position[1]
    across = dx * closing[0] + dy * closing[1] + dz * closing[2]
    rise = dx * toward[0] + dy * toward[1] + dz * toward[2]
    up = support.up
    keep = ((np.abs(across) <= max(reach, _STRIP))
            & (np.abs(dx * axis[0] + dy * axis[1] + dz * axis[2]) <= _STRIP)
            & (dx * up[0] + dy * up[1] + dz * up[2]
               > SUPPORT_BAND - support.height(position)))
    if not keep.any():
        return position
    top = float(rise[keep].max())
    between = across[keep & (rise >= top - _TOP_BAND)]
    centre = float(between.sum()) / between.size   # their mean, as in depth_plane
    return add(position, add(scaled(closing, centre), scaled(toward, top)))


def _surface_depth(window: np.ndarray) -> float | None:
    """Median of the valid depths of ``window`` near its front (within DEPTH_BAND of the
    nearest quarter), or None when none is valid."""
    z = np.sort(window[(window > 0) & (window < np.inf)], axis=None)  # NaN compares false
    if not z.size:
        return None
    front = z[(z.size - 1) // 4]
    kept = int(np.searchsorted(z, front + DEPTH_BAND, side="right"))
    return float(z[(kept - 1) // 2] + z[kept // 2]) / 2


def _surface_normal(depth_m: np.ndarray, intrinsics: Intrinsics, u: int, v: int, half: int,
                    z0: float, ray: Vec3) -> Vec3:
    """Unit normal, facing the camera, of the plane z = a x + b y + c fitted by least
    squares in depth (the sensor's noise is along z) to the points of the window around
    (u, v) within DEPTH_BAND of ``z0``; facing straight back along the ray when they are too
    few, on one line, or give a plane the ray meets edge-on or from behind (the approach
    must point away from the camera). A surface the camera sees is a function of x, y."""
    rows, cols = _window(depth_m.shape, u, v, half)
    stride = max(1, (2 * half + 1) // _PLANE_SIDE)
    first_row = rows.start + (v - rows.start) % stride
    first_col = cols.start + (u - cols.start) % stride
    z = depth_m[first_row:rows.stop:stride, first_col:cols.stop:stride]
    ok = (z > 0) & (np.abs(z - z0) <= DEPTH_BAND)   # NaN compares false
    vv, uu = np.nonzero(ok)
    length = math.sqrt(dot(ray, ray))
    back = (-ray[0] / length, -ray[1] / length, -ray[2] / length)
    if uu.size < _MIN_PLANE_POINTS:
        return back
    zs = z[vv, uu].astype(np.float64)
    fit = depth_plane(*camera_xy(uu, vv, zs, first_row, first_col, stride, intrinsics), zs)
    if fit is None or -dot(fit[0], ray) < MIN_RAY_COSINE * length:  # edge-on or from
        return back                                    # behind: noise, not a surface to approach
    return fit[0]


