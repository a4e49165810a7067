"""The grasp check against the depth (core.collision) on analytic scenes with a known answer:
a camera looking straight down at a table 0.6 m away, boxes standing on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from affordance_ros.core import collision, grasps
from affordance_ros.core.geometry import Intrinsics
from affordance_ros.core.picks import GraspPoint
from affordance_ros.core.rotation import frame_rows, rotation_to_quaternion, rows_to_quaternion
from affordance_ros.core.support import SupportPlane, support_plane

WIDTH, HEIGHT, FOCAL = 320, 240, 300.0
K = Intrinsics(FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2)
TABLE = 0.6
#: the table in the camera frame: up towards the camera, up . p = -TABLE on it
SUPPORT = SupportPlane((0.0, 0.0, -1.0), -TABLE)
GRIPPER = collision.Gripper()
#: a handle 2 cm wide and 2 cm high lying along the camera's y axis, centred under it
HANDLE = (-0.01, 0.01, -0.08, 0.08, 0.02)


def render(*boxes: tuple[float, float, float, float, float]) -> np.ndarray:
    """Depth (m) of boxes (x0, x1, y0, y1, height) standing on the table, ray marched in
    0.5 mm steps: each pixel's nearest depth inside a box, else the table."""
    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    rx, ry = (u - K.cx) / K.fx, (v - K.cy) / K.fy
    depth = np.full((HEIGHT, WIDTH), TABLE, dtype=np.float32)
    for z in np.arange(TABLE - 0.2, TABLE, 0.0005)[::-1]:   # far to near: the nearest wins
        x, y = rx * z, ry * z
        for x0, x1, y0, y1, height in boxes:
            inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z >= TABLE - height)
            depth[inside] = z
    return depth


def top_down(depth: np.ndarray, width: float = 0.03) -> grasps.Grasp:
    """The proposal at the handle's middle: from straight above, closing along x."""
    z = float(depth[HEIGHT // 2, WIDTH // 2])
    rows = frame_rows((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))
    pick = GraspPoint(0.8, 1.0, 0, 0, WIDTH // 2, HEIGHT // 2)
    return grasps.Grasp(pick, WIDTH / 2, HEIGHT / 2, 0.0, 10.0, 4.0, 0.8, (0.0, 0.0, z),
                        (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), rows_to_quaternion(rows), width)


def choose(depth: np.ndarray, grasp: grasps.Grasp | None = None) -> grasps.Grasp:
    return collision.check_grasps([grasp or top_down(depth)], depth, K, GRIPPER, SUPPORT, 0.01)[0]


def test_a_handle_alone_keeps_its_proposal_with_the_tips_kept_off_the_table():
    depth = render(HANDLE)
    proposal = top_down(depth)
    chosen = choose(depth, proposal)
    assert chosen.collision == collision.FREE and chosen.collision_free
    assert chosen.approach == proposal.approach and chosen.width == proposal.width
    assert chosen.clearance == pytest.approx(collision.CLEARANCE_RANGE)
    # the handle's top is 2 cm above the table: the tips stop 3 mm above it
    assert chosen.depth == pytest.approx(0.02 - collision.TABLE_CLEARANCE, abs=1e-3)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_beside_a_tall_box_the_free_side_is_chosen(side):
    # a box 10 cm tall whose near face stands 2 cm from the handle: the fingers from above
    # pass it, the palm (9.6 cm wide) does not
    near, far = sorted((side * 0.03, side * 0.12))
    depth = render(HANDLE, (near, far, -0.1, 0.1, 0.10))
    proposal = top_down(depth)
    alone = collision.check(depth, K, proposal.position, proposal.rotation[None],
                            np.array([proposal.width]), GRIPPER, SUPPORT)
    assert alone.outcome[0] == collision.COLLIDES
    chosen = choose(depth, proposal)
    assert chosen.collision == collision.FREE and chosen.clearance > 0
    # tilted about the handle's axis (y), the hand coming from the side away from the box
    assert chosen.approach[1] == pytest.approx(0.0, abs=1e-9)
    assert side * chosen.approach[0] > math.sin(math.radians(20))
    np.testing.assert_allclose(chosen.rotation[:, 1], (0.0, 1.0, 0.0), atol=1e-9)
    # the frame is still right-handed and its quaternion is its rotation's
    assert rotation_to_quaternion(chosen.rotation) == pytest.approx(chosen.quaternion)


def test_a_tilted_finger_meets_the_part_under_its_seen_top():
    # tilted 30 degrees about the handle's axis at 3 cm open, one finger's inner face
    # sweeps through the handle's lower corner (x' = 0.866 * 1 cm + 0.5 * 2 cm = 1.87 cm
    # from the origin, the face at 1.5 cm), which the camera above does not see: the
    # handle is solid down to the table under its top; one margin wider (2 cm) clears it
    depth = render(HANDLE)
    proposal = top_down(depth)
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    for sign in (1.0, -1.0):
        turn = np.array([[c, 0.0, sign * s], [0.0, 1.0, 0.0], [-sign * s, 0.0, c]])
        rotation = (proposal.rotation @ turn)[None]
        narrow, wide = (collision.check(depth, K, proposal.position, rotation,
                                        np.array([width]), GRIPPER, SUPPORT).outcome[0]
                        for width in (0.03, 0.04))
        assert narrow == collision.COLLIDES and wide == collision.FREE


def test_a_handle_in_a_slot_narrower_than_the_fingers_has_no_free_grasp():
    # walls 4 cm tall, 5 mm from the handle on each side: no finger (8 mm) fits between
    depth = render(HANDLE, (0.015, 0.06, -0.1, 0.1, 0.04), (-0.06, -0.015, -0.1, 0.1, 0.04))
    chosen = choose(depth)
    assert chosen.collision == collision.COLLIDES and not chosen.collision_free
    assert chosen.clearance == 0.0
    # without the walls the same proposal is free
    assert choose(render(HANDLE)).collision_free


def test_a_finger_on_an_under_read_part_opens_wider():
    # the proposal's opening (2.2 cm) leaves 1 mm a side on the 2 cm handle: a 3 cm part
    # under it puts the fingers on the part; one margin wider clears it
    depth = render((-0.015, 0.015, -0.08, 0.08, 0.02))
    chosen = choose(depth, top_down(depth, width=0.026))
    assert chosen.collision_free and chosen.width == pytest.approx(0.036)


def test_a_window_of_depth_holes_is_unknown_not_free():
    # the handle's top is seen, everything around it is a hole (a black table): the old
    # proposal had 3D fields from the top alone; the check cannot tell the fingers' path
    depth = render(HANDLE)
    depth[depth > TABLE - 0.019] = np.nan
    chosen = choose(depth)
    assert chosen.collision == collision.UNKNOWN and not chosen.collision_free
    assert math.isnan(chosen.clearance)
    # and with the depth wholly missing around the pick, unknown too
    assert choose(np.full((HEIGHT, WIDTH), np.nan, np.float32),
                  top_down(render(HANDLE))).collision == collision.UNKNOWN


def test_the_table_is_an_obstacle_where_the_camera_does_not_see_it():
    # a grasp of the handle turned 100 degrees about its axis, its approach rising: from its
    # stand-off the hand comes up through the table, which the depth does not show there
    depth = render(HANDLE)
    c, s = math.cos(math.radians(100)), math.sin(math.radians(100))
    rotation = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    origin = (0.0, 0.0, TABLE - 0.02)
    checked = collision.check(depth, K, origin, rotation[None], np.array([0.03]), GRIPPER,
                              SUPPORT)
    assert checked.outcome[0] == collision.COLLIDES
    depth[depth > TABLE - 0.004] = np.nan   # the same where the camera sees no table
    assert collision.check(depth, K, origin, rotation[None], np.array([0.03]), GRIPPER,
                           SUPPORT).outcome[0] == collision.COLLIDES


def test_a_frame_s_grasps_checked_together_are_each_checked_alone():
    # check_grasps checks every proposal of a frame in one vectorised call (their windows
    # of different sizes padded to one): the same outcome, clearance, depth and chosen
    # frame as each grasp checked on its own, a 2D grasp passed through unchanged
    depth = render(HANDLE, (0.03, 0.12, -0.1, 0.1, 0.10), (-0.09, -0.05, -0.1, 0.0, 0.03))
    base = top_down(depth)
    found = []
    for u, v, width in ((160, 120, 0.03), (150, 100, 0.05), (170, 140, 0.022),
                        (120, 110, 0.03)):
        z = float(depth[v, u])
        position = ((u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z)
        found.append(grasps.Grasp(base.pick, u, v, 0.0, 10.0, 4.0, 0.8 - u / 1000, position,
                                  base.approach, base.closing, base.quaternion, width))
    found.insert(2, grasps.Grasp(base.pick, 10.0, 10.0, 0.0, 10.0, 4.0, 0.5))
    together = collision.check_grasps(found, depth, K, GRIPPER, SUPPORT, 0.01)
    alone = [choose(depth, g) if g.has_3d else g for g in found]
    assert together == alone
    assert {g.collision for g in together} >= {collision.FREE, collision.COLLIDES, ""}


def test_a_chosen_candidate_is_free_checked_alone():
    # a coarse 64x48 frame: a handle 3 px (2.2 cm) wide, 2 cm high, and 5 px off it a box
    # 15 cm tall. The candidates share one window, sampled every 2nd pixel, which steps over
    # the handle's edge; a tilted one that looks free there collides in its own window,
    # sampled as finely as it asks. What is chosen is free alone too (here: nothing is)
    coarse = Intrinsics(80.0, 90.0, 30.0, 22.0)
    depth = np.full((48, 64), TABLE, np.float32)
    depth[:, 32:35], depth[:, 38:50] = TABLE - 0.02, TABLE - 0.15
    origin = ((33 - 30.0) / 80.0 * 0.58, (23 - 22.0) / 90.0 * 0.58, 0.58)
    rows = frame_rows((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))
    proposal = grasps.Grasp(GraspPoint(0.8, 1.0, 0, 0, 33, 23), 33.0, 23.0, 0.0, 3.0, 4.0,
                            0.8, origin, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0),
                            rows_to_quaternion(rows), 0.03175)
    support = support_plane(depth, coarse)
    rotations, widths = collision.candidates(proposal.rotation, proposal.width, GRIPPER, 0.01)
    together = collision.check(depth, coarse, origin, rotations, widths, GRIPPER, support)
    looks_free = np.flatnonzero(together.outcome == collision.FREE)
    assert looks_free.size and all(
        collision.check(depth, coarse, origin, rotations[c:c + 1], widths[c:c + 1], GRIPPER,
                        support).outcome[0] == collision.COLLIDES for c in looks_free)
    chosen = collision.check_grasps([proposal], depth, coarse, GRIPPER, support, 0.01)[0]
    assert chosen.collision == collision.COLLIDES


def test_candidates_turn_about_the_part_axis_and_open_one_margin_wider():
    rotation = top_down(render(HANDLE)).rotation
    rotations, widths = collision.candidates(rotation, 0.03, GRIPPER, 0.01)
    assert len(rotations) == 2 * (1 + len(collision.TILTS))
    np.testing.assert_allclose(rotations[:2], [rotation, rotation])
    assert widths[:2] == pytest.approx([0.03, 0.04])
    np.testing.assert_allclose(rotations[:, :, 1],
                               np.broadcast_to(rotation[:, 1], (len(rotations), 3)))
    for frame in rotations:
        np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-12)
        assert np.linalg.det(frame) == pytest.approx(1.0)
    # at the gripper's widest there is no wider candidate
    assert np.all(collision.candidates(rotation, 0.08, GRIPPER, 0.01)[1] == 0.08)


def test_the_outline_is_the_model_at_its_dimensions():
    gripper = collision.Gripper(finger_width=0.02, finger_thickness=0.01, finger_length=0.05,
                                palm_width=0.12, palm_thickness=0.03, palm_depth=0.02,
                                depth=0.03)
    points = np.array(gripper.outline(0.04, 0.025))
    assert np.all(points[:, 1] == 0.0)
    xs, zs = points[:, 0], points[:, 2]
    assert xs.max() == pytest.approx(0.06) and xs.min() == pytest.approx(-0.06)   # the palm
    assert zs.max() == pytest.approx(0.025)                                      # the tips
    fingers = points[zs > 0.025 - 0.05 + 1e-9]
    assert set(np.round(np.abs(fingers[:, 0]), 6)) <= {0.02, 0.03}   # inner, outer faces
    assert zs.min() == pytest.approx(0.025 - 0.05 - 0.02 - 0.02)     # palm, then the stem
