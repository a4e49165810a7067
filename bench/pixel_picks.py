"""Patch-centre picks against pixel picks, with and without guided-filter refinement, on the
UMD-i dev images' pixel regions (the dev measurement behind the refinement default).

The README workflow, steps 1-4, in-process (``bench/reproduce_tables.py``'s helpers), once
per seed (``--seeds``: seed s splits the objects with seed s and simulates with s, s + 1):
``import_umd`` with the auto split, two simulated raters answering 450 active pairs each
(15% flipped, ~100 shared), a linear head trained on all 900. Then per image of each split,
against the image's own pixel-level graspable region (grasp rank 1, else wrap-grasp rank 1:
``regions/`` of the imported data directory):

- ``patch centres``: the head's top-K cells (``picks.top_k``) at their centre pixels, on
  the bilinear heatmap;
- ``pixel``: ``picks.pixel_picks`` on the same heatmap;
- ``pixel + guided r, eps``: the same on the heatmap refined by ``refine.refined_heatmap``
  (radius in patch cells; the pipeline's path).

Each variant's 2D grasps (``grasps.propose``) give the closing directions. Metrics
(``metrics.pixel_pick_metrics``, mean over the images of a split, ``all`` = both splits;
axis_ok over the images whose top-1 pick lies in an elongated part of the region, their
count in ``axis n``): top1_hit, top5_hit, pixel_auroc, axis_ok; printed as mean±sd over
the seeds. The refinement does not learn, so the train objects' images measure it as
fairly as the eval ones; ``all`` halves the noise of 16 eval images. K and the separation
are the node's defaults (``config/affordance.yaml``). A second table sweeps the grasp
window (``window_cells``) for the variant with the most ``all`` top-1 hits.

Run: ``python bench/pixel_picks.py [--seeds 3] [--workdir DIR] [--cache-dir DIR]
[--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from affordance_ros.config import load_defaults
from affordance_ros.core import grasps, refine
from affordance_ros.core import heatmap as hm
from affordance_ros.core.geometry import FrameGeometry
from affordance_ros.core.images import read_rgb
from affordance_ros.core.picks import GraspPoint, pixel_picks, top_k
from affordance_ros.learn import metrics
from affordance_ros.learn.cache import BackboneSettings
from affordance_ros.learn.training import TrainConfig, train_data_dir

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reproduce_tables import (  # a sibling script, not a package
    UMD_DEV,
    bench_settings,
    fmt,
    log,
    mean_sd,
    prepare,
    simulate,
)

PAIRS = 900
RADII = (0.25, 0.5, 1.0, 2.0)
EPS = (1e-3,)
WINDOWS = (1.0, 1.5, 2.0, 3.0)
METRICS = ("top1_hit", "top5_hit", "pixel_auroc", "axis_ok")
JAW = {name: load_defaults()[name] for name in ("gripper_max_width", "grasp_margin")}


@dataclass(frozen=True)
class Image:
    """What one image's variants need: the frame, its head scores and geometry, its region."""

    split: str
    rgb: np.ndarray
    scores: np.ndarray
    geo: FrameGeometry
    region: np.ndarray


Variant = Callable[[Image], tuple[np.ndarray, list[GraspPoint]]]


def variants(k: int, separation: float, radii: Sequence[float],
             eps_values: Sequence[float]) -> dict[str, Variant]:
    """name -> (image -> the heatmap the picks are read from, the picks)."""
    def patch_centres(image: Image):
        return hm.heatmap(image.scores, image.geo), top_k(image.scores, image.geo, k,
                                                          separation)

    def pixel(radius: float, eps: float) -> Variant:
        def run(image: Image):
            heat = refine.refined_heatmap(image.scores, image.rgb, image.geo, radius, eps)
            return heat, pixel_picks(heat, image.scores, image.geo, k, separation)
        return run

    out: dict[str, Variant] = {"patch centres": patch_centres, "pixel": pixel(0.0, 1.0)}
    for radius in radii:
        for eps in eps_values:
            out[f"pixel + guided r {radius:g}, eps {eps:g}"] = pixel(radius, eps)
    return out


def measure(images: Sequence[Image], variant: Variant, window_cells: float
            ) -> dict[str, dict[str, float]]:
    """{split (and "all"): {metric: mean over its images, n_images, axis_n}}."""
    rows: dict[str, list[dict[str, float]]] = defaultdict(list)
    for image in images:
        heat, picks = variant(image)
        found = grasps.propose(heat, picks[:1], image.geo, window_cells=window_cells,
                               gripper_max_width=JAW["gripper_max_width"],
                               margin=JAW["grasp_margin"])   # 2D: the jaw is not used
        angle = found[0].angle if found else math.nan
        row = metrics.pixel_pick_metrics(heat, [(p.u, p.v) for p in picks], angle,
                                         image.region)
        rows[image.split].append(row)
        rows["all"].append(row)
    out = {}
    for split, values in sorted(rows.items()):
        summary = {m: float(np.nanmean([v[m] for v in values]))
                   if any(math.isfinite(v[m]) for v in values) else math.nan
                   for m in METRICS}
        summary["n_images"] = len(values)
        summary["axis_n"] = sum(math.isfinite(v["axis_ok"]) for v in values)
        out[split] = summary
    return out


def over_seeds(per_seed: Sequence[Mapping[str, Mapping[str, float]]]) -> dict:
    """{split: {metric: [value per seed]}} from one measure() per seed."""
    return {split: {m: [run[split][m] for run in per_seed] for m in per_seed[0][split]}
            for split in per_seed[0]}


def table(title: str, results: Mapping[str, Mapping[str, Mapping[str, list[float]]]]) -> str:
    width = max(len(name) for name in results)
    lines = [title, f"  {'split':<6} {'variant':<{width}} {'images':>6} {'top-1':>11} "
                    f"{'top-5':>11} {'AUROC':>11} {'axis_ok':>11} {'axis n':>6}"]
    splits = sorted({s for by_split in results.values() for s in by_split})
    for split in splits:
        for name, by_split in results.items():
            row = by_split[split]
            lines.append(f"  {split:<6} {name:<{width}} {round(np.mean(row['n_images'])):>6} "
                         + " ".join(f"{fmt(*mean_sd(row[m])):>11}" for m in METRICS)
                         + f" {round(np.mean(row['axis_n'])):>6}")
    return "\n".join(lines)


def seed_images(source: Path, root: Path, cache_dir: Path, seed: int,
                settings: BackboneSettings) -> list[Image]:
    """Steps 1-4 of the workflow with ``seed``; every labelled image with its head scores."""
    setup = prepare(source, root, settings.mode, settings.input_size, settings, cache_dir,
                    split_seed=seed)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)   # only small matrices in the collection and training
    simulate(setup, setup.data, "sim_a", PAIRS // 2, seed)
    simulate(setup, setup.data, "sim_b", PAIRS - PAIRS // 2, seed + 1, overlap_from="sim_a")
    head, _ = train_data_dir(setup.data, setup.cache, TrainConfig(seed=seed), progress=False)
    torch.set_num_threads(threads)
    log(f"seed {seed}: trained a linear head on {PAIRS} simulated answers")
    images = []
    for path in sorted(setup.label_grids):
        rgb = read_rgb(setup.data.image_file(path))
        region = setup.data.region(path, rgb.shape[:2])   # import-umd's regions/
        if region is None:
            raise RuntimeError(f"{path}: no pixel region, but import-umd writes one")
        images.append(Image(setup.splits[path], rgb, head.score(setup.features[path].tokens),
                            setup.features[path].geometry, region))
    return images


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, default=UMD_DEV, help="UMD-i folders")
    parser.add_argument("--workdir", type=Path, help="keep the data here (default: a temp dir)")
    parser.add_argument("--cache-dir", type=Path, help="feature cache (default: in the workdir)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default: 0)")
    parser.add_argument("--seeds", type=int, default=3, help="how many seeds (default: 3)")
    parser.add_argument("--dtype", default="float32",
                        choices=("auto", "float32", "bfloat16", "float16"))
    parser.add_argument("--radii", type=float, nargs="+", default=RADII,
                        help="guided filter radii in patch cells")
    parser.add_argument("--eps", type=float, nargs="+", default=EPS)
    parser.add_argument("--windows", type=float, nargs="+", default=WINDOWS,
                        help="grasp windows (half-side, patch cells) of the second table")
    parser.add_argument("--json", type=Path, help="write both tables' figures here")
    args = parser.parse_args(argv)
    if not args.source.is_dir():
        parser.error(f"{args.source}: no UMD-i folders there")
    settings = bench_settings(args.dtype)
    defaults = load_defaults()
    k, separation = int(defaults["top_k"]), float(defaults["min_separation"])
    seeds = list(range(args.seed, args.seed + args.seeds))
    chosen = variants(k, separation, args.radii, args.eps)
    runs: dict[str, list] = defaultdict(list)
    per_seed_images = []
    with tempfile.TemporaryDirectory(prefix="pixel_picks.") as tmp:
        work = args.workdir or Path(tmp)
        if any((work / f"data_s{seed}").exists() for seed in seeds):
            parser.error(f"{work} holds data of an earlier run; pass an empty --workdir")
        cache_dir = args.cache_dir or work / "features"
        for seed in seeds:
            images = seed_images(args.source, work / f"data_s{seed}", cache_dir, seed,
                                 settings)
            per_seed_images.append(images)
            for name, variant in chosen.items():
                runs[name].append(measure(images, variant, grasps.WINDOW_CELLS))
    results = {name: over_seeds(per_seed) for name, per_seed in runs.items()}
    best = max((n for n in results if n != "patch centres"),
               key=lambda n: np.mean(results[n]["all"]["top1_hit"]))
    windows = {f"window {w:g} cells": over_seeds([measure(images, chosen[best], w)
                                                  for images in per_seed_images])
               for w in args.windows}
    log("variants measured")
    print(f"UMD-i dev, {settings.spec} {settings.mode} {settings.input_size}px "
          f"{settings.dtype}, linear head on {PAIRS} simulated answers, seeds {seeds} "
          f"(mean±sd); top-{k} picks {separation:g} px apart, grasp window "
          f"{grasps.WINDOW_CELLS:g} cells")
    print(table("Picks against the pixel regions (mean over images)", results))
    print()
    print(table(f"Grasp window sweep, {best}", windows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(metrics.json_ready(
            {"seeds": seeds, "variants": results, "windows": windows}), indent=2,
            allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
