"""Pixel-precise picks and grasp proposals on analytic scenes with known answers: a capsule
handle drawn at a known angle (closing direction, width), one ray-cast with metric depth
(closing axis, width, approach against its true axis, radius and surface normal), tilted
planes, missing and partial depth, picks at the frame border; the grasp frame's rotation
and quaternion."""

from __future__ import annotations

import functools
import math
import warnings

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from quaternions import quaternion_matrix

from affordance_ros.core import grasps
from affordance_ros.core.geometry import FrameGeometry, Intrinsics, plan_geometry
from affordance_ros.core.grasps import (
    Grasp,
)
from affordance_ros.core.heatmap import normalise
from affordance_ros.core.picks import GraspPoint, pixel_picks
from affordance_ros.core.region import axis_difference, wrap_angle
from affordance_ros.synthetic import scenes

GEO = plan_geometry(240, 320, "full", 224)     # cells of 20 x 15 pixels
INTRINSICS = Intrinsics(300.0, 300.0, 160.0, 120.0)
GRIPPER_MAX_WIDTH, MARGIN = 0.08, 0.01   # a Franka Hand's opening, 1 cm of clearance
propose = functools.partial(grasps.propose, gripper_max_width=GRIPPER_MAX_WIDTH,
                            margin=MARGIN)


def _handle(angle_deg: float, thickness: int = 16, length: int = 90,
            centre: tuple[int, int] = (160, 120), geo: FrameGeometry = GEO
            ) -> tuple[np.ndarray, np.ndarray]:
    """A capsule mask at ``angle_deg`` (from +u towards +v) and the heatmap a scorer would
    give it: the mask blurred by a third of a cell, peak 1."""
    mask = np.zeros((geo.height, geo.width), np.uint8)
    a = math.radians(angle_deg)
    half = np.array([math.cos(a), math.sin(a)]) * length / 2
    c = np.array(centre, float)
    cv2.line(mask, tuple(np.round(c - half).astype(int)), tuple(np.round(c + half).astype(int)),
             255, thickness, cv2.LINE_AA)
    heat = cv2.GaussianBlur(mask.astype(np.float32) / 255, (0, 0), geo.cell_size / 3)
    return mask > 127, heat / heat.max()


def _zero_scores() -> np.ndarray:
    return np.zeros(GEO.grid)


def _check_frame(grasp: Grasp) -> None:
    """The stated convention: right-handed orthonormal frame, x = closing, z = approach,
    y = z x x, a unit quaternion with w >= 0 of that matrix, approach away from the camera."""
    rotation = grasp.rotation
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation[:, 0], grasp.closing, atol=1e-12)
    np.testing.assert_allclose(rotation[:, 2], grasp.approach, atol=1e-12)
    np.testing.assert_allclose(rotation[:, 1], np.cross(grasp.approach, grasp.closing),
                               atol=1e-9)
    assert np.linalg.norm(grasp.quaternion) == pytest.approx(1.0)
    assert grasp.quaternion[3] >= 0
    np.testing.assert_allclose(quaternion_matrix(grasp.quaternion), rotation, atol=1e-9)
    assert np.dot(grasp.approach, grasp.position) > 0   # facing away from the camera


# -- 2D grasps ----------------------------------------------------------------------------------
@pytest.mark.parametrize("angle", [0.0, 25.0, 60.0, 90.0, 135.0])
def test_fingers_close_across_a_capsule_handle(angle):
    mask, heat = _handle(angle)
    (grasp,) = propose(heat, pixel_picks(heat, _zero_scores(), GEO, 1), GEO)
    across = wrap_angle(math.radians(angle + 90))
    assert math.degrees(axis_difference(grasp.angle, across)) < 4.0
    assert -math.pi / 2 < grasp.angle <= math.pi / 2
    assert 14.0 <= grasp.width_px <= 20.0          # the handle is 16 px thick
    assert grasp.elongation > 2.0
    assert mask[round(grasp.v), round(grasp.u)]
    # the centre lies on the handle's axis line
    a = math.radians(angle)
    offset = (grasp.u - 160) * -math.sin(a) + (grasp.v - 120) * math.cos(a)
    assert abs(offset) < 1.5
    assert not grasp.has_3d and math.isnan(grasp.width) and np.isnan(grasp.position).all()


@pytest.mark.parametrize("angle", [15.0, 70.0, 120.0])
def test_the_same_at_640x480_where_the_shape_is_read_from_every_third_pixel(angle):
    geo = plan_geometry(480, 640, "full", 224)
    mask, heat = _handle(angle, thickness=32, length=180, centre=(320, 240), geo=geo)
    (grasp,) = propose(heat, pixel_picks(heat, np.zeros(geo.grid), geo, 1), geo)
    across = wrap_angle(math.radians(angle + 90))
    assert math.degrees(axis_difference(grasp.angle, across)) < 4.0
    assert 30.0 <= grasp.width_px <= 40.0          # 32 px thick
    assert grasp.elongation > 2.0
    assert mask[round(grasp.v), round(grasp.u)]


def test_the_centre_moves_to_the_middle_of_the_region():
    """A pick off the middle of the handle's cross-section: the grasp centres between the
    edges, along the closing direction only."""
    _, heat = _handle(0.0, thickness=20)
    pick = GraspPoint(float(heat[115, 150]), 0.0, 7, 7, 150, 115)
    (grasp,) = propose(heat, [pick], GEO)
    assert grasp.u == pytest.approx(150.0, abs=1e-9)
    assert grasp.v == pytest.approx(120.0, abs=1.0)
    assert grasp.score == pick.score


# -- 3D grasps ----------------------------------------------------------------------------------
def _rendered_handle(yaw_deg: float, radius: float = 0.014):
    """A capsule lying on the table at ``yaw_deg``, ray-cast at 320x240: its metric depth
    (sensor holes at edges), mask, the camera, and the capsule in the camera frame."""
    yaw = math.radians(yaw_deg)
    along = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    a = np.array([0.0, 0.33, radius]) - 0.08 * along
    b = a + 0.16 * along
    depth, mask, intrinsics, camera = _rendered(scenes.Capsule(tuple(a), tuple(b), radius))
    in_camera = [camera.rotation @ (p - camera.centre) for p in (a, b)]
    return depth, mask, intrinsics, in_camera


def _rendered(shape: scenes.Primitive):
    """One graspable part on the table, ray-cast at 320x240: its metric depth (sensor holes
    at edges), mask, intrinsics and camera."""
    part = scenes.Part(shape, scenes.plain((150, 100, 60)), True)
    scene = scenes.Scene(("hammer",), (part,), scenes.plain((220, 214, 196)), (0,))
    camera = scenes.make_camera(320, 240)
    frame = scenes.render(scene, camera, scenes.Lighting(np.array([0.3, 0.2, 1.0])),
                          np.random.default_rng(0), supersample=1)
    depth = frame.depth_mm.astype(np.float32) / 1000.0
    return depth, frame.mask > 0, Intrinsics.from_k(camera.k), camera


def _world_up(camera: scenes.Camera) -> np.ndarray:
    """The table's normal (world z) in the camera's optical frame."""
    return camera.rotation @ np.array([0.0, 0.0, 1.0])


def _degrees(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b),
                                          -1.0, 1.0)))


@pytest.mark.parametrize("yaw", [10.0, 55.0, 100.0, 150.0])
def test_a_ray_cast_handle_gives_its_axis_width_and_normal(yaw):
    radius = 0.014
    depth, mask, intrinsics, (a, b) = _rendered_handle(yaw, radius)
    heat = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), GEO.cell_size / 3)
    heat /= heat.max()
    found = propose(heat, pixel_picks(heat, _zero_scores(), GEO, 3, 20.0), GEO, depth,
                    intrinsics, gripper_max_width=0.08)
    axis = (b - a) / np.linalg.norm(b - a)
    for grasp in found:
        assert grasp.has_3d
        _check_frame(grasp)
        p = np.array(grasp.position)
        t = np.clip((p - a) @ axis, 0, np.linalg.norm(b - a))
        to_axis = a + t * axis - p
        assert np.linalg.norm(to_axis) == pytest.approx(radius, abs=0.004)  # on the surface
        assert abs(np.dot(grasp.closing, axis)) < math.sin(math.radians(10))
        inward = to_axis / np.linalg.norm(to_axis)
        assert math.degrees(math.acos(np.clip(np.dot(grasp.approach, inward), -1, 1))) < 20
        assert 2 * radius <= grasp.width <= 0.08


@pytest.mark.parametrize("yaw", [10.0, 55.0, 100.0, 150.0])
def test_a_handle_on_the_table_is_grasped_from_above_at_its_top(yaw):
    """A capsule lying on the table, seen from 52 degrees above the horizon: the approach is
    straight down the table's normal (not the local normal, which faces the camera), the
    fingers close horizontally across the capsule, the origin is on its top line, where
    fingers coming from above meet it, and the opening clears its diameter."""
    radius = 0.014
    depth, mask, intrinsics, (a, b) = _rendered_handle(yaw, radius)
    heat = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), GEO.cell_size / 3)
    heat /= heat.max()
    found = propose(heat, pixel_picks(heat, _zero_scores(), GEO, 3, 20.0), GEO, depth,
                    intrinsics)
    up = _world_up(scenes.make_camera(320, 240))
    axis = (b - a) / np.linalg.norm(b - a)
    for grasp in found:
        _check_frame(grasp)
        assert _degrees(-np.array(grasp.approach), up) < 1.0
        assert abs(_degrees(np.array(grasp.closing), axis) - 90) < 8
        assert abs(_degrees(np.array(grasp.closing), up) - 90) < 1.0
        p = np.array(grasp.position)
        t = np.clip((p - a) @ axis, 0, np.linalg.norm(b - a))
        top = a + t * axis + radius * up
        assert np.linalg.norm(p - top) < 0.003
        assert 2 * radius <= grasp.width <= 2 * radius + MARGIN + 0.006


def _project(camera: scenes.Camera, intrinsics: Intrinsics, point) -> tuple[int, int]:
    """The pixel (u, v) a world point falls on."""
    x, y, z = camera.rotation @ (np.asarray(point, float) - camera.centre)
    return (round(intrinsics.fx * x / z + intrinsics.cx),
            round(intrinsics.fy * y / z + intrinsics.cy))


def _check_across_top(grasp: Grasp, camera: scenes.Camera, a, b, radius: float) -> None:
    """A grasp from above closing across the capsule a-b (world) at its top, opening
    clearing it."""
    up = _world_up(camera)
    a, b = (camera.rotation @ (np.asarray(p, float) - camera.centre) for p in (a, b))
    axis = (b - a) / np.linalg.norm(b - a)
    _check_frame(grasp)
    assert _degrees(-np.array(grasp.approach), up) < 1.0
    assert abs(_degrees(np.array(grasp.closing), axis) - 90) < 8
    p = np.array(grasp.position)
    top = a + np.clip((p - a) @ axis, 0, np.linalg.norm(b - a)) * axis + radius * up
    assert np.linalg.norm(p - top) < 0.003
    assert 2 * radius <= grasp.width <= 2 * radius + MARGIN + 0.006


def _spilling(mask: np.ndarray, u: int, v: int, below: int) -> np.ndarray:
    """The heatmap of ``mask`` with a round blob ``below`` pixels under (u, v), blurred,
    its peak at (u, v): a score spilling from a part onto the table."""
    heat = mask.astype(np.float32)
    cv2.ellipse(heat, (u, v + below), (22, 22), 0, 0, 360, 1.0, -1)
    heat = cv2.GaussianBlur(heat, (0, 0), 4)
    heat[v, u] += 0.01
    return heat / heat.max()


def test_a_score_spilling_onto_the_table_in_front_of_a_handle_stays_on_the_handle():
    """A handle lying on the table meets it without a depth jump on its near side; a score
    blob spilling from it onto the table there (a round region, the fingers would close
    anyhow) is cut to what stands above the table: across the handle, at its width."""
    radius = 0.013
    a, b = (-0.08, 0.33, radius), (0.08, 0.33, radius)
    depth, mask, intrinsics, camera = _rendered(scenes.Capsule(a, b, radius))
    u, v = _project(camera, intrinsics, (0.0, 0.33, radius))
    heat = _spilling(mask, u, v, 14)   # onto the table below it
    (grasp,) = propose(heat, [GraspPoint(1.0, 0.0, 0, 0, u, v)], GEO, depth, intrinsics)
    _check_across_top(grasp, camera, a, b, radius)


def test_a_pick_on_the_edge_of_a_raised_handle_grasps_the_handle():
    """A pan's handle 3 cm above the table, picked just off its lower edge in the image (a
    depth hole or the table's depth there), its score spilling onto the table there: the
    surface grows from the handle in front, so the grasp closes across the handle at its
    top, at its width, as for a pick on it."""
    radius = 0.013
    a, b = (-0.07, 0.30, 0.03), (0.07, 0.30, 0.03)
    depth, mask, intrinsics, camera = _rendered(scenes.Capsule(a, b, radius))
    u, _ = _project(camera, intrinsics, (0.0, 0.30, 0.03))
    v = int(np.flatnonzero(mask[:, u]).max()) + 1        # just off its lower edge
    heat = _spilling(mask, u, v, 8)
    (grasp,) = propose(heat, [GraspPoint(1.0, 0.0, 0, 0, u, v)], GEO, depth, intrinsics)
    _check_across_top(grasp, camera, a, b, radius)


def test_an_upright_rod_is_grasped_from_the_side():
    """An upright rod 3 cm across and 16 cm tall (a bottle's neck), picked on its side 6 to
    12 cm up: approached horizontally, through its axis, the fingers closing horizontally;
    the origin on its surface, the opening clearing it."""
    x, y, r = 0.0, 0.28, 0.015
    depth, mask, intrinsics, camera = _rendered(scenes.Frustum(x, y, 0.0, 0.16, r, r))
    heat = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), GEO.cell_size / 3)
    heat /= heat.max()
    up = _world_up(camera)
    bottom = camera.rotation @ (np.array([x, y, 0.0]) - camera.centre)
    picks = []
    for z in (0.06, 0.09, 0.12):   # the side facing the camera, at that height
        px, py, pz = camera.rotation @ (np.array([x, y - r, z]) - camera.centre)
        u, v = (round(intrinsics.fx * px / pz + intrinsics.cx),
                round(intrinsics.fy * py / pz + intrinsics.cy))
        picks.append(GraspPoint(float(heat[v, u]), 0.0, 0, 0, u, v))
    for grasp in propose(heat, picks, GEO, depth, intrinsics):
        _check_frame(grasp)
        p, approach = np.array(grasp.position), np.array(grasp.approach)
        assert abs(_degrees(approach, up) - 90) < 1.0
        assert abs(_degrees(np.array(grasp.closing), up) - 90) < 1.0
        to_axis = bottom - p
        to_axis -= (to_axis @ up) * up    # horizontal, from the origin to the axis
        assert np.linalg.norm(to_axis) == pytest.approx(r, abs=0.004)
        assert _degrees(approach, to_axis) < 10
        assert 2 * r <= grasp.width <= 2 * r + MARGIN + 0.006


def test_a_handle_pointing_at_the_camera_is_grasped_from_above_at_its_near_end():
    """A handle lying on the table pointing away from the camera, picked near its near end,
    where its rounded surface faces the camera almost horizontally: it lies flat (its
    surface followed along the region's major axis stays level), so from above, closing
    across it."""
    radius = 0.014
    a, b = (0.0, 0.26, radius), (0.0, 0.40, radius)
    depth, mask, intrinsics, camera = _rendered(scenes.Capsule(a, b, radius))
    heat = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 3)
    heat /= heat.max()
    u, v = _project(camera, intrinsics, (0.0, 0.26 - 0.6 * radius, 0.6 * radius))
    (grasp,) = propose(heat, [GraspPoint(1.0, 0.0, 0, 0, u, v)], GEO, depth, intrinsics)
    _check_frame(grasp)
    assert _degrees(-np.array(grasp.approach), _world_up(camera)) < 5
    along = camera.rotation @ (np.subtract(b, a) / np.linalg.norm(np.subtract(b, a)))
    assert abs(_degrees(np.array(grasp.closing), along) - 90) < 10


def test_a_sloping_handle_is_met_at_right_angles_from_above():
    """A rod rising 40 degrees across the view (a mug handle's sloping side): approached from
    above at right angles to it (about 40 degrees from straight down, not straight down,
    which the rod's surface would deflect), the fingers closing horizontally across it."""
    radius, slope = 0.012, math.radians(40)
    a = np.array([-0.04, 0.30, 0.03])
    b = a + 0.09 * np.array([math.cos(slope), 0.0, math.sin(slope)])
    depth, mask, intrinsics, camera = _rendered(scenes.Capsule(tuple(a), tuple(b), radius))
    heat = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 3)
    heat /= heat.max()
    u, v = _project(camera, intrinsics, (a + b) / 2 + radius * np.array([0, -0.6, 0.8]))
    (grasp,) = propose(heat, [GraspPoint(1.0, 0.0, 0, 0, u, v)], GEO, depth, intrinsics)
    _check_frame(grasp)
    up = _world_up(camera)
    along = camera.rotation @ ((b - a) / np.linalg.norm(b - a))
    assert abs(_degrees(np.array(grasp.approach), along) - 90) < 10
    assert abs(_degrees(-np.array(grasp.approach), up) - 40) < 10
    assert abs(_degrees(np.array(grasp.closing), up) - 90) < 5


def test_a_tilted_plane_gives_its_normal_and_the_width_in_metres():
    """A handle region painted on a plane tilted 30 degrees about the camera x axis, depth
    exact: the approach is the plane's inward normal; the width is the region's extent on
    the plane plus the margin."""
    tilt = math.radians(30)
    normal = np.array([0.0, -math.sin(tilt), -math.cos(tilt)])   # facing the camera
    origin = np.array([0.0, 0.0, 0.5])
    vv, uu = np.mgrid[0:240, 0:320].astype(float)
    rays = np.stack([(uu - INTRINSICS.cx) / INTRINSICS.fx, (vv - INTRINSICS.cy) / INTRINSICS.fy,
                     np.ones_like(uu)], axis=-1)
    depth = ((normal @ origin) / (rays @ normal)).astype(np.float32)
    _, heat = _handle(0.0, thickness=16)          # along u: the fingers close along v
    (grasp,) = propose(heat, pixel_picks(heat, _zero_scores(), GEO, 1), GEO, depth,
                       INTRINSICS, margin=0.01)
    _check_frame(grasp)
    assert np.dot(grasp.approach, -normal) == pytest.approx(1.0, abs=1e-4)
    assert grasp.position[2] == pytest.approx(float(depth[round(grasp.v), round(grasp.u)]),
                                              abs=1e-3)
    # the closing axis is the image v direction lifted onto the tilted plane
    lifted = np.array([0.0, math.cos(tilt), -math.sin(tilt)])
    assert abs(np.dot(grasp.closing, lifted)) == pytest.approx(1.0, abs=1e-3)
    step = 0.5 / 300 / math.cos(tilt)   # metres per image row on the plane, at the centre
    assert grasp.width == pytest.approx(grasp.width_px * step + 0.01, rel=0.08)


def test_width_is_clipped_to_the_gripper():
    _, heat = _handle(0.0, thickness=70)
    depth = np.full((240, 320), 0.5, np.float32)
    (grasp,) = propose(heat, pixel_picks(heat, _zero_scores(), GEO, 1), GEO, depth,
                       INTRINSICS, gripper_max_width=0.05)
    assert grasp.width == 0.05
    with pytest.raises(ValueError, match="gripper_max_width"):
        propose(heat, [], GEO, depth, INTRINSICS, gripper_max_width=0.0)
    with pytest.raises(ValueError, match="margin"):
        propose(heat, [], GEO, depth, INTRINSICS, margin=-0.01)


def test_a_window_over_edges_reads_the_surface_not_the_background():
    """A thin rod (3 pixels, a third of the depth window) 10 cm in front of the table, holes
    around: the position is the rod's depth, not the background's, not a mix, not NaN."""
    depth = np.full((240, 320), 0.60, np.float32)
    depth[:, 157:160] = 0.50
    rng = np.random.default_rng(0)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    depth[rng.random(depth.shape) < 0.1] = np.nan
    depth[120, 158] = 0.0                     # none at the pick itself
    heat = np.zeros((240, 320), np.float32)
    heat[:, 157:160] = 1.0
    heat = cv2.GaussianBlur(heat, (0, 0), 3)
    pick = GraspPoint(1.0, 0.0, 8, 7, 158, 120)
    (grasp,) = propose(heat, [pick], GEO, depth, INTRINSICS)
    assert grasp.u == pytest.approx(158.0)
    assert grasp.position[2] == pytest.approx(0.50, abs=1e-6)
    _check_frame(grasp)
    assert np.dot(grasp.approach, [0, 0, 1]) > math.cos(math.radians(10))


def test_with_depth_the_fingers_close_across_the_surface_the_pick_is_on():
    """A score blob spilling sideways from an upright rod (20 px wide, 10 cm before the
    table) onto the table: in 2D the region is wide and the fingers would close along the
    rod; with depth only the rod's surface counts, so they close across it, at its width."""
    depth = np.full((240, 320), 0.60, np.float32)
    depth[40:200, 150:170] = 0.50
    depth[40:200, [149, 170]] = 0.0                # no return at its edges
    heat = np.zeros((240, 320), np.float32)
    cv2.ellipse(heat, (160, 120), (70, 25), 0, 0, 360, 1.0, -1)
    heat = cv2.GaussianBlur(heat, (0, 0), 8)
    heat[120, 160] += 0.01                          # the pick on the rod
    heat /= heat.max()
    (pick,) = pixel_picks(heat, _zero_scores(), GEO, 1)
    assert (pick.u, pick.v) == (160, 120)
    (flat,) = propose(heat, [pick], GEO)
    assert math.degrees(axis_difference(flat.angle, math.pi / 2)) < 10   # along v
    (grasp,) = propose(heat, [pick], GEO, depth, INTRINSICS)
    assert math.degrees(axis_difference(grasp.angle, 0.0)) < 10          # across
    # within the rod, its edges at most half way through the holes beside it (a hole is as
    # likely the part's pixel as the background's)
    assert grasp.u - grasp.width_px / 2 >= 149.0 and grasp.u + grasp.width_px / 2 <= 170.0
    assert 18 <= grasp.width_px <= 21
    assert abs(grasp.closing[0]) > math.cos(math.radians(10))
    assert grasp.width == pytest.approx(grasp.width_px * 0.5 / 300 + MARGIN, rel=0.1)


def test_no_depth_all_holes_or_a_mismatched_size_leave_3d_unset_without_warnings():
    _, heat = _handle(40.0)
    picks = pixel_picks(heat, _zero_scores(), GEO, 3, 20.0)
    holes = np.zeros((240, 320), np.float32)
    holes[::2] = np.nan
    cases = [(None, INTRINSICS), (np.full((240, 320), 0.5, np.float32), None), (holes, INTRINSICS),
             (np.full((120, 160), 0.5, np.float32), INTRINSICS)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for depth, intrinsics in cases:
            for grasp in propose(heat, picks, GEO, depth, intrinsics):
                assert not grasp.has_3d
                assert all(math.isnan(x) for x in (*grasp.position, *grasp.approach,
                                                   *grasp.closing, *grasp.quaternion))
                assert all(math.isfinite(x) for x in (grasp.u, grasp.v, grasp.angle,
                                                      grasp.width_px, grasp.elongation))


def test_a_grasp_that_cannot_be_lifted_keeps_its_2d_fields():
    """NaN intrinsics (built past Intrinsics' check, as a caller's own could be before it)
    give no grasp frame: each pick keeps its 2D grasp, and the frame its picks."""
    _, heat = _handle(40.0)
    picks = pixel_picks(heat, _zero_scores(), GEO, 3, 20.0)
    broken = object.__new__(Intrinsics)
    for name, value in zip(("fx", "fy", "cx", "cy"), (math.nan, 300.0, 160.0, 120.0),
                           strict=True):
        object.__setattr__(broken, name, value)
    found = propose(heat, picks, GEO, np.full((240, 320), 0.5, np.float32), broken)
    assert len(found) == len(picks) and not any(g.has_3d for g in found)
    assert found == propose(heat, picks, GEO)


def test_a_pick_at_the_frame_border_is_nan_free():
    heat = np.zeros((240, 320), np.float32)
    heat[0, 319] = 1.0
    heat[239, 0] = 0.9
    heat = cv2.GaussianBlur(heat, (0, 0), 5)
    picks = pixel_picks(heat, _zero_scores(), GEO, 2, 10.0)
    assert [(p.u, p.v) for p in picks] == [(319, 0), (0, 239)]
    assert (picks[0].row, picks[0].col) == (0, GEO.grid[1] - 1)
    depth = np.full((240, 320), 0.4, np.float32)
    depth[:3, -3:] = 0.0    # and no depth at the very corner
    for grasp in propose(heat, picks, GEO, depth, INTRINSICS):
        assert grasp.has_3d
        _check_frame(grasp)
        assert 0 <= grasp.u <= 319 and 0 <= grasp.v <= 239


@pytest.mark.parametrize("u", [0, 1, 4, 8])
def test_a_bar_running_off_the_frame_edge_is_grasped_from_above(u):
    """A bar lying on the table runs off the left edge: its direction, followed past the
    edge, must not read depth from a window wrapped round to the far side of the frame
    (where a box stands 150 px away), which turned the grasp sideways."""
    depth = np.full((240, 320), 0.8, np.float32)    # the table, facing the camera
    depth[112:129, :100] = 0.77                     # the bar, 3 cm high
    depth[:, 150:] = 0.5                            # a box
    mask = np.zeros(depth.shape, bool)
    mask[112:129, :100] = True
    heat = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 4)
    heat[120, u] += 0.01
    heat /= heat.max()
    (grasp,) = propose(heat, [GraspPoint(1.0, 0.0, 8, 0, u, 120)], GEO, depth, INTRINSICS)
    assert grasp.has_3d
    np.testing.assert_allclose(grasp.approach, (0.0, 0.0, 1.0), atol=0.05)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), blur=st.floats(0.5, 20.0),
       hole_fraction=st.floats(0.0, 1.0), k=st.integers(1, 6),
       separation=st.floats(0.0, 60.0))
def test_any_heatmap_and_depth_give_nan_free_grasps(seed, blur, hole_fraction, k, separation):
    rng = np.random.default_rng(seed)
    heat = normalise(cv2.GaussianBlur(rng.random((240, 320)).astype(np.float32), (0, 0),
                                         blur))
    depth = rng.uniform(0.3, 1.2, (240, 320)).astype(np.float32)
    depth[rng.random(depth.shape) < hole_fraction] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        found = propose(heat, pixel_picks(heat, _zero_scores(), GEO, k, separation), GEO,
                        depth, INTRINSICS)
    for grasp in found:
        assert all(math.isfinite(x) for x in (grasp.u, grasp.v, grasp.angle, grasp.width_px,
                                              grasp.elongation, grasp.score))
        if grasp.has_3d:
            _check_frame(grasp)
            assert 0 < grasp.width <= GRIPPER_MAX_WIDTH
        else:
            assert np.isnan(grasp.position).all()
