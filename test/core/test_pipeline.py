"""Tests for affordance_ros.core.pipeline with head files of several tasks: one forward
scores every task, the main task stays what single-scorer callers get, a swap is a file."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from random_heads import heads_for

from affordance_ros.config import load_defaults
from affordance_ros.core.head import Head, HeadError, HeadFile, HeadInfo, ScoringHead, save_heads
from affordance_ros.core.pipeline import Pipeline, PipelineSettings, build_pipeline, grasp_outputs


@pytest.fixture
def frame(rng) -> np.ndarray:
    return rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)


def test_one_forward_scores_every_task_asked_for(tiny_backbone, frame, monkeypatch):
    heads = heads_for(tiny_backbone, ("graspable", "cut", "scoop"))
    pipeline = Pipeline(tiny_backbone, heads, PipelineSettings.from_settings({"top_k": 3}))
    forwards = []
    features_of = tiny_backbone.features
    monkeypatch.setattr(tiny_backbone, "features",
                        lambda images: forwards.append(1) or features_of(images))
    timings: dict[str, float] = {}
    features, main, extra = pipeline.infer_tasks(frame, timings, ["scoop", "cut"])
    assert len(forwards) == 1 and timings["backbone"] > 0
    assert list(extra) == ["cut", "scoop"]   # file order
    for head in heads:
        expected = head.score(features.tokens)
        np.testing.assert_array_equal(pipeline.score_tasks(features)[head.task], expected)
        if head.task != "graspable":
            np.testing.assert_array_equal(extra[head.task], expected)
    np.testing.assert_array_equal(main, heads.head("graspable").score(features.tokens))
    assert pipeline.tasks == ("graspable", "cut", "scoop")
    assert pipeline.head is heads.first
    # A task's own heatmap and picks are the main path's, on that task's scores.
    result = pipeline.finish(frame, features, extra["cut"])
    heat, picks, _ = grasp_outputs(frame, features.geometry, extra["cut"],
                                   pipeline.settings.grasp)
    np.testing.assert_array_equal(result.heatmap, heat)
    assert result.picks == picks
    assert pipeline.infer(frame, {})[1].tolist() == main.tolist()


def test_a_swap_swaps_the_whole_file_and_unknown_tasks_are_left_out(tiny_backbone, frame):
    pipeline = Pipeline(tiny_backbone, heads_for(tiny_backbone, ("graspable", "cut")))
    features = tiny_backbone.features([frame])[0]
    new = heads_for(tiny_backbone, ("pound", "graspable"), seed=7)
    pipeline.set_head(new)
    scores = pipeline.score_tasks(features, ["cut", "graspable"])
    assert list(scores) == ["graspable"]   # cut went with the old file
    np.testing.assert_array_equal(scores["graspable"],
                                  new.head("graspable").score(features.tokens))
    np.testing.assert_array_equal(pipeline.score(features),
                                  new.head("pound").score(features.tokens))
    pipeline.set_head(None)
    assert pipeline.tasks == () and pipeline.score_tasks(features) == {}
    np.testing.assert_array_equal(pipeline.score(features), features.norms)
    pipeline.set_head(new.head("graspable"))   # one head is a file of one task
    assert pipeline.tasks == ("graspable",)


def test_build_pipeline_runs_the_tasks_asked_for(tiny_backbone, tmp_path):
    path = save_heads(heads_for(tiny_backbone, ("graspable", "cut", "scoop")),
                      tmp_path / "tasks.safetensors")
    settings = dict(load_defaults(), backbone=tiny_backbone.spec, head=str(path),
                    device="cpu", dtype="float32", mode="full", input_size=224, top_k=5,
                    min_separation=0.0, overlay_alpha=0.5, refine_radius=0.5,
                    gripper_max_width=0.08, grasp_margin=0.01, depth_min=0.1,
                    depth_max=10.0)
    assert build_pipeline(settings).tasks == ("graspable", "cut", "scoop")
    pipeline = build_pipeline(settings, tasks=["scoop", "graspable"])
    assert pipeline.tasks == ("scoop", "graspable") and pipeline.head.task == "scoop"
    assert "tasks scoop, graspable" in pipeline.scorer_name()
    with pytest.raises(HeadError, match=r"no task 'pound' .*its tasks: graspable, cut, scoop"):
        build_pipeline(settings, tasks=["pound"])


def test_the_pipeline_scores_a_context_head_from_the_frame_features(tiny_backbone, frame,
                                                                    tmp_path):
    """Every frame path (the node, replay, heatmap) scores through the pipeline: a context
    head's scores there are its own on the frame's features, a hot swap to one works, and
    the tasks of a file of mixed kinds each score by their kind."""
    from affordance_ros.core.head import load_heads
    from affordance_ros.core.head_inputs import CONTEXT_INPUTS, patch_inputs

    dim = tiny_backbone.feature_dim
    torch.manual_seed(5)
    context = Head(ScoringHead(dim, "context").eval(),
                   HeadInfo(backbone=tiny_backbone.spec, feature_dim=dim, kind="context",
                            mode="full", input_size=224, task="cut"))
    path = save_heads(HeadFile([*heads_for(tiny_backbone, ("graspable",)), context]),
                      tmp_path / "mixed.safetensors")
    pipeline = Pipeline(tiny_backbone, heads_for(tiny_backbone, ("graspable",)))
    pipeline.set_head(load_heads(path).select(["cut", "graspable"]))   # the node's reload
    result = pipeline.process(frame)
    expected = context.module.score(patch_inputs(result.features, CONTEXT_INPUTS))
    np.testing.assert_allclose(result.scores, expected, rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(result.scores, context.score_features(result.features))
    scores = pipeline.score_tasks(result.features)
    np.testing.assert_array_equal(scores["cut"], result.scores)
    np.testing.assert_array_equal(scores["graspable"], load_heads(path).head(
        "graspable").score(result.features.tokens))
    assert result.heatmap.shape == frame.shape[:2] and result.picks


# -- depth heads: the model stage gets the frame's depth --------------------------------------
def test_a_depth_head_scores_the_frame_with_its_depth(tiny_backbone):
    from depth_heads import depth_heads, metres, scene_frame

    from affordance_ros.core.depth_inputs import with_depth
    from affordance_ros.core.head_inputs import patch_inputs
    from affordance_ros.core.panels import heatmap_panel

    scene = scene_frame()
    depth = metres(scene.depth_mm)
    heads = depth_heads(tiny_backbone.spec, tiny_backbone.feature_dim,
                        (("graspable", "depth"), ("cut", "neighbour_depth")))
    pipeline = Pipeline(tiny_backbone, heads, PipelineSettings.from_settings({"top_k": 3}))
    result = pipeline.process(scene.rgb, depth)
    assert result.features.depth is not None and result.picks
    features = with_depth(tiny_backbone.features([scene.rgb])[0], depth)
    head = heads.head("graspable")
    np.testing.assert_allclose(result.scores, head.module.score(
        patch_inputs(features, head.module.inputs)), rtol=1e-5, atol=1e-4)
    flat = pipeline.process(scene.rgb, np.full_like(depth, 0.8))   # the depth matters
    assert not np.allclose(flat.scores, result.scores)
    tasks = pipeline.score_tasks(result.features)
    np.testing.assert_array_equal(tasks["cut"], heads.head("cut").score_features(features))
    panel, panel_result = heatmap_panel(pipeline, scene.rgb, False, depth)
    np.testing.assert_array_equal(panel_result.scores, result.scores)
    assert panel.shape[1] > 3 * scene.rgb.shape[1]   # RGB | graspable | cut


@pytest.mark.parametrize(("depth", "reason"), [
    (None, "the frame has no depth"),
    (lambda d: np.zeros_like(d), "depth covers 0% of the frame"),
    (lambda d: d * 100, "depth covers 0% of the frame"),   # beyond depth_max: none
])
def test_a_depth_head_refuses_a_frame_without_depth_in_one_line(tiny_backbone, depth, reason):
    from depth_heads import depth_heads, metres, scene_frame

    from affordance_ros.core.depth_inputs import DepthInputError

    scene = scene_frame()
    pipeline = Pipeline(tiny_backbone, depth_heads(tiny_backbone.spec,
                                                   tiny_backbone.feature_dim))
    given = None if depth is None else depth(metres(scene.depth_mm))
    with pytest.raises(DepthInputError) as info:
        pipeline.process(scene.rgb, given)
    message = str(info.value)
    assert reason in message and "has a depth head" in message and "\n" not in message


def test_a_depth_task_needs_depth_only_when_it_is_asked_for(tiny_backbone):
    from depth_heads import depth_heads, metres, scene_frame

    from affordance_ros.core.depth_inputs import DepthInputError

    scene = scene_frame()
    heads = depth_heads(tiny_backbone.spec, tiny_backbone.feature_dim,
                        (("graspable", "linear"), ("cut", "depth")))
    pipeline = Pipeline(tiny_backbone, heads)
    assert not pipeline.needs_depth() and pipeline.needs_depth(["cut"])
    _, scores, extra = pipeline.infer_tasks(scene.rgb, {}, ())
    assert extra == {}
    with pytest.raises(DepthInputError, match="the frame has no depth"):
        pipeline.infer_tasks(scene.rgb, {}, ["cut"])
    _, with_depth_scores, extra = pipeline.infer_tasks(scene.rgb, {}, ["cut"],
                                                       metres(scene.depth_mm))
    np.testing.assert_array_equal(with_depth_scores, scores)   # the linear main task
    assert set(extra) == {"cut"}


def test_build_pipeline_checks_the_head_file_before_the_backbone_loads(tiny_backbone,
                                                                       tmp_path, monkeypatch):
    """A door's own rule (the node's: no depth head without use_depth) refuses before the
    slow load."""
    import affordance_ros.core.pipeline as pipeline_module

    path = save_heads(heads_for(tiny_backbone, ("graspable", "cut")),
                      tmp_path / "tasks.safetensors")
    settings = dict(load_defaults(), backbone=tiny_backbone.spec, head=str(path),
                    device="cpu", dtype="float32")
    monkeypatch.setattr(pipeline_module, "Backbone",
                        lambda *args, **kwargs: pytest.fail("the backbone was loaded"))
    seen = []

    def refuse(heads: HeadFile | None) -> None:
        seen.append(heads.tasks)
        raise HeadError("refused")

    with pytest.raises(HeadError, match=r"^refused$"):
        build_pipeline(settings, tasks=["cut"], check_heads=refuse)
    assert seen == [("cut",)]
