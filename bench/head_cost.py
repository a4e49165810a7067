"""What scoring one 640x480 frame costs for each head kind (goal: at most 2 ms).

A head's cost is everything :meth:`Head.score_features` does after the backbone: for the
context kinds, building each patch's inputs (:mod:`affordance_ros.core.head_inputs`: 3x3
and 5x5 neighbourhood means, the object product, the shape scalars) and then the linear
layer or MLP. This times exactly that call on the features of one real 640x480 frame
(skimage's coffee photo resized, or --image) from the backbone and preprocessing of
``config/affordance.yaml``, for a random head of each kind: the median and 90th percentile
over --repeats calls, with 1 torch thread (a model worker of the node's bfloat16 plan) and
with torch's default count. The load average is printed beside, since the cores are shared.

Run: ``python bench/head_cost.py [--repeats 300] [--hidden 64 256] [--image FILE]
[--backbone SPEC]``.
Prints only.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from task_cost import frame  # a sibling script, not a package

from affordance_ros.config import load_defaults
from affordance_ros.core.backbone import Backbone, Features
from affordance_ros.core.head import KIND_PARTS, Head, HeadInfo, ScoringHead

GOAL_MS = 2.0
TORCH_THREADS = torch.get_num_threads()


def timed(head: Head, features: Features, repeats: int) -> list[float]:
    for _ in range(10):
        head.score_features(features)
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        head.score_features(features)
        out.append((time.perf_counter() - start) * 1000)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 256],
                        help="hidden units of the mlp kinds (default: 64 256)")
    parser.add_argument("--image", type=Path, help="frame to score (default: skimage coffee)")
    parser.add_argument("--backbone", help="backbone spec (default: config/affordance.yaml's)")
    args = parser.parse_args(argv)
    settings = load_defaults()
    backbone = Backbone(args.backbone or settings["backbone"], "cpu", settings["dtype"],
                        settings["mode"], int(settings["input_size"]))
    features = backbone.features([frame(args.image)])[0]
    dim = backbone.feature_dim
    print(f"one 640x480 frame, {features.grid[0]}x{features.grid[1]} patches of {dim}-d "
          f"tokens ({backbone.spec}, {backbone.mode} {backbone.input_size}); load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"  {'kind':<12} {'hidden':>6} {'inputs':>6} {'threads':>7} {'median ms':>9} "
          f"{'p90 ms':>7}  goal {GOAL_MS} ms")
    for kind, (net, _) in KIND_PARTS.items():
        for hidden in (args.hidden if net == "mlp" else [0]):
            torch.manual_seed(0)
            module = ScoringHead(dim, kind, hidden).eval()
            head = Head(module, HeadInfo(backbone=backbone.spec, feature_dim=dim, kind=kind,
                                         hidden=hidden))
            for threads in sorted({1, TORCH_THREADS}):
                torch.set_num_threads(threads)
                ms = timed(head, features, args.repeats)
                median, p90 = statistics.median(ms), float(np.percentile(ms, 90))
                print(f"  {kind:<12} {hidden:>6} {module.input_dim:>6} {threads:>7} "
                      f"{median:>9.3f} {p90:>7.3f}  {'ok' if median <= GOAL_MS else 'MISSED'}")
            torch.set_num_threads(TORCH_THREADS)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
