"""Evaluation metrics of paper section 3.5 (plus patch AUROC), and of picks and grasps
against ground-truth regions and parts, on plain arrays.

Pairwise metrics take the scores of the two patches of each pair and the label (1 = patch i
preferred). Patch metrics take one image's scores and its label grid (1 graspable, 0 not,
-1 unlabelled: ignored). Each returns NaN where it is undefined (no pairs, one class only),
so callers can average with ``nanmean`` and report null.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
from numpy.typing import ArrayLike

from ..core.head import bt_loss
from ..core.heatmap import normalise
from ..core.region import axis_difference, region_shape

if TYPE_CHECKING:
    from ..core.grasps import Grasp


def _pairs(score_i: ArrayLike, score_j: ArrayLike, label: ArrayLike) -> tuple[np.ndarray,
           np.ndarray, np.ndarray]:
    si, sj, y = (np.asarray(a, dtype=np.float64).ravel() for a in (score_i, score_j, label))
    if not si.shape == sj.shape == y.shape:
        raise ValueError(f"pair arrays differ in length: {si.size}, {sj.size}, {y.size}")
    return si, sj, y


def pairwise_accuracy(score_i: ArrayLike, score_j: ArrayLike, label: ArrayLike) -> float:
    """Fraction of pairs ordered as labelled; a tie counts half (the scorer cannot tell)."""
    si, sj, y = _pairs(score_i, score_j, label)
    if not y.size:
        return float("nan")
    correct = np.where(y == 1, si > sj, sj > si).astype(float)
    correct[si == sj] = 0.5
    return float(correct.mean())


def mean_bt_loss(score_i: ArrayLike, score_j: ArrayLike, label: ArrayLike) -> float:
    """The Bradley-Terry loss the head is trained with (head.bt_loss), on raw scores."""
    si, sj, y = _pairs(score_i, score_j, label)
    if not y.size:
        return float("nan")
    return float(bt_loss(torch.from_numpy(si), torch.from_numpy(sj), torch.from_numpy(y)))


def _labelled(scores: ArrayLike, labels: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    scores = np.asarray(scores, dtype=np.float64)
    labels = np.asarray(labels)
    if scores.shape != labels.shape:
        raise ValueError(f"scores are {scores.shape}, labels are {labels.shape}")
    keep = labels >= 0
    return scores[keep], labels[keep].astype(int)


def score_gap(scores: ArrayLike, labels: ArrayLike) -> float:
    """Mean score on graspable patches minus mean score on non-graspable ones."""
    s, y = _labelled(scores, labels)
    if not (y == 1).any() or not (y == 0).any():
        return float("nan")
    return float(s[y == 1].mean() - s[y == 0].mean())


def top_k_precision(scores: ArrayLike, labels: ArrayLike, k: int) -> float:
    """Fraction of the k highest-scoring LABELLED patches that are graspable (all of them
    when fewer than k are labelled); NaN when the image has no graspable patch."""
    s, y = _labelled(scores, labels)
    if not (y == 1).any():
        return float("nan")
    order = np.argsort(-s, kind="stable")[:k]
    return float(y[order].mean())


def average_ranks(values: ArrayLike) -> np.ndarray:
    """1-based ranks with ties given their average rank."""
    values = np.asarray(values, dtype=np.float64)
    order = np.argsort(values, kind="stable")
    sorted_values = values[order]
    starts = np.r_[0, np.flatnonzero(np.diff(sorted_values)) + 1]
    ends = np.r_[starts[1:], values.size]
    ranks = np.empty(values.size)
    ranks[order] = np.repeat((starts + ends + 1) / 2.0, ends - starts)
    return ranks


def auroc(scores: ArrayLike, labels: ArrayLike) -> float:
    """Area under the ROC curve of graspable vs not (Mann-Whitney U, ties averaged)."""
    s, y = _labelled(scores, labels)
    positives, negatives = int((y == 1).sum()), int((y == 0).sum())
    if not positives or not negatives:
        return float("nan")
    rank_sum = average_ranks(s)[y == 1].sum()
    return float((rank_sum - positives * (positives + 1) / 2) / (positives * negatives))


def pooled_auroc(scores: Iterable[ArrayLike], labels: Iterable[ArrayLike]) -> float:
    """AUROC of the raw scores of several images pooled into one ranking: whether a scorer
    keeps the positives of every image above the negatives of every other one (a cut head
    staying low on a mug), which per-image AUROC cannot say."""
    scores, labels = list(scores), list(labels)
    if not scores:
        return float("nan")
    return auroc(np.concatenate([np.ravel(s) for s in scores]),
                 np.concatenate([np.ravel(y) for y in labels]))


def raw_agreement(a: ArrayLike, b: ArrayLike) -> float:
    """Fraction of items on which two raters gave the same answer."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"rater answers differ in length: {a.size}, {b.size}")
    return float((a == b).mean()) if a.size else float("nan")


def cohen_kappa(a: ArrayLike, b: ArrayLike) -> float:
    """Cohen's kappa of two raters' answers (any categories); NaN when undefined (no items,
    or chance agreement is 1 because both always gave the same single answer)."""
    a, b = np.asarray(a), np.asarray(b)
    observed = raw_agreement(a, b)
    if not a.size:
        return float("nan")
    categories = np.union1d(a, b)
    chance = sum(float((a == c).mean() * (b == c).mean()) for c in categories)
    if chance >= 1.0:
        return float("nan")
    return (observed - chance) / (1.0 - chance)


def patch_metrics(scores: ArrayLike, labels: ArrayLike) -> dict[str, float]:
    """One image's patch metrics (labels 1, 0, -1 = unlabelled): score gap on min-max
    normalised scores, so a norm and a logit share one scale, top-5/10 precision, AUROC."""
    return {"score_gap": score_gap(normalise(scores), labels),
            "top5": top_k_precision(scores, labels, 5),
            "top10": top_k_precision(scores, labels, 10),
            "auroc": auroc(scores, labels)}


def finite_or_none(value: float | None) -> float | None:
    """An undefined metric (NaN, inf or None) as None, which JSON can hold; else a float."""
    return None if value is None or not math.isfinite(value) else float(value)


def json_ready(value: object) -> object:
    """``value`` with every non-finite float inside its dicts and lists as None, so a report
    dumps as strict JSON (``allow_nan=False``)."""
    if isinstance(value, dict):
        return {key: json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(item) for item in value]
    if isinstance(value, float):
        return finite_or_none(value)
    return value


def format_metric(value: float | None, digits: int = 3) -> str:
    """A metric for a report table; an undefined one (NaN, inf, None) as "n/a"."""
    value = finite_or_none(value)
    return "n/a" if value is None else f"{value:.{digits}f}"


# -- pixel picks and grasps ----------------------------------------------------------------------
#: A region counts as elongated (its minor axis a closing direction to check against) from
#: this principal-axis ratio on.
ELONGATED_RATIO = 2.0
#: Angles within this many degrees pass the axis and approach checks.
ANGLE_TOLERANCE_DEG = 30.0


def _region(region: ArrayLike, shape: tuple[int, ...] | None = None) -> np.ndarray:
    region = np.asarray(region, dtype=bool)
    if region.ndim != 2 or (shape is not None and region.shape != shape[:2]):
        raise ValueError(f"region is {region.shape}, expected a 2D mask"
                         + (f" of {shape[:2]}" if shape is not None else ""))
    return region


def pick_hits(picks: Sequence[tuple[int, int]], region: ArrayLike) -> np.ndarray:
    """Per pick (u, v), in order, whether its pixel lies in ``region`` (H x W mask); a pick
    outside the frame misses."""
    region = _region(region)
    height, width = region.shape
    return np.array([0 <= u < width and 0 <= v < height and bool(region[v, u])
                     for u, v in picks], dtype=bool)


def top_hit_rate(picks: Sequence[tuple[int, int]], region: ArrayLike, k: int) -> float:
    """Share of the first ``k`` picks inside ``region`` (of all of them when fewer); NaN
    without picks or when the region is empty (an image without ground truth)."""
    region = _region(region)
    if not picks or not region.any():
        return float("nan")
    return float(pick_hits(picks[:k], region).mean())


#: top1_within's tolerance: this many pixels, or this share of the image diagonal if more.
WITHIN_MIN_PX = 3.0
WITHIN_DIAGONAL_SHARE = 0.01


def within_tolerance_px(shape: tuple[int, ...]) -> float:
    """How far from the region a top-1 pick may lie and count for :func:`top1_within`."""
    return max(WITHIN_MIN_PX, WITHIN_DIAGONAL_SHARE * math.hypot(shape[0], shape[1]))


def top1_within(picks: Sequence[tuple[int, int]], region: ArrayLike) -> float:
    """1.0 when the top-1 pick (u, v) lies within :func:`within_tolerance_px` of a region
    pixel (Euclidean, pixel centres), 0.0 when not; NaN without picks or with an empty
    region. Beside the strict top1_hit: a pick 1-4 px outside a handle a few pixels wide is
    a near-miss, not the wrong part."""
    region = _region(region)
    if not picks or not region.any():
        return float("nan")
    v_all, u_all = np.nonzero(region)
    u, v = picks[0]
    nearest = float(np.sqrt(((u_all - u) ** 2 + (v_all - v) ** 2).min()))
    return float(nearest <= within_tolerance_px(region.shape))


def pixel_auroc(heat: ArrayLike, region: ArrayLike) -> float:
    """AUROC of the full-resolution heatmap against the region, over every pixel."""
    heat = np.asarray(heat)
    region = _region(region, heat.shape)
    return auroc(heat, region.astype(int))


def closing_axis_ok(u: int, v: int, closing_angle: float, region: ArrayLike,
                    min_ratio: float = ELONGATED_RATIO,
                    tolerance_deg: float = ANGLE_TOLERANCE_DEG) -> float:
    """1.0 when the image closing direction ``closing_angle`` (radians from +u towards +v)
    is within ``tolerance_deg`` of the minor axis of the region's connected part holding
    pixel (u, v), 0.0 when not; NaN when (u, v) is outside the region or that part is not
    elongated (principal-axis ratio below ``min_ratio``: no axis to close across)."""
    region = _region(region)
    if not pick_hits([(u, v)], region)[0]:
        return float("nan")
    _, labels = cv2.connectedComponents(region.astype(np.uint8), connectivity=8)
    shape = region_shape(labels == labels[v, u])
    if shape.elongation < min_ratio:
        return float("nan")
    return float(math.degrees(axis_difference(closing_angle, shape.minor_angle))
                 <= tolerance_deg)


def pixel_pick_metrics(heat: ArrayLike, picks: Sequence[tuple[int, int]],
                       top1_closing_angle: float, region: ArrayLike) -> dict[str, float]:
    """One image's pick metrics against its graspable region: top1_hit, top1_within,
    top5_hit, pixel_auroc and axis_ok (of the top-1 pick's closing direction; NaN unless it
    lies in an elongated part of the region)."""
    axis = (closing_axis_ok(picks[0][0], picks[0][1], top1_closing_angle, region)
            if picks else float("nan"))
    return {"top1_hit": top_hit_rate(picks, region, 1),
            "top1_within": top1_within(picks, region),
            "top5_hit": top_hit_rate(picks, region, 5),
            "pixel_auroc": pixel_auroc(heat, region), "axis_ok": axis}


@dataclass(frozen=True)
class Rod:
    """A graspable part as a rod with rounded ends (a handle, a neck): axis from ``a`` to
    ``b`` in the camera frame, metres, radius ``radius`` at ``a`` and ``radius_b`` at ``b``
    (the same when None: a capsule; else a cone frustum, such as a bottle neck)."""

    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float
    radius_b: float | None = None

    def axis(self) -> np.ndarray:
        """Unit direction of the axis."""
        along = np.subtract(self.b, self.a)
        return along / np.linalg.norm(along)

    def _foot(self, point: ArrayLike) -> tuple[np.ndarray, float]:
        """The axis point nearest ``point`` (ends included), and where ``point`` lies along
        the axis, as a fraction from a (0) to b (1), not clipped."""
        a, b = np.asarray(self.a, float), np.asarray(self.b, float)
        along = b - a
        t = float((np.asarray(point, float) - a) @ along / (along @ along))
        return a + min(max(t, 0.0), 1.0) * along, t

    def _taper(self) -> float:
        """Radius gained per metre along the axis."""
        if self.radius_b is None:
            return 0.0
        return (self.radius_b - self.radius) / float(np.linalg.norm(np.subtract(self.b,
                                                                                self.a)))

    def radius_at(self, point: ArrayLike) -> float:
        """The rod's radius across from ``point``."""
        t = min(max(self._foot(point)[1], 0.0), 1.0)
        end = self.radius if self.radius_b is None else self.radius_b
        return self.radius + t * (end - self.radius)

    def surface_gap(self, point: ArrayLike) -> float:
        """Distance (m) from ``point`` to the surface, negative inside."""
        foot, _ = self._foot(point)
        gap = float(np.linalg.norm(np.asarray(point, float) - foot)) - self.radius_at(point)
        return gap / math.sqrt(1.0 + self._taper() ** 2)   # across a cone's slanted side

    def inward_normal(self, point: ArrayLike) -> np.ndarray | None:
        """Unit inward surface normal where the surface is nearest ``point``; None on the
        axis (no direction). Beside the rod it is perpendicular to the side (on a cone
        tilted from the axis by the taper); past an end it points at the end's centre (the
        rounded cap)."""
        foot, t = self._foot(point)
        radial = np.asarray(point, float) - foot
        distance = float(np.linalg.norm(radial))
        if distance <= 1e-9:
            return None
        radial /= distance
        if not 0.0 <= t <= 1.0:
            return -radial
        outward = radial - self._taper() * self.axis()
        return -outward / np.linalg.norm(outward)


def grasp_part_checks(position: ArrayLike, approach: ArrayLike, closing: ArrayLike,
                      width: float, parts: Sequence[Rod], gripper_max_width: float,
                      contact_tolerance: float = 0.01,
                      tolerance_deg: float = ANGLE_TOLERANCE_DEG) -> dict[str, float]:
    """A 3D grasp against the graspable parts, each check 1.0 / 0.0: ``on_part`` (the
    position is within ``contact_tolerance`` of a part's surface, or inside it); against
    that part (NaN when on none): ``axis_ok`` (the closing axis within ``tolerance_deg`` of
    perpendicular to its axis), ``width_ok`` (its diameter <= width <= gripper_max_width),
    ``approach_ok`` (the approach within ``tolerance_deg`` of its inward surface normal
    where it is nearest, :meth:`Rod.inward_normal`). All NaN for a grasp without 3D."""
    checks = dict.fromkeys(("on_part", "axis_ok", "width_ok", "approach_ok"), float("nan"))
    position = np.asarray(position, dtype=float)
    if not parts or not np.all(np.isfinite(position)) or not math.isfinite(width):
        return checks
    gaps = [part.surface_gap(position) for part in parts]
    best = int(np.argmin(gaps))
    checks["on_part"] = float(gaps[best] <= contact_tolerance)
    if not checks["on_part"]:
        return checks
    part = parts[best]
    sin_tol, cos_tol = (f(math.radians(tolerance_deg)) for f in (math.sin, math.cos))
    closing = np.asarray(closing, dtype=float)
    checks["axis_ok"] = float(abs(closing @ part.axis()) <= sin_tol * np.linalg.norm(closing))
    checks["width_ok"] = float(2 * part.radius_at(position) <= width <= gripper_max_width)
    inward = part.inward_normal(position)
    if inward is not None:
        approach = np.asarray(approach, dtype=float)
        checks["approach_ok"] = float(approach @ inward >= cos_tol * np.linalg.norm(approach))
    return checks


#: The per-frame grasp metrics of a bag with part geometry (``replay --json``'s ``grasps``).
GRASP_METRICS = ("top1_on_part", "axis_ok", "width_ok", "approach_ok")


def top_grasp_checks(grasp: Grasp | None, parts: Sequence[Rod],
                     gripper_max_width: float) -> dict[str, float]:
    """A frame's best grasp against its parts (:func:`grasp_part_checks`) as the
    :data:`GRASP_METRICS`: a frame without a grasp, or whose best grasp has no 3D (no valid
    depth near it), counts as off the part, since a planner cannot execute it."""
    if grasp is None or not grasp.has_3d:
        return dict.fromkeys(GRASP_METRICS, float("nan")) | {"top1_on_part": 0.0}
    checks = grasp_part_checks(grasp.position, grasp.approach, grasp.closing, grasp.width,
                               parts, gripper_max_width)
    return {"top1_on_part": checks["on_part"], "axis_ok": checks["axis_ok"],
            "width_ok": checks["width_ok"], "approach_ok": checks["approach_ok"]}
