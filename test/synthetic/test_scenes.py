"""The synthetic scenes: deterministic, and colour, depth and mask from one geometry."""

from __future__ import annotations

import numpy as np
import pytest

from affordance_ros.synthetic import scenes


@pytest.fixture(scope="module")
def frames() -> list[scenes.SceneFrame]:
    return list(scenes.sequence(11, n_scenes=2, frames_per_scene=2, width=160, height=120))


def test_same_seed_same_pixels_other_seed_other_scene(frames):
    again = list(scenes.sequence(11, n_scenes=2, frames_per_scene=2, width=160, height=120))
    for a, b in zip(frames, again, strict=True):
        assert np.array_equal(a.rgb, b.rgb)
        assert np.array_equal(a.depth_mm, b.depth_mm)
        assert np.array_equal(a.mask, b.mask)
    other = next(scenes.sequence(12, n_scenes=1, frames_per_scene=1, width=160, height=120))
    assert not np.array_equal(other.rgb, frames[0].rgb)


def test_frames_have_the_documented_types_and_objects(frames):
    for frame in frames:
        assert frame.rgb.shape == (120, 160, 3) and frame.rgb.dtype == np.uint8
        assert frame.depth_mm.shape == (120, 160) and frame.depth_mm.dtype == np.uint16
        assert set(np.unique(frame.mask)) <= {0, 255}
        assert 0.002 < (frame.mask == 255).mean() < 0.3  # some handle visible, not all
        assert len(frame.kinds) >= 2 and set(frame.kinds) <= set(scenes.OBJECT_KINDS)
    assert frames[0].kinds == frames[1].kinds  # one scene, camera moving
    assert not np.array_equal(frames[0].rgb, frames[1].rgb)


def _world_heights(frame: scenes.SceneFrame) -> tuple[np.ndarray, np.ndarray]:
    """Height above the table (m) of every pixel with depth, by deprojecting the depth map
    through the camera's intrinsics and pose; and the pixels' mask values."""
    cam = frame.camera
    v, u = np.nonzero(frame.depth_mm)
    z = frame.depth_mm[v, u] / 1000.0
    local = np.stack([(u + 0.5 - cam.cx) * z / cam.fx, (v + 0.5 - cam.cy) * z / cam.fy, z], 1)
    world = local @ cam.rotation + cam.centre
    return world[:, 2], frame.mask[v, u]


def test_depth_is_consistent_with_the_drawn_geometry(frames):
    """Deprojected depth lands on the table plane for most pixels; graspable pixels sit on
    objects above it, below the camera."""
    for frame in frames:
        height, mask = _world_heights(frame)
        assert np.mean(np.abs(height) < 0.006) > 0.6  # mostly table (noise ~1 mm at 0.6 m)
        on_handles = height[mask == 255]
        assert np.median(on_handles) > 0.005
        assert np.all(on_handles < scenes.CAMERA_HEIGHT)
        assert (frame.depth_mm == 0).mean() < 0.05  # a few holes at edges, no more


def test_intrinsics_match_the_frame_size(frames):
    cam = frames[0].camera
    assert cam.k[2] == 80 and cam.k[5] == 60 and cam.k[0] == cam.k[4] > 0


def test_a_frame_carries_its_scene_and_each_part_its_object(frames):
    """The simulator needs the geometry behind a frame and which parts move together."""
    scene = frames[0].scene
    assert scene is not None and scene.kinds == frames[0].kinds
    assert len(scene.owners) == len(scene.parts)
    assert sorted(set(scene.owners)) == list(range(len(scene.kinds)))
    for obj, kind in enumerate(scene.kinds):  # each object's parts: one of them graspable
        parts = [p for p, o in zip(scene.parts, scene.owners, strict=True) if o == obj]
        assert any(p.graspable for p in parts) and not all(p.graspable for p in parts), kind


def test_cast_meets_what_each_pixel_shows(frames):
    """A ray through a pixel centre meets the part the mask and depth say is there."""
    frame = frames[0]
    cam, scene = frame.camera, frame.scene
    v, u = np.nonzero(frame.mask == 255)
    pick = len(u) // 2
    dirs, zfac = cam.directions(np.array([u[pick] + 0.5]), np.array([v[pick] + 0.5]))
    hit = scenes.cast(scene, cam.centre, dirs)
    assert scene.parts[int(hit.part[0])].graspable
    depth = (hit.point[0] - cam.centre) @ dirs[0] * zfac[0]
    assert depth * 1000 == pytest.approx(float(frame.depth_mm[v[pick], u[pick]]), abs=6)
    table = scenes.cast(scene, np.array([0.0, 0.0, 1.0]), np.array([[0.0, 0.0, -1.0]]))
    assert table.part[0] == -1 and table.point[0] == pytest.approx([0, 0, 0])
    sky = scenes.cast(scene, np.array([0.0, 0.0, 1.0]), np.array([[0.0, 0.0, 1.0]]))
    assert sky.part[0] == -1 and np.all(np.isnan(sky.point[0]))


def test_the_graspable_parts_geometry_is_where_the_mask_and_depth_are(frames):
    """graspable_rods in the camera frame: every graspable pixel's depth point lies on the
    surface of one of them, and no table pixel does."""
    bottle = next(scenes.sequence(2026, n_scenes=1, frames_per_scene=1, width=160, height=120))
    assert "bottle" in bottle.kinds
    assert any(rod.radius_b is not None for rod in scenes.graspable_rods(bottle))  # the neck
    for frame in [*frames, bottle]:
        rods = scenes.graspable_rods(frame)
        assert rods and all(rod.a[2] > 0 and rod.b[2] > 0 for rod in rods)   # before the camera
        cam = frame.camera
        v, u = np.nonzero(frame.depth_mm)
        z = frame.depth_mm[v, u] / 1000.0
        points = np.stack([(u + 0.5 - cam.cx) * z / cam.fx, (v + 0.5 - cam.cy) * z / cam.fy,
                           z], 1)
        graspable = frame.mask[v, u] == 255
        gaps = np.array([min(abs(rod.surface_gap(p)) for rod in rods)
                         for p in points[graspable]])
        assert np.mean(gaps < 0.003) > 0.95 and np.median(gaps) < 0.0015
        height, _ = _world_heights(frame)
        table = np.flatnonzero(~graspable & (np.abs(height) < 0.003))[::25]
        assert min(min(abs(rod.surface_gap(points[i])) for rod in rods) for i in table) > 0.002
