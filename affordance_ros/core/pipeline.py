"""The frame path every door shares: :meth:`Pipeline.infer` (backbone and scorer, all
the torch work), then :meth:`Pipeline.finish` (heatmap, pixel picks, grasps, points,
overlay).

Doors only translate messages or files into an RGB frame (plus optional depth and
intrinsics) and the :class:`FrameResult` back out; everything in between happens here, so
live and replayed frames take exactly one code path. The node and the bag replay run the
two stages through :mod:`affordance_ros.ros.frames` (the node on different threads); a
single image takes :meth:`Pipeline.process`, the two in one call.

A head file may hold several task heads (:class:`~.head.HeadFile`); one backbone forward
feeds them all. The first task is the main one: :meth:`Pipeline.infer` and
:meth:`Pipeline.score` give its scores, as before tasks. :meth:`Pipeline.infer_tasks`
also scores the other tasks asked for, from the same file, and :meth:`Pipeline.finish`
turns each task's scores into its heatmap and picks.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..config import PARAMETERS, configured
from ..errors import AffordanceError
from . import collision
from . import grasps as gr
from .backbone import Backbone, Features
from .default_head import fitted, head_label, load_setting
from .depth_inputs import DepthInputError, with_depth
from .draw import overlay
from .geometry import FrameGeometry, Intrinsics, deproject, depth_in_range
from .head import Head, HeadFile
from .heatmap import no_picks_reason
from .picks import GraspPoint, pixel_picks
from .refine import Guide, frame_guide, refined_heatmap
from .support import SupportPlane, support_plane


@dataclass
class FrameResult:
    """Everything one frame produces."""

    heatmap: np.ndarray             # (H, W) float32 in [0, 1], original frame size, refined
    scores: np.ndarray              # (rows, cols) raw scores of the scorer in use
    picks: list[GraspPoint]      # the heatmap's best pixels, best first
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
    depth_m: np.ndarray | None = None   # the frame's depth as its grasps read it (depths
    #                                 out of range NaN), for its other tasks
    support: SupportPlane | None = None  # the frame's support plane (None: none found, or
    #                                 no usable depth), for its other tasks
    settings: PipelineSettings | None = None  # what the frame was finished with, and
    intrinsics: Intrinsics | None = None      # its camera: its other tasks take the same


@dataclass(frozen=True)
class GraspSettings:
    """How a scorer's patch grid becomes the heatmap, the picks and their grasps: the node
    parameters of these names (made by :class:`PipelineSettings`, whose ``grasp`` it is)."""

    top_k: int
    min_separation: float
    refine_radius: float
    gripper_max_width: float
    grasp_margin: float
    #: the model each 3D grasp is checked with against the depth (None: not checked)
    gripper: collision.Gripper | None = None


def grasp_outputs(rgb: np.ndarray, geo: FrameGeometry, scores: np.ndarray,
                  settings: GraspSettings, depth_m: np.ndarray | None = None,
                  intrinsics: Intrinsics | None = None, guide: Guide | None = None,
                  support: SupportPlane | bool | None = True
                  ) -> tuple[np.ndarray, list[GraspPoint], list[gr.Grasp]]:
    """A scorer's grid as the frame's heatmap (refined by the frame, on ``guide`` when
    given), its top-K pixel picks and one grasp per pick; with depth, each 3D grasp checked
    against it with ``settings.gripper`` (:func:`.collision.check_grasps`). ``support``: the
    frame's :func:`.support.support_plane` where the caller has it already (True: found
    here, when there are picks to lift)."""
    heat = refined_heatmap(scores, rgb, geo, settings.refine_radius, guide=guide)
    if no_picks_reason(scores):   # a broken or constant scorer: nothing for a planner
        return heat, [], []
    picks = pixel_picks(heat, scores, geo, settings.top_k, settings.min_separation)
    usable = _depth_usable(depth_m, intrinsics, heat.shape)
    if support is True:
        support = support_plane(depth_m, intrinsics) if usable and picks else None
    found = gr.propose(heat, picks, geo, depth_m, intrinsics,
                       gripper_max_width=settings.gripper_max_width,
                       margin=settings.grasp_margin, support=support)
    if usable and settings.gripper is not None:
        found = collision.check_grasps(found, depth_m, intrinsics, settings.gripper, support,
                                       settings.grasp_margin)
    return heat, picks, found


def _depth_usable(depth_m: np.ndarray | None, intrinsics: Intrinsics | None,
                  size: tuple[int, ...]) -> bool:
    """Whether a frame of ``size`` (rows, cols) has depth its grasps can be lifted with."""
    return depth_m is not None and intrinsics is not None and depth_m.shape[:2] == size


def planner_grasps(grasps: Sequence[gr.Grasp]) -> list[gr.Grasp]:
    """The grasps a planner is given (``~/grasps``), best first: the 3D ones the check
    against the depth found free (or, where it did not run, every 3D one)."""
    return [g for g in grasps if g.has_3d and g.collision in (collision.FREE, "")]


def score_features(features: Features, head: Head | None) -> np.ndarray:
    """Patch scores from the head (of any kind: it builds its own inputs from the frame's
    features), or the DINO feature-norm baseline when there is none."""
    return features.norms if head is None else head.score_features(features)


class SettingsError(AffordanceError, ValueError):
    """A pipeline setting outside its parameter's range (``config.PARAMETERS``)."""


@dataclass(frozen=True)
class PipelineSettings:
    """Everything after the model as one value: how a scorer's grid becomes the heatmap, the
    picks and their grasps, the overlay's heatmap weight and the valid depth range, checked
    against the node parameters' ranges when made. A pipeline holds one and a change makes a
    new one, swapped whole (:attr:`Pipeline.settings`), so a frame in flight sees the old
    settings or the new ones, never a mix."""

    top_k: int
    min_separation: float
    refine_radius: float
    grasp_margin: float
    #: the gripper model (its ``max_width``: the parameter ``gripper_max_width``)
    gripper: collision.Gripper
    overlay_alpha: float
    #: Depths outside this range (m) count as none (:func:`~.geometry.depth_in_range`).
    depth_min: float
    depth_max: float
    #: check each 3D grasp against the depth with ``gripper`` (False: as proposed, for the
    #: benchmarks of the check)
    check_grasps: bool = True
    #: what :func:`grasp_outputs` takes, made once from the fields above
    grasp: GraspSettings = field(init=False, repr=False, compare=False)

    #: the parameters (``config/affordance.yaml``) a pipeline's settings are made from
    PARAMETER_NAMES: ClassVar[tuple[str, ...]] = (
        "top_k", "min_separation", "refine_radius", "grasp_margin",
        *collision.Gripper.PARAMETERS.values(), "overlay_alpha", "depth_min", "depth_max")

    def __post_init__(self) -> None:
        for name, value in self.parameters().items():
            try:
                PARAMETERS[name].check(value)
            except ValueError as exc:
                raise SettingsError(f"pipeline setting {name}: {exc}") from None
        object.__setattr__(self, "grasp", GraspSettings(
            self.top_k, self.min_separation, self.refine_radius, self.gripper.max_width,
            self.grasp_margin, self.gripper if self.check_grasps else None))

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any] | None = None,
                      check_grasps: bool = True) -> PipelineSettings:
        """From parameter settings (the keys of ``config/affordance.yaml``; one left out is
        the installed file's, :func:`~affordance_ros.config.configured`)."""
        given = dict(settings or {})
        value = {name: given[name] if name in given else configured(name)
                 for name in cls.PARAMETER_NAMES}
        return cls(int(value["top_k"]), float(value["min_separation"]),
                   float(value["refine_radius"]), float(value["grasp_margin"]),
                   collision.Gripper.from_settings(value), float(value["overlay_alpha"]),
                   float(value["depth_min"]), float(value["depth_max"]), check_grasps)

    def parameters(self) -> dict[str, int | float]:
        """The parameter settings these are made of (:attr:`PARAMETER_NAMES`)."""
        gripper = {name: getattr(self.gripper, part)
                   for part, name in collision.Gripper.PARAMETERS.items()}
        return {"top_k": self.top_k, "min_separation": self.min_separation,
                "refine_radius": self.refine_radius, "grasp_margin": self.grasp_margin,
                **gripper, "overlay_alpha": self.overlay_alpha, "depth_min": self.depth_min,
                "depth_max": self.depth_max}

    def changed(self, changes: Mapping[str, Any]) -> PipelineSettings:
        """These settings with the parameter ``changes`` (other keys are not read)."""
        return self.from_settings({**self.parameters(), **changes}, self.check_grasps)


class Pipeline:
    """A backbone, the task heads of one head file (none: the DINO-norm baseline) and the
    output settings. A head swap is one attribute assignment of a whole file, so a frame in
    flight scores every task with the old file or the new one, never a mix; so is a change
    of :attr:`settings`."""

    def __init__(self, backbone: Backbone, head: Head | HeadFile | None = None,
                 settings: PipelineSettings | None = None) -> None:
        """``settings`` left out: ``config/affordance.yaml``'s."""
        self.backbone = backbone
        #: read once by each frame's :meth:`finish`; replaced whole, never changed in place
        self.settings = settings or PipelineSettings.from_settings()
        self._heads: HeadFile | None = None
        self.set_head(head)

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
        """The model stage, all the torch work (see :mod:`affordance_ros.ros.frames`):
        backbone features and the patch scores of the main scorer; its seconds go to
        ``timings["backbone"]``."""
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
            settings = self.settings
            try:
                features = with_depth(features, depth_in_range(depth_m, settings.depth_min,
                                                               settings.depth_max))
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
        the same frame (another task's), whose refinement then costs less (its other tasks
        take :meth:`finish_tasks`, which shares its depth and support plane too)."""
        start = time.perf_counter()
        settings = self.settings   # one value for the whole frame
        depth_m = depth_in_range(depth_m, settings.depth_min, settings.depth_max)
        if guide is None:
            guide = frame_guide(rgb, features.geometry, settings.refine_radius)
        # found once for every task of the frame (finish_tasks)
        support = support_plane(depth_m, intrinsics) \
            if _depth_usable(depth_m, intrinsics, rgb.shape[:2]) else None
        return self._finish(settings, rgb, features, scores, depth_m, intrinsics, guide,
                            support, want_overlay, timings, start)

    def _finish(self, settings: PipelineSettings, rgb: np.ndarray, features: Features,
                scores: np.ndarray, depth_m: np.ndarray | None,
                intrinsics: Intrinsics | None, guide: Guide | None,
                support: SupportPlane | None,
                want_overlay: bool, timings: dict[str, float] | None,
                start: float) -> FrameResult:
        """:meth:`finish` from the frame's depth already in range, its guide and its
        support plane."""
        heat, picks, found = grasp_outputs(rgb, features.geometry, scores, settings.grasp,
                                           depth_m, intrinsics, guide, support)
        points = deproject(np.array([p.u for p in picks], dtype=int),
                           np.array([p.v for p in picks], dtype=int),
                           depth_m, intrinsics, rgb.shape[:2])
        image = overlay(rgb, heat, settings.overlay_alpha, grasps=found) if want_overlay \
            else None
        timings = dict(timings or {})
        timings["post"] = time.perf_counter() - start
        return FrameResult(heat, scores, picks, points, features, image, timings, found,
                           "" if picks else no_picks_reason(scores), guide,
                           settings.gripper, depth_m, support, settings, intrinsics)

    def finish_tasks(self, rgb: np.ndarray, main: FrameResult,
                     task_scores: Mapping[str, np.ndarray]) -> dict[str, FrameResult]:
        """Each task's result for the frame whose main result is ``main`` (in the order of
        ``task_scores``): the main task reuses ``main``, the others its settings, camera,
        guide, depth in range and support plane, so a frame filters its depth and fits its
        plane once whatever the number of tasks, and a settings change while it is in
        flight reaches none of its tasks or all of them."""
        main_task = next(iter(self.tasks), None)
        settings = main.settings or self.settings
        return {task: main if task == main_task else self._finish(
                    settings, rgb, main.features, scores, main.depth_m, main.intrinsics,
                    main.guide, main.support, False, None, time.perf_counter())
                for task, scores in task_scores.items()}


def _score_tasks(features: Features, heads: HeadFile | None,
                 tasks: Iterable[str]) -> dict[str, np.ndarray]:
    if heads is None:
        return {}
    wanted = set(tasks)
    return {head.task: head.score_features(features) for head in heads
            if head.task in wanted}


def build_pipeline(settings: Mapping[str, Any], warn: Callable[[str], object] | None = None,
                   tasks: Sequence[str] | None = None,
                   check_heads: Callable[[HeadFile | None], object] | None = None
                   ) -> Pipeline:
    """A pipeline from parameter settings (the keys of ``config/affordance.yaml``), running
    ``tasks`` of the head file in that order (None or empty: all of them). The ``head``
    setting as :func:`.default_head.load_setting` reads it: empty is the shipped head, which
    on a backbone it does not fit gives way to the baseline with one warning. The head file
    comes before the backbone: a bad file or task, or one ``check_heads`` raises for (a
    door's own rule), fails before the slow load."""
    head = load_setting(settings.get("head") or "", tasks or ())
    if check_heads is not None:
        check_heads(head)
    backbone = Backbone(settings["backbone"], settings["device"], settings["dtype"],
                        settings["mode"], int(settings["input_size"]),
                        engine=settings.get("engine", configured("engine")))
    return Pipeline(backbone, running_head(head, backbone, warn),
                    PipelineSettings.from_settings(settings))


def running_head(heads: HeadFile | None, backbone: Backbone,
                 warn: Callable[[str], object] | None) -> HeadFile | None:
    """The head file a pipeline on ``backbone`` runs of ``heads``
    (:func:`.default_head.fitted`: the shipped head gives way to the baseline where it does
    not fit, warned), and the one warning for a head trained with other preprocessing: at
    start and on every hot swap."""
    heads = fitted(heads, backbone.spec, backbone.feature_dim, warn)
    if heads is not None and warn and heads.preprocessing_differs(backbone.mode,
                                                                  backbone.input_size):
        warn(f"head {heads.source} was trained with {heads.info.mode} "
             f"{heads.info.input_size}px, running with {backbone.mode} {backbone.input_size}px")
    return heads

