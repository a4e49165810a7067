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
the proposal itself where it clears its neighbours), checked again alone before it is kept
(the candidates' shared window is sampled more coarsely than each one's own).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np

from .geometry import Intrinsics
from .grasps import Grasp
from .rotation import rotation_to_quaternion
from .support import SUPPORT_BAND, SupportPlane

#: Grasp check outcomes (``Grasp.collision``); "" is a grasp without 3D fields.
FREE, COLLIDES, UNKNOWN = "free", "collides", "unknown"
#: The fingertips and the palm stop this far (m) above the support plane.
TABLE_CLEARANCE = 0.003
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
    """Per grasp (P of them) the surface points of its window and of the square the
    fingers span at it (camera frame; with a support, only those standing more than
    SUPPORT_BAND above it), NaN-padded to one length: ``points`` (P, N, 3), ``heights``
    (P, N) above the support (0 without one), and ``holes`` (P,): the share of the
    square's samples that have no depth."""

    points: np.ndarray
    heights: np.ndarray
    holes: np.ndarray
    outside: np.ndarray   # (P,) the window holds no pixel of the frame


def check(depth_m: np.ndarray, intrinsics: Intrinsics, origin: Sequence[float],
          rotations: np.ndarray, widths: np.ndarray, gripper: Gripper,
          support: SupportPlane | None = None) -> Checked:
    """The module text's check of C grasps sharing ``origin`` (camera frame, m):
    ``rotations`` (C, 3, 3), columns x = closing, y, z = approach, and ``widths`` (C,).
    ``support``: the frame's support plane or None."""
    result = _check(depth_m, intrinsics, np.asarray(origin, dtype=np.float64)[None],
                    np.asarray(rotations, dtype=np.float64)[None],
                    np.asarray(widths, dtype=np.float64)[None], gripper, support)
    return Checked(result.outcome[0], result.clearance[0], result.tip[0])


def _check(depth_m: np.ndarray, intrinsics: Intrinsics, origins: np.ndarray,
           rotations: np.ndarray, widths: np.ndarray, gripper: Gripper,
           support: SupportPlane | None) -> Checked:
    """:func:`check` of P grasps at once, C candidates each, in one set of numpy calls
    (the per-call overhead, not the arithmetic, is what a frame's few grasps cost):
    ``origins`` (P, 3), ``rotations`` (P, C, 3, 3), ``widths`` (P, C); a Checked of
    (P, C) arrays."""
    count, per = widths.shape
    tip, lowest = _tips(origins, rotations, widths, gripper, support)
    boxes = gripper.boxes(widths.ravel(), tip.ravel()).reshape(count, per, 4, 2, 3)
    sample = _window(depth_m, intrinsics, origins, rotations, boxes, support)
    # points in each candidate's frame, axis by axis (3, P, C, 1, N; plain products: no
    # BLAS threads, and cheaper than einsum for 3 x 3), and how far outside each box (P, C,
    # 4, N) along each axis: <= 0 inside; elementwise per axis, not reductions over a short
    # middle axis (slow in numpy); a padding point is NaN, inside nothing
    d = [(sample.points[:, :, k] - origins[:, k, None])[:, None, None] for k in range(3)]
    turn = rotations[..., None, None]   # (P, C, 3, 3, 1, 1)
    q = [d[0] * turn[:, :, 0, j] + d[1] * turn[:, :, 1, j] + d[2] * turn[:, :, 2, j]
         for j in range(3)]
    beyond = [np.maximum(boxes[..., 0, a, None] - q[a], q[a] - boxes[..., 1, a, None])
              for a in range(3)]
    inside = (beyond[0] <= _GROWN) & (beyond[1] <= _GROWN) & (beyond[2] <= _GROWN)
    hit = (inside[:, :, :3].any(axis=(2, 3)) | (lowest < 0)   # the table: unseen too
           | _under_surface(q, sample.heights, rotations, boxes[:, :, :3], support))
    unknown = ~hit & (sample.holes > UNKNOWN_SHARE)[:, None]
    colliding = hit | (~unknown & ~inside[:, :, 3].any(axis=2))   # or closing on nothing
    # a window wholly outside the frame: nothing seen, nothing known
    unknown[sample.outside], colliding[sample.outside] = True, False
    outcome = np.where(colliding, COLLIDES, np.where(unknown, UNKNOWN, FREE)).astype(object)
    # clearance: the nearest point outside the part (between the fingers' planes)
    out = [np.maximum(b[:, :, :3], 0.0) for b in beyond]
    gap = out[0] * out[0] + out[1] * out[1] + out[2] * out[2]   # (P, C, 3, N), NaN: padding
    part = ~(np.abs(q[0]) > (widths / 2)[..., None, None])   # NaN: not an obstacle either
    gap = np.where(part, np.inf, gap).min(axis=(2, 3), initial=np.inf)
    clearance = np.where(colliding, 0.0, np.where(
        unknown, np.nan, np.minimum(np.sqrt(gap), CLEARANCE_RANGE)))
    return Checked(outcome, clearance, tip)


def _under_surface(q: np.ndarray, heights: np.ndarray, rotations: np.ndarray,
                   hand: np.ndarray, support: SupportPlane | None) -> np.ndarray:
    """(P, C) whether the solid below an observed point (the segment from each point
    ``q`` (3 of (P, C, 1, N), grasp frames), down to the support, ``heights`` (P, N) long)
    crosses a finger's or the palm's swept box (``hand``: (P, C, 3, 2, 3)), grown by
    COLLISION_MARGIN: the depth shows a surface, not what is under it, and a part on the
    table is solid down to it as far as the hand can tell (a tilted finger sweeping under
    a handle's top meets the handle). No support: nothing below is known, so no test. A
    slab test: the stretch of the segment within each axis' slab, intersected."""
    if support is None or not q[0].shape[3]:
        return np.zeros(q[0].shape[:2], dtype=bool)
    down = -np.einsum("pckj,k->jpc", rotations, np.asarray(support.up, dtype=np.float64))
    down = np.where(np.abs(down) < 1e-12, 1e-12, down)[..., None, None]   # (3, P, C, 1, 1)
    enter, leave = 0.0, heights[:, None, None]
    for a in range(3):
        low = (hand[..., 0, a, None] - COLLISION_MARGIN - q[a]) / down[a]   # (P, C, 3, N)
        high = (hand[..., 1, a, None] + COLLISION_MARGIN - q[a]) / down[a]
        enter = np.maximum(enter, np.minimum(low, high))
        leave = np.minimum(leave, np.maximum(low, high))
    return (enter <= leave).any(axis=(2, 3))


def _tips(origins: np.ndarray, rotations: np.ndarray, widths: np.ndarray, gripper: Gripper,
          support: SupportPlane | None) -> tuple[np.ndarray, np.ndarray]:
    """How far beyond the origin each candidate's fingertips reach (P, C):
    ``gripper.depth``, less where a finger or the palm would come nearer than
    TABLE_CLEARANCE to the support (as the bench's simulated robot, which knows its table,
    stops); with the lowest height above the support (m) that a finger or the palm passes
    through on the way in (inf without a support)."""
    tip = np.full(widths.shape, gripper.depth)
    if support is None:
        return tip, np.full(widths.shape, np.inf)
    up = np.asarray(support.up, dtype=np.float64)
    up_in_frame = np.einsum("pcjk,j->pck", rotations, up)   # (P, C, 3)
    corners = _corners(gripper.boxes(widths.ravel(), np.zeros(widths.size), swept=False)
                       [:, :3]).reshape(*widths.shape, -1, 3)
    heights = np.einsum("pk,k->p", origins, up) - support.offset
    at_origin = (np.einsum("pcnk,pck->pcn", corners, up_in_frame).min(axis=2)
                 + heights[:, None])
    down = -up_in_frame[..., 2]
    lowered = down > 1e-9   # how far each metre of reach lowers the hand
    tip[lowered] = np.minimum(gripper.depth,
                              (at_origin[lowered] - TABLE_CLEARANCE) / down[lowered])
    # every corner moves alike: the lowest at the grasp, or at the stand-off where the
    # approach rises
    lowest = at_origin - tip * down + np.minimum(0.0, gripper.standoff * down)
    return tip, lowest


#: How far each box is grown for the test of what lies inside it: the hand's by
#: COLLISION_MARGIN, the gap between the fingers not at all.
_GROWN = np.array([COLLISION_MARGIN] * 3 + [0.0])[:, None]
#: Which of a box's low (0) and high (1) corners gives each of its 8 corners' coordinates.
_CORNER_PICK = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)])


def _corners(box: np.ndarray) -> np.ndarray:
    """(..., 8, 3) corners of boxes given as (..., 2, 3) low and high corners."""
    return np.where(_CORNER_PICK == 0, box[..., None, 0, :], box[..., None, 1, :])


def _pixel_boxes(corners: np.ndarray, intrinsics: Intrinsics, shape: tuple[int, ...]
                 ) -> np.ndarray:
    """(P, 4) u0, u1, v0, v1: per grasp the pixels, in frame, that its camera-frame
    ``corners`` (P, M, 3) of convex volumes project into (the whole frame where one is at
    or behind the camera)."""
    height, width = shape[:2]
    z = corners[..., 2]
    ahead = (z > 1e-6).all(axis=1)
    z = np.where(ahead[:, None], z, 1.0)
    u = intrinsics.fx * corners[..., 0] / z + intrinsics.cx
    v = intrinsics.fy * corners[..., 1] / z + intrinsics.cy
    box = np.stack([np.maximum(0, np.floor(u.min(axis=1))),
                    np.minimum(width, np.ceil(u.max(axis=1)) + 1),
                    np.maximum(0, np.floor(v.min(axis=1))),
                    np.minimum(height, np.ceil(v.max(axis=1)) + 1)], axis=1)
    box[~ahead] = (0, width, 0, height)
    return box.astype(np.int64)


def _window(depth_m: np.ndarray, intrinsics: Intrinsics, origins: np.ndarray,
            rotations: np.ndarray, boxes: np.ndarray, support: SupportPlane | None
            ) -> _Sample:
    """Per grasp the samples of the pixels that its candidates' swept volumes (``boxes``
    (P, C, 4, 2, 3)), grown by CLEARANCE_RANGE, project into, every n-th pixel (at most
    SAMPLE_SIDE across), and of the square around its origin that the fingers at its
    widest candidate span, seen face on (at most FINE_SIDE across)."""
    hand = boxes[:, :, :3]
    grown = np.stack([hand[:, :, :, 0].min(axis=2) - CLEARANCE_RANGE,
                      hand[:, :, :, 1].max(axis=2) + CLEARANCE_RANGE], axis=2)
    corners = origins[:, None, None] + np.einsum("pcnk,pcjk->pcnj", _corners(grown),
                                                 rotations)
    wide = _pixel_boxes(corners.reshape(len(origins), -1, 3), intrinsics, depth_m.shape)
    reach = boxes[:, :, 0, 1, 0].max(axis=1)   # the outer face of the widest finger
    u = intrinsics.fx * origins[:, 0] / origins[:, 2] + intrinsics.cx
    v = intrinsics.fy * origins[:, 1] / origins[:, 2] + intrinsics.cy
    du, dv = intrinsics.fx * reach / origins[:, 2], intrinsics.fy * reach / origins[:, 2]
    height, width = depth_m.shape[:2]
    fine = np.stack([np.maximum(0, np.ceil(u - du)), np.minimum(width, np.floor(u + du) + 1),
                     np.maximum(0, np.ceil(v - dv)),
                     np.minimum(height, np.floor(v + dv) + 1)], axis=1).astype(np.int64)
    return _points(depth_m, intrinsics, wide, fine, support)


def _grids(boxes: np.ndarray, sides: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every n-th pixel's u and v of each of ``boxes`` (B, 4: u0, u1, v0, v1), at most
    ``sides`` (B,) across, box after box and row by row in each, in one set of calls; with
    each box's sample count (0 for an empty box)."""
    u0, u1, v0, v1 = boxes.T
    stride = np.maximum(1, -(-np.maximum(u1 - u0, v1 - v0) // sides))
    across = np.maximum(0, -(-(u1 - u0) // stride))
    down = np.maximum(0, -(-(v1 - v0) // stride))
    sizes = across * down
    box = np.repeat(np.arange(len(boxes)), sizes)
    at = np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    row, col = np.divmod(at, np.maximum(across, 1)[box])
    return u0[box] + col * stride[box], v0[box] + row * stride[box], sizes


def _points(depth_m: np.ndarray, intrinsics: Intrinsics, wide: np.ndarray, fine: np.ndarray,
            support: SupportPlane | None) -> _Sample:
    """The samples of each grasp's ``wide`` (SAMPLE_SIDE) and ``fine`` (FINE_SIDE) pixel
    boxes (P, 4), read from the depth in one gather: their surface points less the
    support's, and the share of each fine box's samples without depth (1 if empty)."""
    count = len(wide)
    uu, vv, sizes = _grids(np.stack([wide, fine], axis=1).reshape(-1, 4),
                           np.tile([SAMPLE_SIDE, FINE_SIDE], count))
    owner = np.repeat(np.arange(count), sizes[0::2] + sizes[1::2])   # grasp by grasp
    z = depth_m[vv, uu].astype(np.float64)
    valid = (z > 0) & (z < np.inf)   # NaN compares false
    fine_sizes = sizes[1::2]
    seen = np.bincount(owner[valid & np.repeat(np.tile([False, True], count), sizes)],
                       minlength=count)
    holes = np.where(fine_sizes > 0, 1.0 - seen / np.maximum(fine_sizes, 1), 1.0)
    ray_x = (uu - intrinsics.cx) / intrinsics.fx
    ray_y = (vv - intrinsics.cy) / intrinsics.fy
    if support is not None:   # the support itself: the analytic plane, not its points
        up = support.up
        heights = z * (ray_x * up[0] + ray_y * up[1] + up[2]) - support.offset
        keep = np.flatnonzero(valid & (heights > SUPPORT_BAND))
        heights = heights[keep]
    else:
        keep = np.flatnonzero(valid)
        heights = np.zeros(len(keep))
    owner, z = owner[keep], z[keep]
    per = np.bincount(owner, minlength=count)
    slot = np.arange(len(owner)) - np.repeat(np.cumsum(per) - per, per)
    padded = np.full((count, int(per.max(initial=0)), 3), np.nan)
    padded[owner, slot, 0] = ray_x[keep] * z
    padded[owner, slot, 1] = ray_y[keep] * z
    padded[owner, slot, 2] = z
    lifted = np.full(padded.shape[:2], np.nan)
    lifted[owner, slot] = heights
    return _Sample(padded, lifted, holes, (wide[:, 1] <= wide[:, 0]) | (wide[:, 3] <= wide[:, 2]))


def _chosen(grasp: Grasp, rotations: np.ndarray, widths: np.ndarray, result: Checked,
            alone: Callable[[int], Checked]) -> Grasp:
    """``grasp`` as the best free of its candidates (``rotations`` (C, 3, 3), ``widths``
    (C,), checked together in ``result``'s first row), with its ``collision``,
    ``clearance`` and ``depth``. Best: the pick's heatmap score times ``min(1, clearance /
    CLEARANCE_SCALE)`` (ties: the first). The free ones are taken best first and each is
    checked again alone (``alone(c)``: in its own window, sampled as finely as its own
    volume asks, where the candidates' shared window can be too coarse for a thin part);
    the first still free wins, with its own clearance and depth. Where none is, the
    proposal (candidate 0), with its own outcome."""
    outcome, clearance = result.outcome[0], result.clearance[0]
    free = np.flatnonzero(outcome == FREE)
    scores = grasp.score * np.minimum(1.0, clearance[free] / CLEARANCE_SCALE)
    for best in free[np.argsort(-scores, kind="stable")]:
        mine = alone(int(best))
        if mine.outcome[0, 0] != FREE:
            continue
        common = {"collision": FREE, "clearance": float(mine.clearance[0, 0]),
                  "depth": float(mine.tip[0, 0])}
        if best == 0:
            return replace(grasp, **common)
        frame = rotations[best]
        return replace(grasp, approach=tuple(float(c) for c in frame[:, 2]),
                       closing=tuple(float(c) for c in frame[:, 0]),
                       quaternion=rotation_to_quaternion(frame), width=float(widths[best]),
                       **common)
    mine = alone(0)
    return replace(grasp, collision=str(mine.outcome[0, 0]),
                   clearance=float(mine.clearance[0, 0]), depth=float(mine.tip[0, 0]))


def check_grasps(grasps: list[Grasp], depth_m: np.ndarray, intrinsics: Intrinsics,
                 gripper: Gripper, support: SupportPlane | None, wider: float) -> list[Grasp]:
    """Each 3D grasp of a frame (2D ones unchanged) as its best free candidate, with its
    ``collision``, ``clearance`` and ``depth`` (the proposal, with its own outcome, where
    none is free): ``support`` the frame's support plane or None, ``wider`` (m) the wider
    candidates' extra opening (the node's ``grasp_margin``). The proposals are checked
    first, all in one call, and each kept without trying its other candidates where it
    clears everything by CLEARANCE_SCALE (it would win)."""
    index = [i for i, g in enumerate(grasps) if g.has_3d]
    out = list(grasps)
    if not index:
        return out
    origins = np.array([grasps[i].position for i in index], dtype=np.float64)
    # the frames from their unit columns, all at once (Grasp.rotation re-orthonormalises
    # each in plain Python: a fifth of the check's time for 5 picks)
    closing = np.array([grasps[i].closing for i in index], dtype=np.float64)
    approach = np.array([grasps[i].approach for i in index], dtype=np.float64)
    frames = np.stack([closing, np.cross(approach, closing), approach], axis=2)
    widths = np.array([[grasps[i].width] for i in index], dtype=np.float64)
    first = _check(depth_m, intrinsics, origins, frames[:, None], widths, gripper, support)
    for row, i in enumerate(index):
        if first.outcome[row, 0] == FREE and first.clearance[row, 0] >= CLEARANCE_SCALE:
            out[i] = replace(grasps[i], collision=FREE, clearance=float(first.clearance[row, 0]),
                             depth=float(first.tip[row, 0]))
            continue
        rotations, opened = candidates(frames[row], float(widths[row, 0]), gripper, wider)
        origin = origins[row:row + 1]
        result = _check(depth_m, intrinsics, origin, rotations[None], opened[None], gripper,
                        support)

        def alone(c: int, row: int = row, origin: np.ndarray = origin,
                  rotations: np.ndarray = rotations, opened: np.ndarray = opened) -> Checked:
            if c == 0:   # the proposal: checked alone already
                return Checked(*(a[row:row + 1] for a in
                                 (first.outcome, first.clearance, first.tip)))
            return _check(depth_m, intrinsics, origin, rotations[None, c:c + 1],
                          opened[None, c:c + 1], gripper, support)

        out[i] = _chosen(grasps[i], rotations, opened, result, alone)
    return out
