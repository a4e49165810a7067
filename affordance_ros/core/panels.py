"""The composed pictures of "a scorer on a frame", one drawing for every door: each scorer's
heatmap over the frame with the grasps the pipeline would give a planner from it (refined
heatmap, pixel picks, grasps, under the pipeline's settings), as tiles (the bag replay's
panels, ``affordance evaluate --vis``) or one panel (``affordance heatmap``, the demo).
The primitives they draw with are :mod:`.draw`'s."""

from __future__ import annotations

import numpy as np

from .draw import overlay
from .geometry import FrameGeometry
from .images import panel
from .pipeline import FrameResult, GraspSettings, Pipeline, grasp_outputs, score_features


def scorer_overlay(rgb: np.ndarray, geo: FrameGeometry, scores: np.ndarray,
                   settings: GraspSettings, alpha: float) -> np.ndarray:
    """One scorer's heatmap over the frame with its own grasps, as :meth:`Pipeline.finish`
    would draw them (comparison panels)."""
    heat, _, found = grasp_outputs(rgb, geo, scores, settings)
    return overlay(rgb, heat, alpha, grasps=found)


def comparison_tiles(pipeline: Pipeline, rgb: np.ndarray, result: FrameResult,
                     baseline: bool = True) -> tuple[list[np.ndarray], list[str]]:
    """RGB | DINO-norm baseline | each task of the head file (when there is one), each
    scorer's heatmap with its own top-K picks under the pipeline's settings, as the node
    would publish them. One task beside the baseline is titled "head", as before tasks;
    otherwise each task by its name. Without ``baseline``, a pipeline with a head shows
    RGB | task 1 | task 2 | ..."""
    geo, settings = result.features.geometry, pipeline.settings

    def tile(scores: np.ndarray) -> np.ndarray:
        return scorer_overlay(rgb, geo, scores, settings.grasp, settings.overlay_alpha)

    tiles, titles = [rgb], ["RGB"]
    scores = pipeline.score_tasks(result.features)
    if baseline or not scores:
        tiles.append(tile(score_features(result.features, None)))
        titles.append("DINO-norm baseline")
    for rank, (task, task_scores) in enumerate(scores.items()):
        main = rank == 0 and result.overlay is not None
        tiles.append(result.overlay if main else tile(task_scores))
        titles.append("head" if baseline and len(scores) == 1 else task)
    return tiles, titles


def heatmap_panel(pipeline: Pipeline, rgb: np.ndarray, baseline: bool = True,
                  depth_m: np.ndarray | None = None) -> tuple[np.ndarray, FrameResult]:
    """:func:`comparison_tiles` side by side, for people who would rather look than read;
    with the frame's result (its main task's). ``depth_m``: the frame's depth, metres (a
    depth head needs it)."""
    result = pipeline.process(rgb, depth_m, want_overlay=True)
    return panel(*comparison_tiles(pipeline, rgb, result, baseline)), result
