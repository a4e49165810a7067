"""What each extra task of a head file costs per 640x480 frame, on top of the main task.

One backbone forward feeds every task, so an extra task costs only its own work: scoring
the frame's patch tokens with its head (on the model worker) and its heatmap and picks
(upsample to the frame, normalise, top-K: :meth:`Pipeline.finish` without the overlay, on
the output thread). This times exactly that, with the pipeline's own calls, on the tokens of
one real 640x480 frame (skimage's coffee photo resized, or --image) from the backbone and
preprocessing of ``config/affordance.yaml`` (the embedded ViT-S/14: 384-d tokens), for a head
file of 1 + --tasks random heads: the median per extra task when one extra task runs, and
when all of them run (per task), against the goal of at most 1.5 ms per extra task. Each row
runs with 1 torch thread (a model worker of the node's default plan on a bfloat16 CPU) and
with torch's default count (the float32 plan: one worker on every core): the scoring is a
tiny matrix product, and with two OpenMP threads on busy cores one late thread stalls it.

Run: ``python bench/task_cost.py [--tasks 7] [--repeats 300] [--kind linear|mlp]``.
Prints only.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from affordance_ros.config import load_defaults
from affordance_ros.core.backbone import Backbone, Features
from affordance_ros.core.head import Head, HeadFile, HeadInfo, ScoringHead
from affordance_ros.core.images import read_rgb
from affordance_ros.core.pipeline import Pipeline, PipelineSettings
from affordance_ros.core.tasks import QUESTIONS

GOAL_MS = 1.5
TORCH_THREADS = torch.get_num_threads()
MLP_HIDDEN = 256


def frame(path: Path | None) -> np.ndarray:
    if path is None:
        from skimage import data

        rgb = data.coffee()
    else:
        rgb = read_rgb(path)
    return cv2.resize(rgb, (640, 480), interpolation=cv2.INTER_AREA)


def head_file(backbone: Backbone, tasks: Sequence[str], kind: str) -> HeadFile:
    heads = []
    for seed, task in enumerate(tasks):
        torch.manual_seed(seed)
        hidden = MLP_HIDDEN if kind == "mlp" else 0
        info = HeadInfo(backbone=backbone.spec, feature_dim=backbone.feature_dim, kind=kind,
                        hidden=hidden, mode=backbone.mode, input_size=backbone.input_size,
                        task=task)
        heads.append(Head(ScoringHead(backbone.feature_dim, kind, hidden).eval(), info))
    return HeadFile(heads)


def extra_ms(pipeline: Pipeline, rgb: np.ndarray, features: Features, extra: Sequence[str],
             repeats: int) -> tuple[float, float]:
    """Median and 90th percentile ms per task of scoring ``extra`` and finishing them, as
    the node does after the main task's result (``Pipeline.finish_tasks``: they share its
    refinement guide, depth and support plane)."""
    main = pipeline.finish(rgb, features, pipeline.score(features))

    def once() -> float:
        start = time.perf_counter()
        pipeline.finish_tasks(rgb, main, pipeline.score_tasks(features, extra))
        return (time.perf_counter() - start) / len(extra)

    for _ in range(max(5, repeats // 10)):
        once()
    times = sorted(1000 * once() for _ in range(repeats))
    return statistics.median(times), times[int(0.9 * (len(times) - 1))]


def main(argv: Sequence[str] | None = None) -> int:
    defaults = load_defaults()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backbone", default=defaults["backbone"],
                        help="backbone spec (default: %(default)s)")
    parser.add_argument("--image", type=Path, help="frame to score (default: skimage coffee)")
    parser.add_argument("--tasks", type=int, default=7,
                        help="extra tasks beside the main one (default: %(default)s)")
    parser.add_argument("--repeats", type=int, default=300, help="timed rounds per row")
    parser.add_argument("--kind", choices=("linear", "mlp"), default="linear",
                        help="the heads' kind (default: %(default)s; mlp: hidden "
                             f"{MLP_HIDDEN})")
    args = parser.parse_args(argv)
    if args.tasks < 1 or args.repeats < 1:
        parser.error("--tasks and --repeats must be at least 1")
    backbone = Backbone(args.backbone, device="cpu", dtype="float32", mode=defaults["mode"],
                        input_size=int(defaults["input_size"]))
    rgb = frame(args.image)
    features = backbone.features([rgb])[0]
    names = [*QUESTIONS, *(f"task_{i}" for i in range(len(QUESTIONS), args.tasks + 1))]
    heads = head_file(backbone, names[:args.tasks + 1], args.kind)
    pipeline = Pipeline(backbone, heads, PipelineSettings.from_settings(defaults))
    extra = list(heads.tasks[1:])
    rows, tokens = features.tokens.shape[:2], features.tokens.shape[-1]
    print(f"{rgb.shape[1]}x{rgb.shape[0]} frame, backbone {backbone.spec} {backbone.mode} "
          f"{backbone.input_size}px: {rows[0]}x{rows[1]} patches of {tokens}-d tokens; "
          f"{args.kind} heads; OpenCV {cv2.getNumThreads()} thread(s); top_k "
          f"{pipeline.settings.top_k}, min_separation {pipeline.settings.min_separation:g}; "
          f"{args.repeats} rounds a row")
    print("per extra task (scoring + upsample + normalise + top-K), ms:")
    worst = 0.0
    for threads in sorted({1, TORCH_THREADS}):
        torch.set_num_threads(threads)
        for label, tasks in ((f"1 extra task ({extra[0]})", extra[:1]),
                             (f"{len(extra)} extra tasks, per task", extra)):
            median, p90 = extra_ms(pipeline, rgb, features, tasks, args.repeats)
            worst = max(worst, median)
            print(f"  torch {threads} thread(s), {label:<32} median {median:.3f}  "
                  f"p90 {p90:.3f}")
    verdict = "PASS" if worst <= GOAL_MS else "FAIL"
    print(f"goal per extra task <= {GOAL_MS} ms (median, worst row): {verdict} "
          f"({worst:.3f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
