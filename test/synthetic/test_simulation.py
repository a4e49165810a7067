"""Grasps executed in MuJoCo on the synthetic scenes' geometry: what holds, what does not,
and why."""

from __future__ import annotations

import numpy as np
import pytest

from affordance_ros.synthetic import scenes, textures
from affordance_ros.synthetic import simulation as sim

DOWN = np.array([0.0, 0.0, -1.0])


def _scene(*builders) -> scenes.Scene:
    """Objects placed by hand: (builder, x, y) each, seeded, on a plain table."""
    rng = np.random.default_rng(0)
    parts, owners = [], []
    for obj, (build, x, y) in enumerate(builders):
        built = build(rng, x, y)
        parts += built
        owners += [obj] * len(built)
    kinds = tuple(build.__name__ for build, _, _ in builders)
    return scenes.Scene(kinds, tuple(parts), textures.plain((200, 200, 200)), tuple(owners))


def _top_down(position, closing, width: float) -> sim.GraspPose:
    closing = np.asarray(closing, float) / np.linalg.norm(closing)
    return sim.GraspPose(np.asarray(position, float),
                         np.column_stack([closing, np.cross(DOWN, closing), DOWN]), width)


@pytest.fixture(scope="module")
def pan_scene() -> scenes.Scene:
    return _scene((scenes.pan, 0.0, 0.35))


@pytest.fixture(scope="module")
def pan_sim(pan_scene) -> sim.GraspSimulator:
    return sim.GraspSimulator(pan_scene)


def _handle_grasp(scene: scenes.Scene, along: float = 0.25) -> sim.GraspPose:
    """Top-down on the top of the pan's handle, ``along`` its length from the rim, closing
    across it, opened to its diameter plus the margin."""
    handle = next(p.shape for p in scene.parts if p.graspable)
    a, b = np.array(handle.a), np.array(handle.b)
    top = a + along * (b - a) + [0.0, 0.0, handle.r]
    return _top_down(top, np.cross(b - a, [0.0, 0.0, 1.0]), 2 * handle.r + sim.WIDTH_MARGIN)


def test_a_grasp_on_the_pan_handle_holds(pan_scene, pan_sim):
    outcome = pan_sim.execute(_handle_grasp(pan_scene))
    assert outcome.success and outcome.cause is None, outcome
    assert outcome.target == outcome.touched == outcome.held == 0
    assert outcome.on_part is True
    assert outcome.lifted >= sim.MIN_LIFT and outcome.slip < 0.03


def test_a_grasp_on_the_flat_pan_bottom_fails(pan_scene, pan_sim):
    """The pan is wider than the gripper opens: the fingers land on it."""
    body = next(p.shape for p in pan_scene.parts if not p.graspable)
    grasp = _top_down([body.x, body.y, body.z1], [1, 0, 0], sim.GRIPPER_MAX_WIDTH)
    outcome = pan_sim.execute(grasp)
    assert not outcome.success and outcome.cause == "collided", outcome
    assert outcome.target == 0 and outcome.held is None and outcome.on_part is None


def test_a_grasp_in_empty_air_is_a_miss(pan_sim):
    outcome = pan_sim.execute(_top_down([0.0, 0.1, 0.3], [1, 0, 0], 0.05))
    assert (outcome.success, outcome.cause, outcome.target, outcome.touched) == \
        (False, "missed", None, None)


def test_the_same_grasp_on_the_same_seeded_scene_gives_the_same_outcome(pan_scene, pan_sim):
    """Deterministic: again on the same simulator, and on a scene rebuilt from the seed."""
    grasp = _handle_grasp(pan_scene, along=0.6)
    first = pan_sim.execute(grasp)
    assert pan_sim.execute(grasp) == first
    rebuilt = sim.GraspSimulator(_scene((scenes.pan, 0.0, 0.35)))
    assert rebuilt.execute(grasp) == first


def test_closing_on_a_neighbour_of_the_grasp_point_is_the_wrong_object():
    """A grasp on the bare table beside a hammer's handle sweeps the handle up: the object
    held is not the one (none) under the grasp point."""
    scene = _scene((scenes.hammer, 0.0, 0.35))
    handle = next(p.shape for p in scene.parts if p.graspable)
    a, b = np.array(handle.a), np.array(handle.b)
    across = np.cross(b - a, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    beside = (a + b) / 2 + 0.022 * across
    beside[2] = 0.0
    outcome = sim.GraspSimulator(scene).execute(_top_down(beside, across, 0.08))
    assert outcome.cause == "wrong_object" and outcome.target is None, outcome
    assert outcome.held == 0 and not outcome.success


def test_the_fingertips_stay_above_the_table(pan_sim):
    """A grasp point on a thin part closes less deep than DEPTH, never into the table."""
    grasp = _top_down([0.0, 0.1, 0.004], [1, 0, 0], 0.05)
    depth = pan_sim.closing_depth(grasp.position, grasp.rotation, grasp.width)
    assert depth == pytest.approx(0.004 - sim.TIP - sim.TABLE_CLEARANCE)
    high = _top_down([0.0, 0.1, 0.1], [1, 0, 0], 0.05)
    assert pan_sim.closing_depth(high.position, high.rotation, high.width) == sim.DEPTH


def test_camera_poses_convert_to_the_world():
    """The camera's optical axis (z) in its own frame is its viewing direction in the world;
    a point one metre along it is one metre in front of the camera."""
    camera = scenes.make_camera(320, 240)
    position, rotation = sim.camera_to_world(camera, [0.0, 0.0, 1.0], np.eye(3))
    assert rotation[:, 2] == pytest.approx(camera.rotation[2])
    assert position == pytest.approx(camera.centre + camera.rotation[2])
    assert np.linalg.det(rotation) == pytest.approx(1.0)


def test_a_reflected_frame_is_refused(pan_scene, pan_sim):
    grasp = _handle_grasp(pan_scene)
    mirrored = sim.GraspPose(grasp.position, grasp.rotation * [-1, 1, 1], grasp.width)
    with pytest.raises(ValueError, match="reflection"):
        pan_sim.execute(mirrored)


def test_pose_at_a_pixel_grasps_across_the_part_it_shows():
    """A pick on the pan's handle becomes a top-down grasp on the handle's top, closing
    across its axis, opened to its diameter plus the margin, and it holds; a pick on the
    table opens wide; a pick on a bottle's neck grasps the neck from the side."""
    scene = _scene((scenes.pan, -0.08, 0.40), (scenes.bottle, 0.1, 0.3))
    camera = scenes.make_camera(320, 240)
    o, d, _ = camera.rays()
    part = scenes.cast(scene, o, d).part.reshape(camera.height, camera.width)
    handle_index = next(i for i, p in enumerate(scene.parts) if p.graspable)
    handle = scene.parts[handle_index].shape
    v, u = np.nonzero(part == handle_index)
    grasp = sim.pose_at_pixel(scene, camera, u[len(u) // 2], v[len(v) // 2])
    axis = np.subtract(handle.b, handle.a)
    assert grasp.rotation[:, 2] == pytest.approx(DOWN)
    assert abs(grasp.rotation[:, 0] @ axis) < 1e-9
    assert grasp.width == pytest.approx(2 * handle.r + sim.WIDTH_MARGIN)
    simulator = sim.GraspSimulator(scene)
    outcome = simulator.execute(grasp)
    assert outcome.success and outcome.on_part, outcome

    v, u = np.nonzero(part == -1)
    assert sim.pose_at_pixel(scene, camera, u[0], v[0]).width == sim.GRIPPER_MAX_WIDTH

    neck_index = next(i for i, (p, o) in enumerate(zip(scene.parts, scene.owners, strict=True))
                      if o == 1 and p.graspable)
    v, u = np.nonzero(part == neck_index)
    side = sim.pose_at_pixel(scene, camera, u[len(u) // 2], v[len(v) // 2])
    assert abs(side.rotation[2, 2]) < 1e-9  # horizontal approach
    outcome = simulator.execute(side)
    assert outcome.success and outcome.target == 1, outcome


def test_render_shows_the_objects_where_the_scene_has_them(pan_scene, pan_sim):
    """The simulated view (at the model's start, hand out of sight) has the table's colour
    where the ray caster sees the table and other colours where it sees the pan."""
    camera = scenes.make_camera(160, 120)
    image = pan_sim.render(camera, pan_sim.model.qpos0).astype(int)
    o, d, _ = camera.rays()
    on_pan = scenes.cast(pan_scene, o, d).part.reshape(120, 160) >= 0
    table = np.median(image[~on_pan], axis=0)
    like_table = np.all(np.abs(image - table) <= 2, axis=-1)
    assert image.shape == (120, 160, 3) and on_pan.mean() > 0.02
    assert like_table[~on_pan].mean() > 0.97 and like_table[on_pan].mean() < 0.03


def test_the_centroid_planner_takes_the_largest_object_that_fits_the_gripper():
    """The pan covers more pixels, but at its centroid it is wider than the gripper opens:
    the planner takes the hammer's centroid."""
    scene = _scene((scenes.pan, -0.06, 0.27), (scenes.hammer, 0.08, 0.5))
    camera = scenes.make_camera(320, 240)
    parts = sim.part_image(scene, camera)
    owners = np.array((*scene.owners, -1))[parts]
    assert (owners == 0).sum() > (owners == 1).sum()
    u, v = sim.centroid_pick(scene, camera, parts)
    assert owners[v, u] == 1
    assert sim.centroid_pick(scene, camera, np.full_like(parts, -1)) is None


def test_the_random_planner_picks_object_pixels_from_its_seed():
    parts = np.full((20, 30), -1)
    parts[5:8, 10:20] = 3
    picks = [sim.random_pick(parts, np.random.default_rng(s)) for s in range(20)]
    assert all(parts[v, u] == 3 for u, v in picks) and len(set(picks)) > 5
    assert sim.random_pick(parts, np.random.default_rng(4)) == picks[4]
    assert sim.random_pick(np.full((4, 4), -1), np.random.default_rng(0)) is None


@pytest.mark.parametrize(("wins", "n", "low", "high"), [
    (5, 10, 0.2366, 0.7634), (0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0),
    (24, 30, 0.6269, 0.9049)])
def test_wilson_interval(wins, n, low, high):
    assert sim.wilson_interval(wins, n) == pytest.approx((low, high), abs=1e-4)


def test_the_check_models_the_simulated_gripper():
    """The grasp check (core/collision.py) runs the bench with this simulator's gripper: its
    pads, palm, opening, where its pads close and where its approach starts."""
    g = sim.GRIPPER
    assert (g.finger_thickness, g.finger_width, g.finger_length) == sim.PAD
    assert (g.max_width, g.palm_depth, g.palm_thickness) == \
        (sim.GRIPPER_MAX_WIDTH, sim.PALM, sim.PAD[1])
    assert g.palm_width == pytest.approx(sim.GRIPPER_MAX_WIDTH + 2 * sim.PAD[0])
    assert (g.depth, g.standoff) == (sim.DEPTH + sim.TIP, sim.PRE_GRASP)


def test_summary_counts_successes_grips_on_parts_and_causes():
    def outcome(success, cause, on_part, slip=0.0):
        return sim.Outcome(success, cause, 0, 0, 0 if success else None, on_part, 0.0, slip)

    summary = sim.summarize([outcome(True, None, True, 0.01), outcome(False, "slipped", True, 1),
                             outcome(False, "collided", None), outcome(True, None, False, 0.03)])
    assert summary["rate"] == 0.5 and summary["on_part"] == 0.5 and summary["n"] == 4
    assert summary["slip"] == pytest.approx(0.02)  # of the grasps that held
    assert summary["ci_low"] < 0.5 < summary["ci_high"]
    assert summary["causes"] == {"missed": 0, "collided": 1, "slipped": 1, "wrong_object": 0,
                                 "unstable": 0, "no_grasp": 0}
    empty = sim.summarize([])
    assert empty["n"] == 0 and np.isnan(empty["rate"])


def test_a_diverged_simulation_is_a_failure_of_its_own(pan_scene, pan_sim, monkeypatch):
    """When MuJoCo reports bad accelerations the outcome says so instead of trusting the
    reset state it leaves behind."""
    step = sim.mujoco.mj_step

    def diverging(model, data):
        step(model, data)
        data.warning[sim.mujoco.mjtWarning.mjWARN_BADQACC].number = 1

    monkeypatch.setattr(sim.mujoco, "mj_step", diverging)
    outcome = pan_sim.execute(_handle_grasp(pan_scene))
    assert (outcome.success, outcome.cause, outcome.held) == (False, "unstable", None)
