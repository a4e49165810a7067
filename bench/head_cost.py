"""What scoring one 640x480 frame costs for each head kind (goal: at most 2 ms).

A head's cost is everything :meth:`Head.score_features` does after the backbone: for the
context kinds, building each patch's inputs (:mod:`affordance_ros.core.head_inputs`: 3x3
and 5x5 neighbourhood means, the object product, the shape scalars) and then the linear
layer or MLP. This times exactly that call on the features of one real 640x480 frame
(skimage's coffee photo resized, or --image) from the backbone and preprocessing of
``config/affordance.yaml``, for a random head of each kind: the median and 90th percentile
over --repeats calls (the depth kinds: with the depth of a synthetic 640x480 table scene,
``affordance_ros.synthetic.scenes``, or --depth, a 16-bit millimetre PNG), with 1 torch
thread (a model worker of the node's bfloat16 plan) and
with torch's default count. The load average is printed beside, since the cores are shared.

Run: ``python bench/head_cost.py [--repeats 300] [--hidden 64 256] [--image FILE]
[--depth FILE] [--backbone SPEC]``.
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
from affordance_ros.core.depth_inputs import with_depth
from affordance_ros.core.head import KIND_PARTS, Head, HeadInfo, ScoringHead
from affordance_ros.core.head_inputs import needs_depth
from affordance_ros.learn.depth import read_depth_m

GOAL_MS = 2.0
TORCH_THREADS = torch.get_num_threads()


def timed(head: Head, features: Features, repeats: int,
          depth_m: np.ndarray | None = None) -> list[float]:
    """Milliseconds of each call; with ``depth_m``, the depth inputs are built each time."""
    def score() -> None:
        head.score_features(features if depth_m is None else with_depth(features, depth_m))

    for _ in range(10):
        score()
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        score()
        out.append((time.perf_counter() - start) * 1000)
    return out


def scene_depth(path: Path | None) -> np.ndarray:
    """A 640x480 depth in metres: the file's, or a synthetic table scene's."""
    if path is not None:
        return read_depth_m(path)
    from affordance_ros.synthetic import scenes

    scene = next(scenes.sequence(3, n_scenes=1, frames_per_scene=1, width=640, height=480))
    return scene.depth_mm.astype(np.float32) / 1000.0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 256],
                        help="hidden units of the mlp kinds (default: 64 256)")
    parser.add_argument("--image", type=Path, help="frame to score (default: skimage coffee)")
    parser.add_argument("--depth", type=Path,
                        help="640x480 16-bit mm depth PNG for the depth kinds (default: a "
                             "synthetic table scene's)")
    parser.add_argument("--backbone", help="backbone spec (default: config/affordance.yaml's)")
    args = parser.parse_args(argv)
    settings = load_defaults()
    backbone = Backbone(args.backbone or settings["backbone"], "cpu", settings["dtype"],
                        settings["mode"], int(settings["input_size"]))
    features = backbone.features([frame(args.image)])[0]
    depth_m = scene_depth(args.depth)
    dim = backbone.feature_dim
    print(f"one 640x480 frame, {features.grid[0]}x{features.grid[1]} patches of {dim}-d "
          f"tokens ({backbone.spec}, {backbone.mode} {backbone.input_size}); load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"  {'kind':<15} {'hidden':>6} {'inputs':>6} {'threads':>7} {'median ms':>9} "
          f"{'p90 ms':>7}  goal {GOAL_MS} ms")
    for kind, (net, _) in KIND_PARTS.items():
        for hidden in (args.hidden if net == "mlp" else [0]):
            torch.manual_seed(0)
            module = ScoringHead(dim, kind, hidden).eval()
            head = Head(module, HeadInfo(backbone=backbone.spec, feature_dim=dim, kind=kind,
                                         hidden=hidden))
            for threads in sorted({1, TORCH_THREADS}):
                torch.set_num_threads(threads)
                ms = timed(head, features, args.repeats,
                           depth_m if needs_depth(module.inputs) else None)
                median, p90 = statistics.median(ms), float(np.percentile(ms, 90))
                print(f"  {kind:<15} {hidden:>6} {module.input_dim:>6} {threads:>7} "
                      f"{median:>9.3f} {p90:>7.3f}  {'ok' if median <= GOAL_MS else 'MISSED'}")
            torch.set_num_threads(TORCH_THREADS)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
