"""The evaluation report (paper 3.5, tables 1 and 2, appendix A.4): head vs DINO-norm baseline.

- pairwise: accuracy and mean BT loss of each scorer on the preference pairs (raw scores);
- patch (per split train / eval / overall, each metric averaged over the split's images
  that have the affordance, a positive patch: ``n_images``): score gap, top-5 and top-10
  precision, patch AUROC. The score gap is taken on each image's min-max normalised scores
  (as the heatmap shows them), so the baseline's norms and the head's logits are on one
  scale; the ranking metrics are scale-free anyway. Beside them ``pooled_auroc``: the AUROC
  of the raw scores of all the split's labelled images in one ranking
  (``n_pooled_images``), the objects without the affordance included;
- agreement: over pairs shown to two raters (same image, same unordered patch pair), raw
  agreement and Cohen's kappa of their answers;
- pixel (per split and scorer, over the labelled images with a pixel-level graspable region,
  ``regions/``): each scorer's top-K picks and grasps as the frame path makes them
  (``pipeline.grasp_outputs``: refined heatmap, pixel picks, 2D grasps), scored by
  :func:`metrics.pixel_pick_metrics`: top-1 and top-5 hits, top1_within (the top-1 pick within
  max(3 px, 1% of the image diagonal) of the region), pixel AUROC of the heatmap,
  and axis_ok over the images whose top-1 pick lies in an elongated part (``n_axis``);
- checks (of a data directory): the eval objects the head was trained on, so the eval split
  is not held out, and the images labelled only in part.

Several tasks (one data directory each, the heads of one head file): each task's report as
above under ``tasks.<task>`` (:func:`tasks_report`), the first task's also at the top level
as before tasks.

Undefined values (no pairs, an image with one class) are NaN in memory and null in JSON.
The core works on in-memory features (:func:`evaluate`), so benchmarks need no files.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..config import load_defaults
from ..core.atomic import atomic_path, write_text
from ..core.backbone import Features
from ..core.head import Head
from ..core.images import panel, read_rgb, write_png
from ..core.panels import scorer_overlay
from ..core.pipeline import GraspSettings, PipelineSettings, grasp_outputs, score_features
from ..core.refine import frame_guide
from ..errors import some
from . import metrics
from .cache import FeatureCache, data_features
from .datadir import DataDir
from .depth import data_depth_features
from .metrics import format_metric as fmt
from .records import SPLITS, DataError, Preference, category_of, pair_images, parse_object_id

SCORER_TITLES = {"baseline": "DINO-norm baseline", "head": "head"}
PATCH_METRICS = ("score_gap", "top5", "top10", "auroc")
PIXEL_METRICS = ("top1_hit", "top1_within", "top5_hit", "pixel_auroc", "axis_ok")
REPORT_SPLITS = (*SPLITS, "overall")
COMPOSITE_PER_SPLIT = 4

Scorer = Callable[[Features], np.ndarray]


def scorers_for(head: Head) -> dict[str, Scorer]:
    """The two scorers of the report: the DINO-norm baseline and the head."""
    return {"baseline": lambda f: score_features(f, None),
            "head": lambda f: score_features(f, head)}


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def pairwise_report(preferences: Sequence[Preference], features: Mapping[str, Features],
                    scorers: Mapping[str, Scorer]) -> dict:
    """{scorer: {accuracy, bt_loss, n}} on the preference pairs."""
    out = {}
    label = np.array([p.label for p in preferences], dtype=int)
    for name, scorer in scorers.items():
        grids = {image: scorer(features[image]) for image in pair_images(preferences)}
        si = np.array([grids[p.image_path][p.row_i, p.col_i] for p in preferences], float)
        sj = np.array([grids[p.image_j][p.row_j, p.col_j] for p in preferences], float)
        out[name] = {"accuracy": metrics.pairwise_accuracy(si, sj, label),
                     "bt_loss": metrics.mean_bt_loss(si, sj, label), "n": len(preferences)}
    return out


def patch_report(label_grids: Mapping[str, np.ndarray], splits: Mapping[str, str],
                 features: Mapping[str, Features], scorers: Mapping[str, Scorer]
                 ) -> tuple[dict, dict[str, dict[str, dict[str, float]]]]:
    """{split: {scorer: {metric..., n_images, pooled_auroc, n_pooled_images}}} (the module
    text), and the per-image metrics ({scorer: {image: {metric: value}}})."""
    scores = {name: {image: scorer(features[image]) for image in label_grids}
              for name, scorer in scorers.items()}
    per_image = {name: {image: metrics.patch_metrics(grids[image], label_grids[image])
                        for image in label_grids}
                 for name, grids in scores.items()}
    out: dict = {}
    for split in REPORT_SPLITS:
        images = [i for i in label_grids if split == "overall" or splits[i] == split]
        having = [i for i in images if (label_grids[i] == 1).any()]
        out[split] = {name: {**{m: _mean([per_image[name][i][m] for i in having])
                                for m in PATCH_METRICS}, "n_images": len(having),
                             "pooled_auroc": metrics.pooled_auroc(
                                 [scores[name][i] for i in images],
                                 [label_grids[i] for i in images]),
                             "n_pooled_images": len(images)}
                      for name in scorers}
    return out, per_image


def pixel_report(data: DataDir, splits: Mapping[str, str], features: Mapping[str, Features],
                 scorers: Mapping[str, Scorer], settings: GraspSettings,
                 progress: bool = True) -> dict:
    """{split: {scorer: {pixel metric..., n_images, n_axis}}} over the images of ``splits``
    that have a pixel region (see the module text)."""
    per_image: dict[str, dict[str, dict[str, float]]] = {name: {} for name in scorers}
    for image in tqdm(sorted(splits), desc="pixel picks", unit="img", file=sys.stderr,
                      disable=not progress):
        if not data.region_file(image).is_file():
            continue
        rgb = read_rgb(data.image_file(image))
        region = data.region(image, rgb.shape[:2])
        geo = features[image].geometry
        guide = frame_guide(rgb, geo, settings.refine_radius)   # one per image, every scorer
        for name, scorer in scorers.items():
            heat, picks, found = grasp_outputs(rgb, geo, scorer(features[image]), settings,
                                               guide=guide)
            per_image[name][image] = metrics.pixel_pick_metrics(
                heat, [(p.u, p.v) for p in picks], found[0].angle if found else math.nan,
                region)
    out: dict = {}
    for split in REPORT_SPLITS:
        out[split] = {}
        for name in scorers:
            rows = [row for image, row in per_image[name].items()
                    if split == "overall" or splits[image] == split]
            out[split][name] = {**{m: _mean([r[m] for r in rows]) for m in PIXEL_METRICS},
                                "n_images": len(rows),
                                "n_axis": sum(math.isfinite(r["axis_ok"]) for r in rows)}
    return out


def agreement_report(preferences: Sequence[Preference]) -> dict:
    """Raw agreement and kappa over every (pair, two raters) where both answered the pair;
    a rater's first answer to a pair counts."""
    answers: dict[tuple, dict[str, int]] = {}
    for pref in preferences:
        answers.setdefault(pref.unordered_pair, {}).setdefault(pref.rater_id,
                                                               pref.prefers_smaller)
    first, second = [], []
    for by_rater in answers.values():
        for a, b in itertools.combinations(sorted(by_rater), 2):
            first.append(by_rater[a])
            second.append(by_rater[b])
    return {"n_pairs": len(first), "raw": metrics.raw_agreement(first, second),
            "kappa": metrics.cohen_kappa(first, second)}


def evaluate(preferences: Sequence[Preference], label_grids: Mapping[str, np.ndarray],
             splits: Mapping[str, str], features: Mapping[str, Features], head: Head
             ) -> tuple[dict, dict]:
    """The report (see the module text) and the per-image patch metrics.

    ``splits`` maps each labelled image to its split; ``features`` must cover every image
    in ``preferences`` and ``label_grids``.
    """
    scorers = scorers_for(head)
    patch, per_image = patch_report(label_grids, splits, features, scorers)
    report = {"pairwise": pairwise_report(preferences, features, scorers), "patch": patch,
              "agreement": agreement_report(preferences)}
    return report, per_image


def data_inputs(data: DataDir, preferences_path: str | Path | None = None,
                raters: set[str] | None = None
                ) -> tuple[list[Preference], dict[str, np.ndarray], dict[str, str]]:
    """Preferences, label grids and image splits of a data directory (each may be empty:
    a directory without its preferences file has none; a ``preferences_path`` asked for
    that is missing is the reader's one-line error, never an empty table, and so are
    ``raters`` of whom it has no answer, as in training)."""
    prefs = data.preferences(raters, path=preferences_path) \
        if preferences_path or data.preferences_path.is_file() else []
    if raters and not prefs:
        raise DataError(f"{preferences_path or data.preferences_path}: no preferences of "
                        f"rater(s) {', '.join(sorted(raters))}")
    grids: dict[str, np.ndarray] = {}
    splits: dict[str, str] = {}
    if data.labels_path.is_file():
        for image in data.labels_by_image():
            grids[image] = data.label_grid(image)
            splits[image] = data.split_of(image)
    return prefs, grids, splits


@dataclass
class Evaluation:
    """A data directory's evaluation: the report and what panels need."""

    report: dict
    per_image: dict
    features: dict[str, Features]
    splits: dict[str, str]


def evaluate_data_dir(data: DataDir, cache: FeatureCache, head: Head,
                      preferences_path: str | Path | None = None,
                      raters: set[str] | None = None, progress: bool = True,
                      settings: GraspSettings | None = None,
                      warn: Callable[[str], object] | None = None) -> Evaluation:
    """Read the data directory, get features through the cache, evaluate ``head``; the
    report's ``checks`` say what would make its numbers mean less (:func:`data_checks`).
    The pixel metrics pick and grasp with ``settings`` (default: the configured ones). A
    depth head gets each image's depth from the data directory (:mod:`.depth`; ``warn``
    names the images without)."""
    prefs, grids, splits = data_inputs(data, preferences_path, raters)
    images = pair_images(prefs) | set(grids)
    features = data_features(data, cache, images, progress=progress)
    if head.needs_depth:
        features = data_depth_features(data, features, warn)
    report, per_image = evaluate(prefs, grids, splits, features, head)
    report["pixel"] = pixel_report(data, splits, features, scorers_for(head), settings or
                                   PipelineSettings.from_settings(load_defaults()).grasp, progress)
    report["checks"] = data_checks(data, head)
    return Evaluation(report, per_image, features, splits)


def tasks_report(reports: Mapping[str, dict]) -> dict:
    """One report of several tasks ({task: its report}, the main task first): each under
    ``tasks.<task>``, the first also at the top level, where readers from before tasks
    look."""
    first = next(iter(reports.values()))
    return {**first, "tasks": dict(reports)}


def eval_objects_trained_on(head: Head, object_splits: Mapping[str, str]) -> list[str] | None:
    """The head's training objects that are eval objects, as recorded at training or in
    ``object_splits`` (object -> split) now; None when the head records no objects (a head
    file from before heads recorded them)."""
    objects = head.info.training.get("objects")
    if not isinstance(objects, dict):
        return None
    return sorted(o for o, split in objects.items()
                  if split == "eval" or object_splits.get(o) == "eval")


def data_checks(data: DataDir, head: Head) -> dict:
    """{"eval_objects_in_training": the eval objects the head was trained on (None: not
    recorded), "partly_labelled": [{image, rater_id, labelled, patches}]}."""
    object_splits = data.splits() if data.split_path.is_file() else {}
    patches = data.grid[0] * data.grid[1]
    partly = [{"image": image, "rater_id": rater, "labelled": n, "patches": patches}
              for image, rater, n in data.partly_labelled()]
    return {"eval_objects_in_training": eval_objects_trained_on(head, object_splits),
            "partly_labelled": partly}


def check_warnings(report: dict) -> list[str]:
    """One line for each of the report's checks that failed (none without ``checks``), per
    task when it has several."""
    tasks = report.get("tasks", {})
    if len(tasks) > 1:
        return [f"task {task}: {line}" for task, own in tasks.items()
                for line in check_warnings(own)]
    out = _empty_tables(report)
    checks = report.get("checks")
    if not checks:
        return out
    seen = checks["eval_objects_in_training"]
    if seen is None:
        out.append("the head file does not record the objects it was trained on: the eval "
                   "split may not be held out")
    elif seen:
        out.append(f"the head was trained on pairs of {len(seen)} eval object(s) "
                   f"({some(seen)}): the eval split is NOT held out")
    partly = checks["partly_labelled"]
    if partly:
        out.append(f"{len(partly)} image(s) only partly labelled, their metrics use the "
                   "labelled patches only (a cut or edited labels file?): " + some(
                       [f"{row['image']} ({row['rater_id']}: {row['labelled']} of "
                        f"{row['patches']} patches)" for row in partly]))
    return out


def _empty_tables(report: dict) -> list[str]:
    """A line for each table with nothing to measure (all n/a), saying what would fill it;
    no pixel table is usual for painted labels, so it is named only beside the patch table."""
    def count(table: str, split: str | None, key: str) -> object:
        row = report.get(table, {})
        row = row.get(split, {}) if split else row
        return row.get("head", {}).get(key)

    out = []
    if count("pairwise", None, "n") == 0:
        out.append("no preferences to score: the pairwise table is n/a (collect answers with "
                   "affordance collect or serve, or give --prefs)")
    if count("patch", "overall", "n_pooled_images") == 0:
        tables = "patch and pixel tables are" if count("pixel", "overall", "n_images") == 0 \
            else "patch table is"
        out.append(f"no labelled images: the {tables} n/a (paint patch labels with affordance "
                   "paint, or import labelled images: import-umd, import-bag --labels-topic)")
    return out


# -- output ----------------------------------------------------------------------------------
def write_json(path: str | Path, report: dict) -> Path:
    """The report as JSON (NaN -> null), written atomically."""
    text = json.dumps(metrics.json_ready(report), indent=2, allow_nan=False)
    return write_text(path, text + "\n")


def format_report(report: dict) -> str:
    """The report as readable tables (table 1: pairs, table 2: patches, agreement; for each
    task when there are several), then the tasks' table with the pooled AUROC."""
    tasks = report.get("tasks", {})
    if len(tasks) > 1:
        parts = [f"Task {task}\n{_format_tables(own)}" for task, own in tasks.items()]
    else:
        parts = [_format_tables(report)]
    if tasks:
        parts.append(_format_tasks(tasks))
    lines = ["\n\n".join(parts)]
    lines += [f"warning: {line}" for line in check_warnings(report)]
    return "\n".join(lines)


def _format_tasks(tasks: Mapping[str, dict]) -> str:
    lines = ["Tasks (mean over the images with the affordance; pooled AUROC over every "
             "labelled image)",
             f"  {'task':<12} {'split':<8} {'scorer':<20} {'images':>6} {'pooled':>6} "
             f"{'top-5':>7} {'top-10':>7} {'AUROC':>7} {'pooled AUROC':>12}"]
    for task, own in tasks.items():
        for split, rows in own["patch"].items():
            for name, row in rows.items():
                lines.append(f"  {task:<12} {split:<8} {SCORER_TITLES[name]:<20} "
                             f"{row['n_images']:>6} {row['n_pooled_images']:>6} "
                             f"{fmt(row['top5']):>7} {fmt(row['top10']):>7} "
                             f"{fmt(row['auroc']):>7} {fmt(row['pooled_auroc']):>12}")
    return "\n".join(lines)


def _format_tables(report: dict) -> str:
    pairwise = report["pairwise"]
    lines = [f"Pairwise preferences ({pairwise['head']['n']} pairs)",
             f"  {'scorer':<20} {'accuracy':>9} {'BT loss':>9}"]
    lines += [f"  {SCORER_TITLES[name]:<20} {fmt(row['accuracy']):>9} "
              f"{fmt(row['bt_loss']):>9}" for name, row in pairwise.items()]
    lines += ["", "Patch labels (mean over the annotated images with the affordance)",
              f"  {'split':<8} {'scorer':<20} {'images':>6} {'gap':>7} {'top-5':>7} "
              f"{'top-10':>7} {'AUROC':>7}"]
    for split, rows in report["patch"].items():
        for name, row in rows.items():
            lines.append(f"  {split:<8} {SCORER_TITLES[name]:<20} {row['n_images']:>6} "
                         f"{fmt(row['score_gap']):>7} {fmt(row['top5']):>7} "
                         f"{fmt(row['top10']):>7} {fmt(row['auroc']):>7}")
    agreement = report["agreement"]
    lines += ["", f"Inter-rater agreement: {agreement['n_pairs']} pairs shown to two raters, "
                  f"raw {fmt(agreement['raw'])}, kappa {fmt(agreement['kappa'])}"]
    pixel = report.get("pixel", {})
    if any(row["n_images"] for rows in pixel.values() for row in rows.values()):
        lines += ["", "Pixel picks against the graspable regions (regions/: top-K pixels of the "
                      "refined heatmap, the top-1 grasp's closing axis)",
                  f"  {'split':<8} {'scorer':<20} {'images':>6} {'top-1':>7} {'within':>7} "
                  f"{'top-5':>7} {'pix AUROC':>9} {'axis ok':>7} {'(n)':>4}"]
        for split, rows in pixel.items():
            for name, row in rows.items():
                lines.append(f"  {split:<8} {SCORER_TITLES[name]:<20} {row['n_images']:>6} "
                             f"{fmt(row['top1_hit']):>7} {fmt(row['top1_within']):>7} "
                             f"{fmt(row['top5_hit']):>7} "
                             f"{fmt(row['pixel_auroc']):>9} {fmt(row['axis_ok']):>7} "
                             f"{row['n_axis']:>4}")
    return "\n".join(lines)


def _tiles(rgb: np.ndarray, features: Features, scorers: Mapping[str, Scorer],
           settings: GraspSettings, alpha: float) -> list[np.ndarray]:
    return [rgb, *(scorer_overlay(rgb, features.geometry, scorer(features), settings, alpha)
                   for scorer in scorers.values())]


def write_panels(data: DataDir, splits: Mapping[str, str], features: Mapping[str, Features],
                 head: Head, out_dir: str | Path, per_image: Mapping | None = None,
                 settings: GraspSettings | None = None, alpha: float | None = None,
                 progress: bool = True) -> list[Path]:
    """RGB | norm baseline | head panels under ``out_dir/<split>/`` and one composite
    figure ``out_dir/composite.png`` (the first images of each split); each scorer drawn as
    the node draws it (:func:`~affordance_ros.core.panels.scorer_overlay`: its refined
    heatmap and the grasps of its pixel picks) under ``settings`` and overlay weight
    ``alpha`` (default: the configured ones, which the CLI passes)."""
    out_dir = Path(out_dir)
    if settings is None or alpha is None:
        defaults = load_defaults()
        settings = settings or PipelineSettings.from_settings(defaults).grasp
        alpha = float(defaults["overlay_alpha"]) if alpha is None else alpha
    scorers = scorers_for(head)
    titles = ["RGB", *(SCORER_TITLES[n] for n in scorers)]
    names = list(scorers)
    shown = _composite_images(splits)
    written, chosen = [], {}
    for image in tqdm(sorted(splits), desc="panels", unit="img", file=sys.stderr,
                      disable=not progress):
        rgb = read_rgb(data.image_file(image))
        tiles = _tiles(rgb, features[image], scorers, settings, alpha)
        written.append(write_png(out_dir / splits[image] / f"{Path(image).stem}.png",
                                 panel(tiles, titles)))
        if image in shown:
            chosen[image] = tiles
    chosen = [(image, chosen[image]) for image in shown]
    if chosen:
        written.append(_composite(out_dir / "composite.png", chosen, splits, titles, names,
                                  per_image or {}))
    return written


def _composite_images(splits: Mapping[str, str]) -> list[str]:
    """Up to COMPOSITE_PER_SPLIT images per split (train first), one per category before
    a second of any category."""
    seen: dict[tuple[str, str], int] = {}
    keyed = []
    for image in sorted(splits):
        group = (splits[image], category_of(parse_object_id(image)))
        keyed.append((seen.get(group, 0), image))
        seen[group] = seen.get(group, 0) + 1
    ordered = [image for _, image in sorted(keyed)]
    return [image for split in SPLITS
            for image in [i for i in ordered if splits[i] == split][:COMPOSITE_PER_SPLIT]]


def _composite(path: Path, chosen: list, splits: Mapping[str, str], titles: list[str],
               names: list[str], per_image: Mapping) -> Path:
    # A bare Figure (no pyplot) renders with Agg and needs no display.
    from matplotlib.figure import Figure

    figure = Figure(figsize=(3 * len(titles), 2.6 * len(chosen)), dpi=100)
    axes = figure.subplots(len(chosen), len(titles), squeeze=False)
    for row, (image, tiles) in enumerate(chosen):
        for col, (tile, title) in enumerate(zip(tiles, titles, strict=True)):
            axis = axes[row][col]
            axis.imshow(tile)
            axis.set_xticks([])
            axis.set_yticks([])
            name = names[col - 1] if col else None
            detail = ""
            if name and image in per_image.get(name, {}):
                m = per_image[name][image]
                detail = f"\ntop-5 {fmt(m['top5'], 2)}  AUROC {fmt(m['auroc'], 2)}"
            axis.set_title(f"{title}{detail}" if col else
                           f"{Path(image).stem} ({splits[image]})", fontsize=8)
    figure.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        figure.savefig(tmp, format="png")
    return path
