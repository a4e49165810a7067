"""The frame path's grasp stages (core.pipeline): the refined heatmap, pixel picks on it, one
grasp per pick (3D with depth), their settings from the parameters, drawn as grippers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from random_heads import heads_for

from affordance_ros.config import load_defaults
from affordance_ros.core import collision, grasps
from affordance_ros.core import heatmap as hm
from affordance_ros.core import pipeline as pl
from affordance_ros.core.backbone import Features
from affordance_ros.core.draw import overlay
from affordance_ros.core.geometry import Intrinsics
from affordance_ros.core.head import Head, HeadFile, HeadInfo, ScoringHead
from affordance_ros.core.picks import pixel_picks
from affordance_ros.core.pipeline import (
    GraspSettings,
    Pipeline,
    PipelineSettings,
    SettingsError,
    build_pipeline,
    running_head,
)
from affordance_ros.core.refine import refined_heatmap
from affordance_ros.core.support import support_plane
from affordance_ros.synthetic import scenes


@pytest.fixture(scope="module")
def frame() -> scenes.SceneFrame:
    return next(scenes.sequence(3, n_scenes=1, frames_per_scene=1, width=160, height=120))


def _depth(frame: scenes.SceneFrame) -> tuple[np.ndarray, Intrinsics]:
    depth = frame.depth_mm.astype(np.float32) / 1000
    depth[frame.depth_mm == 0] = np.nan
    return depth, Intrinsics.from_k(frame.camera.k)


def settings(**changes: float) -> PipelineSettings:
    """The configured settings with ``changes`` (parameter names)."""
    return PipelineSettings.from_settings(changes)


def test_finish_refines_picks_pixels_and_gives_one_grasp_per_pick(tiny_backbone, frame):
    pipeline = Pipeline(tiny_backbone, settings=settings(
        top_k=4, min_separation=15.0, refine_radius=1.0, gripper_max_width=0.03,
        grasp_margin=0.005))
    depth, intrinsics = _depth(frame)
    result = pipeline.process(frame.rgb, depth, intrinsics, want_overlay=True)
    geo = result.features.geometry
    np.testing.assert_array_equal(result.heatmap,
                                  refined_heatmap(result.scores, frame.rgb, geo, 1.0))
    assert result.picks == pixel_picks(result.heatmap, result.scores, geo, 4, 15.0)
    assert len(result.grasps) == len(result.picks) == 4
    assert [g.pick for g in result.grasps] == result.picks
    assert all(g.has_3d and g.width <= 0.03 for g in result.grasps)
    proposed = grasps.propose(result.heatmap, result.picks, geo, depth, intrinsics,
                              gripper_max_width=0.03, margin=0.005)
    expected = collision.check_grasps(proposed, depth, intrinsics,
                                      pipeline.settings.grasp.gripper,
                                      support_plane(depth, intrinsics), 0.005)
    assert result.grasps == expected and all(g.collision for g in expected)
    assert pipeline.settings.grasp.gripper.max_width == 0.03
    drawn = overlay(frame.rgb, result.heatmap, pipeline.settings.overlay_alpha,
                    grasps=expected)
    np.testing.assert_array_equal(result.overlay, drawn)
    assert not np.array_equal(result.overlay, overlay(frame.rgb, result.heatmap))


@pytest.mark.parametrize("far", [65.535, 1e30])
def test_depth_outside_depth_min_max_counts_as_none(tiny_backbone, frame, far):
    """16UC1 65535 (a driver's 'invalid', 65.5 m) or a 32FC1 1e30 gives no grasp that far
    away: out of depth_min .. depth_max it is no depth; in range it is used as before."""
    depth, intrinsics = _depth(frame)
    pipeline = Pipeline(tiny_backbone, settings=settings(top_k=3))
    assert (pipeline.settings.depth_min, pipeline.settings.depth_max) == \
        (load_defaults()["depth_min"], load_defaults()["depth_max"])
    near = pipeline.process(frame.rgb, depth, intrinsics)
    assert all(g.has_3d for g in near.grasps) and np.isfinite(near.points).all()
    for absurd in (np.full_like(depth, far), np.full_like(depth, 0.01)):
        result = pipeline.process(frame.rgb, absurd, intrinsics)
        assert result.grasps and not any(g.has_3d for g in result.grasps)
        assert np.isnan(result.points).all()
    mixed = np.where(np.arange(depth.shape[1]) < depth.shape[1] // 2, depth, far)
    result = pipeline.process(frame.rgb, mixed.astype(np.float32), intrinsics)
    assert all(g.position[2] < 10.0 for g in result.grasps if g.has_3d)
    assert np.nanmax(result.points[:, 2], initial=0.0) < 10.0
    wide = Pipeline(tiny_backbone, settings=settings(top_k=3, depth_max=100.0))
    assert all(g.has_3d for g in wide.process(frame.rgb, np.full_like(depth, 65.535),
                                              intrinsics).grasps)


def _task_frame(backbone, frame: scenes.SceneFrame
                ) -> tuple[Pipeline, np.ndarray, Intrinsics, Features, np.ndarray,
                           dict[str, np.ndarray]]:
    """A pipeline of three task heads and one RGB-D frame's model stage, with a strip of
    depth out of range (so the range filter has something to do)."""
    pipeline = Pipeline(backbone, heads_for(backbone, ("graspable", "cut", "scoop")),
                        settings(top_k=3))
    depth, intrinsics = _depth(frame)
    depth[:, :10] = 65.535
    features, scores, extra = pipeline.infer_tasks(frame.rgb, {}, ("cut", "scoop"))
    return pipeline, depth, intrinsics, features, scores, extra


def test_a_frames_other_tasks_are_what_finish_gives_each_of_them(tiny_backbone, frame):
    pipeline, depth, intrinsics, features, scores, extra = _task_frame(tiny_backbone, frame)
    main = pipeline.finish(frame.rgb, features, scores, depth, intrinsics)
    tasks = pipeline.finish_tasks(frame.rgb, main, {"graspable": scores, **extra})
    assert list(tasks) == ["graspable", "cut", "scoop"] and tasks["graspable"] is main
    for task, task_scores in extra.items():
        alone = pipeline.finish(frame.rgb, features, task_scores, depth, intrinsics)
        together = tasks[task]
        np.testing.assert_array_equal(together.heatmap, alone.heatmap)
        np.testing.assert_array_equal(together.points, alone.points)
        assert together.picks == alone.picks and together.no_picks == alone.no_picks
        assert together.grasps == alone.grasps and any(g.has_3d for g in together.grasps)
        assert together.support == alone.support is not None


def test_a_settings_change_while_a_frame_is_in_flight_reaches_none_of_its_tasks(
        tiny_backbone, frame):
    """The node swaps ``pipeline.settings`` from its parameter callback while output
    workers finish frames: a frame's other tasks keep the settings its main result had."""
    pipeline, depth, intrinsics, features, scores, extra = _task_frame(tiny_backbone, frame)
    main = pipeline.finish(frame.rgb, features, scores, depth, intrinsics)
    pipeline.settings = pipeline.settings.changed({"top_k": 1, "depth_max": 1.0, "depth_min": 1.0})
    tasks = pipeline.finish_tasks(frame.rgb, main, {"graspable": scores, **extra})
    for task in extra:
        assert tasks[task].settings is main.settings and len(tasks[task].picks) == 3
        assert any(g.has_3d for g in tasks[task].grasps)   # main's depth range, not 1 m only


def test_a_frame_filters_its_depth_and_fits_its_support_once_for_every_task(
        tiny_backbone, frame, monkeypatch):
    pipeline, depth, intrinsics, features, scores, extra = _task_frame(tiny_backbone, frame)
    calls = {"support_plane": 0, "depth_in_range": 0}

    def counted(module, name):
        real = getattr(module, name)

        def count(*args, **kwargs):
            calls[name] += 1
            return real(*args, **kwargs)
        monkeypatch.setattr(module, name, count)

    counted(pl, "support_plane")
    counted(grasps, "support_plane")
    counted(pl, "depth_in_range")
    main = pipeline.finish(frame.rgb, features, scores, depth, intrinsics)
    tasks = pipeline.finish_tasks(frame.rgb, main, {"graspable": scores, **extra})
    assert calls == {"support_plane": 1, "depth_in_range": 1}
    assert all(any(g.has_3d for g in r.grasps) for r in tasks.values())


def test_without_depth_the_grasps_are_2d_and_radius_0_leaves_the_heatmap_unrefined(
        tiny_backbone, frame):
    result = Pipeline(tiny_backbone, settings=settings(refine_radius=0.0)).process(frame.rgb)
    np.testing.assert_array_equal(result.heatmap,
                                  hm.heatmap(result.scores, result.features.geometry))
    assert result.grasps and not any(g.has_3d for g in result.grasps)
    assert all(np.isfinite(g.angle) and g.width_px > 0 for g in result.grasps)


def test_the_grasp_settings_come_from_the_parameters(tiny_dinov2_dir):
    defaults = load_defaults()
    settings = dict(defaults, backbone=str(tiny_dinov2_dir), device="cpu", dtype="float32",
                    refine_radius=2.0, gripper_max_width=0.05, grasp_margin=0.0,
                    gripper_finger_length=0.06, grasp_standoff=0.2, depth_min=0.3,
                    depth_max=2.5)
    pipeline = build_pipeline(settings)
    assert (pipeline.settings.depth_min, pipeline.settings.depth_max) == (0.3, 2.5)
    model = collision.Gripper(**{**{f: defaults[n] for f, n in
                                    collision.Gripper.PARAMETERS.items()},
                                 "max_width": 0.05, "finger_length": 0.06, "standoff": 0.2})
    assert pipeline.settings.grasp == GraspSettings(defaults["top_k"],
                                                    defaults["min_separation"], 2.0, 0.05, 0.0,
                                                    model)
    by_hand = Pipeline(pipeline.backbone)   # the configured values where none are given
    assert by_hand.settings == PipelineSettings.from_settings(defaults)
    assert by_hand.settings.parameters() == {name: defaults[name]
                                             for name in PipelineSettings.PARAMETER_NAMES}
    assert by_hand.settings.grasp.gripper == collision.Gripper.from_settings(defaults)


def test_the_settings_are_one_value_checked_once_and_changed_whole():
    """Out of a parameter's range is refused when the value is made, naming it; a change
    makes a new value (the old one, which a frame in flight may hold, stays as it was)."""
    defaults = load_defaults()
    with pytest.raises(SettingsError, match=r"^pipeline setting top_k: 0 is outside 1 \.\. 100$"):
        settings(top_k=0)
    with pytest.raises(SettingsError, match="pipeline setting gripper_palm_width: "):
        settings(gripper_palm_width=2.0)
    old = settings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        old.top_k = 3
    new = old.changed({"top_k": 2, "gripper_max_width": 0.05, "grasp_depth": 0.03,
                       "publish_overlay": False})   # not a pipeline setting: not read
    assert (old.top_k, old.gripper.max_width) == (defaults["top_k"],
                                                  defaults["gripper_max_width"])
    assert (new.top_k, new.grasp.top_k, new.gripper.max_width, new.grasp.gripper_max_width,
            new.grasp.gripper.depth) == (2, 2, 0.05, 0.05, 0.03)
    assert new.changed({}) == new and new.parameters()["grasp_depth"] == 0.03
    unchecked = dataclasses.replace(old, check_grasps=False)
    assert unchecked.grasp.gripper is None and unchecked.changed({"top_k": 2}).grasp.gripper \
        is None
    with pytest.raises(SettingsError, match="depth_max"):
        old.changed({"depth_max": 0.5})


def test_one_warning_for_a_head_trained_with_other_preprocessing(tiny_backbone):
    """At start (build_pipeline) and on a hot swap (the node) alike: running_head."""
    info = HeadInfo(backbone=tiny_backbone.spec, feature_dim=tiny_backbone.feature_dim,
                    mode="crop", input_size=448)
    head = HeadFile([Head(ScoringHead(tiny_backbone.feature_dim).eval(), info)], "crop.st")
    warnings: list[str] = []
    assert running_head(head, tiny_backbone, warnings.append) is head
    assert warnings == ["head crop.st was trained with crop 448px, running with "
                        f"{tiny_backbone.mode} {tiny_backbone.input_size}px"]
    same = HeadFile([Head(ScoringHead(tiny_backbone.feature_dim).eval(), HeadInfo(
        backbone=tiny_backbone.spec, feature_dim=tiny_backbone.feature_dim,
        mode=tiny_backbone.mode, input_size=tiny_backbone.input_size))], "same.st")
    assert running_head(same, tiny_backbone, pytest.fail) is same
    assert running_head(None, tiny_backbone, pytest.fail) is None
