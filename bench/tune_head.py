"""What helps beyond the paper's linear head on the last layer, measured on UMD-i eval objects.

Same data, raters and evaluation as ``bench/reproduce_tables`` (auto split, simulated raters
with 15% flips on the train objects, a fresh head per point, eval-object top-5 precision and
AUROC, mean±sd over seeds). Sections (``--only`` picks some):

- ``heads``: one 900-answer run per sampler (active with the default regime mix, random)
  and seed; on those same pairs: linear (default), linear with Adam weight decay, bigger
  batches, MLPs of 32, 64 and 256 hidden units (plain and with weight decay);
- ``fusion``: the same active pairs, linear head on the mean or concatenation of the last
  N layers' layer-normed patch tokens (the final layer norm applied to each layer's output,
  as DINOv2's ``get_intermediate_layers(norm=True)``), computed here in-script;
- ``regimes``: the learning curve (100, 200, 400, 900 labels) of the active sampler for
  several high-vs-high / high-vs-mid / high-vs-background mixes, random pairs for reference;
- ``448``: import and features at 448 px (32x32 grid, its own patch labels), active and
  random curves with the linear head. Top-5 on a 32x32 grid picks a quarter of the area a
  16x16 top-5 does, so compare AUROC across input sizes more than top-5.

Caveat printed with the tables: 16 eval images, so one image moves a mean top-5 by up to
0.06; read differences below about 0.05 as noise. Choosing a default on the eval objects
also makes the reported eval number optimistic.

Measured 2026-12-12 (2 shared cores, float32, seeds 0-2, regimes also 3-5): on the active
sampler's pairs nothing beat the linear head beyond noise (MLP 64 + wd 0.1 top-5 +0.03);
weight decay 1.0 helps random pairs (top-5 0.57 vs 0.48) but hurts active ones (0.74 vs
0.78); last-layers fusion (mean or concat of 2 or 4) was no better (top-5 0.68-0.76 vs
0.78); 448 px matched 224 (900 labels: 0.79 / AUROC 0.97 both) with 4x the patch
tokens; no regime mix beat (0.2, 0.2, 0.6) over six seeds. Hence the defaults stay: linear
head, no weight decay, last layer, 224 px, regime mix (0.2, 0.2, 0.6).

Run: ``python bench/tune_head.py [--only heads,fusion] [--seeds 3] [--first-seed 0]
[--mixes 0.2/0.2/0.6,0.4/0.2/0.4] [--cache-dir DIR]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from affordance_ros.core.backbone import Features
from affordance_ros.core.images import read_rgb
from affordance_ros.learn.sampling import DEFAULT_REGIME_WEIGHTS
from affordance_ros.learn.training import TrainConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reproduce_tables import (  # a sibling script, not a package
    CURVE_LABELS,
    UMD_DEV,
    Setup,
    bench_settings,
    curve,
    eval_metrics,
    first_answers,
    fit,
    fmt,
    format_curve,
    labels_to_match,
    log,
    mean_sd,
    prepare,
    run_dir,
    simulate,
)

SECTIONS = ("heads", "fusion", "regimes", "448")
PAIRS = 900
HEADS = {
    "linear (default)": TrainConfig(),
    "linear wd 0.01": TrainConfig(weight_decay=0.01),
    "linear wd 0.1": TrainConfig(weight_decay=0.1),
    "linear wd 1.0": TrainConfig(weight_decay=1.0),
    "linear batch 128": TrainConfig(batch_size=128),
    "mlp 32": TrainConfig(kind="mlp", hidden=32),
    "mlp 64": TrainConfig(kind="mlp", hidden=64),
    "mlp 64 wd 0.1": TrainConfig(kind="mlp", hidden=64, weight_decay=0.1),
    "mlp 256": TrainConfig(kind="mlp", hidden=256),
}
FUSIONS = {"last layer": ("mean", 1), "mean last 2": ("mean", 2), "mean last 4": ("mean", 4),
           "concat last 2": ("concat", 2), "concat last 4": ("concat", 4)}
REGIME_MIXES = {"0.2/0.2/0.6": (0.2, 0.2, 0.6), "0/0/1": (0.0, 0.0, 1.0),
                "0.1/0.1/0.8": (0.1, 0.1, 0.8), "1/3 each": (1 / 3, 1 / 3, 1 / 3),
                "0.4/0.2/0.4": (0.4, 0.2, 0.4), "0.5/0.25/0.25": (0.5, 0.25, 0.25),
                "0.25/0.5/0.25": (0.25, 0.5, 0.25), "0.6/0.2/0.2": (0.6, 0.2, 0.2)}


def runs(setup: Setup, work: Path, sampler: str, seeds: Sequence[int], tag: str = ""):
    """One 900-answer simulated run per seed: {seed: its first PAIRS answers}."""
    out = {}
    for seed in seeds:
        data = run_dir(setup, work / f"{tag}{sampler}_s{seed}")
        simulate(setup, data, f"sim_{sampler}", PAIRS, seed, sampler)
        out[seed] = first_answers(data, PAIRS)
    return out


def score(setup: Setup, prefs_by_seed: Mapping, config: TrainConfig,
          features: Mapping[str, Features] | None = None) -> dict[str, tuple[float, float]]:
    """Mean±sd over seeds of eval top-5 / AUROC (and train AUROC) of fresh heads."""
    rows: dict[str, list[float]] = {"top5": [], "auroc": [], "train_auroc": []}
    for seed, prefs in prefs_by_seed.items():
        head = fit(setup, prefs, replace(config, seed=seed), features)
        patch = eval_metrics(setup, head, features)
        rows["top5"].append(patch["eval"]["head"]["top5"])
        rows["auroc"].append(patch["eval"]["head"]["auroc"])
        rows["train_auroc"].append(patch["train"]["head"]["auroc"])
    return {k: mean_sd(v) for k, v in rows.items()}


def table(title: str, results: Mapping[str, Mapping[str, dict]]) -> str:
    """Rows: variants; columns: eval top-5, eval AUROC, train AUROC per sampler."""
    samplers = list(next(iter(results.values())))
    lines = [title, f"  {'variant':<24} " + " ".join(
        f"{s + ' top-5':>13} {s + ' AUROC':>13} {'(train AUROC)':>13}" for s in samplers)]
    for name, by_sampler in results.items():
        cells = []
        for sampler in samplers:
            r = by_sampler[sampler]
            cells += [fmt(*r["top5"]), fmt(*r["auroc"]), fmt(*r["train_auroc"])]
        lines.append(f"  {name:<24} " + " ".join(f"{c:>13}" for c in cells))
    return "\n".join(lines)


def curve_table(title: str, results: Mapping[str, Mapping], labels: Sequence[int]) -> str:
    """Rows: variants; columns: eval top-5 at each label count, eval AUROC at the last."""
    lines = [title, f"  {'variant':<24} " + " ".join(f"{f'top-5 @{n}':>13}" for n in labels)
             + f" {f'AUROC @{labels[-1]}':>13}"]
    for name, by_n in results.items():
        cells = [fmt(*mean_sd(by_n[n]["top5"])) for n in labels]
        cells.append(fmt(*mean_sd(by_n[labels[-1]]["auroc"])))
        lines.append(f"  {name:<24} " + " ".join(f"{c:>13}" for c in cells))
    return "\n".join(lines)


# -- last-layers fusion (in-script: the product backbone gives the last layer only) -----------
@torch.inference_mode()
def layer_tokens(setup: Setup, depth: int) -> dict[str, np.ndarray]:
    """image -> (depth, rows, cols, D): the last ``depth`` layers' patch tokens, each through
    the model's final layer norm, in the dtype the cache's settings resolve to."""
    backbone = setup.cache.backbone
    model = backbone.model
    start = 1 + backbone.num_registers
    out = {}
    for image in sorted(setup.features):
        pixels, geo = backbone.preprocess(read_rgb(setup.data.image_file(image)))
        hidden = model(pixel_values=torch.from_numpy(pixels[None]).to(
            backbone.device, backbone.dtype), output_hidden_states=True).hidden_states
        rows, cols = geo.grid
        layers = [model.layernorm(h)[0, start:].float().cpu().numpy().reshape(rows, cols, -1)
                  for h in hidden[-depth:]]
        out[image] = np.stack(layers)
    return out


def fused(setup: Setup, stacked: Mapping[str, np.ndarray], how: str, n: int
          ) -> dict[str, Features]:
    out = {}
    for image, layers in stacked.items():
        last = layers[-n:]
        tokens = last.mean(axis=0) if how == "mean" else np.concatenate(list(last), axis=-1)
        base = setup.features[image]
        tokens = np.ascontiguousarray(tokens, np.float32)
        out[image] = Features(tokens, base.objectness,
                              np.linalg.norm(tokens, axis=-1).astype(np.float32),
                              base.geometry)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, default=UMD_DEV)
    parser.add_argument("--only", default=",".join(SECTIONS),
                        help=f"comma-separated sections of {','.join(SECTIONS)}")
    parser.add_argument("--seeds", type=int, default=3, help="how many seeds (default: 3)")
    parser.add_argument("--first-seed", type=int, default=0, help="seeds from (default: 0)")
    parser.add_argument("--mixes", default=",".join(REGIME_MIXES),
                        help=f"regime mixes to run, of {','.join(REGIME_MIXES)}")
    parser.add_argument("--workdir", type=Path, help="default: a temp dir")
    parser.add_argument("--cache-dir", type=Path, help="feature cache (default: in workdir)")
    parser.add_argument("--dtype", default="float32", help="backbone dtype (default: "
                        "%(default)s, as bench/reproduce_tables)")
    args = parser.parse_args(argv)
    sections = args.only.split(",")
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        parser.error(f"unknown section(s) {', '.join(sorted(unknown))}")
    unknown = set(args.mixes.split(",")) - set(REGIME_MIXES)
    if unknown:
        parser.error(f"unknown mix(es) {', '.join(sorted(unknown))}")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="tune_head.") as tmp:
        work = args.workdir or Path(tmp)
        cache_dir = args.cache_dir or work / "cache"
        settings = bench_settings(args.dtype)
        size = settings.input_size
        setup = prepare(args.source, work / f"data{size}", settings.mode, size, settings,
                        cache_dir)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        print(f"UMD-i dev, {settings.spec} {settings.mode} {size}px {settings.dtype}, "
              f"{len(setup.splits)} images "
              f"({sum(s == 'eval' for s in setup.splits.values())} eval objects); "
              f"{PAIRS} simulated answers per run, seeds {seeds}; mean±sd over seeds.\n"
              "Caveat: 16 eval images; differences below ~0.05 top-5 are noise.\n")
        pairs = {}
        if {"heads", "fusion"} & set(sections):
            pairs = {s: runs(setup, work, s, seeds) for s in ("active", "random")}
            log("collected the active and random runs")
        if "heads" in sections:
            results = {name: {s: score(setup, pairs[s], config) for s in pairs}
                       for name, config in HEADS.items()}
            print(table(f"Heads on the same {PAIRS} pairs (224 px, last layer)", results))
            print(flush=True)
        if "fusion" in sections:
            torch.set_num_threads(threads)
            stacked = layer_tokens(setup, max(n for _, n in FUSIONS.values()))
            torch.set_num_threads(1)
            check = min(float(np.min(np.sum(stacked[i][-1] * f.tokens, -1) / (
                np.linalg.norm(stacked[i][-1], axis=-1) * np.linalg.norm(f.tokens, axis=-1))))
                for i, f in setup.features.items())
            results = {}
            for name, (how, n) in FUSIONS.items():
                feats = fused(setup, stacked, how, n)
                results[name] = {s: score(setup, pairs[s], TrainConfig(), feats) for s in pairs}
            print(table(f"Last-layers fusion, linear head, same {PAIRS} pairs (224 px; in-script "
                        f"'last layer' vs the cache's tokens: min cosine {check:.4f})", results))
            print(flush=True)
        if "regimes" in sections:
            results = {}
            for name in args.mixes.split(","):
                weights = REGIME_MIXES[name]
                mark = " (default)" if np.allclose(weights, DEFAULT_REGIME_WEIGHTS) else ""
                results[name + mark] = curve(setup, work, seeds, CURVE_LABELS, TrainConfig(),
                                             ("active",), weights,
                                             tag=f"_mix{len(results)}")["active"]
            results["random pairs"] = curve(setup, work, seeds, CURVE_LABELS, TrainConfig(),
                                            ("random",), tag="_mixr")["random"]
            print(curve_table("Regime mix (hh/hm/hb), active sampler, linear head, 224 px",
                              results, CURVE_LABELS))
            print(flush=True)
        if "448" in sections:
            torch.set_num_threads(threads)
            big = replace(settings, input_size=448)
            setup448 = prepare(args.source, work / "data448", big.mode, 448, big, cache_dir)
            torch.set_num_threads(1)
            result = curve(setup448, work, seeds, CURVE_LABELS, TrainConfig(), tag="_448")
            print("448 px input (32x32 grid, its own labels), linear head")
            print(format_curve(result, CURVE_LABELS, seeds))
            print(f"  {labels_to_match(result, CURVE_LABELS)}")
            print(flush=True)
    print(f"wall time {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
