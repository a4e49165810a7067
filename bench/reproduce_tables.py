"""Reproduce the paper's tables 1-2 and the active-vs-random learning curve on UMD-i.

On ``../shared/data/umd_i_dev`` with the embedded backbone (the pipeline defaults of
``config/affordance.yaml``), all in-process through the toolkit's core functions:

1. ``import_umd`` with the auto split (object-level, stratified, about one third eval) into
   ``WORKDIR/data`` (a temp directory unless ``--workdir``);
2. 900 simulated preferences on the train objects (pairs within one image, as in the
   paper: ``cross_share`` 0), 15% of answers flipped, from two raters
   through the collection loop (``collect.start_session``): ``sim_a`` answers 450 pairs of
   the active sampler, then ``sim_b`` answers 450 of which about 100 are ``sim_a``'s pairs
   shown again (``--overlap-from``), the rest its own active pairs;
3. offline training of a fresh head on all 900 answers (``train_data_dir``, TrainConfig
   defaults), evaluation (``evaluate_data_dir``): table 1 (pairwise accuracy and BT loss),
   table 2 (per split score gap, top-5, top-10, AUROC), inter-rater agreement;
4. the learning curve: for each sampler (active, random) and seed, one simulated rater
   answers 900 pairs in its own run; at 100, 200, 400, 900 labels a fresh head is trained
   offline on the first N answers of that run (paper 3.3: offline training starts from
   scratch) and scored on the eval objects. Mean (and spread) over the seeds, printed and
   saved as ``learning_curve.png``.

Every image's backbone pass happens once (the feature cache); training runs single-threaded
(``train_head``), so the numbers do not depend on the core count. Everything printed comes
from this run; seeds are explicit (``--seed``, seeds ``seed .. seed+n-1`` for the curve).

Run: ``python bench/reproduce_tables [--quick] [--workdir DIR] [--output DIR]``.
Outputs (report.json, curve.json, learning_curve.png) go to ``--output``
(default ``results/reproduce_tables``).
"""

from __future__ import annotations

import argparse
import math
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from affordance_ros.config import load_defaults
from affordance_ros.core.backbone import Features
from affordance_ros.core.head import Head, HeadInfo
from affordance_ros.learn import collect, evaluation
from affordance_ros.learn.cache import BackboneSettings, FeatureCache, data_features
from affordance_ros.learn.datadir import PREPROCESSING_FILE, SPLIT_FILE, DataDir, grid_for
from affordance_ros.learn.sampling import DEFAULT_REGIME_WEIGHTS
from affordance_ros.learn.simulated_rater import SimulatedRater, graspable_grids
from affordance_ros.learn.training import TrainConfig, pair_arrays, train_data_dir, train_head
from affordance_ros.learn.umd import import_umd

REPO = Path(__file__).resolve().parents[1]
UMD_DEV = REPO.parent / "shared" / "data" / "umd_i_dev"
FLIP = 0.15
TABLE_PAIRS = 900          # sim_a answers half, sim_b the other half
OVERLAP = 100              # of sim_b's pairs, shown to sim_a before
CURVE_LABELS = (100, 200, 400, 900)
CURVE_SEEDS = 3
SAMPLERS = ("active", "random")
_START = time.perf_counter()


def log(message: str) -> None:
    print(f"[+{time.perf_counter() - _START:5.0f}s] {message}", file=sys.stderr, flush=True)


@dataclass
class Setup:
    """An imported data directory, its feature cache and what evaluation needs."""

    data: DataDir
    cache: FeatureCache
    features: dict[str, Features]
    label_grids: dict[str, np.ndarray]
    splits: dict[str, str]
    rater_grids: dict[str, np.ndarray]


def prepare(source: Path, root: Path, mode: str, input_size: int, settings: BackboneSettings,
            cache_dir: Path | None = None, split_seed: int = 0) -> Setup:
    """Import UMD-i (auto split) into ``root`` and compute every image's features once."""
    report = import_umd(source, root, "auto", mode, input_size, split_seed, progress=False)
    log(report.summary().splitlines()[0])
    data = DataDir(root, grid_for(input_size))
    cache = FeatureCache(cache_dir or root / ".cache" / "features", settings)
    features = data_features(data, cache)
    log(f"features of {len(features)} images ({cache.computed} backbone passes, "
        f"{settings.mode} {settings.input_size}px)")
    _, grids, splits = evaluation.data_inputs(data)
    return Setup(data, cache, features, grids, splits,
                 graspable_grids(data.labels(), data.grid))


def run_dir(setup: Setup, root: Path) -> DataDir:
    """A data directory sharing ``setup``'s images and split but with its own preferences
    file, so each simulated run logs to its own CSV (the cache is keyed by content)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "images").symlink_to(setup.data.images_dir.resolve(), target_is_directory=True)
    for name in (SPLIT_FILE, PREPROCESSING_FILE):
        shutil.copyfile(setup.data.root / name, root / name)
    return DataDir(root, setup.data.grid)


def simulate(setup: Setup, data: DataDir, rater_id: str, pairs: int, seed: int,
             sampler: str = "active", weights: Sequence[float] = DEFAULT_REGIME_WEIGHTS,
             overlap_from: str | None = None, overlap: int = OVERLAP) -> collect.Summary:
    """One simulated rater's session on the train objects, through the collection loop."""
    rater = SimulatedRater(setup.rater_grids, FLIP, seed)
    # The paper's pairs compare two patches of one image: no cross-image share.
    options = collect.CollectOptions(sampler=sampler, split="train", pairs=pairs, seed=seed,
                                     weights=tuple(weights), overlap_from=overlap_from,
                                     overlap=overlap, cross_share=0.0)
    session = collect.start_session(data, setup.cache, rater_id, options, rater=rater)
    return collect.run(session, rater.answer)


def head_info(setup: Setup) -> HeadInfo:
    s = setup.cache.settings
    dim = next(iter(setup.features.values())).tokens.shape[-1]
    return HeadInfo(backbone=s.spec, feature_dim=dim, mode=s.mode, input_size=s.input_size,
                    grid=setup.data.grid)


def fit(setup: Setup, prefs, config: TrainConfig,
        features: Mapping[str, Features] | None = None) -> Head:
    """A fresh head trained offline on ``prefs`` (features: the setup's unless given)."""
    zi, zj, label = pair_arrays(prefs, features or setup.features)
    head, _ = train_head(zi, zj, label, config, head_info(setup))
    return head


def eval_metrics(setup: Setup, head: Head, features: Mapping[str, Features] | None = None
                 ) -> dict:
    """{split: {scorer: metrics}} of a head and the norm baseline on the patch labels."""
    patch, _ = evaluation.patch_report(setup.label_grids, setup.splits,
                                       features or setup.features,
                                       evaluation.scorers_for(head))
    return patch


def first_answers(data: DataDir, n: int):
    """The first ``n`` answers of a run (by query_index)."""
    prefs = sorted(data.preferences(), key=lambda p: p.query_index)
    if len(prefs) < n:
        raise RuntimeError(f"{data.preferences_path}: only {len(prefs)} answers, wanted {n}")
    return prefs[:n]


def mean_sd(values: Sequence[float]) -> tuple[float, float]:
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return math.nan, math.nan
    return statistics.fmean(finite), statistics.stdev(finite) if len(finite) > 1 else math.nan


def fmt(mean: float, sd: float | None = None) -> str:
    if not math.isfinite(mean):
        return "-"
    return f"{mean:.3f}" if sd is None or not math.isfinite(sd) else f"{mean:.3f}±{sd:.3f}"


# -- the two parts -----------------------------------------------------------------------------
def tables(setup: Setup, seed: int, pairs: int, config: TrainConfig) -> dict:
    """Two raters, 900 answers with ~100 shared pairs; train; evaluate (tables 1, 2)."""
    first = pairs // 2
    a = simulate(setup, setup.data, "sim_a", first, seed)
    b = simulate(setup, setup.data, "sim_b", pairs - first, seed + 1, overlap_from="sim_a")
    log(f"sim_a {a.answered} answers ({a.skipped} ties skipped), sim_b {b.answered} "
        f"({b.skipped} skipped)")
    head, summary = train_data_dir(setup.data, setup.cache, replace(config, seed=seed),
                                   progress=False)
    log(f"trained {config.kind} head on {summary['n_pairs']} pairs, best epoch "
        f"{summary['best_epoch']}")
    result = evaluation.evaluate_data_dir(setup.data, setup.cache, head, progress=False)
    return result.report


def curve(setup: Setup, work: Path, seeds: Sequence[int], labels: Sequence[int],
          config: TrainConfig, samplers: Sequence[str] = SAMPLERS,
          weights: Sequence[float] = DEFAULT_REGIME_WEIGHTS, tag: str = "") -> dict:
    """{sampler: {n: {"top5": [per seed], "auroc": [...]}}} on the eval objects."""
    out: dict = {}
    for sampler in samplers:
        out[sampler] = {n: {"top5": [], "auroc": []} for n in labels}
        for seed in seeds:
            data = run_dir(setup, work / f"curve{tag}_{sampler}_s{seed}")
            simulate(setup, data, f"sim_{sampler}", max(labels), seed, sampler, weights)
            for n in labels:
                head = fit(setup, first_answers(data, n), replace(config, seed=seed))
                metrics = eval_metrics(setup, head)["eval"]["head"]
                out[sampler][n]["top5"].append(metrics["top5"])
                out[sampler][n]["auroc"].append(metrics["auroc"])
        log(f"curve {sampler}{tag}: {len(seeds)} seeds x {list(labels)} labels")
    return out


def format_curve(result: Mapping, labels: Sequence[int], seeds: Sequence[int]) -> str:
    lines = [f"Learning curve: eval objects, mean±sd over seeds {list(seeds)}",
             f"  {'labels':>6} " + " ".join(f"{s + ' top-5':>13} {s + ' AUROC':>13}"
                                            for s in result)]
    for n in labels:
        cells = []
        for sampler in result:
            cells += [fmt(*mean_sd(result[sampler][n]["top5"])),
                      fmt(*mean_sd(result[sampler][n]["auroc"]))]
        lines.append(f"  {n:>6} " + " ".join(f"{c:>13}" for c in cells))
    return "\n".join(lines)


def labels_to_match(result: Mapping, labels: Sequence[int]) -> str:
    """The fewest labels at which active's mean top-5 reaches random's at the most labels."""
    if not {"active", "random"} <= set(result):
        return ""
    target = mean_sd(result["random"][max(labels)]["top5"])[0]
    for n in labels:
        if mean_sd(result["active"][n]["top5"])[0] >= target:
            return (f"active reaches random's {max(labels)}-label eval top-5 ({target:.3f}) "
                    f"at {n} labels")
    return f"active does not reach random's {max(labels)}-label eval top-5 ({target:.3f})"


def plot_curve(result: Mapping, labels: Sequence[int], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    figure = Figure(figsize=(6, 4), dpi=100)
    axis = figure.subplots()
    for sampler, marker in zip(result, "os", strict=False):
        stats = [mean_sd(result[sampler][n]["top5"]) for n in labels]
        means = np.array([m for m, _ in stats])
        sds = np.array([s for _, s in stats])
        axis.plot(labels, means, marker=marker, label=sampler)
        axis.fill_between(labels, means - sds, means + sds, alpha=0.2)
    axis.set_xscale("log")
    axis.minorticks_off()
    axis.set_xticks(list(labels), [str(n) for n in labels])
    axis.set_xlabel("preference labels")
    axis.set_ylabel("eval top-5 precision")
    axis.set_ylim(0, 1)
    axis.set_title(title, fontsize=9)
    axis.grid(alpha=0.3)
    axis.legend()
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    figure.savefig(tmp, format="png")
    tmp.replace(path)
    return path


def bench_settings(dtype: str) -> BackboneSettings:
    """The pipeline defaults (config/affordance.yaml) with an explicit dtype: ``auto`` picks
    bfloat16 only when a timing probe finds it faster, which on busy cores varies from run
    to run (tokens then differ at cosine ~0.9994, enough to move a 16-image top-5 by a few
    hundredths), so the benchmark pins float32 unless told otherwise."""
    defaults = load_defaults()
    return BackboneSettings(defaults["backbone"], dtype, defaults["mode"],
                            int(defaults["input_size"]), defaults["device"])


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, default=UMD_DEV, help="UMD-i folders")
    parser.add_argument("--workdir", type=Path, help="keep the data here (default: a temp dir)")
    parser.add_argument("--cache-dir", type=Path,
                        help="feature cache (default: in the workdir; keyed by image content, "
                             "so a kept one saves the backbone passes of a re-run)")
    parser.add_argument("--output", type=Path, default=REPO / "results" / "reproduce_tables")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default: 0)")
    parser.add_argument("--dtype", default="float32",
                        choices=("auto", "float32", "bfloat16", "float16"),
                        help="backbone dtype (default: %(default)s, for run-to-run "
                             "reproducibility; see bench_settings)")
    parser.add_argument("--quick", action="store_true",
                        help="one seed, curve at 100 and 400 labels, 400 table pairs")
    args = parser.parse_args(argv)
    settings = bench_settings(args.dtype)
    n_seeds, labels, pairs = (1, (100, 400), 400) if args.quick else \
        (CURVE_SEEDS, CURVE_LABELS, TABLE_PAIRS)
    seeds = list(range(args.seed, args.seed + n_seeds))
    config = TrainConfig()
    with tempfile.TemporaryDirectory(prefix="reproduce_tables.") as tmp:
        work = args.workdir or Path(tmp)
        if (work / "data").exists():
            parser.error(f"{work / 'data'} exists; pass an empty --workdir")
        setup = prepare(args.source, work / "data", settings.mode, settings.input_size,
                        settings, args.cache_dir, split_seed=args.seed)
        torch.set_num_threads(1)   # only small matrices from here on
        report = tables(setup, args.seed, pairs, config)
        result = curve(setup, work, seeds, labels, config)
    wall = time.perf_counter() - _START
    train_n = sum(s == "train" for s in setup.splits.values())
    print(f"UMD-i dev, {settings.spec} backbone, {settings.mode} {settings.input_size}px "
          f"{settings.dtype} (grid {setup.data.grid[0]}x{setup.data.grid[1]}), "
          f"{len(setup.splits)} images "
          f"({train_n} train, {len(setup.splits) - train_n} eval objects); {config.kind} head, "
          f"TrainConfig defaults; {FLIP:.0%} flipped answers; seed {args.seed}")
    print(f"\nTables 1-2: {pairs} preferences on train objects (sim_a {pairs // 2}, sim_b "
          f"{pairs - pairs // 2} with ~{OVERLAP} of sim_a's pairs), active sampler, "
          f"regimes hh/hm/hb {DEFAULT_REGIME_WEIGHTS}")
    pairwise, patch, *rest = evaluation.format_report(report).split("\n\n")
    print(f"\nTable 1. {pairwise}\n\nTable 2. {patch}\n\n" + "\n\n".join(rest))
    print()
    print(format_curve(result, labels, seeds))
    print(f"  {labels_to_match(result, labels)}")
    args.output.mkdir(parents=True, exist_ok=True)
    png = plot_curve(result, labels, args.output / "learning_curve.png",
                     f"UMD-i dev eval objects, {settings.spec} {settings.input_size}px, "
                     f"{config.kind} head, mean±sd of {n_seeds} seed(s)")
    evaluation.write_json(args.output / "report.json", report)
    evaluation.write_json(args.output / "curve.json", {
        "seeds": seeds, "labels": list(labels),
        "eval": {s: {str(n): v for n, v in r.items()} for s, r in result.items()}})
    print(f"\nlearning curve -> {png}; report -> {args.output / 'report.json'}")
    print(f"wall time {wall:.0f} s ({time.perf_counter() - _START:.0f} s with outputs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
