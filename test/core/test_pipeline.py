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
