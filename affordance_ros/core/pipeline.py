"""The frame path every door shares: :meth:`Pipeline.run_model` (backbone and scorer, all
the torch work), then :meth:`Pipeline.finish` (heatmap, picks, points, overlay).

Doors only translate messages or files into an RGB frame (plus optional depth and
intrinsics) and the :class:`FrameResult` back out; everything in between happens here, so
live and replayed frames take exactly one code path. The node and the bag replay run the
two stages through :mod:`.frames` (the node on different threads); a single image takes
:meth:`Pipeline.process_frame`, the two in one call.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import heatmap as hm
from .backbone import Backbone, Features
from .geometry import Intrinsics, deproject
from .head import Head


@dataclass
class FrameResult:
    """Everything one frame produces."""

    heatmap: np.ndarray             # (H, W) float32 in [0, 1], original frame size
    scores: np.ndarray              # (rows, cols) raw scores of the scorer in use
    picks: list[hm.GraspPoint]      # best first
    points: np.ndarray              # (K, 3) float32 camera-frame metres; NaN without depth
    features: Features
    overlay: np.ndarray | None = None   # RGB uint8, only when asked for
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    no_picks: str = ""              # why ``picks`` is empty: see heatmap.no_picks_reason


def score_features(features: Features, head: Head | None) -> np.ndarray:
    """Patch scores from the head, or the DINO feature-norm baseline when there is none."""
    return features.norms if head is None else head.score(features.tokens)


class Pipeline:
    """A backbone, a scorer and the output settings. A head swap is one attribute
    assignment, so a frame in flight scores with the old head or the new one, never a mix."""

    def __init__(self, backbone: Backbone, head: Head | None = None, top_k: int = 5,
                 min_separation: float = 0.0, overlay_alpha: float = 0.5) -> None:
        self.backbone = backbone
        self.top_k = top_k
        self.min_separation = min_separation
        self.overlay_alpha = overlay_alpha
        self._head: Head | None = None
        self.set_head(head)

    @property
    def head(self) -> Head | None:
        return self._head

    def set_head(self, head: Head | None) -> None:
        """Swap the scorer after checking it fits the backbone (raises HeadError if not)."""
        if head is not None:
            head.check_compatible(self.backbone.spec, self.backbone.feature_dim)
        self._head = head

    def scorer_name(self) -> str:
        head = self._head
        return "dino-norm baseline" if head is None else (head.source or "head")

    def process_frame(self, rgb: np.ndarray, depth_m: np.ndarray | None = None,
                      intrinsics: Intrinsics | None = None,
                      want_overlay: bool = False) -> FrameResult:
        """Heatmap, top-K picks (and 3D points when depth is given) for one RGB frame."""
        timings: dict[str, float] = {}
        features, scores = self.run_model(rgb, timings)
        return self.finish(rgb, features, scores, depth_m, intrinsics, want_overlay, timings)

    def run_model(self, rgb: np.ndarray,
                  timings: dict[str, float]) -> tuple[Features, np.ndarray]:
        """The model stage, all the torch work (see :mod:`.frames`): backbone features and
        the patch scores of the scorer in use; its seconds go to ``timings["backbone"]``."""
        start = time.perf_counter()
        features = self.backbone.features([rgb])[0]
        scores = self.score(features)
        timings["backbone"] = time.perf_counter() - start
        return features, scores

    def score(self, features: Features) -> np.ndarray:
        """Patch scores of the scorer in use."""
        return score_features(features, self._head)

    def finish(self, rgb: np.ndarray, features: Features, scores: np.ndarray,
               depth_m: np.ndarray | None = None, intrinsics: Intrinsics | None = None,
               want_overlay: bool = False,
               timings: dict[str, float] | None = None) -> FrameResult:
        """Everything after the model (numpy and OpenCV only); split out so batched callers
        and the node's output thread share it."""
        start = time.perf_counter()
        geo = features.geometry
        heat = hm.heatmap(scores, geo)
        picks = hm.top_k(scores, geo, self.top_k, self.min_separation)
        points = deproject(np.array([p.u for p in picks], dtype=int),
                           np.array([p.v for p in picks], dtype=int),
                           depth_m, intrinsics, rgb.shape[:2])
        image = None
        if want_overlay:
            image = hm.overlay(rgb, heat, self.overlay_alpha, picks)
        timings = dict(timings or {})
        timings["post"] = time.perf_counter() - start
        return FrameResult(heat, scores, picks, points, features, image, timings,
                           "" if picks else hm.no_picks_reason(scores))


def build_pipeline(settings: dict,
                   warn: Callable[[str], object] | None = None) -> Pipeline:
    """A pipeline from parameter settings (the keys of ``config/affordance.yaml``)."""
    from .head import load_head

    head = load_head(settings["head"]) if settings.get("head") else None  # fail before loading
    backbone = Backbone(settings["backbone"], settings["device"], settings["dtype"],
                        settings["mode"], int(settings["input_size"]))
    if head is not None:
        head.check_compatible(backbone.spec, backbone.feature_dim)  # before any warning
    if head is not None and warn and head.preprocessing_differs(backbone.mode,
                                                                backbone.input_size):
        warn(f"head {head.source} was trained with {head.info.mode} {head.info.input_size}px, "
             f"running with {backbone.mode} {backbone.input_size}px")
    return Pipeline(backbone, head, int(settings["top_k"]), float(settings["min_separation"]),
                    float(settings["overlay_alpha"]))


def comparison_tiles(pipeline: Pipeline, rgb: np.ndarray,
                     result: FrameResult) -> tuple[list[np.ndarray], list[str]]:
    """RGB | DINO-norm baseline | head (when there is one), each scorer's heatmap with its own
    top-K picks under the pipeline's settings, as the node would publish them."""
    geo = result.features.geometry

    def tile(scores: np.ndarray) -> np.ndarray:
        return hm.scored_overlay(rgb, scores, geo, pipeline.top_k, pipeline.min_separation,
                                 pipeline.overlay_alpha)

    tiles = [rgb, tile(score_features(result.features, None))]
    titles = ["RGB", "DINO-norm baseline"]
    if pipeline.head is not None:
        tiles.append(result.overlay if result.overlay is not None else tile(result.scores))
        titles.append("head")
    return tiles, titles


def heatmap_panel(pipeline: Pipeline, rgb: np.ndarray) -> tuple[np.ndarray, FrameResult]:
    """:func:`comparison_tiles` side by side, for people who would rather look than read;
    with the frame's result."""
    from .images import panel

    result = pipeline.process_frame(rgb, want_overlay=True)
    return panel(*comparison_tiles(pipeline, rgb, result)), result
