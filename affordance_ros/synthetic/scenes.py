"""Synthetic tabletop scenes with a ground-truth graspable mask, for the demo bag and tests.

A small numpy ray caster: a textured table plane and household objects built from a few
analytic primitives (vertical frusta, capsules, boxes) seen by a pinhole camera looking down
at the table. Because every pixel is a ray hit, the colour image, the metric depth and the
mask of graspable parts (handles, necks) come from one geometry and agree exactly.
Non-graspable parts carry distracting textures and printed logos, so a feature-norm scorer
that likes texture is pulled away from the handles (their colours: :mod:`.textures`).
Everything is drawn here (no image files) and deterministic from a seed.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from itertools import pairwise

import cv2
import numpy as np

from ..learn.metrics import Rod
from .textures import (
    BRANDS,
    BRIGHT,
    HANDLE,
    Albedo,
    busy,
    checker,
    handle_look,
    logo,
    plain,
    stripes,
    wood,
)

OBJECT_KINDS = ("mug", "pan", "hammer", "bottle", "spatula")
#: Camera height above the table (m), pitch below the horizon (rad), horizontal field of view.
CAMERA_HEIGHT = 0.42
CAMERA_PITCH = np.deg2rad(52.0)
HORIZONTAL_FOV = np.deg2rad(62.0)
_BIG = np.float64(1e9)  # "no hit"


@dataclass(frozen=True)
class Hits:
    """Ray hits of one primitive: distance (``_BIG`` on a miss), unit normal, texture (s, t)."""

    t: np.ndarray
    normal: np.ndarray
    s: np.ndarray
    v: np.ndarray


def _safe(d: np.ndarray) -> np.ndarray:
    return np.where(np.abs(d) < 1e-12, 1e-12, d)


@dataclass(frozen=True)
class Frustum:
    """A vertical cone frustum (cylinder when r0 == r1) standing on (x, y), with a top cap."""

    x: float
    y: float
    z0: float
    z1: float
    r0: float
    r1: float
    facing: float = 0.0  # angle (rad) of the texture seam, so logos face the camera

    def bound(self) -> tuple[np.ndarray, float]:
        half = (self.z1 - self.z0) / 2
        return np.array([self.x, self.y, self.z0 + half]), float(np.hypot(max(self.r0, self.r1),
                                                                          half))

    def intersect(self, o: np.ndarray, d: np.ndarray) -> Hits:
        k = (self.r1 - self.r0) / (self.z1 - self.z0)
        ox, oy = o[:, 0] - self.x, o[:, 1] - self.y
        w = self.r0 + k * (o[:, 2] - self.z0)
        dw = k * d[:, 2]
        a = d[:, 0] ** 2 + d[:, 1] ** 2 - dw ** 2
        b = 2 * (ox * d[:, 0] + oy * d[:, 1] - w * dw)
        c = ox ** 2 + oy ** 2 - w ** 2
        disc = b * b - 4 * a * c
        root = np.sqrt(np.maximum(disc, 0))
        t = np.full(len(o), _BIG)
        for sign in (1.0, -1.0):  # far root first, so the near one overwrites it
            cand = (-b - sign * root) / (2 * _safe(a))
            z = o[:, 2] + cand * d[:, 2]
            ok = (disc >= 0) & (cand > 1e-6) & (z >= self.z0) & (z <= self.z1) & (cand < t)
            t = np.where(ok, cand, t)
        cap_t = (self.z1 - o[:, 2]) / _safe(d[:, 2])
        cx, cy = ox + cap_t * d[:, 0], oy + cap_t * d[:, 1]
        cap = (cap_t > 1e-6) & (cx ** 2 + cy ** 2 <= self.r1 ** 2) & (cap_t < t)
        t = np.where(cap, cap_t, t)
        p = o + np.minimum(t, 1e3)[:, None] * d
        px, py = p[:, 0] - self.x, p[:, 1] - self.y
        radius = self.r0 + k * (p[:, 2] - self.z0)
        normal = np.stack([px, py, -k * radius], axis=1)
        normal[cap] = (0.0, 0.0, 1.0)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        angle = np.mod(np.arctan2(py, px) - self.facing + np.pi, 2 * np.pi) / (2 * np.pi)
        s = np.where(cap, 0.5 + px / (2 * self.r1), angle)
        v = np.where(cap, 0.5 - py / (2 * self.r1), (self.z1 - p[:, 2]) / (self.z1 - self.z0))
        return Hits(t, normal, s, v)


@dataclass(frozen=True)
class Capsule:
    """A rounded rod from a to b (handles); s runs along the axis, v around it."""

    a: tuple[float, float, float]
    b: tuple[float, float, float]
    r: float

    def bound(self) -> tuple[np.ndarray, float]:
        a, b = np.array(self.a), np.array(self.b)
        return (a + b) / 2, float(np.linalg.norm(b - a) / 2 + self.r)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> Hits:
        a, b = np.array(self.a), np.array(self.b)
        ba = b - a
        oa = o - a
        baba = ba @ ba
        bard = d @ ba
        baoa = oa @ ba
        rdoa = np.einsum("ij,ij->i", d, oa)
        oaoa = np.einsum("ij,ij->i", oa, oa)
        qa = baba - bard * bard
        qb = baba * rdoa - baoa * bard
        qc = baba * oaoa - baoa * baoa - self.r ** 2 * baba
        h = qb * qb - qa * qc
        t = np.full(len(o), _BIG)
        body = (-qb - np.sqrt(np.maximum(h, 0))) / _safe(qa)
        y = baoa + body * bard
        on_body = (h >= 0) & (y > 0) & (y < baba) & (body > 1e-6)
        t = np.where(on_body, body, t)
        oc = np.where((y <= 0)[:, None], oa, o - b)
        sb = np.einsum("ij,ij->i", d, oc)
        sc = np.einsum("ij,ij->i", oc, oc) - self.r ** 2
        sh = sb * sb - sc
        cap = (h >= 0) & ~on_body & (sh > 0)
        cap_t = -sb - np.sqrt(np.maximum(sh, 0))
        t = np.where(cap & (cap_t > 1e-6), cap_t, t)
        p = o + np.minimum(t, 1e3)[:, None] * d
        pa = p - a
        along = np.clip((pa @ ba) / baba, 0.0, 1.0)
        normal = (pa - along[:, None] * ba) / self.r
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        return Hits(t, normal, along, 0.5 + 0.5 * normal[:, 2])


@dataclass(frozen=True)
class Box:
    """A box lying on the table, turned by ``yaw`` about the vertical; s, v span its top."""

    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float

    def bound(self) -> tuple[np.ndarray, float]:
        return np.array(self.centre), float(np.linalg.norm(self.half))

    def intersect(self, o: np.ndarray, d: np.ndarray) -> Hits:
        c, sn = np.cos(self.yaw), np.sin(self.yaw)
        rot = np.array([[c, sn, 0.0], [-sn, c, 0.0], [0.0, 0.0, 1.0]])  # world -> local
        lo = (o - np.array(self.centre)) @ rot.T
        ld = d @ rot.T
        half = np.array(self.half)
        inv = 1.0 / _safe(ld)
        t1, t2 = (-half - lo) * inv, (half - lo) * inv
        near, far = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near, t_far = near.max(axis=1), far.min(axis=1)
        hit = (t_near <= t_far) & (t_near > 1e-6)
        t = np.where(hit, t_near, _BIG)
        axis = near.argmax(axis=1)
        local_n = np.zeros_like(lo)
        local_n[np.arange(len(o)), axis] = -np.sign(ld[np.arange(len(o)), axis])
        p = lo + np.minimum(t, 1e3)[:, None] * ld
        return Hits(t, local_n @ rot, 0.5 + p[:, 0] / (2 * half[0]),
                    0.5 + p[:, 1] / (2 * half[1]))


Primitive = Frustum | Capsule | Box


@dataclass(frozen=True)
class Part:
    """A primitive with its look and whether it is where a hand or gripper should hold."""

    shape: Primitive
    albedo: Albedo
    graspable: bool
    shine: float = 0.0  # specular weight (metal, glazed ceramic)


# -- objects -----------------------------------------------------------------------------------
def _toward(x: float, y: float, camera_xy: tuple[float, float]) -> float:
    return float(np.arctan2(camera_xy[1] - y, camera_xy[0] - x))


def mug(rng, x, y) -> list[Part]:
    r, h = rng.uniform(0.040, 0.050), rng.uniform(0.085, 0.105)
    face = _toward(x, y, (0.0, 0.0))
    side = face + rng.choice([-1, 1]) * rng.uniform(np.deg2rad(70), np.deg2rad(110))
    out = np.array([np.cos(side), np.sin(side), 0.0])
    centre = np.array([x, y, 0.0]) + out * r + np.array([0, 0, 0.52 * h])
    arc, tube = 0.30 * h, rng.uniform(0.012, 0.015)
    angles = np.linspace(-np.pi / 2, np.pi / 2, 9)
    pts = [centre + out * arc * np.cos(a) * 1.25 + np.array([0, 0, arc * np.sin(a)])
           for a in angles]
    handle = handle_look(rng)
    parts = [Part(Frustum(x, y, 0.0, h, r * 0.92, r, facing=face), busy(rng), False, 0.4)]
    parts += [Part(Capsule(tuple(p), tuple(q), tube), handle, True, 0.4)
              for p, q in pairwise(pts)]
    return parts


def bottle(rng, x, y) -> list[Part]:
    r, h = rng.uniform(0.032, 0.040), rng.uniform(0.10, 0.12)
    face = _toward(x, y, (0.0, 0.0))
    neck_r, neck_h = r * 0.42, rng.uniform(0.06, 0.075)
    glass = HANDLE[int(rng.integers(len(HANDLE)))]
    return [
        Part(Frustum(x, y, 0.0, h, r, r, facing=face), busy(rng), False, 0.6),
        Part(Frustum(x, y, h, h + 0.03, r, neck_r), plain(glass), False, 0.6),
        Part(Frustum(x, y, h + 0.03, h + 0.03 + neck_h, neck_r, neck_r * 0.95), plain(glass),
             True, 0.6),
        Part(Frustum(x, y, h + 0.03 + neck_h, h + 0.045 + neck_h, neck_r * 1.1, neck_r * 1.1),
             plain(BRIGHT[int(rng.integers(len(BRIGHT)))]), False, 0.2),
    ]


def _along(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw), np.sin(yaw), 0.0])


def pan(rng, x, y) -> list[Part]:
    r, h = rng.uniform(0.065, 0.08), 0.04
    yaw = rng.uniform(0, 2 * np.pi)
    start = np.array([x, y, 0.032]) + _along(yaw) * (r + 0.005)
    end = start + _along(yaw) * rng.uniform(0.11, 0.13) + np.array([0, 0, 0.012])
    inside = logo(checker((48, 48, 52), (70, 70, 76), 14.0), str(rng.choice(BRANDS)),
                  BRIGHT[int(rng.integers(len(BRIGHT)))], (0.25, 0.75, 0.4, 0.6))
    return [Part(Frustum(x, y, 0.0, h, r * 0.85, r), inside, False, 0.5),
            Part(Capsule(tuple(start), tuple(end), 0.013), handle_look(rng), True, 0.2)]


def hammer(rng, x, y) -> list[Part]:
    yaw = rng.uniform(0, 2 * np.pi)
    length, rod = rng.uniform(0.16, 0.19), 0.014
    a = np.array([x, y, rod]) - _along(yaw) * length / 2
    b = a + _along(yaw) * length
    head = b + _along(yaw) * 0.012
    metal = logo(stripes((150, 155, 160), (110, 115, 120), 10.0, along_s=False),
                 str(rng.choice(BRANDS)), (200, 30, 30), (0.2, 0.8, 0.3, 0.7))
    return [Part(Capsule(tuple(a), tuple(b), rod), handle_look(rng), True, 0.1),
            Part(Box((head[0], head[1], 0.018), (0.016, 0.05, 0.016), yaw), metal, False,
                 0.9)]


def spatula(rng, x, y) -> list[Part]:
    yaw = rng.uniform(0, 2 * np.pi)
    a = np.array([x, y, 0.011]) - _along(yaw) * 0.08
    b = a + _along(yaw) * 0.11
    blade = b + _along(yaw) * 0.045
    c1, c2 = (BRIGHT[i] for i in rng.choice(len(BRIGHT), 2, replace=False))
    look = logo(stripes(c1, c2, 7.0, along_s=False), str(rng.choice(BRANDS)), (250, 250, 250),
                (0.15, 0.85, 0.35, 0.65))
    return [Part(Capsule(tuple(a), tuple(b), 0.011), handle_look(rng), True, 0.2),
            Part(Box((blade[0], blade[1], 0.004), (0.045, 0.035, 0.004), yaw), look, False, 0.3)]


_BUILDERS = {"mug": mug, "pan": pan, "hammer": hammer, "bottle": bottle, "spatula": spatula}
#: Where objects may stand (x0, x1, y0, y1 in metres on the table): fully inside the view.
TABLE_AREA = (-0.19, 0.19, 0.17, 0.60)
#: Tall objects stand within this distance of the near edge of that area, so they fit the frame.
_STANDING_DEPTH = 0.2


@dataclass(frozen=True)
class Scene:
    """Objects on a table, with the table's look; ``owners[i]`` is the index in ``kinds`` of
    the object that ``parts[i]`` belongs to (a simulator moves an object's parts as one)."""

    kinds: tuple[str, ...]
    parts: tuple[Part, ...]
    table: Albedo
    owners: tuple[int, ...]


def _footprint(parts: list[Part]) -> np.ndarray:
    """(N, 3) discs x, y, radius on the table covering the parts (for placement)."""
    discs = []
    for part in parts:
        shape = part.shape
        if isinstance(shape, Frustum):
            discs.append((shape.x, shape.y, max(shape.r0, shape.r1)))
        elif isinstance(shape, Box):
            discs.append((*shape.centre[:2], float(np.hypot(*shape.half[:2]))))
        else:
            for f in np.linspace(0, 1, 6):
                x, y, _ = np.array(shape.a) + f * (np.array(shape.b) - np.array(shape.a))
                discs.append((x, y, shape.r))
    return np.array(discs, dtype=float)


def _fits(discs: np.ndarray, placed: list[np.ndarray]) -> bool:
    x0, x1, y0, y1 = TABLE_AREA
    x, y, r = discs.T
    if np.any(x - r < x0) or np.any(x + r > x1) or np.any(y - r < y0) or np.any(y + r > y1):
        return False
    for other in placed:
        gap = np.hypot(discs[:, None, 0] - other[None, :, 0], discs[:, None, 1] - other[None, :, 1])
        if np.any(gap < discs[:, None, 2] + other[None, :, 2] + 0.01):
            return False
    return True


def random_scene(rng: np.random.Generator, n_objects: int = 3, tries: int = 300) -> Scene:
    """Up to ``n_objects`` different objects placed without overlap, each with random
    textures and handle looks (a kind that finds no free spot is left out)."""
    kinds: list[str] = []
    parts: list[Part] = []
    owners: list[int] = []
    placed: list[np.ndarray] = []
    x0, x1, y0, y1 = TABLE_AREA
    for kind in rng.choice(OBJECT_KINDS, n_objects, replace=False):
        top = y0 + _STANDING_DEPTH if kind in ("mug", "bottle") else y1  # tall: keep in view
        for _ in range(tries):
            built = _BUILDERS[str(kind)](rng, float(rng.uniform(x0, x1)),
                                         float(rng.uniform(y0, top)))
            discs = _footprint(built)
            if _fits(discs, placed):
                owners += [len(kinds)] * len(built)
                kinds.append(str(kind))
                parts += built
                placed.append(discs)
                break
    cloth = [(222, 214, 196), (200, 206, 214), (180, 160, 130), (226, 226, 220)]
    c1 = cloth[int(rng.integers(len(cloth)))]
    c2 = tuple(int(v * 0.86) for v in c1)
    table = (checker(c1, c2, 18.0) if rng.random() < 0.5
             else wood(tuple(int(v * 0.8) for v in c1), rings=30.0,
                       seed=int(rng.integers(1 << 30))))
    return Scene(tuple(kinds), tuple(parts), table, tuple(owners))


# -- camera and rendering ----------------------------------------------------------------------
@dataclass(frozen=True)
class Camera:
    """Pinhole camera: intrinsics in pixels, pose as world->camera rotation and centre."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    rotation: np.ndarray  # (3, 3) rows = camera x (right), y (down), z (forward) in world
    centre: np.ndarray    # (3,) world position

    @property
    def k(self) -> list[float]:
        return [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]

    def rays(self, supersample: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World ray origins, unit directions and, per ray, camera-z per unit distance."""
        n = supersample
        us = (np.arange(self.width * n) + 0.5) / n
        vs = (np.arange(self.height * n) + 0.5) / n
        uu, vv = np.meshgrid(us, vs)
        dirs, zfac = self.directions(uu.reshape(-1), vv.reshape(-1))
        return np.broadcast_to(self.centre, dirs.shape), dirs, zfac

    def directions(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World unit directions of the rays through continuous pixel coordinates (pixel
        ``(col, row)``'s centre is ``(col + 0.5, row + 0.5)``) and camera-z per unit
        distance along each."""
        u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
        cam = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)],
                       axis=-1).reshape(-1, 3)
        norm = np.linalg.norm(cam, axis=1, keepdims=True)
        return (cam / norm) @ self.rotation, 1.0 / norm[:, 0]


def make_camera(width: int, height: int, x: float = 0.0, yaw: float = 0.0,
                pitch: float = CAMERA_PITCH, height_m: float = CAMERA_HEIGHT) -> Camera:
    """The camera above the table's near edge, looking along +y and down by ``pitch``."""
    f = width / 2 / np.tan(HORIZONTAL_FOV / 2)
    cz, sz = np.cos(pitch), np.sin(pitch)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, -sz, -cz], [0.0, cz, -sz]])
    cy_, sy_ = np.cos(yaw), np.sin(yaw)
    rot = rot @ np.array([[cy_, sy_, 0.0], [-sy_, cy_, 0.0], [0.0, 0.0, 1.0]])
    return Camera(width, height, float(f), float(f), width / 2, height / 2, rot,
                  np.array([x, 0.0, height_m]))


@dataclass(frozen=True)
class Lighting:
    """One directional light plus ambient, with a colour tint (white balance drift)."""

    direction: np.ndarray  # unit, towards the light
    ambient: float = 0.38
    strength: float = 0.75
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class SceneFrame:
    """One rendered view: what the camera sees and the truth behind it."""

    rgb: np.ndarray       # (H, W, 3) uint8, with sensor noise
    depth_mm: np.ndarray  # (H, W) uint16 millimetres along the optical axis, 0 = no return
    mask: np.ndarray      # (H, W) uint8, 255 where a graspable part is visible
    camera: Camera
    kinds: tuple[str, ...]
    scene: Scene | None = None  # the geometry it was drawn from


def graspable_rods(frame: SceneFrame) -> list[Rod]:
    """The exact geometry of the frame's graspable parts (seen or not) as rods in its
    camera's optical frame (x right, y down, z forward; metres): a capsule as it is, a
    frustum (a bottle neck) from its base to its top with both radii."""
    rotation, centre = frame.camera.rotation, frame.camera.centre

    def camera_point(point) -> tuple[float, float, float]:
        x, y, z = rotation @ (np.asarray(point, dtype=float) - centre)
        return float(x), float(y), float(z)

    rods = []
    for part in frame.scene.parts if frame.scene is not None else ():
        shape = part.shape
        if not part.graspable:
            continue
        if isinstance(shape, Capsule):
            rods.append(Rod(camera_point(shape.a), camera_point(shape.b), shape.r))
        elif isinstance(shape, Frustum):
            rods.append(Rod(camera_point((shape.x, shape.y, shape.z0)),
                            camera_point((shape.x, shape.y, shape.z1)), shape.r0, shape.r1))
        else:
            raise TypeError(f"a graspable {type(shape).__name__} has no rod geometry")
    return rods



@dataclass(frozen=True)
class Surface:
    """Where rays first meet the scene: world points (N, 3), unit normals (N, 3), part
    indices (N,) (-1: the table, or nothing, where the point is NaN)."""

    point: np.ndarray
    normal: np.ndarray
    part: np.ndarray


def cast(scene: Scene, origins: np.ndarray, directions: np.ndarray) -> Surface:
    """The first surfaces along rays (unit ``directions``), by the renderer's ray caster,
    so a pixel's ray meets exactly what that pixel shows."""
    o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).reshape(-1, 3))
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    o = np.ascontiguousarray(np.broadcast_to(o, d.shape))
    t, index, normal, *_ = _trace(scene.parts, o, d)
    point = np.where((t < 10.0)[:, None], o + np.minimum(t, 1e3)[:, None] * d, np.nan)
    return Surface(point, normal, index)


def _trace(parts: tuple[Part, ...], o: np.ndarray, d: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit over the table (index -1) and the parts: t, part index, normal, s, v."""
    n = len(o)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[:, 2] < -1e-9, -o[:, 2] / _safe(d[:, 2]), _BIG)
    index = np.full(n, -1)
    normal = np.tile([0.0, 0.0, 1.0], (n, 1))
    p = o + np.minimum(t, 1e3)[:, None] * d
    s, v = p[:, 0].copy(), p[:, 1].copy()
    for i, part in enumerate(parts):
        centre, radius = part.shape.bound()
        oc = o - centre
        b = np.einsum("ij,ij->i", oc, d)
        near = np.flatnonzero(b * b - (np.einsum("ij,ij->i", oc, oc) - radius ** 2) >= 0)
        if near.size == 0:
            continue
        hits = part.shape.intersect(o[near], d[near])
        closer = hits.t < t[near]
        idx = near[closer]
        t[idx] = hits.t[closer]
        index[idx] = i
        normal[idx] = hits.normal[closer]
        s[idx], v[idx] = hits.s[closer], hits.v[closer]
    return t, index, normal, s, v


def _shadowed(parts: tuple[Part, ...], points: np.ndarray, normal: np.ndarray,
              light: np.ndarray) -> np.ndarray:
    origins = points + normal * 2e-3
    t, index, *_ = _trace(parts, origins, np.broadcast_to(light, points.shape))
    return (index >= 0) & (t < 10.0)


def render(scene: Scene, camera: Camera, lighting: Lighting, rng: np.random.Generator,
           supersample: int = 2, noise: float = 2.5) -> SceneFrame:
    """Colour (supersampled, shaded, soft shadows, vignetting, sensor noise), depth, mask."""
    o, d, zfac = camera.rays(1)
    t, index, *_ = _trace(scene.parts, np.ascontiguousarray(o), d)
    depth = np.where(t < 10.0, t * zfac, 0.0).reshape(camera.height, camera.width)
    graspable = np.array([p.graspable for p in scene.parts] + [False])
    mask = np.where(graspable[index], 255, 0).astype(np.uint8).reshape(depth.shape)

    o, d, _ = camera.rays(supersample)
    t, index, normal, s, v = _trace(scene.parts, np.ascontiguousarray(o), d)
    points = o + np.minimum(t, 1e3)[:, None] * d
    albedo = np.empty((len(t), 3))
    table = index < 0
    albedo[table] = scene.table(s[table] * 4.0, v[table] * 4.0)
    shine = np.zeros(len(t))
    for i, part in enumerate(scene.parts):
        sel = index == i
        if sel.any():
            albedo[sel] = part.albedo(s[sel], v[sel])
            shine[sel] = part.shine
    light = lighting.direction / np.linalg.norm(lighting.direction)
    hh, ww = camera.height * supersample, camera.width * supersample
    shadow = _shadowed(scene.parts, points, normal, light).astype(np.float32).reshape(hh, ww)
    shadow = cv2.GaussianBlur(shadow, (0, 0), 1.5 * supersample).reshape(-1)
    lambert = np.clip(normal @ light, 0.0, 1.0) * (1.0 - 0.75 * shadow)
    half = light - d
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    specular = shine * np.clip(np.einsum("ij,ij->i", normal, half), 0, 1) ** 40 * (1 - shadow)
    colour = albedo * (lighting.ambient + lighting.strength * lambert)[:, None] + specular[:, None]
    colour = colour * np.asarray(lighting.tint)
    image = colour.reshape(hh, ww, 3).astype(np.float32)
    image = cv2.resize(image, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    yy, xx = np.mgrid[0:camera.height, 0:camera.width]
    r2 = ((xx - camera.cx) / camera.width) ** 2 + ((yy - camera.cy) / camera.height) ** 2
    image *= (1.0 - 0.35 * r2)[..., None]
    image = image * 255.0 + rng.normal(0.0, noise, image.shape)
    rgb = np.clip(np.round(image), 0, 255).astype(np.uint8)
    return SceneFrame(rgb, _sensor_depth(depth, rng), mask, camera, scene.kinds, scene)


def _sensor_depth(depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Millimetres as a structured-light sensor reports them: quantised, noisier with range,
    and holes where the surface jumps (edges give no return)."""
    valid = depth_m > 0
    mm = depth_m * 1000.0 + rng.normal(0.0, 1.0, depth_m.shape) * (depth_m ** 2) * 1.5
    padded = np.pad(depth_m, 1, mode="edge")
    jump = np.max([np.abs(depth_m - padded[1 + dy:padded.shape[0] - 1 + dy,
                                          1 + dx:padded.shape[1] - 1 + dx])
                   for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1))], axis=0)
    holes = (jump > 0.02) & (rng.random(depth_m.shape) < 0.6)
    out = np.where(valid & ~holes, np.round(mm), 0)
    return np.clip(out, 0, 65535).astype(np.uint16)


def sequence(seed: int, n_scenes: int = 3, frames_per_scene: int = 10, width: int = 320,
             height: int = 240, sweep: float = 1.0) -> Iterator[SceneFrame]:
    """Frames of ``n_scenes`` tabletop scenes, the camera sweeping sideways over each one
    (``sweep`` scales the motion: 1 = a slow hand-held pan, larger = distinct views) under
    slowly drifting light."""
    rng = np.random.default_rng(seed)
    for _ in range(n_scenes):
        scene = random_scene(rng, int(rng.integers(3, 5)))
        azimuth = rng.uniform(0, 2 * np.pi)
        elevation = rng.uniform(np.deg2rad(45), np.deg2rad(70))
        phase = rng.uniform(-1, 1)
        for f in range(frames_per_scene):
            a = (f / max(1, frames_per_scene - 1) - 0.5) * 2 if frames_per_scene > 1 else phase
            camera = make_camera(width, height, x=0.035 * sweep * a,
                                 yaw=np.deg2rad(-4.0 * sweep * a),
                                 pitch=CAMERA_PITCH + np.deg2rad(1.5 * np.sin(3 * a)))
            az = azimuth + 0.15 * a
            light = np.array([np.cos(az) * np.cos(elevation), np.sin(az) * np.cos(elevation),
                              np.sin(elevation)])
            warm = 0.04 * np.sin(2.0 * a + phase)
            lighting = Lighting(light, strength=0.75 * (1.0 + 0.1 * np.sin(1.7 * a + phase)),
                                tint=(1.0 + warm, 1.0, 1.0 - warm))
            yield render(scene, camera, lighting, rng)
