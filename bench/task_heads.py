"""One head per task on UMD-i: every affordance imported, collected, trained and evaluated.

On ``../shared/data/umd_i_dev`` with the embedded backbone (the pipeline defaults of
``config/affordance.yaml``, float32), in-process through the toolkit's functions, for each
task (``graspable`` and the seven ``label_rank.npy`` channels):

1. ``import_umd --affordance TASK`` with the auto split into ``WORKDIR/<task>`` (one data
   directory per task; the split is the same in each); objects without the affordance come
   in with all-negative labels. With ``--train-only-with-affordance`` the preferences are
   collected (and the head trained) in a second directory, ``WORKDIR/<task>_with``, imported
   with ``--only-with-affordance`` (as the issue's yardstick trained), and the evaluation
   still runs on every object;
2. 900 simulated preferences on the train objects as ``bench/reproduce_tables.py`` collects
   them (``sim_a`` 450 active pairs, ``sim_b`` 450 with ~100 of ``sim_a``'s, 15% of answers
   flipped), ``--cross-image`` of the pairs shown across two train images (objects without
   the affordance included); the rater skips ties, so the objects without the affordance
   yield pairs only against another image;
3. a linear head (TrainConfig defaults) added to one head file (``add_task``);
4. ``evaluate_data_dir`` per task: per-image top-5 / AUROC on the eval images that have the
   affordance, and the AUROC pooled over every eval image, objects without it included.

Prints one table (head and DINO-norm baseline per task) and the goals: for every task with at
least 3 eval images that have it, head top-5 >= 0.7 and pooled AUROC >= 0.95. All features
come from one shared cache (one backbone pass per image). Everything printed comes from this
run.

Run: ``python bench/task_heads.py [--cross-image SHARE] [--train-only-with-affordance]
[--workdir DIR] [--output DIR]``.
Outputs (``tasks.safetensors``, ``report.json``) go to ``--output`` (default
``results/task_heads``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import torch
from reproduce_tables import FLIP, OVERLAP, TABLE_PAIRS, UMD_DEV, bench_settings, log

from affordance_ros.core.head import add_task
from affordance_ros.learn import collect, evaluation
from affordance_ros.learn.cache import FeatureCache, data_features
from affordance_ros.learn.datadir import DataDir, grid_for
from affordance_ros.learn.metrics import format_metric as fmt
from affordance_ros.learn.simulated_rater import SimulatedRater, graspable_grids
from affordance_ros.learn.training import TrainConfig, train_data_dir
from affordance_ros.learn.umd import AFFORDANCE_CHOICES, import_umd

REPO = Path(__file__).resolve().parents[1]
GOAL_TOP5, GOAL_POOLED, GOAL_MIN_IMAGES = 0.7, 0.95, 3
#: The cross-image share docs/workflow.md recommends for task heads (``collect --cross-image
#: 0.3``): chosen over 0 and 0.5 in a trial of three seeds per share.
TASK_CROSS_SHARE = 0.3


def simulate(data: DataDir, cache: FeatureCache, rater_id: str, pairs: int, seed: int,
             cross_share: float, overlap_from: str | None = None) -> collect.Summary:
    """One simulated rater's active session on the train objects (reproduce_tables')."""
    rater = SimulatedRater(graspable_grids(data.labels(), data.grid), FLIP, seed)
    options = collect.CollectOptions(split="train", pairs=pairs, seed=seed,
                                     overlap_from=overlap_from, overlap=OVERLAP,
                                     cross_share=cross_share)
    return collect.run(collect.start_session(data, cache, rater_id, options, rater=rater),
                       rater.answer)


def imported(task: str, source: Path, root: Path, split_seed: int, only_with: bool
             ) -> DataDir:
    settings = bench_settings("float32")
    report = import_umd(source, root, "auto", settings.mode, settings.input_size, split_seed,
                        progress=False, affordance=task, only_with_affordance=only_with)
    log(f"{task}: {report.summary().splitlines()[0]}")
    return DataDir(root, grid_for(settings.input_size))


def run_task(task: str, source: Path, work: Path, cache_dir: Path, head_path: Path,
             split_seed: int, seed: int, pairs: int, train_only_with: bool,
             cross_share: float) -> dict:
    """Import, collect, train (into ``head_path``) and evaluate one task; its report."""
    cache = FeatureCache(cache_dir, bench_settings("float32"))
    data = imported(task, source, work / task, split_seed, False)
    train = imported(task, source, work / f"{task}_with", split_seed, True) \
        if train_only_with else data
    first = pairs // 2
    a = simulate(train, cache, "sim_a", first, seed, cross_share)
    b = simulate(train, cache, "sim_b", pairs - first, seed + 1, cross_share,
                 overlap_from="sim_a")
    head, summary = train_data_dir(train, cache, replace(TrainConfig(), seed=seed),
                                   progress=False)
    add_task(head_path, head)
    log(f"{task}: sim_a {a.answered} answers ({a.skipped} skipped), sim_b {b.answered} "
        f"({b.skipped}); head on {summary['n_pairs']} pairs, best epoch "
        f"{summary['best_epoch']}, val accuracy {fmt(summary['val_accuracy'])}")
    data_features(data, cache, progress=False)
    return evaluation.evaluate_data_dir(data, cache, head, progress=False).report


def goal_rows(report: dict) -> list[tuple[str, str]]:
    """(task, verdict) for each task, against the goals on the eval split."""
    out = []
    for task, own in report["tasks"].items():
        head = own["patch"]["eval"]["head"]
        if head["n_images"] < GOAL_MIN_IMAGES:
            out.append((task, f"not rated ({head['n_images']} eval image(s) with it)"))
            continue
        top5, pooled = head["top5"], head["pooled_auroc"]
        misses = [f"{name} {fmt(value)} < {goal}" for name, value, goal in
                  (("top-5", top5, GOAL_TOP5), ("pooled AUROC", pooled, GOAL_POOLED))
                  if not value >= goal]
        out.append((task, "FAIL: " + ", ".join(misses) if misses else "PASS"))
    return out


def format_table(report: dict) -> str:
    lines = [f"  {'task':<11} {'with':>4} {'all':>4}  {'head top-5':>10} {'AUROC':>6} "
             f"{'pooled':>6}  {'baseline top-5':>14} {'AUROC':>6} {'pooled':>6}"]
    for task, own in report["tasks"].items():
        head, base = own["patch"]["eval"]["head"], own["patch"]["eval"]["baseline"]
        lines.append(f"  {task:<11} {head['n_images']:>4} {head['n_pooled_images']:>4}  "
                     f"{fmt(head['top5']):>10} {fmt(head['auroc']):>6} "
                     f"{fmt(head['pooled_auroc']):>6}  {fmt(base['top5']):>14} "
                     f"{fmt(base['auroc']):>6} {fmt(base['pooled_auroc']):>6}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, default=UMD_DEV, help="UMD-i folders")
    parser.add_argument("--workdir", type=Path, help="keep the data here (default: a temp dir)")
    parser.add_argument("--output", type=Path, default=REPO / "results" / "task_heads")
    parser.add_argument("--tasks", default=",".join(AFFORDANCE_CHOICES),
                        help="comma-separated, the main task first (default: %(default)s)")
    parser.add_argument("--pairs", type=int, default=TABLE_PAIRS,
                        help="simulated answers per task (default: %(default)s)")
    parser.add_argument("--split-seed", type=int, default=0,
                        help="auto split seed (default: %(default)s, the dev eval split)")
    parser.add_argument("--seed", type=int, default=0,
                        help="rater, sampler and training seed (default: %(default)s)")
    parser.add_argument("--cross-image", type=float, default=TASK_CROSS_SHARE,
                        metavar="SHARE", help="share of cross-image pairs shown, as collect "
                        "--cross-image (default: %(default)s)")
    parser.add_argument("--train-only-with-affordance", action="store_true",
                        help="collect and train on the objects that have each affordance "
                             "only (the evaluation keeps every object)")
    args = parser.parse_args(argv)
    tasks = args.tasks.split(",")
    args.output.mkdir(parents=True, exist_ok=True)
    head_path = args.output / "tasks.safetensors"
    head_path.unlink(missing_ok=True)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="task_heads.") as tmp:
        work = args.workdir or Path(tmp)
        cache_dir = work / "cache"
        torch.set_num_threads(1)   # the backbone runs once per image; small matrices after
        reports = {task: run_task(task, args.source, work, cache_dir, head_path,
                                  args.split_seed, args.seed, args.pairs,
                                  args.train_only_with_affordance, args.cross_image)
                   for task in tasks}
    report = evaluation.tasks_report(reports)
    evaluation.write_json(args.output / "report.json", report)
    settings = bench_settings("float32")
    objects = "the objects with the affordance only" if args.train_only_with_affordance \
        else "every object, those without the affordance all-negative"
    print(f"UMD-i dev, {settings.spec} {settings.mode} {settings.input_size}px float32, auto "
          f"split seed {args.split_seed}; per task {args.pairs} simulated active preferences "
          f"(two raters, {FLIP:.0%} flipped, seed {args.seed}; {args.cross_image:.0%} of the "
          f"pairs shown across two images) on {objects}, linear head")
    print("\nEval split: images with the affordance (per-image top-5 and AUROC averaged "
          "over them), all eval images (pooled AUROC over them)")
    print(format_table(report))
    print(f"\nGoals (tasks with >= {GOAL_MIN_IMAGES} eval images with it): head top-5 >= "
          f"{GOAL_TOP5}, pooled AUROC >= {GOAL_POOLED}")
    for task, verdict in goal_rows(report):
        print(f"  {task:<11} {verdict}")
    print(f"\nhead file -> {head_path} (tasks {', '.join(tasks)}); report -> "
          f"{args.output / 'report.json'}; {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
