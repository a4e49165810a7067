"""Do the grasps hold? A parallel-jaw grasp executed in MuJoCo on a synthetic scene's own
geometry (issue #16).

The scene's objects (``scenes.py``: frusta, capsules, boxes) become free rigid bodies with
the same primitives (a frustum as its convex mesh), plausible masses and friction, on the
table plane z = 0. A parallel-jaw gripper (a palm and two box fingers on prismatic joints,
each closed by a force-limited position actuator) rides on a free hand welded to a mocap
body, so contacts push back on the hand. :meth:`GraspSimulator.execute` runs one grasp:
the hand starts ``PRE_GRASP`` back along the approach axis with the fingers opened to the
grasp's width, approaches, closes, lifts ``LIFT`` straight up and holds ``HOLD`` seconds.
Physics only, no rendering (:meth:`GraspSimulator.render` ray casts the simulated scene for
pictures).

Grasp frame (as Contact-GraspNet, and ``grasps.py``): columns of the rotation are x = the
closing direction (finger motion), y = z x x, z = the approach, pointing into the surface;
the origin is the surface point at the grasp centre. ``execute`` takes it in the WORLD
frame (z up, the table at z = 0); :func:`camera_to_world` converts a camera optical-frame
pose with the scene camera's pose. The pads close ``DEPTH`` beyond the surface point along
the approach, less where that would put a fingertip closer than ``TABLE_CLEARANCE`` to the
table (the robot knows its table).

:func:`pose_at_pixel` is the geometry-only grasp for a pixel, from the scene's exact
geometry (the centroid and random planners', and the head's and baseline's picks until the
node's grasp proposals take over): from the side on an upright part's side, else top down
onto the top of what stands at the pick, closing across the part there.
Deterministic: the same scene and grasp give the same outcome.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from ..core.collision import Gripper
from . import scenes, textures

#: Widest opening of the gripper (m): a Franka Hand's 80 mm, as the node parameter
#: ``gripper_max_width``.
GRIPPER_MAX_WIDTH = 0.08
#: Added to a part's width (m) so the open fingers clear it, as the node parameter ``grasp_margin``.
WIDTH_MARGIN = 0.01
#: Pads (m): thickness along the closing axis, width across it, length along the approach.
PAD = (0.008, 0.022, 0.045)
#: How far the fingertips reach beyond the closing line (m), and the palm's thickness.
TIP, PALM = 0.012, 0.012
#: Squeeze of each finger (N), a Franka Hand's continuous force.
GRIP_FORCE = 70.0
#: Pre-grasp distance back along the approach, lift height (m), hold time (s).
PRE_GRASP, LIFT, HOLD = 0.10, 0.10, 2.0
#: Closing line beyond the surface point along the approach (m); fingertips kept this high.
DEPTH, TABLE_CLEARANCE = 0.012, 0.003
#: The gripper as the grasp check (core/collision.py) models it: this simulator's values.
GRIPPER = Gripper(max_width=GRIPPER_MAX_WIDTH, finger_width=PAD[1], finger_thickness=PAD[0],
                  finger_length=PAD[2], palm_width=GRIPPER_MAX_WIDTH + 2 * PAD[0],
                  palm_thickness=PAD[1], palm_depth=PALM, depth=DEPTH + TIP,
                  standoff=PRE_GRASP)
#: Lifted far enough (m), and the approach contact force (N) that stops the approach.
MIN_LIFT, COLLISION_FORCE = 0.05, 3.0
#: Hand speed (m/s), time to close the fingers and to let the grip settle (s).
SPEED, CLOSE_TIME, SETTLE_TIME = 0.25, 0.3, 0.2
#: Physics step (s): a 70 N squeeze on a 1 cm thin part stays stable at this step.
TIMESTEP = 0.001
#: Per object kind: mass (kg) of its non-graspable and of its graspable parts, each spread
#: over those parts by volume (bodies are solid: hollow shells are not modelled).
MASSES = {"mug": (0.30, 0.05), "pan": (0.60, 0.12), "hammer": (0.40, 0.15),
          "bottle": (0.45, 0.05), "spatula": (0.03, 0.04)}
#: Sliding friction: rubber pads, the objects, the table (MuJoCo takes the larger of two).
PAD_FRICTION, OBJECT_FRICTION, TABLE_FRICTION = 1.0, 0.5, 0.4
#: Why a grasp failed: the fingers closed on nothing; the approach met something (a contact
#: force above COLLISION_FORCE stops it); the object was not lifted MIN_LIFT or left the
#: fingers; the object held is not the one under the grasp point; the simulation diverged
#: (MuJoCo's own check: counted as a failure, and shown, never silently); the planner was
#: given no grasp (every pick's grasp failed the check against the depth: nothing to run).
CAUSES = ("missed", "collided", "slipped", "wrong_object", "unstable", "no_grasp")
_DIVERGED = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
             mujoco.mjtWarning.mjWARN_BADQACC)
#: The closing target lies this far past closed (m), so a finger pressing on an object
#: pushes with its full GRIP_FORCE.
_SQUEEZE = 0.05
#: The table's contact margin (m), its plane lowered by as much: a flat base meeting the
#: plane exactly gives contacts over its whole rim, not one that rocks.
_TABLE_MARGIN = 0.001
#: The object under the grasp point is met within this distance of it (m).
_UNDER = 0.01
_FRUSTUM_SIDES = 24
_GRIPPER_GROUP, _OBJECT_GROUP, _TABLE_GROUP = 1, 0, 2


@dataclass(frozen=True)
class GraspPose:
    """A parallel-jaw grasp in the world frame: surface point at the grasp centre, rotation
    (columns x = closing, y = z x x, z = approach), opening width (m)."""

    position: np.ndarray
    rotation: np.ndarray
    width: float


@dataclass(frozen=True)
class Outcome:
    """What one executed grasp did. Objects are indices into ``scene.kinds`` (None: none)."""

    success: bool
    cause: str | None       # None on success, else one of CAUSES
    target: int | None      # the object under the grasp point
    touched: int | None     # the object the closed fingers press on most
    held: int | None        # the object between both fingers at the end, lifted MIN_LIFT
    on_part: bool | None    # the fingers' grip is mostly (by force) on graspable parts
    lifted: float           # rise of the touched object's centre of mass (m)
    slip: float             # how far its centre of mass moved in the hand, lift to end (m)


def camera_to_world(camera: scenes.Camera, position: np.ndarray,
                    rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pose in the camera optical frame (x right, y down, z forward) in the world frame."""
    r = camera.rotation  # world -> camera
    return r.T @ np.asarray(position, float) + camera.centre, r.T @ np.asarray(rotation, float)


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def _mean_colour(albedo: textures.Albedo) -> np.ndarray:
    s, v = np.meshgrid(np.linspace(0.02, 0.98, 16), np.linspace(0.02, 0.98, 16))
    return albedo(s.ravel(), v.ravel()).mean(axis=0)


def _volume(shape: scenes.Primitive) -> float:
    if isinstance(shape, scenes.Frustum):
        r0, r1 = shape.r0, shape.r1
        return np.pi * (shape.z1 - shape.z0) * (r0 * r0 + r0 * r1 + r1 * r1) / 3
    if isinstance(shape, scenes.Capsule):
        length = float(np.linalg.norm(np.subtract(shape.b, shape.a)))
        return np.pi * shape.r ** 2 * length + 4 / 3 * np.pi * shape.r ** 3
    return 8 * float(np.prod(shape.half))


def _geom(name: str, shape: scenes.Primitive, origin: np.ndarray, mass: float,
          rgba: np.ndarray, assets: list[str]) -> str:
    """One part as an MJCF geom of a body at ``origin``."""
    common = (f'name="{name}" mass="{mass:.6g}" group="{_OBJECT_GROUP}" '
              f'rgba="{_fmt(rgba)} 1"')
    if isinstance(shape, scenes.Capsule):
        ends = np.concatenate([np.subtract(shape.a, origin), np.subtract(shape.b, origin)])
        return f'<geom type="capsule" fromto="{_fmt(ends)}" size="{shape.r:.6g}" {common}/>'
    if isinstance(shape, scenes.Box):
        pos = np.subtract(shape.centre, origin)
        return (f'<geom type="box" pos="{_fmt(pos)}" size="{_fmt(shape.half)}" '
                f'euler="0 0 {shape.yaw:.6g}" {common}/>')
    angles = np.linspace(0, 2 * np.pi, _FRUSTUM_SIDES, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    centre = np.array([shape.x, shape.y]) - origin[:2]
    vertices = [np.column_stack([centre + r * ring, np.full(len(ring), z - origin[2])])
                for z, r in ((shape.z0, shape.r0), (shape.z1, shape.r1))]
    assets.append(f'<mesh name="{name}" vertex="{_fmt(np.concatenate(vertices))}"/>')
    return f'<geom type="mesh" mesh="{name}" {common}/>'


def scene_mjcf(scene: scenes.Scene, max_width: float = GRIPPER_MAX_WIDTH) -> str:
    """The MJCF model (a string, no files) of a scene and the gripper, hand at the origin."""
    assets: list[str] = []
    bodies: list[str] = []
    parts = np.array(scene.owners)
    for obj, kind in enumerate(scene.kinds):
        own = np.flatnonzero(parts == obj)
        origin = np.mean([scene.parts[i].shape.bound()[0] for i in own], axis=0)
        origin[2] = 0.0
        volumes = {i: _volume(scene.parts[i].shape) for i in own}
        geoms = []
        for i in own:
            part = scene.parts[i]
            group = [j for j in own if scene.parts[j].graspable == part.graspable]
            mass = MASSES[kind][int(part.graspable)] * volumes[i] / sum(volumes[j] for j in group)
            geoms.append(_geom(f"part{i}", part.shape, origin, mass,
                               _mean_colour(part.albedo), assets))
        bodies.append(f'<body name="object{obj}" pos="{_fmt(origin)}"><freejoint/>'
                      + "".join(geoms) + "</body>")
    t, w, length = PAD
    half = max_width / 2
    pad_z = TIP - length / 2
    palm_z = TIP - length - PALM / 2
    fingers = "".join(
        f'<body name="finger{k}" gravcomp="1">'
        f'<joint name="finger{k}" type="slide" axis="{sign} 0 0" '
        f'range="0 {half:.6g}" damping="20" armature="0.01" '
        f'solreflimit="0.004 1"/>'
        f'<geom name="pad{k}" type="box" pos="{sign * t / 2:.6g} 0 {pad_z:.6g}" '
        f'size="{t / 2:.6g} {w / 2:.6g} {length / 2:.6g}" mass="0.05" '
        f'friction="{PAD_FRICTION} 0.01 0.0001" group="{_GRIPPER_GROUP}" '
        f'rgba="0.25 0.25 0.28 1"/></body>'
        for k, sign in ((0, 1), (1, -1)))
    table = _mean_colour(scene.table)
    return f"""<mujoco model="grasp">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"
          iterations="100" ls_iterations="20"/>
  <default>
    <geom condim="4" friction="{OBJECT_FRICTION} 0.005 0.0001" solref="0.004 1"
          solimp="0.95 0.99 0.001"/>
  </default>
  <asset>{"".join(assets)}</asset>
  <worldbody>
    <geom name="table" type="plane" size="1 1 0.01" group="{_TABLE_GROUP}"
          pos="0 0 {-_TABLE_MARGIN}" margin="{_TABLE_MARGIN}"
          friction="{TABLE_FRICTION} 0.005 0.0001" rgba="{_fmt(table)} 1"/>
    {"".join(bodies)}
    <body name="target" mocap="true"/>
    <body name="hand" gravcomp="1"><freejoint/>
      <geom name="palm" type="box" pos="0 0 {palm_z:.6g}" mass="0.4"
            size="{half + t:.6g} {w / 2:.6g} {PALM / 2:.6g}" group="{_GRIPPER_GROUP}"
            rgba="0.6 0.6 0.62 1"/>
      {fingers}
    </body>
  </worldbody>
  <equality><weld body1="hand" body2="target" solref="0.005 1"/></equality>
  <contact><exclude body1="finger0" body2="finger1"/></contact>
  <actuator>
    <position name="close0" joint="finger0" kp="3000" ctrlrange="{-_SQUEEZE:.6g} {half:.6g}"
              forcerange="-{GRIP_FORCE} {GRIP_FORCE}"/>
    <position name="close1" joint="finger1" kp="3000" ctrlrange="{-_SQUEEZE:.6g} {half:.6g}"
              forcerange="-{GRIP_FORCE} {GRIP_FORCE}"/>
  </actuator>
</mujoco>"""


_UP = np.array([0.0, 0.0, 1.0])
#: A surface whose normal is this close to horizontal (|z| below it) is a side.
_SIDE = 0.5


def _horizontal(vector: np.ndarray) -> np.ndarray | None:
    flat = np.array([vector[0], vector[1], 0.0])
    norm = np.linalg.norm(flat)
    return flat / norm if norm > 1e-9 else None


def _across(shape: scenes.Primitive, point: np.ndarray, fallback: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, float]:
    """For a top-down grasp of ``shape`` near ``point``: the point on its centre line, the
    horizontal closing direction across its narrow side and its width along that."""
    if isinstance(shape, scenes.Capsule):
        a, b = np.array(shape.a), np.array(shape.b)
        f = float(np.clip((point - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0))
        along = _horizontal(b - a)
        closing = fallback if along is None else np.cross(along, _UP)
        return a + f * (b - a), closing, 2 * shape.r
    if isinstance(shape, scenes.Box):
        c, s = np.cos(shape.yaw), np.sin(shape.yaw)
        axes = (np.array([c, s, 0.0]), np.array([-s, c, 0.0]))
        narrow = int(shape.half[1] < shape.half[0])
        centre = np.array(shape.centre)
        on_line = point - ((point - centre) @ axes[narrow]) * axes[narrow]
        return on_line, axes[narrow], 2 * shape.half[narrow]
    return np.array([shape.x, shape.y, point[2]]), fallback, 2 * max(shape.r0, shape.r1)


def pose_at_pixel(scene: scenes.Scene, camera: scenes.Camera, u: float, v: float,
                  max_width: float = GRIPPER_MAX_WIDTH) -> GraspPose:
    """The geometry-only grasp for the pick at pixel (u, v) (integer pixel indices, as
    ``picks.GraspPoint``), from the part that pixel shows:

    - the side of an upright part (a frustum: a bottle's neck, a mug's body): from the side,
      horizontally along its inward normal at the hit, closing around it;
    - anything else: from straight above, onto the top of what stands over the point of the
      part's centre line nearest the hit (a handle's top), closing across that top part (a
      rod's axis, a box's short side; a frustum any way: the camera's right);
    - the table: there, from above, wide open.

    The opening is the part's width plus WIDTH_MARGIN, at most ``max_width``."""
    dirs, _ = camera.directions(np.array([u + 0.5]), np.array([v + 0.5]))
    hit = scenes.cast(scene, camera.centre, dirs)
    point, part, normal = hit.point[0], int(hit.part[0]), hit.normal[0]
    if not np.all(np.isfinite(point)):
        raise ValueError(f"pixel ({u}, {v}) sees nothing: no grasp there")
    right = _horizontal(camera.rotation[0])
    fallback = right if right is not None else np.array([1.0, 0.0, 0.0])
    approach, closing, width = -_UP, fallback, max_width
    shape = scene.parts[part].shape if part >= 0 else None
    inward = _horizontal(-normal)
    if isinstance(shape, scenes.Frustum) and abs(normal[2]) < _SIDE and inward is not None:
        approach, closing = inward, np.cross(inward, _UP)
        width = 2 * max(shape.r0, shape.r1)
    elif shape is not None:
        centre, closing, width = _across(shape, point, fallback)
        top = scenes.cast(scene, np.array([centre[0], centre[1], 1.0]), -_UP)
        point, part = top.point[0], int(top.part[0])
        if part >= 0:
            _, closing, width = _across(scene.parts[part].shape, point, fallback)
    rotation = np.column_stack([closing, np.cross(approach, closing), approach])
    return GraspPose(point, rotation, float(min(width + WIDTH_MARGIN, max_width)))


def part_image(scene: scenes.Scene, camera: scenes.Camera) -> np.ndarray:
    """(H, W) index of the part each pixel shows (-1: the table), by the renderer's rays."""
    origins, directions, _ = camera.rays()
    return scenes.cast(scene, origins, directions).part.reshape(camera.height, camera.width)


def centroid_pick(scene: scenes.Scene, camera: scenes.Camera, parts: np.ndarray,
                  max_width: float = GRIPPER_MAX_WIDTH) -> tuple[int, int] | None:
    """The geometry-only planner's pick (u, v): the centroid of an object's visible pixels
    (its own pixel nearest the centroid, when that falls off it), for the largest visible
    object whose grasp there fits the gripper, else the largest (None: no object seen)."""
    owners = np.array((*scene.owners, -1))  # index -1 (the table) -> owner -1
    objects = owners[parts]
    candidates = []
    for obj in range(len(scene.kinds)):
        vs, us = np.nonzero(objects == obj)
        if len(us) == 0:
            continue
        nearest = int(np.argmin((us - us.mean()) ** 2 + (vs - vs.mean()) ** 2))
        u, v = int(us[nearest]), int(vs[nearest])
        fits = pose_at_pixel(scene, camera, u, v, np.inf).width <= max_width
        candidates.append((fits, len(us), -obj, (u, v)))
    return max(candidates)[3] if candidates else None


def random_pick(parts: np.ndarray, rng: np.random.Generator) -> tuple[int, int] | None:
    """A pixel drawn uniformly from those showing an object (None: no object seen)."""
    vs, us = np.nonzero(parts >= 0)
    if len(us) == 0:
        return None
    k = int(rng.integers(len(us)))
    return int(us[k]), int(vs[k])


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate (95% for z = 1.96): unlike the normal
    approximation it stays inside [0, 1] and is not empty at 0 or n successes."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    scale = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / scale
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / scale
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def summarize(outcomes: list[Outcome]) -> dict:
    """Success rate with its 95% Wilson interval, the share of grasps whose grip was on a
    graspable part, the median slip of the grasps that held, the count, failures by
    cause."""
    n = len(outcomes)
    wins = sum(o.success for o in outcomes)
    low, high = wilson_interval(wins, n)
    slips = [o.slip for o in outcomes if o.held is not None]
    return {"rate": wins / n if n else float("nan"), "ci_low": low, "ci_high": high,
            "on_part": sum(o.on_part is True for o in outcomes) / n if n else float("nan"),
            "slip": float(np.median(slips)) if slips else float("nan"),
            "n": n, "causes": {c: sum(o.cause == c for o in outcomes) for c in CAUSES}}


def _quat(rotation: np.ndarray) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=np.float64).ravel())
    return quat


def _orthonormal(rotation: np.ndarray) -> np.ndarray:
    """The nearest rotation (a frame read from noisy data need not be exactly one)."""
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape != (3, 3) or not np.all(np.isfinite(rotation)):
        raise ValueError(f"grasp rotation must be a finite 3x3 matrix, got {rotation!r}")
    u, _, vt = np.linalg.svd(rotation)
    if np.linalg.det(u @ vt) < 0:
        raise ValueError("grasp rotation is a reflection, not a right-handed frame")
    return u @ vt


class GraspSimulator:
    """One scene in MuJoCo; :meth:`execute` runs grasps on it, each from the same start."""

    def __init__(self, scene: scenes.Scene, max_width: float = GRIPPER_MAX_WIDTH) -> None:
        if max_width <= 0:
            raise ValueError(f"gripper max width must be positive, got {max_width:g}")
        self.scene = scene
        self.max_width = max_width
        self.model = m = mujoco.MjModel.from_xml_string(scene_mjcf(scene, max_width))
        self.data = mujoco.MjData(m)

        def ident(kind: mujoco.mjtObj, name: str) -> int:
            return mujoco.mj_name2id(m, kind, name)

        geom, body = mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_BODY
        self._pads = (ident(geom, "pad0"), ident(geom, "pad1"))
        self._gripper = set(np.flatnonzero(m.geom_group == _GRIPPER_GROUP).tolist())
        self._objects = [ident(body, f"object{k}") for k in range(len(scene.kinds))]
        object_of = {b: k for k, b in enumerate(self._objects)}
        self._geom_object = np.array([object_of.get(int(b), -1) for b in m.geom_bodyid])
        self._geom_graspable = np.zeros(m.ngeom, bool)
        for i, part in enumerate(scene.parts):
            self._geom_graspable[ident(geom, f"part{i}")] = part.graspable
        self._hand = ident(body, "hand")
        self._hand_q = int(m.jnt_qposadr[m.body_jntadr[self._hand]])
        self._fingers = [int(m.jnt_qposadr[ident(mujoco.mjtObj.mjOBJ_JOINT, f"finger{k}")])
                         for k in range(2)]
        #: The simulation state (qpos) when the fingers have closed (or the approach
        #: stopped), and at the end: what the bench draws.
        self.states: dict[str, np.ndarray] = {}

    def closing_depth(self, position: np.ndarray, rotation: np.ndarray, width: float
                      ) -> float:
        """How far beyond the surface point the pads close: DEPTH, less where a fingertip
        or the palm would come nearer than TABLE_CLEARANCE to the table."""
        t, w, length = PAD
        corners = [(sx * (width / 2 + t), sy * w / 2, TIP) for sx in (-1, 1) for sy in (-1, 1)]
        corners += [(sx * (self.max_width / 2 + t), sy * w / 2, z) for sx in (-1, 1)
                    for sy in (-1, 1) for z in (TIP - length, TIP - length - PALM)]
        lowest = float(np.min(position[2] + np.array(corners) @ rotation[2]))
        down = -rotation[2, 2]  # how far each metre of depth lowers the hand
        return DEPTH if down <= 1e-9 else min(DEPTH, (lowest - TABLE_CLEARANCE) / down)

    def _object_under(self, position: np.ndarray, approach: np.ndarray) -> int | None:
        """The object whose surface is at the grasp point: met by a short ray along the
        approach from just before it."""
        geom = np.array([-1], dtype=np.int32)
        groups = np.zeros(6, np.uint8)
        groups[_OBJECT_GROUP] = 1
        dist = mujoco.mj_ray(self.model, self.data, position - _UNDER * approach, approach,
                             groups, 0, -1, geom)
        if dist < 0 or dist > 3 * _UNDER or geom[0] < 0:
            return None
        return int(self._geom_object[geom[0]])

    def _gripper_contacts(self) -> list[tuple[int, int, float]]:
        """(gripper geom, other geom, normal force) of every contact of the gripper with
        something else."""
        d = self.data
        force = np.zeros(6)
        out = []
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g2 in self._gripper:
                g1, g2 = g2, g1
            if g1 in self._gripper and g2 not in self._gripper:
                mujoco.mj_contactForce(self.model, d, i, force)
                out.append((g1, g2, float(force[0])))
        return out

    def _clear(self) -> bool:
        return sum(f for _, _, f in self._gripper_contacts()) <= COLLISION_FORCE

    def _move(self, start: np.ndarray, end: np.ndarray, seconds: float,
              ctrl: Callable[[float], float] | None = None, check: bool = False) -> bool:
        """Drive the hand's mocap target in a straight line (and the finger targets by
        ``ctrl`` of the fraction done); with ``check``, stop (False) at a collision."""
        n = max(1, round(seconds / TIMESTEP))
        d = self.data
        for i in range(1, n + 1):
            d.mocap_pos[0] = start + i / n * (end - start)
            if ctrl is not None:
                d.ctrl[:] = ctrl(i / n)
            mujoco.mj_step(self.model, d)
            if check and not self._clear():
                return False
        return True

    def _grip(self) -> tuple[int | None, bool | None, set[int]]:
        """The object the pads press on most, whether that grip is mostly (by force) on
        graspable parts, and the objects touching both pads."""
        force: dict[int, float] = {}
        on_part: dict[int, float] = {}
        pads: dict[int, set[int]] = {}
        for pad, geom, f in self._gripper_contacts():
            obj = int(self._geom_object[geom])
            if pad in self._pads and obj >= 0:
                force[obj] = force.get(obj, 0.0) + f
                on_part[obj] = on_part.get(obj, 0.0) + f * self._geom_graspable[geom]
                pads.setdefault(obj, set()).add(pad)
        both = {obj for obj, touching in pads.items() if len(touching) == 2}
        if not force:
            return None, None, both
        touched = max(force, key=force.__getitem__)
        return touched, bool(on_part[touched] > 0.5 * force[touched]), both

    def _com_in_hand(self, body: int) -> np.ndarray:
        d = self.data
        return d.xmat[self._hand].reshape(3, 3).T @ (d.xipos[body] - d.xpos[self._hand])

    def execute(self, grasp: GraspPose) -> Outcome:
        """Pre-grasp, approach along z, close along x, lift LIFT, hold HOLD: the outcome."""
        m, d = self.model, self.data
        rotation = _orthonormal(grasp.rotation)
        position = np.asarray(grasp.position, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(position)) and np.isfinite(grasp.width)):
            raise ValueError("grasp position and width must be finite")
        width = float(np.clip(grasp.width, 0.0, self.max_width))
        approach = rotation[:, 2]
        mujoco.mj_resetData(m, d)
        mujoco.mj_forward(m, d)
        target = self._object_under(position, approach)
        close_at = position + self.closing_depth(position, rotation, width) * approach
        start = close_at - PRE_GRASP * approach
        quat = _quat(rotation)
        d.qpos[self._hand_q:self._hand_q + 3] = d.mocap_pos[0] = start
        d.qpos[self._hand_q + 3:self._hand_q + 7] = d.mocap_quat[0] = quat
        d.qpos[self._fingers] = d.ctrl[:] = width / 2
        mujoco.mj_forward(m, d)

        if not self._clear() or not self._move(start, close_at, PRE_GRASP / SPEED,
                                               check=True):
            self.states = {"grasp": d.qpos.copy(), "end": d.qpos.copy()}
            return Outcome(False, "collided", target, None, None, None, 0.0, 0.0)
        self._move(close_at, close_at, CLOSE_TIME,
                   ctrl=lambda f: width / 2 - f * (width / 2 + _SQUEEZE))
        self._move(close_at, close_at, SETTLE_TIME, ctrl=lambda f: -_SQUEEZE)
        self.states = {"grasp": d.qpos.copy()}
        touched, on_part, _ = self._grip()
        if touched is None:
            self.states["end"] = d.qpos.copy()
            return Outcome(False, "missed", target, None, None, None, 0.0, 0.0)
        body = self._objects[touched]
        com, in_hand = d.xipos[body][2], self._com_in_hand(body)
        top = close_at + np.array([0.0, 0.0, LIFT])
        self._move(close_at, top, LIFT / SPEED)
        self._move(top, top, HOLD)
        self.states["end"] = d.qpos.copy()
        lifted = float(d.xipos[body][2] - com)
        slip = float(np.linalg.norm(self._com_in_hand(body) - in_hand))
        held = touched if touched in self._grip()[2] and lifted >= MIN_LIFT else None
        cause = "slipped" if held is None else "wrong_object" if held != target else None
        if any(d.warning[w].number for w in _DIVERGED):
            held, cause = None, "unstable"
        return Outcome(cause is None, cause, target, touched, held, on_part, lifted, slip)

    def render(self, camera: scenes.Camera, qpos: np.ndarray | None = None,
               light: tuple[float, float, float] = (0.3, -0.4, 0.87)) -> np.ndarray:
        """RGB uint8 view of the simulated scene (at ``qpos``, default the current state)
        from ``camera``, ray cast with MuJoCo: flat part colours, one light. For pictures
        of executed grasps (physics needs no rendering)."""
        m, d = self.model, self.data
        if qpos is not None:
            d.qpos[:] = qpos
            d.mocap_pos[0] = d.qpos[self._hand_q:self._hand_q + 3]
            d.mocap_quat[0] = d.qpos[self._hand_q + 3:self._hand_q + 7]
        mujoco.mj_kinematics(m, d)
        us, vs = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
        dirs, _ = camera.directions(us.ravel(), vs.ravel())
        n = len(dirs)
        geom = np.zeros(n, np.int32)
        dist = np.zeros(n)
        normal = np.zeros((n, 3))
        mujoco.mj_multiRay(m, d, camera.centre.astype(np.float64), dirs.ravel(), None, 1, -1,
                           geom, dist, normal.ravel(), n, 10.0)
        rgb = np.where((geom >= 0)[:, None], m.geom_rgba[geom, :3], 1.0)
        towards = np.asarray(light) / np.linalg.norm(light)
        shade = 0.45 + 0.55 * np.clip(np.abs(normal @ towards), 0.0, 1.0)
        image = (rgb * shade[:, None]).reshape(camera.height, camera.width, 3)
        return np.clip(np.round(image * 255), 0, 255).astype(np.uint8)
