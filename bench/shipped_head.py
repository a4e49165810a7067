"""Train the head the package ships (``affordance_ros/heads/``) from the real UMD-i dev images.

    python bench/shipped_head.py            # writes it; refuses to replace a different one
    python bench/shipped_head.py --replace  # replaces a different one, printing both

The README workflow (steps 1, 3 simulated, 4, 5) with the project's defaults, in-process
as ``bench/reproduce_tables.py`` runs it: the pipeline defaults of config/affordance.yaml
(float32 on the CPU, so a rerun gives the same bytes), collect's defaults (active sampler,
its cross-image share) for two simulated raters of 900 answers (15% flipped, ~100 shared
pairs), and ``train``'s defaults (:class:`TrainConfig`), read from where those commands read
them, so a change of a default is picked up by the next run of this script. Twice:

1. the figure: on the auto split (seed 0), trained on the train objects and evaluated on the
   eval objects, **one split** (an estimate of the recipe on unseen objects, not a
   cross-validated figure);
2. the shipped head: the same recipe on every dev object that has a graspable region.

Beside the head it writes ``umd_i_graspable.json`` (the file's sha256, the settings, the
figures; test/core/test_default_head.py checks the shipped file against it) and the
provenance note ``README.md``. A head whose bytes differ from the one there is refused
(exit 1, both described) unless ``--replace``. Needs the UMD-i dev images.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shlex
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch
from reproduce_tables import FLIP, OVERLAP, TABLE_PAIRS, UMD_DEV, bench_settings, log
from task_heads import simulate

from affordance_ros.core.atomic import write_bytes, write_text
from affordance_ros.core.default_head import SHIPPED_HEAD, SHIPPED_NOTE, SHIPPED_RECORD
from affordance_ros.core.head import Head, save_head
from affordance_ros.learn import evaluation
from affordance_ros.learn.cache import FeatureCache
from affordance_ros.learn.collect import CollectOptions
from affordance_ros.learn.datadir import DataDir, grid_for
from affordance_ros.learn.training import TrainConfig, train_data_dir
from affordance_ros.learn.umd import import_umd

SPLIT_SEED = 0
#: What the head's metadata says about its preferences (not the temporary CSV's path, which
#: would change the bytes from run to run).
PREFERENCES = "simulated by bench/shipped_head.py from the UMD-i label ranks"
FIGURES = (("patch", "top5"), ("patch", "auroc"), ("pixel", "top1_hit"),
           ("pixel", "top5_hit"), ("pixel", "pixel_auroc"))


def recipe(data: DataDir, cache: FeatureCache, pairs: int) -> Head:
    """Two simulated raters on ``data``'s train objects, then a fresh head (train's
    defaults)."""
    first = pairs // 2
    share = CollectOptions().cross_share
    a = simulate(data, cache, "sim_a", first, 0, share)
    b = simulate(data, cache, "sim_b", pairs - first, 1, share, overlap_from="sim_a")
    head, summary = train_data_dir(data, cache, TrainConfig(), progress=False)
    log(f"{data.root.name}: sim_a {a.answered} answers, sim_b {b.answered}; "
        f"{summary['n_pairs']} pairs, best epoch {summary['best_epoch']}")
    return head


def one_split(source: Path, work: Path, cache: FeatureCache, pairs: int) -> dict:
    """Eval-split figures of the recipe trained on the auto split's train objects."""
    settings = cache.settings
    report = import_umd(source, work / "split", "auto", settings.mode, settings.input_size,
                        SPLIT_SEED, progress=False)
    log(report.summary().splitlines()[0])
    data = DataDir(work / "split", grid_for(settings.input_size))
    head = recipe(data, cache, pairs)
    full = evaluation.evaluate_data_dir(data, cache, head, progress=False).report
    splits = data.splits()
    figures = {scorer: {metric: full[part]["eval"][scorer][metric] for part, metric in FIGURES}
               for scorer in ("head", "baseline")}
    return {"split_seed": SPLIT_SEED,
            "train_objects": sorted(o for o, s in splits.items() if s == "train"),
            "eval_objects": sorted(o for o, s in splits.items() if s == "eval"),
            "eval_images": full["pixel"]["eval"]["head"].get("n_images"), **figures}


def shipped(source: Path, work: Path, cache: FeatureCache, pairs: int) -> tuple[Head, DataDir]:
    """The recipe on every object with a graspable region (all in train), and its data."""
    settings = cache.settings
    report = import_umd(source, work / "all", "train", settings.mode, settings.input_size,
                        progress=False)
    log(report.summary().splitlines()[0])
    data = DataDir(work / "all", grid_for(settings.input_size))
    head = recipe(data, cache, pairs)
    head.info.training = {**head.info.training, "preferences": PREFERENCES}
    return head, data


def without_options(argv: list[str]) -> list[str]:
    """The command line as recorded: without what does not change the head (--replace, and
    where the data and the cache are kept)."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--replace":
            continue
        elif arg in ("--workdir", "--cache-dir"):
            skip = True
        elif not arg.startswith(("--workdir=", "--cache-dir=")):
            out.append(arg)
    return out


def cpu_name() -> str:
    """The CPU the figures came from (Linux's model name; else what platform says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()}, {os.cpu_count()} cores"
    except OSError:
        pass
    return platform.processor() or platform.machine()


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def note(record: dict) -> str:
    """The provenance note beside the head (heads/README.md), from the record."""
    split = record["one_split"]
    head, base = split["head"], split["baseline"]
    rows = "\n".join(
        f"| {name} | {head[key]:.3f} | {base[key]:.3f} |" for name, key in (
            ("patch top-5 (share of the 5 best patches in the region)", "top5"),
            ("patch AUROC", "auroc"), ("pixel top-1 pick in the region", "top1_hit"),
            ("pixel top-5 picks in the region", "top5_hit"), ("pixel AUROC", "pixel_auroc")))
    settings, train = record["backbone"], record["training"]
    return f"""# The shipped head: `{record['file']}`

What the node, `affordance heatmap`, `replay` and `evaluate` use when no head is given
(`head` empty; `baseline` selects the DINO feature-norm baseline): a {record['kind']}
graspable head of {record['parameters']} parameters ({record['bytes']} bytes) for the
backbone `{settings['spec']}` ({settings['mode']} {settings['input_size']}px), sha256

    {record['sha256']}

On any other backbone the node falls back to the baseline and says how to train a head for
it. Fine-tune for your own objects with the README workflow.

## Data

The {record['data']['objects']} objects with a graspable region among the 64 UMD-i dev
objects ({record['data']['images']} real RGB images; the 10 bowls have no graspable
region). UMD-i comes from `UMD_i.zip` in the public repository RPL-CS-UCL/UCL-AffCorrs
(Hadjivelichkov et al., "One-Shot Transfer of Affordance Regions? AffCorrs!", CoRL 2022),
after the UMD Part Affordance dataset (Myers et al., "Affordance Detection of Tool Parts
from Geometric Features", ICRA 2015). **That repository states no terms of use for UMD-i**;
the project keeps it as research data outside the repository, marked "research use only"
where it was handed to the project. No image is shipped, only the head's parameters, learned
from simulated answers on the images; whether those terms reach the parameters is not
stated anywhere, so check before a commercial use. "Graspable" is the
grasp label's rank-1 region, else the wrap-grasp one (cups, pots).

## How it was made

    {record['command']}

{record['pairs']} simulated preferences on every object (two raters, {record['flip']:.0%}
of the answers flipped, ~{record['overlap']} pairs shown to both; collect's defaults:
active sampler, cross-image share {record['cross_share']}), then `affordance train`'s
defaults: {', '.join(f'{k} {v}' for k, v in train.items())}. Backbone float32 on the CPU.
The script reads those defaults where the commands do, so rerunning it after a default
changes retrains the head; it refuses to replace a head whose bytes differ unless
`--replace`. Recorded in `{Path(SHIPPED_RECORD).name}`; `test/core/test_default_head.py`
checks the file against the record and the record against the current defaults.

## Figures

**Cross-validated:** the recipe's figures on objects its head did not see (the linear kind,
`affordance crossval` over these 54 objects, 5 object-level folds x 3 seeds, 900 simulated
answers a fold with 15% flipped; mean over the images with its 95% interval) are in
`docs/benchmarks.md`, "Cross-validated head kinds", and in the README's workflow step 5.

One split, not a claim of generalisation: the same recipe trained on the
{len(split['train_objects'])} train objects of the auto split (seed {split['split_seed']})
and measured on its {len(split['eval_objects'])} eval objects ({split['eval_images']}
images), as `evaluate` reports them (on {record['cpu']}):

| eval split (one split) | head | DINO-norm baseline |
| --- | --- | --- |
{rows}

The shipped head itself is trained on every object, the eval ones included, so these are
figures of the recipe, not of the shipped file on unseen objects.
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, default=UMD_DEV, help="UMD-i folders")
    parser.add_argument("--workdir", type=Path, help="keep the data here (default: a temp dir)")
    parser.add_argument("--cache-dir", type=Path,
                        help="feature cache (default: in the workdir; keyed by image content, "
                             "so a kept one saves the backbone passes of a rerun)")
    parser.add_argument("--output", type=Path, default=SHIPPED_HEAD,
                        help="head file; its record and note go beside it (default: the "
                             "shipped one)")
    parser.add_argument("--pairs", type=int, default=TABLE_PAIRS,
                        help="simulated answers (default: %(default)s)")
    parser.add_argument("--replace", action="store_true",
                        help="replace a head file whose bytes differ")
    args = parser.parse_args(argv)
    if not args.source.is_dir():
        parser.error(f"--source {args.source}: no UMD-i folders there")
    start = time.perf_counter()
    settings = replace(bench_settings("float32"), device="cpu")
    torch.set_num_threads(1)   # one backbone pass per image, small matrices after
    with tempfile.TemporaryDirectory(prefix="shipped_head.") as tmp:
        work = args.workdir or Path(tmp)
        cache = FeatureCache(args.cache_dir or work / "cache", settings)
        figures = one_split(args.source, work, cache, args.pairs)
        head, data = shipped(args.source, work, cache, args.pairs)
        objects, images = len(data.splits()), len(data.image_paths())
        fresh = save_head(head, work / "head.safetensors").read_bytes()
    command = shlex.join(["python", "bench/shipped_head.py",
                          *without_options(argv if argv is not None else sys.argv[1:])])
    record = {"file": args.output.name, "sha256": sha256(fresh), "bytes": len(fresh),
              "command": command,
              "backbone": {**asdict(settings), "feature_dim": head.info.feature_dim},
              "kind": head.info.kind,
              "parameters": sum(p.numel() for p in head.module.parameters()),
              "data": {"source": "UMD-i dev (RPL-CS-UCL/UCL-AffCorrs UMD_i.zip)",
                       "objects": objects, "images": images},
              "pairs": args.pairs, "flip": FLIP, "overlap": OVERLAP,
              "cross_share": CollectOptions().cross_share,
              "training": asdict(TrainConfig()),
              "one_split": figures, "cross_validated": None, "cpu": cpu_name()}
    seconds = time.perf_counter() - start
    head_row, base_row = figures["head"], figures["baseline"]
    print(f"eval split (one split, seed {SPLIT_SEED}): head top-1 {head_row['top1_hit']:.3f} "
          f"top-5 {head_row['top5']:.3f} AUROC {head_row['auroc']:.3f}; baseline top-1 "
          f"{base_row['top1_hit']:.3f} top-5 {base_row['top5']:.3f} AUROC "
          f"{base_row['auroc']:.3f}")
    kept = args.output.read_bytes() if args.output.exists() else None
    if kept is not None and kept != fresh:
        old = sha256(kept)
        if not args.replace:
            print(f"{args.output}: NOT replaced: this run's head differs (sha256 "
                  f"{record['sha256']}, the file's {old}); --replace writes it", file=sys.stderr)
            return 1
        print(f"{args.output}: replacing sha256 {old}")
    write_bytes(args.output, fresh)
    record_path = args.output.with_suffix(".json")
    write_text(record_path, json.dumps(record, indent=2, sort_keys=True) + "\n")
    write_text(args.output.with_name(SHIPPED_NOTE.name), note(record))
    print(f"{args.output} ({len(fresh)} bytes, sha256 {record['sha256']}); record "
          f"{record_path}; note {args.output.with_name(SHIPPED_NOTE.name)}; {seconds:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
