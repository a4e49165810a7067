"""What the engine costs in accuracy: a head's held-out metrics on torch float32 features
against ONNX Runtime int8 features, over several object-level splits of UMD-i.

For each split seed: UMD-i dev imported with the auto split (object-level, stratified, about
one third eval objects), 400 simulated answers on the train objects (active sampler, 15%
flipped, as ``bench/reproduce_tables``), then three heads scored on the eval objects:

- trained on torch float32 features, run on them (today's node);
- the same head run on int8 features (a head trained before the switch, on an int8 node);
- trained and run on int8 features (``engine=auto`` end to end on a CPU without bf16).

Prints per split, then for the eval patch top-5 and AUROC each run's mean with its 95%
t-interval over the splits and the paired difference to float32 with its interval.
Features are computed once per image and engine (a shared content-keyed cache), so the
backbone passes are 2 x 54.

Run: ``python bench/engine_accuracy.py [--splits 5] [--pairs 400]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import torch
from reproduce_tables import UMD_DEV, eval_metrics, fit, log, prepare, simulate

from affordance_ros.config import load_defaults
from affordance_ros.learn.cache import BackboneSettings, FeatureCache, data_features
from affordance_ros.learn.crossval import mean_interval
from affordance_ros.learn.training import TrainConfig

RUNS = ("float32", "float32 head on int8", "int8 head on int8")


def interval(values: list[float], signed: bool = True) -> str:
    """The mean and its 95% t-interval over the splits (:func:`crossval.mean_interval`)."""
    form = "+.3f" if signed else ".3f"
    m = mean_interval(values)
    if m["n"] < 2:
        return f"{m['mean']:{form}}"
    return f"{m['mean']:{form}} [{m['low']:{form}}, {m['high']:{form}}]"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, default=UMD_DEV)
    parser.add_argument("--splits", type=int, default=5, help="split seeds 0 .. N-1")
    parser.add_argument("--pairs", type=int, default=400, help="simulated answers per split")
    parser.add_argument("--cache-dir", type=Path, help="feature cache to keep between runs")
    args = parser.parse_args()
    if not (args.source / "README.md").is_file():
        parser.error(f"UMD-i dev data not found at {args.source}")
    defaults = load_defaults()
    mode, size = defaults["mode"], int(defaults["input_size"])
    fp32 = BackboneSettings("embedded", "float32", mode, size, "cpu", "torch")
    int8 = BackboneSettings("embedded", "int8", mode, size, "cpu", "onnxruntime")
    rows: dict[str, dict[str, list[float]]] = {run: {"top5": [], "auroc": []} for run in RUNS}
    config = TrainConfig()
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory(prefix="engine_accuracy.") as tmp:
        cache_dir = args.cache_dir or Path(tmp) / "features"
        for seed in range(args.splits):
            setup = prepare(args.source, Path(tmp) / f"split{seed}", mode, size, fp32,
                            cache_dir, split_seed=seed)
            quantized = data_features(setup.data, FeatureCache(cache_dir, int8),
                                      progress=False)
            torch.set_num_threads(1)   # only small matrices from here on
            simulate(setup, setup.data, "sim_a", args.pairs, seed)
            prefs = setup.data.preferences()
            trained = replace(config, seed=seed)
            head32, head8 = fit(setup, prefs, trained), fit(setup, prefs, trained, quantized)
            for run, head, features in ((RUNS[0], head32, None), (RUNS[1], head32, quantized),
                                        (RUNS[2], head8, quantized)):
                metrics = eval_metrics(setup, head, features)["eval"]["head"]
                rows[run]["top5"].append(metrics["top5"])
                rows[run]["auroc"].append(metrics["auroc"])
            log(f"split {seed}: " + ", ".join(
                f"{run} top-5 {rows[run]['top5'][-1]:.3f} AUROC {rows[run]['auroc'][-1]:.3f}"
                for run in RUNS))
            torch.set_num_threads(threads)   # for the next split's backbone passes
    print(f"UMD-i dev eval objects, embedded {mode} {size}px, {config.kind} head on "
          f"{args.pairs} simulated answers, {args.splits} object-level splits (seeds 0.."
          f"{args.splits - 1}); means with their 95% t-intervals, and the paired "
          "difference to float32 with its own")
    print(f"{'features':24} {'top-5':>22} {'AUROC':>22}  {'top-5 - float32':>28}  "
          f"{'AUROC - float32':>28}")
    for run in RUNS:
        diffs = {m: [a - b for a, b in zip(rows[run][m], rows[RUNS[0]][m], strict=True)]
                 for m in ("top5", "auroc")}
        paired = {m: interval(diffs[m]) if run != RUNS[0] else "" for m in diffs}
        print(f"{run:24} {interval(rows[run]['top5'], signed=False):>22} "
              f"{interval(rows[run]['auroc'], signed=False):>22}  {paired['top5']:>28}  "
              f"{paired['auroc']:>28}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
