"""Tests for affordance_ros.core.panels: each scorer drawn as the node draws it, the tasks
side by side, one panel of them."""

from __future__ import annotations

import numpy as np
import pytest
from random_heads import heads_for

from affordance_ros.core.images import panel
from affordance_ros.core.panels import comparison_tiles, heatmap_panel, scorer_overlay
from affordance_ros.core.pipeline import Pipeline, PipelineSettings


@pytest.fixture
def frame(rng) -> np.ndarray:
    return rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)


def test_a_scorer_overlay_is_the_overlay_the_pipeline_publishes(tiny_backbone, frame):
    """The main scorer's tile is ``~/overlay`` itself: its refined heatmap with the grasps of
    its pixel picks, at the pipeline's overlay weight."""
    pipeline = Pipeline(tiny_backbone, heads_for(tiny_backbone, ("graspable",)),
                        PipelineSettings.from_settings(
                            {"top_k": 3, "min_separation": 6.0, "overlay_alpha": 0.7}))
    result = pipeline.process(frame, want_overlay=True)
    assert result.grasps
    tile = scorer_overlay(frame, result.features.geometry, result.scores,
                          pipeline.settings.grasp, pipeline.settings.overlay_alpha)
    np.testing.assert_array_equal(tile, result.overlay)
    other = scorer_overlay(frame, result.features.geometry, result.scores,
                           pipeline.settings.grasp, 0.2)
    assert not np.array_equal(other, result.overlay)


def test_panels_show_the_tasks_side_by_side(tiny_backbone, frame):
    pipeline = Pipeline(tiny_backbone, heads_for(tiny_backbone, ("graspable", "cut")))
    result = pipeline.process(frame, want_overlay=True)
    tiles, titles = comparison_tiles(pipeline, frame, result)
    assert titles == ["RGB", "DINO-norm baseline", "graspable", "cut"]
    np.testing.assert_array_equal(tiles[2], result.overlay)
    tiles, titles = comparison_tiles(pipeline, frame, result, baseline=False)
    assert titles == ["RGB", "graspable", "cut"] and len(tiles) == 3
    cut = pipeline.score_tasks(result.features, ["cut"])["cut"]
    np.testing.assert_array_equal(tiles[2], scorer_overlay(
        frame, result.features.geometry, cut, pipeline.settings.grasp,
        pipeline.settings.overlay_alpha))
    single = Pipeline(tiny_backbone, pipeline.heads.head("cut"))
    assert comparison_tiles(single, frame, single.process(frame))[1] == \
        ["RGB", "DINO-norm baseline", "head"]
    assert comparison_tiles(single, frame, single.process(frame), False)[1] == \
        ["RGB", "cut"]


def test_heatmap_panel_is_the_tiles_side_by_side_with_the_frames_result(tiny_backbone, frame):
    pipeline = Pipeline(tiny_backbone, heads_for(tiny_backbone, ("graspable", "cut")))
    image, result = heatmap_panel(pipeline, frame)
    assert result.overlay is not None and result.picks == pipeline.process(frame).picks
    np.testing.assert_array_equal(image, panel(*comparison_tiles(pipeline, frame, result)))
    alone, _ = heatmap_panel(pipeline, frame, baseline=False)
    assert alone.shape[1] < image.shape[1]
