"""Object-level k-fold cross-validation: how well a head kind picks the right part of
objects it was never trained on, with an interval.

One held-out split of 16 objects moves a mean by 0.06 an image, and the active sampler's
path swings one run's top-K figures by 0.1, so no single run can rank two heads. Here,
for each seed s: the objects of the data directory are dealt into K folds (stratified by
category, shuffled with s); for each fold, a simulated rater
(:class:`simulated_rater.SimulatedRater`, flip rate ``flip``, seed s) answers ``pairs`` pairs
of the active sampler (seed s) on the OTHER folds' images only (their features and labels
are all it sees), a head of each kind is trained from those answers (seed s; every kind from
the same answers, so kinds are compared pair-wise), and scores every image of the fold.
Every object is so evaluated once per seed by a head trained without it.

Per image and kind: the pixel metrics of ``evaluate`` (top1_hit, top1_within, top5_hit,
pixel_auroc, axis_ok: the frame path's refined heatmap, picks and grasps) and the patch
top-5 and AUROC against the label grid. Each image's value is its mean over the seeds; a
metric's figure is the mean over the images with its 95% Student-t interval (images are
the unit: a new object is what a user brings), beside each seed's mean (the sampler's
spread). ``differences``: the same interval of each kind's per-image difference from the
first kind, which tells heads apart much more finely than two overlapping intervals.
Features come through the feature cache, once per image. Each fold's answers are kept
beside it (``<cache>/../crossval/<key>.csv``, a preferences CSV), keyed by the fold's
images (content and backbone settings), the labels file, the collection settings and seed
and the source of the modules that make them, so a later run with other head kinds
trains on the very same answers without collecting them again.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.backbone import Features
from ..core.head import kind_inputs
from ..core.head_inputs import needs_depth
from ..core.images import read_rgb
from ..core.pipeline import GraspSettings, grasp_outputs
from ..core.refine import Guide, frame_guide
from ..errors import AffordanceError
from . import metrics
from .cache import FeatureCache, data_features, file_sha256
from .collect import MAX_QUERIES_PER_ANSWER, CollectOptions
from .csvfiles import CROSS_COLUMNS, PREFERENCE_COLUMNS, read_preferences, write_csv_atomic
from .datadir import DataDir
from .depth import data_depth_features
from .metrics import format_metric as fmt
from .records import DataError, Preference, category_of
from .sampling import build_sampler
from .simulated_rater import SimulatedRater, graspable_grids
from .training import TrainConfig, pair_arrays, train_head

PIXEL = ("top1_hit", "top1_within", "top5_hit", "pixel_auroc", "axis_ok")
PATCH = ("patch_top5", "patch_auroc")
METRICS = PIXEL + PATCH
#: The metrics of the per-category table (the rest are in the JSON).
CATEGORY_METRICS = ("top1_hit", "top1_within", "top5_hit", "pixel_auroc")
RATER_ID = "sim_crossval"


class CrossvalError(AffordanceError, ValueError):
    """A cross-validation that cannot run: too few objects for the folds, no labels."""


@dataclass(frozen=True)
class CrossvalPlan:
    """What one cross-validation runs: K folds, the seeds, the simulated collection (the
    ``collect --simulate-from`` defaults of the README workflow) and the head kinds, each
    trained with ``train`` (its kind and seed set per run)."""

    folds: int = 5
    seeds: tuple[int, ...] = (0, 1, 2)
    pairs: int = 900
    flip: float = 0.15
    kinds: tuple[str, ...] = ("linear",)
    collect: CollectOptions = field(default_factory=CollectOptions)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        if self.folds < 2:
            raise CrossvalError(f"folds {self.folds}: need at least 2")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise CrossvalError(f"seeds {list(self.seeds)}: need one or more, distinct")
        if self.pairs < 1:
            raise CrossvalError(f"pairs {self.pairs}: need at least 1")
        if not self.kinds or len(set(self.kinds)) != len(self.kinds):
            raise CrossvalError(f"head kinds {list(self.kinds)}: need one or more, distinct")
        for kind in self.kinds:
            TrainConfig(kind=kind)   # a SettingError naming an unknown kind, before any work


# -- folds and intervals ---------------------------------------------------------------------
def object_folds(objects: Sequence[str], folds: int, seed: int) -> list[list[str]]:
    """``objects`` dealt into ``folds`` folds, each object in exactly one: category by
    category (each shuffled with ``seed``), the deal going on where the last category left
    off, so every fold gets its share of each category and the folds' sizes differ by at
    most one."""
    objects = sorted(set(objects))
    if len(objects) < folds:
        raise CrossvalError(f"{folds} folds need at least {folds} objects, got {len(objects)}")
    rng = np.random.default_rng(seed)
    start = int(rng.integers(folds))
    out: list[list[str]] = [[] for _ in range(folds)]
    by_category: dict[str, list[str]] = {}
    for obj in objects:
        by_category.setdefault(category_of(obj), []).append(obj)
    dealt = start
    for category in sorted(by_category):
        members = by_category[category]
        for index in rng.permutation(len(members)):
            out[dealt % folds].append(members[index])
            dealt += 1
    return [sorted(fold) for fold in out]


def t_quantile(p: float, df: int) -> float:
    """The p quantile (p in (0.5, 1)) of Student's t with ``df`` degrees of freedom: its
    CDF integrated numerically (Simpson, 2000 steps) and solved by bisection, to 1e-9."""
    if not 0.5 < p < 1 or df < 1:
        raise ValueError(f"t quantile needs 0.5 < p < 1 and df >= 1, got {p}, {df}")
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)

    def cdf(x: float) -> float:   # P(T <= x) for x >= 0
        t = np.linspace(0.0, x, 2001)
        y = np.exp(log_c - (df + 1) / 2 * np.log1p(t * t / df))
        h = x / 2000
        return 0.5 + h / 3 * (y[0] + y[-1] + 4 * y[1:-1:2].sum() + 2 * y[2:-1:2].sum())

    low, high = 0.0, 1.0
    while cdf(high) < p:
        high *= 2
    while high - low > 1e-9:
        mid = (low + high) / 2
        low, high = (mid, high) if cdf(mid) < p else (low, mid)
    return (low + high) / 2


def mean_interval(values: Sequence[float], level: float = 0.95) -> dict:
    """{mean, low, high, n} of the finite ``values``: the Student-t interval of their mean
    (low = high = mean for one value; all NaN with none)."""
    finite = np.array([v for v in values if math.isfinite(v)], float)
    n = int(finite.size)
    if n == 0:
        return {"mean": math.nan, "low": math.nan, "high": math.nan, "n": 0}
    mean = float(finite.mean())
    if n == 1:
        return {"mean": mean, "low": mean, "high": mean, "n": 1}
    half = t_quantile((1 + level) / 2, n - 1) * float(finite.std(ddof=1)) / math.sqrt(n)
    return {"mean": mean, "low": mean - half, "high": mean + half, "n": n}


# -- one fold --------------------------------------------------------------------------------
def simulate_answers(data: DataDir, features: Mapping[str, Features],
                     grids: Mapping[str, np.ndarray], options: CollectOptions, pairs: int,
                     flip: float, seed: int) -> list[Preference]:
    """``pairs`` simulated answers on ``features``' images, in memory: the collection loop
    of ``collect --simulate-from`` (the options' sampler, seed ``seed``; the rater answers
    from ``grids``, flips with ``flip``, skips ties) without a preferences file."""
    rater = SimulatedRater({image: grids[image] for image in features}, flip, seed)
    dim = next(iter(features.values())).tokens.shape[-1]
    sampler = options.new_sampler(dim, seed=seed)
    answers: list[Preference] = []
    for _ in range(pairs * MAX_QUERIES_PER_ANSWER):
        if len(answers) >= pairs:
            break
        query = sampler.next_pair(features)
        answer = rater.answer(query)
        if answer not in (1, 2):
            continue
        label = 1 if answer == 1 else 0
        answers.append(Preference(
            query.image_path, data.object_id(query.image_path), query.row_i, query.col_i,
            query.row_j, query.col_j, label, RATER_ID, len(answers), query.pair_uncertainty,
            query.pool_mean_uncertainty, query.image_path_j,
            data.object_id(query.image_path_j) if query.image_path_j else ""))
        sampler.observe(query, label, features)
    return answers


@functools.cache
def _source_digest() -> str:
    """What makes the answers besides their inputs: this code and the sampler's, as first
    read in this process (an edit during a run does not change the run's keys)."""
    digest = hashlib.sha256()
    for made_by in (SimulatedRater, CollectOptions, build_sampler, simulate_answers):
        digest.update(Path(sys.modules[made_by.__module__].__file__).read_bytes())
    return digest.hexdigest()


def answers_key(image_keys: Mapping[str, str], labels_sha: str, plan: CrossvalPlan,
                seed: int) -> str:
    """The key of one fold's answers: its images' feature-cache keys (content and backbone
    settings), the labels file's hash, the collection settings and seed, the code."""
    text = json.dumps({"images": sorted(image_keys.values()), "labels": labels_sha,
                       "collect": asdict(plan.collect), "pairs": plan.pairs,
                       "flip": plan.flip, "seed": seed, "code": _source_digest()},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def fold_answers(data: DataDir, path: Path, features: Mapping[str, Features],
                 grids: Mapping[str, np.ndarray], plan: CrossvalPlan, seed: int
                 ) -> tuple[list[Preference], bool]:
    """The fold's answers read from ``path`` (True), or simulated and written there; an
    unreadable file is simulated again and replaced."""
    if path.is_file():
        try:
            return read_preferences(path, data.grid, set(features)), True
        except DataError:
            pass
    answers = simulate_answers(data, features, grids, plan.collect, plan.pairs, plan.flip,
                               seed)
    write_csv_atomic(path, PREFERENCE_COLUMNS + CROSS_COLUMNS, answers)
    return answers, False


@dataclass
class LabelledImage:
    """What scoring one image needs, read once: its pixels, its region, its refinement
    guide, its patch labels."""

    rgb: np.ndarray
    region: np.ndarray
    guide: Guide
    labels: np.ndarray


def image_metrics(labelled: LabelledImage, features: Features, scores: np.ndarray,
                  settings: GraspSettings) -> dict[str, float]:
    """One image's :data:`METRICS` for a scorer's patch grid (the frame path's picks)."""
    heat, picks, found = grasp_outputs(labelled.rgb, features.geometry, scores, settings,
                                       guide=labelled.guide)
    pixel = metrics.pixel_pick_metrics(heat, [(p.u, p.v) for p in picks],
                                       found[0].angle if found else math.nan, labelled.region)
    patch = metrics.patch_metrics(scores, labelled.labels)
    return {**{m: pixel[m] for m in PIXEL}, "patch_top5": patch["top5"],
            "patch_auroc": patch["auroc"]}


# -- the run ---------------------------------------------------------------------------------
@dataclass
class CrossvalResult:
    """Every (seed, kind, image) row, each fold's record, and the summary tables."""

    plan: CrossvalPlan
    rows: list[dict]
    folds: list[dict]
    summary: dict = field(default_factory=dict)

    def report(self) -> dict:
        plan = asdict(self.plan)
        return {"plan": plan, "summary": self.summary, "folds": self.folds,
                "images": self.rows}


def crossval_images(data: DataDir) -> list[str]:
    """The images with patch labels and a pixel region: what the metrics need."""
    if not data.labels_path.is_file():
        raise CrossvalError(f"{data.labels_path}: no patch labels to simulate or score with")
    images = [image for image in data.labels_by_image() if data.region_file(image).is_file()]
    if not images:
        raise CrossvalError(f"{data.root}: no labelled image has a pixel region (regions/)")
    return sorted(images)


def crossvalidate(data: DataDir, cache: FeatureCache, plan: CrossvalPlan,
                  settings: GraspSettings, progress: bool = True,
                  warn: Callable[[str], object] | None = None) -> CrossvalResult:
    """Run ``plan`` on the data directory (see the module text); features through
    ``cache`` (with each image's depth from the data directory when a kind needs it,
    :mod:`.depth`; ``warn`` names the images without). Object splits on file are ignored:
    the folds are the split."""
    images = crossval_images(data)
    object_of = {image: data.object_id(image) for image in images}
    object_folds(object_of.values(), plan.folds, plan.seeds[0])   # enough objects, first
    features = data_features(data, cache, images, progress=progress)
    if any(needs_depth(kind_inputs(kind)) for kind in plan.kinds):
        features = data_depth_features(data, features, warn)
    image_keys = {image: cache.key(data.image_file(image)) for image in images}
    labels_sha = file_sha256(data.labels_path)
    answers_dir = cache.directory.parent / "crossval"
    labels = data.labels()
    rater_grids = graspable_grids(labels, data.grid)
    labelled = {}
    for image in images:
        rgb = read_rgb(data.image_file(image))
        labelled[image] = LabelledImage(rgb, data.region(image, rgb.shape[:2]),
                              frame_guide(rgb, features[image].geometry,
                                          settings.refine_radius),
                              data.label_grid(image))
    rows: list[dict] = []
    records: list[dict] = []
    steps = tqdm(total=len(plan.seeds) * plan.folds, desc="crossval", unit="fold",
                 file=sys.stderr, disable=not progress)
    for seed in plan.seeds:
        for fold, held_out in enumerate(object_folds(object_of.values(), plan.folds, seed)):
            held = set(held_out)
            train_images = {i: features[i] for i in images if object_of[i] not in held}
            start = time.perf_counter()
            key = answers_key({i: image_keys[i] for i in train_images}, labels_sha, plan, seed)
            answers, kept = fold_answers(data, answers_dir / f"{key}.csv", train_images,
                                         rater_grids, plan, seed)
            if not answers:
                raise CrossvalError(f"seed {seed} fold {fold}: the simulated rater answered "
                                    f"none of {plan.pairs * MAX_QUERIES_PER_ANSWER} pairs "
                                    "shown (all ties or unlabelled)")
            record = {"seed": seed, "fold": fold, "eval_objects": sorted(held),
                      "train_objects": sorted({o for p in answers
                                               for o in (p.object_id, p.object_j)}),
                      "answers": len(answers), "answers_kept": kept,
                      "collect_s": round(time.perf_counter() - start, 3), "train_s": {}}
            for kind in plan.kinds:
                start = time.perf_counter()
                zi, zj, label = pair_arrays(answers, train_images, kind_inputs(kind))
                head, _ = train_head(zi, zj, label, replace(plan.train, kind=kind, seed=seed))
                record["train_s"][kind] = round(time.perf_counter() - start, 3)
                for image in images:
                    if object_of[image] in held:
                        scores = head.score_features(features[image])
                        rows.append({"seed": seed, "fold": fold, "kind": kind, "image": image,
                                     "object": object_of[image],
                                     "category": category_of(object_of[image]),
                                     **image_metrics(labelled[image], features[image], scores,
                                                     settings)})
            records.append(record)
            steps.update()
    steps.close()
    result = CrossvalResult(plan, rows, records)
    result.summary = summarize(rows, plan.kinds, plan.seeds)
    return result


def _per_image(rows: Sequence[dict], kind: str, metric: str) -> dict[str, float]:
    """image -> the mean of its finite values over the seeds (NaN when none is)."""
    values: dict[str, list[float]] = {}
    for row in rows:
        if row["kind"] == kind:
            values.setdefault(row["image"], []).append(row[metric])
    return {image: float(np.mean([v for v in vs if math.isfinite(v)]))
            if any(math.isfinite(v) for v in vs) else math.nan
            for image, vs in values.items()}


def summarize(rows: Sequence[dict], kinds: Sequence[str], seeds: Sequence[int]) -> dict:
    """{"kinds": {kind: {metric: {mean, low, high, n, seed_means}}}, "differences": {kind:
    {metric: interval of (kind - first kind) per image}}, "categories": {kind: {category:
    {metric: mean, "n_images"}}}} (see the module text)."""
    out: dict = {"kinds": {}, "differences": {}, "categories": {}}
    category = {row["image"]: row["category"] for row in rows}
    for kind in kinds:
        out["kinds"][kind] = {}
        for metric in METRICS:
            per_image = _per_image(rows, kind, metric)
            seed_means = []
            for seed in seeds:
                vals = [r[metric] for r in rows if r["kind"] == kind and r["seed"] == seed
                        and math.isfinite(r[metric])]
                seed_means.append(float(np.mean(vals)) if vals else math.nan)
            out["kinds"][kind][metric] = {**mean_interval(list(per_image.values())),
                                          "seed_means": seed_means}
        by_category: dict[str, list[str]] = {}
        for image in sorted(category):
            by_category.setdefault(category[image], []).append(image)
        out["categories"][kind] = {}
        for name, members in sorted(by_category.items()):
            own = {m: _per_image(rows, kind, m) for m in METRICS}
            out["categories"][kind][name] = {
                **{m: mean_interval([own[m][i] for i in members if i in own[m]])["mean"]
                   for m in METRICS}, "n_images": len(members)}
    base = kinds[0]
    for kind in kinds[1:]:
        out["differences"][kind] = {}
        for metric in METRICS:
            ours, theirs = _per_image(rows, kind, metric), _per_image(rows, base, metric)
            out["differences"][kind][metric] = mean_interval(
                [ours[i] - theirs[i] for i in ours if i in theirs])
    return out


# -- output ----------------------------------------------------------------------------------
def _cell(stats: Mapping[str, float]) -> str:
    return f"{fmt(stats['mean'])} [{fmt(stats['low'], 2)}, {fmt(stats['high'], 2)}]"


def format_crossval(result: CrossvalResult) -> str:
    """The interval table per kind, each seed's means, the differences from the first kind
    and the per-category table; the kind column as wide as its longest name, so every
    table's columns line up."""
    plan, summary = result.plan, result.summary
    n_images = len({row["image"] for row in result.rows})
    n_objects = len({row["object"] for row in result.rows})
    width = max(12, *map(len, plan.kinds))
    lines = [f"Object-level {plan.folds}-fold cross-validation, seeds "
             f"{', '.join(map(str, plan.seeds))}: {n_images} images of {n_objects} objects, "
             f"{plan.pairs} simulated answers per fold (flip {plan.flip:g}, {plan.collect.sampler}"
             f" sampler) on the other folds' images only.",
             "Mean over the images (each the mean of its seeds) [95% interval]:",
             f"  {'kind':<{width}} " + " ".join(f"{m:>20}" for m in METRICS)]
    for kind, stats in summary["kinds"].items():
        lines.append(f"  {kind:<{width}} "
                     + " ".join(f"{_cell(stats[m]):>20}" for m in METRICS))
    lines += ["", "Each seed's mean over the images:"]
    for kind, stats in summary["kinds"].items():
        lines.append(f"  {kind:<{width}} " + " ".join(
            f"{' '.join(fmt(v, 2) for v in stats[m]['seed_means']):>20}" for m in METRICS))
    if summary["differences"]:
        base = plan.kinds[0]
        lines += ["", f"Difference from {base}, per image (paired) [95% interval]:"]
        for kind, stats in summary["differences"].items():
            lines.append(f"  {kind:<{width}} " + " ".join(f"{_cell(stats[m]):>20}"
                                                          for m in METRICS))
    lines += ["", "Per category (mean over its images and seeds):",
              f"  {'category':<12} {'n':>3} {'kind':<{width}} "
              + " ".join(f"{m:>11}" for m in CATEGORY_METRICS)]
    for kind, categories in summary["categories"].items():
        for name, stats in categories.items():
            lines.append(f"  {name:<12} {stats['n_images']:>3} {kind:<{width}} "
                         + " ".join(f"{fmt(stats[m]):>11}" for m in CATEGORY_METRICS))
    return "\n".join(lines)
