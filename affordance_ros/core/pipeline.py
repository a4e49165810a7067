"""The frame path every door shares: :meth:`Pipeline.infer` (backbone and scorer, all
the torch work), then :meth:`Pipeline.finish` (heatmap, pixel picks, grasps, points,
overlay).

Doors only translate messages or files into an RGB frame (plus optional depth and
intrinsics) and the :class:`FrameResult` back out; everything in between happens here, so
live and replayed frames take exactly one code path. The node and the bag replay run the
two stages through :mod:`.frames` (the node on different threads); a single image takes
:meth:`Pipeline.process`, the two in one call.

A head file may hold several task heads (:class:`~.head.HeadFile`); one backbone forward
feeds them all. The first task is the main one: :meth:`Pipeline.infer` and
:meth:`Pipeline.score` give its scores, as before tasks. :meth:`Pipeline.infer_tasks`
also scores the other tasks asked for, from the same file, and :meth:`Pipeline.finish`
turns each task's scores into its heatmap and picks.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..config import configured
from . import collision
from . import grasps as gr
from . import heatmap as hm
from .backbone import Backbone, Features
from .default_head import fitted, head_label, load_setting
from .depth_inputs import DepthInputError, with_depth
from .geometry import FrameGeometry, Intrinsics, deproject, depth_in_range
from .head import Head, HeadFile
from .refine import Guide, frame_guide, refined_heatmap


@dataclass
class FrameResult:
    """Everything one frame produces."""

    heatmap: np.ndarray             # (H, W) float32 in [0, 1], original frame size, refined
    scores: np.ndarray              # (rows, cols) raw scores of the scorer in use
    picks: list[hm.GraspPoint]      # the heatmap's best pixels, best first
    points: np.ndarray              # (K, 3) float32 camera-frame metres at the picks; NaN
    #                                 without depth
    features: Features
    overlay: np.ndarray | None = None   # RGB uint8 with the grasps drawn, only when asked for
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    grasps: list[gr.Grasp] = field(default_factory=list)  # one per pick, in order: 2D always,
    #                                 3D with depth and intrinsics (grasps.py's frame)
    no_picks: str = ""              # why ``picks`` is empty: see heatmap.no_picks_reason
    guide: Guide | None = None      # the refinement's guide of this frame, for its other maps
    gripper: collision.Gripper = field(default_factory=collision.Gripper)  # the model the
    #                                 grasps were checked with (and ~/grasp_markers draw)


@dataclass(frozen=True)
class GraspSettings:
    """How a scorer's patch grid becomes the heatmap, the picks and their grasps: the node
    parameters of these names."""

    top_k: int
    min_separation: float
    refine_radius: float
    gripper_max_width: float
    grasp_margin: float
    #: the model each 3D grasp is checked with against the depth (None: not checked)
    gripper: collision.Gripper | None = None

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> GraspSettings:
        """From parameter settings (the keys of ``config/affordance.yaml``)."""
        return cls(int(settings["top_k"]), float(settings["min_separation"]),
                   float(settings["refine_radius"]), float(settings["gripper_max_width"]),
                   float(settings["grasp_margin"]), collision.Gripper.from_settings(settings))


def grasp_outputs(rgb: np.ndarray, geo: FrameGeometry, scores: np.ndarray,
                  settings: GraspSettings, depth_m: np.ndarray | None = None,
                  intrinsics: Intrinsics | None = None, guide: Guide | None = None
                  ) -> tuple[np.ndarray, list[hm.GraspPoint], list[gr.Grasp]]:
    """A scorer's grid as the frame's heatmap (refined by the frame, on ``guide`` when
    given), its top-K pixel picks and one grasp per pick; with depth, each 3D grasp checked
    against it with ``settings.gripper`` (:func:`.collision.check_grasps`)."""
    heat = refined_heatmap(scores, rgb, geo, settings.refine_radius, guide=guide)
    if hm.no_picks_reason(scores):   # a broken or constant scorer: nothing for a planner
        return heat, [], []
    picks = gr.pixel_picks(heat, scores, geo, settings.top_k, settings.min_separation)
    usable = (depth_m is not None and intrinsics is not None
              and depth_m.shape[:2] == heat.shape)
    support = gr.support_plane(depth_m, intrinsics) if usable and picks else None
    found = gr.propose(heat, picks, geo, depth_m, intrinsics,
                       gripper_max_width=settings.gripper_max_width,
                       margin=settings.grasp_margin, support=support)
    if usable and settings.gripper is not None:
        found = collision.check_grasps(found, depth_m, intrinsics, settings.gripper, support,
                                       settings.grasp_margin)
    return heat, picks, found


def planner_grasps(grasps: Sequence[gr.Grasp]) -> list[gr.Grasp]:
    """The grasps a planner is given (``~/grasps``), best first: the 3D ones the check
    against the depth found free (or, where it did not run, every 3D one)."""
    return [g for g in grasps if g.has_3d and g.collision in (collision.FREE, "")]


def score_features(features: Features, head: Head | None) -> np.ndarray:
    """Patch scores from the head (of any kind: it builds its own inputs from the frame's
    features), or the DINO feature-norm baseline when there is none."""
    return features.norms if head is None else head.score_features(features)


class Pipeline:
    """A backbone, the task heads of one head file (none: the DINO-norm baseline) and the
    output settings. A head swap is one attribute assignment of a whole file, so a frame in
    flight scores every task with the old file or the new one, never a mix."""

    def __init__(self, backbone: Backbone, head: Head | HeadFile | None = None,
                 top_k: int = 5,
                 min_separation: float = 0.0, overlay_alpha: float = 0.5,
                 refine_radius: float | None = None, gripper_max_width: float | None = None,
                 grasp_margin: float | None = None, gripper: collision.Gripper | None = None,
                 check_grasps: bool = True, depth_min: float | None = None,
                 depth_max: float | None = None) -> None:
        """The grasp and depth parameters left out are ``config/affordance.yaml``'s;
        ``gripper``'s opening is ``gripper_max_width``'s. ``check_grasps``: check the 3D
        grasps against the depth (False: as proposed, for benchmarks of the check)."""
        self.backbone = backbone
        self.top_k = top_k
        self.min_separation = min_separation
        self.overlay_alpha = overlay_alpha
        self.refine_radius = float(configured("refine_radius") if refine_radius is None
                                   else refine_radius)
        self.gripper_max_width = float(configured("gripper_max_width")
                                       if gripper_max_width is None else gripper_max_width)
        self.grasp_margin = float(configured("grasp_margin") if grasp_margin is None
                                  else grasp_margin)
        self.gripper = gripper or collision.Gripper.from_settings(
            {name: configured(name) for name in collision.Gripper.PARAMETERS.values()})
        self.check_grasps = check_grasps
        #: Depths outside this range (m) count as none (:func:`~.geometry.depth_in_range`).
        self.depth_min = float(configured("depth_min") if depth_min is None else depth_min)
        self.depth_max = float(configured("depth_max") if depth_max is None else depth_max)
        self._heads: HeadFile | None = None
        self.set_head(head)

    @property
    def grasp_settings(self) -> GraspSettings:
        """The picking and grasp settings now (one snapshot per frame)."""
        gripper = replace(self.gripper, max_width=self.gripper_max_width)
        return GraspSettings(self.top_k, self.min_separation, self.refine_radius,
                             self.gripper_max_width, self.grasp_margin,
                             gripper if self.check_grasps else None)

    @property
    def head(self) -> Head | None:
        """The main task's head (None: the baseline)."""
        heads = self._heads
        return None if heads is None else heads.first

    @property
    def heads(self) -> HeadFile | None:
        return self._heads

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks scored, the main one first; none for the baseline."""
        heads = self._heads
        return () if heads is None else heads.tasks

    def set_head(self, head: Head | HeadFile | None) -> None:
        """Swap the scorer, one head or a whole head file (:meth:`HeadFile.select` picks
        its tasks), after checking it fits the backbone (raises HeadError if not)."""
        if head is not None:
            head.check_compatible(self.backbone.spec, self.backbone.feature_dim)
        self._heads = HeadFile([head], head.source) if isinstance(head, Head) else head

    def scorer_name(self) -> str:
        heads = self._heads
        if heads is None:
            return "dino-norm baseline"
        name = head_label(heads.source)
        return name if len(heads) == 1 else f"{name} (tasks {', '.join(heads.tasks)})"

    def process(self, rgb: np.ndarray, depth_m: np.ndarray | None = None,
                      intrinsics: Intrinsics | None = None,
                      want_overlay: bool = False) -> FrameResult:
        """Heatmap, top-K picks and their grasps (3D points and grasps when depth is
        given) for one RGB frame."""
        timings: dict[str, float] = {}
        features, scores = self.infer(rgb, timings, depth_m)
        return self.finish(rgb, features, scores, depth_m, intrinsics, want_overlay, timings)

    def infer(self, rgb: np.ndarray, timings: dict[str, float],
              depth_m: np.ndarray | None = None) -> tuple[Features, np.ndarray]:
        """The model stage, all the torch work (see :mod:`.frames`): backbone features and
        the patch scores of the main scorer; its seconds go to ``timings["backbone"]``."""
        features, scores, _ = self.infer_tasks(rgb, timings, (), depth_m)
        return features, scores

    def needs_depth(self, tasks: Iterable[str] = ()) -> bool:
        """Whether the main head or that of one of ``tasks`` is a depth head: the model
        stage then needs the frame's depth."""
        heads = self._heads
        return heads is not None and heads.needs_depth((heads.first.task, *tasks))

    def infer_tasks(self, rgb: np.ndarray, timings: dict[str, float],
                    tasks: Iterable[str], depth_m: np.ndarray | None = None
                    ) -> tuple[Features, np.ndarray, dict[str, np.ndarray]]:
        """:meth:`infer` plus the scores of ``tasks`` (:meth:`score_tasks`), all from
        one forward and one head file. A depth head among them gets the depth inputs of
        ``depth_m`` (metres, the frame's size; the features then carry them); a frame
        without usable depth for it is a one-line :class:`DepthInputError`, never a score
        on zeros."""
        start = time.perf_counter()
        tasks = tuple(tasks)
        features = self.backbone.features([rgb])[0]
        heads = self._heads
        if self.needs_depth(tasks):
            try:
                features = with_depth(features, depth_in_range(depth_m, self.depth_min,
                                                               self.depth_max))
            except DepthInputError as exc:
                raise DepthInputError(f"{self.scorer_name()} has a depth head: {exc}, so "
                                      "the frame is not scored") from None
        scores = score_features(features, None if heads is None else heads.first)
        extra = _score_tasks(features, heads, tasks)
        timings["backbone"] = time.perf_counter() - start
        return features, scores, extra

    def score(self, features: Features) -> np.ndarray:
        """Patch scores of the main scorer."""
        return score_features(features, self.head)

    def score_tasks(self, features: Features,
                    tasks: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Raw patch scores per task, in file order: of ``tasks`` (None: every task); a
        task the running file lacks (one swapped out meanwhile) is left out. Empty for the
        baseline."""
        heads = self._heads
        if heads is None:
            return {}
        return _score_tasks(features, heads, heads.tasks if tasks is None else tasks)

    def finish(self, rgb: np.ndarray, features: Features, scores: np.ndarray,
               depth_m: np.ndarray | None = None, intrinsics: Intrinsics | None = None,
               want_overlay: bool = False,
               timings: dict[str, float] | None = None,
               guide: Guide | None = None) -> FrameResult:
        """Everything after the model (numpy and OpenCV only); split out so batched callers
        and the node's output thread share it. ``guide``: the ``guide`` of another result of
        the same frame (another task's), whose refinement then costs less."""
        start = time.perf_counter()
        settings = self.grasp_settings
        depth_m = depth_in_range(depth_m, self.depth_min, self.depth_max)
        if guide is None:
            guide = frame_guide(rgb, features.geometry, settings.refine_radius)
        heat, picks, found = grasp_outputs(rgb, features.geometry, scores, settings, depth_m,
                                           intrinsics, guide)
        points = deproject(np.array([p.u for p in picks], dtype=int),
                           np.array([p.v for p in picks], dtype=int),
                           depth_m, intrinsics, rgb.shape[:2])
        image = hm.overlay(rgb, heat, self.overlay_alpha, grasps=found) if want_overlay \
            else None
        timings = dict(timings or {})
        timings["post"] = time.perf_counter() - start
        return FrameResult(heat, scores, picks, points, features, image, timings, found,
                           "" if picks else hm.no_picks_reason(scores), guide,
                           settings.gripper or self.gripper)


    def finish_tasks(self, rgb: np.ndarray, main: FrameResult,
                     task_scores: Mapping[str, np.ndarray],
                     depth_m: np.ndarray | None = None,
                     intrinsics: Intrinsics | None = None) -> dict[str, FrameResult]:
        """Each task's result for the frame whose main result is ``main`` (in the order of
        ``task_scores``): the main task reuses ``main``, the others share its guide."""
        main_task = next(iter(self.tasks), None)
        return {task: main if task == main_task else self.finish(
                    rgb, main.features, scores, depth_m, intrinsics, guide=main.guide)
                for task, scores in task_scores.items()}


def _score_tasks(features: Features, heads: HeadFile | None,
                 tasks: Iterable[str]) -> dict[str, np.ndarray]:
    if heads is None:
        return {}
    wanted = set(tasks)
    return {head.task: head.score_features(features) for head in heads
            if head.task in wanted}


def build_pipeline(settings: dict, warn: Callable[[str], object] | None = None,
                   tasks: Sequence[str] | None = None) -> Pipeline:
    """A pipeline from parameter settings (the keys of ``config/affordance.yaml``), running
    ``tasks`` of the head file in that order (None or empty: all of them). The ``head``
    setting as :func:`.default_head.load_setting` reads it: empty is the shipped head, which
    on a backbone it does not fit gives way to the baseline with one warning. The head file
    comes before the backbone: a bad file or task fails before the slow load."""
    head = load_setting(settings.get("head") or "", tasks or ())
    backbone = Backbone(settings["backbone"], settings["device"], settings["dtype"],
                        settings["mode"], int(settings["input_size"]),
                        engine=settings.get("engine", configured("engine")))
    head = fitted(head, backbone.spec, backbone.feature_dim, warn)  # before any other warning
    if head is not None and warn and head.preprocessing_differs(backbone.mode,
                                                                backbone.input_size):
        warn(f"head {head.source} was trained with {head.info.mode} {head.info.input_size}px, "
             f"running with {backbone.mode} {backbone.input_size}px")
    grasp = GraspSettings.from_settings(settings)
    return Pipeline(backbone, head, grasp.top_k, grasp.min_separation,
                    float(settings["overlay_alpha"]), grasp.refine_radius,
                    grasp.gripper_max_width, grasp.grasp_margin, grasp.gripper,
                    depth_min=float(settings["depth_min"]),
                    depth_max=float(settings["depth_max"]))


def scorer_overlay(rgb: np.ndarray, geo: FrameGeometry, scores: np.ndarray,
                   settings: GraspSettings, alpha: float) -> np.ndarray:
    """One scorer's heatmap over the frame with its own grasps, as :meth:`Pipeline.finish`
    would draw them (comparison panels)."""
    heat, _, found = grasp_outputs(rgb, geo, scores, settings)
    return hm.overlay(rgb, heat, alpha, grasps=found)


def comparison_tiles(pipeline: Pipeline, rgb: np.ndarray, result: FrameResult,
                     baseline: bool = True) -> tuple[list[np.ndarray], list[str]]:
    """RGB | DINO-norm baseline | each task of the head file (when there is one), each
    scorer's heatmap with its own top-K picks under the pipeline's settings, as the node
    would publish them. One task beside the baseline is titled "head", as before tasks;
    otherwise each task by its name. Without ``baseline``, a pipeline with a head shows
    RGB | task 1 | task 2 | ..."""
    geo, settings = result.features.geometry, pipeline.grasp_settings

    def tile(scores: np.ndarray) -> np.ndarray:
        return scorer_overlay(rgb, geo, scores, settings, pipeline.overlay_alpha)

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
    from .images import panel

    result = pipeline.process(rgb, depth_m, want_overlay=True)
    return panel(*comparison_tiles(pipeline, rgb, result, baseline)), result
