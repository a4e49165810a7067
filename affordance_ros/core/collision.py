"""The gripper model, and each 3D grasp checked against the observed depth (issue #25).

:mod:`.grasps` proposes one grasp per pick; this module keeps a planner from being handed
one that the hand cannot reach. Numpy only (core: no rclpy, no torch), vectorised over the
points of a window and the candidates of a pick: it runs per frame on the node's output
thread (``bench/grasp_cost.py`` prints its cost).

The gripper (:class:`Gripper`, the node parameters ``gripper_*`` and ``grasp_depth`` /
``grasp_standoff``), in the grasp frame (x = closing, y = z x x, z = approach, origin where
the approach meets the part): two fingers, boxes ``finger_thickness`` along x,
``finger_width`` along y and ``finger_length`` along z, their inner faces at +-width/2 and
their tips ``depth`` beyond the origin; behind them the palm, ``palm_width`` along x,
``palm_thickness`` along y and ``palm_depth`` along z. Where the frame has a support plane
the tips stop short, as the robot that knows its table does: no finger or palm corner comes
nearer than ``TABLE_CLEARANCE`` to it (the tips then reach less far).

A grasp is checked against the surface points of a window around it (the image box that the
hand's swept volume and ``CLEARANCE_RANGE`` around it project to, every n-th pixel so that
at most ``SAMPLE_SIDE`` across) and of a finer grid (``FINE_SIDE`` across) over the square
around its origin that the fingers span, seen face on, taken into its frame; points within
``SUPPORT_BAND`` of the support plane are the plane itself, which is tested as a plane. It
is

- *colliding* where any point lies within ``COLLISION_MARGIN`` of either finger's swept
  volume (from ``standoff`` back along the approach to the grasp) or the palm's, or where
  the solid under a point does: with a support, what stands on it is taken as solid from
  each seen point down to it (the depth shows the top of a handle, not the side a tilted
  finger sweeps through), where a
  finger or the palm would pass below the support plane (the table is an obstacle where
  the camera does not see it too), or, unless unknown, where no point of the part lies
  between the fingers beyond the origin (they would close on nothing);
- *unknown* where more than ``UNKNOWN_SHARE`` of the fine square's samples have no depth:
  a hole is not free space;
- *free* otherwise, with its clearance: the distance (m, at most ``CLEARANCE_RANGE``) from
  the hand's swept volume to the nearest point that is neither the part (between the
  fingers' planes) nor the support.

:func:`choose` tries candidates per pick (:func:`candidates`: the proposal, its approach
tilted about the part's axis, the grasp frame's y, by ``TILTS`` up to a side approach, each
at the proposed width and one ``margin`` wider) and keeps the free one of the best score,
the pick's heatmap score times ``min(1, clearance / CLEARANCE_SCALE)`` (ties: the first, so
the proposal itself where it clears its neighbours).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np

from .geometry import Intrinsics
from .grasps import Grasp, SupportPlane, rotation_to_quaternion

#: Grasp check outcomes (``Grasp.collision``); "" is a grasp without 3D fields.
FREE, COLLIDES, UNKNOWN = "free", "collides", "unknown"
#: The fingertips and the palm stop this far (m) above the support plane.
TABLE_CLEARANCE = 0.003
#: Points within this height (m) of the support plane are the support (not in clearance).
SUPPORT_BAND = 0.004
#: Clearance is measured up to this distance (m); the window reaches this far beyond the hand.
CLEARANCE_RANGE = 0.02
#: A free candidate with at least this clearance (m) scores its pick's full heatmap score.
CLEARANCE_SCALE = 0.005
#: Above this share of holes in the square the fingers span at the grasp, a grasp is unknown.
UNKNOWN_SHARE = 0.25
#: The fingers and the palm collide with points this close (m) to them too: the depth's
#: noise and the spacing of the samples.
COLLISION_MARGIN = 0.002
#: Samples across, at most (every n-th pixel): of the window, and of the square around the
#: grasp the fingers span (finer: a finger a few mm from the part is what is tested).
SAMPLE_SIDE, FINE_SIDE = 48, 28
#: Tilts (degrees) of the approach about the part's axis that candidates try, after 0; 90 is
#: from the side for a grasp from above (and around the part for one from the side).
TILTS = (30.0, -30.0, 60.0, -60.0, 90.0, -90.0)


@dataclass(frozen=True)
class Gripper:
    """A parallel-jaw gripper (m). Defaults: the bench's MuJoCo gripper
    (:data:`affordance_ros.synthetic.simulation.GRIPPER`), a Franka Hand's opening."""

    max_width: float = 0.08         # widest opening between the fingers' inner faces
    finger_width: float = 0.022     # across the closing direction (grasp y)
    finger_thickness: float = 0.008  # along the closing direction (grasp x)
    finger_length: float = 0.045    # along the approach (grasp z)
    palm_width: float = 0.096       # along the closing direction
    palm_thickness: float = 0.022   # across it
    palm_depth: float = 0.012       # along the approach, behind the fingers
    depth: float = 0.024            # the fingertips beyond the grasp origin
    standoff: float = 0.10          # the approach starts this far back from the grasp

    #: node parameter of each field
    PARAMETERS: ClassVar[dict[str, str]] = {
                  "max_width": "gripper_max_width", "finger_width": "gripper_finger_width",
                  "finger_thickness": "gripper_finger_thickness",
                  "finger_length": "gripper_finger_length",
                  "palm_width": "gripper_palm_width",
                  "palm_thickness": "gripper_palm_thickness",
                  "palm_depth": "gripper_palm_depth", "depth": "grasp_depth",
                  "standoff": "grasp_standoff"}

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> Gripper:
        """From parameter settings (the keys of ``config/affordance.yaml``)."""
        return cls(**{field: float(settings[name]) for field, name in cls.PARAMETERS.items()})

    def boxes(self, width: np.ndarray, tip: np.ndarray, swept: bool = True) -> np.ndarray:
        """(C, 4, 2, 3) boxes of C grasps, low and high corners in the grasp frame: the two
        fingers' and the palm's volumes (``swept``: from ``standoff`` back to the grasp),
        then the gap between the fingers at the grasp, beyond the origin (where the part
        is); ``width`` and ``tip`` (C,): the opening and how far beyond the origin the
        fingertips reach."""
        base, per_half, per_tip = _templates(self, swept)
        boxes = (base + (np.asarray(width) / 2)[:, None, None, None] * per_half
                 + np.asarray(tip)[:, None, None, None] * per_tip)
        boxes[:, 3, 0, 2] = np.maximum(boxes[:, 3, 0, 2], 0.0)   # the part: beyond the origin
        return boxes

    def outline(self, width: float, tip: float) -> list[tuple[float, float, float]]:
        """The gripper at a grasp as line-list end points (grasp frame, in the plane y = 0):
        each finger's rectangle from its tip back ``finger_length``, the palm's behind them,
        and a stem ``palm_depth`` long behind the palm's middle."""
        lines = []
        for low, high in self.boxes(np.array([width]), np.array([tip]), swept=False)[0, :3]:
            corners = [(low[0], low[2]), (high[0], low[2]), (high[0], high[2]),
                       (low[0], high[2])]
            for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
                lines += [(float(a[0]), 0.0, float(a[1])), (float(b[0]), 0.0, float(b[1]))]
        back = tip - self.finger_length - self.palm_depth
        return [*lines, (0.0, 0.0, back), (0.0, 0.0, back - self.palm_depth)]


@functools.lru_cache(maxsize=8)
def _templates(gripper: Gripper, swept: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gripper.boxes as base + half-width x per_half + tip x per_tip, each (4, 2, 3)."""
    t, fw, flen = gripper.finger_thickness, gripper.finger_width / 2, gripper.finger_length
    back = gripper.standoff if swept else 0.0
    pw, pt, pd = gripper.palm_width / 2, gripper.palm_thickness / 2, gripper.palm_depth
    base = np.array([[[0.0, -fw, -flen - back], [t, fw, 0.0]],          # finger at +x
                     [[-t, -fw, -flen - back], [0.0, fw, 0.0]],         # finger at -x
                     [[-pw, -pt, -flen - pd - back], [pw, pt, -flen]],  # palm
                     [[0.0, -fw, -flen], [0.0, fw, 0.0]]])              # between
    per_half = np.zeros((4, 2, 3))
    per_half[0, :, 0], per_half[1, :, 0], per_half[3, :, 0] = 1.0, -1.0, (-1.0, 1.0)
    per_tip = np.zeros((4, 2, 3))
    per_tip[:, :, 2] = 1.0
    for array in (base, per_half, per_tip):
        array.flags.writeable = False
    return base, per_half, per_tip


@dataclass(frozen=True)
class Checked:
    """The check of C candidates of one grasp: outcome, clearance (m; 0 colliding, NaN
    unknown) and how far beyond the origin the fingertips reach (m), each (C,)."""

    outcome: np.ndarray
    clearance: np.ndarray
    tip: np.ndarray


def candidates(rotation: np.ndarray, width: float, gripper: Gripper, wider: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """(C, 3, 3) rotations and (C,) widths of a grasp's candidates, the grasp itself first:
    its frame turned about its own y axis (the part's: the fingers close across it) by 0
    and each of ``TILTS``, each at ``width`` and ``wider`` more (at most the gripper's
    opening; once where that is no wider)."""
    c, s = _TILT_COS_SIN
    x, z = rotation[:, 0], rotation[:, 2]
    turned = np.empty((len(c), 3, 3))
    turned[:, :, 0] = c[:, None] * x - s[:, None] * z
    turned[:, :, 1] = rotation[:, 1]
    turned[:, :, 2] = s[:, None] * x + c[:, None] * z
    opened = min(width + wider, gripper.max_width)
    if not opened > width:
        return turned, np.full(len(c), width)
    return np.repeat(turned, 2, axis=0), np.tile(np.array([width, opened]), len(c))


_TILT_COS_SIN = (np.cos(np.radians((0.0, *TILTS))), np.sin(np.radians((0.0, *TILTS))))


@dataclass(frozen=True)
class _Sample:
    """The surface points (N, 3, camera frame; with a support, only those standing more
    than SUPPORT_BAND above it) of the window and of the square the fingers span at the
    grasp, and the share of that square's samples that have no depth."""

    points: np.ndarray
    holes: float
    heights: np.ndarray   # (N,) each point's height above the support (0 without one)


def check(depth_m: np.ndarray, intrinsics: Intrinsics, origin: Sequence[float],
          rotations: np.ndarray, widths: np.ndarray, gripper: Gripper,
          support: SupportPlane | None = None) -> Checked:
    """The module text's check of C grasps sharing ``origin`` (camera frame, m):
    ``rotations`` (C, 3, 3), columns x = closing, y, z = approach, and ``widths`` (C,).
    ``support``: the frame's support plane or None."""
    origin = np.asarray(origin, dtype=np.float64)
    widths = np.asarray(widths, dtype=np.float64)
    tip, lowest = _tips(origin, rotations, widths, gripper, support)
    boxes = gripper.boxes(widths, tip)
    sample = _window(depth_m, intrinsics, origin, rotations, boxes, support)
    count = len(widths)
    if sample is None:
        return Checked(np.full(count, UNKNOWN, dtype=object), np.full(count, np.nan), tip)
    # points in each candidate's frame, (C, 3, N) (einsum: no BLAS threads for this), and
    # how far outside each box (C, 4, 3, N): <= 0 along every axis inside it
    q = np.einsum("nk,ckj->cjn", sample.points - origin, rotations)[:, None]
    beyond = np.maximum(boxes[:, :, 0, :, None] - q, q - boxes[:, :, 1, :, None])
    inside = (beyond <= _GROWN).all(axis=2)   # (C, 4, N)
    hit = (inside[:, :3].any(axis=(1, 2)) | (lowest < 0)   # the table: an obstacle unseen too
           | _under_surface(q[:, 0], sample.heights, rotations, boxes[:, :3], support))
    unknown = ~hit & (sample.holes > UNKNOWN_SHARE)
    colliding = hit | (~unknown & ~inside[:, 3].any(axis=1))   # or closing on nothing
    outcome = np.where(colliding, COLLIDES, np.where(unknown, UNKNOWN, FREE)).astype(object)
    clearance = np.where(colliding, 0.0, np.where(unknown, np.nan, CLEARANCE_RANGE))
    obstacle = np.abs(q[:, 0, 0]) > (widths / 2)[:, None]   # not the part between the planes
    for c in np.flatnonzero(outcome == FREE):
        out = np.maximum(beyond[c, :3][:, :, obstacle[c]], 0.0)   # (3 boxes, 3, M)
        if out.shape[2]:
            gap = math.sqrt(float((out * out).sum(axis=1).min()))
            clearance[c] = min(gap, CLEARANCE_RANGE)
    return Checked(outcome, clearance, tip)


def _under_surface(q: np.ndarray, heights: np.ndarray, rotations: np.ndarray,
                   hand: np.ndarray, support: SupportPlane | None) -> np.ndarray:
    """(C,) whether the solid below an observed point (the segment from each point
    ``q`` (C, 3, N, grasp frames) down to the support, ``heights`` (N,) long) crosses a
    finger's or the palm's swept box (``hand``: (C, 3, 2, 3)), grown by COLLISION_MARGIN:
    the depth shows a surface, not what is under it, and a part on the table is solid
    down to it as far as the hand can tell (a tilted finger sweeping under a handle's
    top meets the handle). No support: nothing below is known, so no test."""
    if support is None or not q.shape[2]:
        return np.zeros(len(q), dtype=bool)
    down = -np.einsum("ckj,k->cj", rotations, np.asarray(support.up, dtype=np.float64))
    down = np.where(np.abs(down) < 1e-12, 1e-12, down)[:, None, :, None]   # (C, 1, 3, 1)
    low = (hand[:, :, 0, :, None] - COLLISION_MARGIN - q[:, None]) / down   # (C, 3, 3, N)
    high = (hand[:, :, 1, :, None] + COLLISION_MARGIN - q[:, None]) / down
    enter = np.maximum(np.minimum(low, high).max(axis=2), 0.0)              # (C, 3, N)
    leave = np.minimum(np.maximum(low, high).min(axis=2), heights)
    return (enter <= leave).any(axis=(1, 2))


def _tips(origin: np.ndarray, rotations: np.ndarray, widths: np.ndarray, gripper: Gripper,
          support: SupportPlane | None) -> tuple[np.ndarray, np.ndarray]:
    """How far beyond the origin each candidate's fingertips reach: ``gripper.depth``, less
    where a finger or the palm would come nearer than TABLE_CLEARANCE to the support (as
    the bench's simulated robot, which knows its table, stops); with the lowest height
    above the support (m) that a finger or the palm passes through on the way in (inf
    without a support)."""
    tip = np.full(len(widths), gripper.depth)
    if support is None:
        return tip, np.full(len(widths), np.inf)
    at_origin = _lowest(origin, rotations,
                        gripper.boxes(widths, np.zeros(len(widths)), swept=False)[:, :3],
                        support)
    down = -np.einsum("cj,j->c", rotations[:, :, 2], np.asarray(support.up, dtype=np.float64))
    lowered = down > 1e-9   # how far each metre of reach lowers the hand
    tip[lowered] = np.minimum(gripper.depth,
                              (at_origin[lowered] - TABLE_CLEARANCE) / down[lowered])
    # every corner moves alike: the lowest at the grasp, or at the stand-off where the
    # approach rises
    lowest = at_origin - tip * down + np.minimum(0.0, gripper.standoff * down)
    return tip, lowest


#: How far each box is grown for the test of what lies inside it: the hand's by
#: COLLISION_MARGIN, the gap between the fingers not at all.
_GROWN = np.array([COLLISION_MARGIN] * 3 + [0.0])[None, :, None, None]
#: Which of a box's low (0) and high (1) corners gives each of its 8 corners' coordinates.
_CORNER_PICK = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)])


def _corners(box: np.ndarray) -> np.ndarray:
    """(..., 8, 3) corners of boxes given as (..., 2, 3) low and high corners."""
    return np.where(_CORNER_PICK == 0, box[..., None, 0, :], box[..., None, 1, :])


def _lowest(origin: np.ndarray, rotations: np.ndarray, boxes: np.ndarray,
            support: SupportPlane) -> np.ndarray:
    """(C,) the lowest height above the support of the corners of each candidate's boxes
    (C, B, 2, 3), grasp frame."""
    corners = _corners(boxes).reshape(len(boxes), -1, 3)
    up = np.asarray(support.up, dtype=np.float64)
    return (np.einsum("cpk,cjk,j->cp", corners, rotations, up).min(axis=1)
            + support.height(tuple(float(c) for c in origin)))


def _pixel_box(corners: np.ndarray, intrinsics: Intrinsics, shape: tuple[int, ...]
               ) -> tuple[int, int, int, int]:
    """(u0, u1, v0, v1): the pixels, in frame, that camera-frame ``corners`` (..., 3) of a
    convex volume project into (the whole frame where one is at or behind the camera)."""
    height, width = shape[:2]
    z = corners[..., 2]
    if not (z > 1e-6).all():
        return 0, width, 0, height
    u = intrinsics.fx * corners[..., 0] / z + intrinsics.cx
    v = intrinsics.fy * corners[..., 1] / z + intrinsics.cy
    return (max(0, math.floor(u.min())), min(width, math.ceil(u.max()) + 1),
            max(0, math.floor(v.min())), min(height, math.ceil(v.max()) + 1))


def _window(depth_m: np.ndarray, intrinsics: Intrinsics, origin: np.ndarray,
            rotations: np.ndarray, boxes: np.ndarray, support: SupportPlane | None
            ) -> _Sample | None:
    """The samples of the pixels that the candidates' swept volumes (``boxes``), grown by
    CLEARANCE_RANGE, project into, every n-th pixel (at most SAMPLE_SIDE across), and of
    the square around the origin that the fingers at the widest candidate span, seen face
    on (at most FINE_SIDE across); None where the window holds no pixel."""
    hand = boxes[:, :3]
    grown = np.stack([hand[:, :, 0].min(axis=1) - CLEARANCE_RANGE,
                      hand[:, :, 1].max(axis=1) + CLEARANCE_RANGE], axis=1)
    corners = origin + np.einsum("cpk,cjk->cpj", _corners(grown), rotations)
    box = _pixel_box(corners, intrinsics, depth_m.shape)
    if box[1] <= box[0] or box[3] <= box[2]:
        return None
    reach = float(boxes[:, 0, 1, 0].max())   # the outer face of the widest finger
    u = intrinsics.fx * origin[0] / origin[2] + intrinsics.cx
    v = intrinsics.fy * origin[1] / origin[2] + intrinsics.cy
    du, dv = intrinsics.fx * reach / origin[2], intrinsics.fy * reach / origin[2]
    height, width = depth_m.shape[:2]
    fine = (max(0, math.ceil(u - du)), min(width, math.floor(u + du) + 1),
            max(0, math.ceil(v - dv)), min(height, math.floor(v + dv) + 1))
    points, _ = _points(depth_m, intrinsics, box, SAMPLE_SIDE, support)
    near, holes = _points(depth_m, intrinsics, fine, FINE_SIDE, support)
    points = np.concatenate([points, near])
    heights = (np.zeros(len(points)) if support is None else
               np.einsum("nk,k->n", points, np.asarray(support.up, dtype=np.float64))
               - support.offset)
    return _Sample(points, holes, heights)


def _points(depth_m: np.ndarray, intrinsics: Intrinsics, box: tuple[int, int, int, int],
            side: int, support: SupportPlane | None) -> tuple[np.ndarray, float]:
    """The surface points (N, 3) of every n-th pixel of ``box`` (u0, u1, v0, v1), at most
    ``side`` across, less the support's; and the share of those samples without depth (1
    for an empty box)."""
    u0, u1, v0, v1 = box
    stride = max(1, -(-max(u1 - u0, v1 - v0) // side))
    z = depth_m[v0:v1:stride, u0:u1:stride]
    if not z.size:
        return np.empty((0, 3)), 1.0
    valid = (z > 0) & (z < np.inf)   # NaN compares false
    ray_x = (np.arange(u0, u1, stride) - intrinsics.cx) / intrinsics.fx
    ray_y = (np.arange(v0, v1, stride) - intrinsics.cy) / intrinsics.fy
    keep = valid
    if support is not None:   # the support itself: the analytic plane, not its points
        up = support.up
        facing = (ray_x * up[0])[None, :] + (ray_y * up[1] + up[2])[:, None]
        keep = valid & (z * facing - support.offset > SUPPORT_BAND)
    vv, uu = np.nonzero(keep)
    zs = z[vv, uu].astype(np.float64)
    return (np.stack([ray_x[uu] * zs, ray_y[vv] * zs, zs], axis=1),
            1.0 - np.count_nonzero(valid) / valid.size)


def choose(grasp: Grasp, depth_m: np.ndarray, intrinsics: Intrinsics, gripper: Gripper,
           support: SupportPlane | None, wider: float) -> Grasp:
    """``grasp`` (with 3D fields) as its best free candidate, with
    its ``collision``, ``clearance`` and ``depth``; the proposal itself, with its own
    outcome, where no candidate is free. The proposal is checked first and kept without
    trying the others where it clears everything by CLEARANCE_SCALE (it would win)."""
    origin = np.array(grasp.position)
    rotation = grasp.rotation
    result = check(depth_m, intrinsics, origin, rotation[None], np.array([grasp.width]),
                   gripper, support)
    rotations, widths = rotation[None], np.array([grasp.width])
    if not (result.outcome[0] == FREE and result.clearance[0] >= CLEARANCE_SCALE):
        rotations, widths = candidates(rotation, float(grasp.width), gripper, wider)
        result = check(depth_m, intrinsics, origin, rotations, widths, gripper, support)
    tips = result.tip
    free = np.flatnonzero(result.outcome == FREE)
    if not free.size:
        return replace(grasp, collision=str(result.outcome[0]),
                       clearance=float(result.clearance[0]), depth=float(tips[0]))
    scores = grasp.score * np.minimum(1.0, result.clearance[free] / CLEARANCE_SCALE)
    best = int(free[int(np.argmax(scores))])
    common = {"collision": FREE, "clearance": float(result.clearance[best]),
              "depth": float(tips[best])}
    if best == 0:
        return replace(grasp, **common)
    frame = rotations[best]
    return replace(grasp, approach=tuple(float(c) for c in frame[:, 2]),
                   closing=tuple(float(c) for c in frame[:, 0]),
                   quaternion=rotation_to_quaternion(frame), width=float(widths[best]),
                   **common)


def check_grasps(grasps: list[Grasp], depth_m: np.ndarray, intrinsics: Intrinsics,
                 gripper: Gripper, support: SupportPlane | None, wider: float) -> list[Grasp]:
    """Each 3D grasp of a frame as :func:`choose` makes it (2D ones unchanged): ``support``
    the frame's support plane or None, ``wider`` (m) the wider candidates' extra opening
    (the node's ``grasp_margin``)."""
    return [choose(g, depth_m, intrinsics, gripper, support, wider) if g.has_3d else g
            for g in grasps]
