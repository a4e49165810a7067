"""Replay throughput: `affordance replay` on the demo bag vs the backbone alone.

Both sides use the embedded ViT-S/14 with the default preprocessing on the same 30 frames
of ``bags/tabletop_demo``:

- backbone only: ``Backbone.features([rgb])`` per frame on frames decoded beforehand
  (preprocessing + forward, nothing else), in the main thread as replay runs it;
- replay: ``bag_replay.replay`` of the whole bag (reading and copying all four input topics,
  JPEG decoding, depth pairing, head scoring, heatmap, overlay, top-K and writing the
  output bag), frames / wall time; once as a node would see the bag (colour, depth,
  camera_info) and once also scoring every frame against the ground-truth mask topic
  (patch labels, top-k precision, score gap, AUROC for head and baseline).

Runs are interleaved (backbone, replay, backbone, ...) because the CPU is shared with other
work; the best run of each (least disturbed, as ``timeit`` reports) is compared, with the
medians beside it: goal replay >= 0.85 x backbone-only. The load average is printed.

Run: ``python bench/replay_throughput.py [--repeats 5] [--head HEAD]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from affordance_ros.config import load_defaults
from affordance_ros.core.backbone import Backbone
from affordance_ros.core.encodings import compressed_to_rgb
from affordance_ros.core.head import Head, HeadInfo, ScoringHead, load_head
from affordance_ros.core.pipeline import Pipeline, PipelineSettings
from affordance_ros.rosbag import replay as bag_replay
from affordance_ros.rosbag import storage as bag_storage
from affordance_ros.synthetic.demo import DEMO_BAG as BAG
from affordance_ros.synthetic.demo import TOPICS

GOAL = 0.85


def bag_frames() -> list:
    with bag_storage.open_bag(BAG) as reader:
        conns = [c for c in reader.connections if c.topic == TOPICS["image_topic"]]
        return [compressed_to_rgb(bag_storage.deserialize(raw, c.msgtype, c.topic))
                for c, _, raw in bag_storage.messages(reader, BAG, conns)]


def backbone_fps(backbone: Backbone, frames: list) -> float:
    start = time.perf_counter()
    for rgb in frames:
        backbone.features([rgb])
    return len(frames) / (time.perf_counter() - start)


def replay_fps(pipeline: Pipeline, workdir: Path, name: str, labels: bool) -> float:
    topics = TOPICS if labels else {k: v for k, v in TOPICS.items() if k != "labels_topic"}
    result = bag_replay.replay(BAG, workdir / name, pipeline, progress=False, **topics)
    return result.fps()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--head", help="a trained head (default: a seeded random linear one)")
    args = parser.parse_args()
    defaults = load_defaults()
    backbone = Backbone("embedded", "cpu", "float32", defaults["mode"],
                        int(defaults["input_size"]))
    if args.head:
        head = load_head(args.head)
    else:
        torch.manual_seed(0)
        head = Head(ScoringHead(backbone.feature_dim).eval(),
                    HeadInfo(backbone="embedded", feature_dim=backbone.feature_dim,
                             mode=backbone.mode, input_size=backbone.input_size), "random")
    pipeline = Pipeline(backbone, head, PipelineSettings.from_settings(defaults))
    frames = bag_frames()
    print(f"{len(frames)} frames {frames[0].shape[1]}x{frames[0].shape[0]} from {BAG.name}; "
          f"{backbone.describe()}; torch threads {torch.get_num_threads()}")
    backbone_fps(backbone, frames[:3])  # warm-up
    alone, plain, scored = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for run in range(args.repeats):
            alone.append(backbone_fps(backbone, frames))
            plain.append(replay_fps(pipeline, Path(tmp), f"plain{run}", labels=False))
            scored.append(replay_fps(pipeline, Path(tmp), f"scored{run}", labels=True))
            print(f"run {run + 1}: backbone only {alone[-1]:.2f} fps, replay {plain[-1]:.2f} "
                  f"fps, replay + label scoring {scored[-1]:.2f} fps "
                  f"(load {os.getloadavg()[0]:.1f})", flush=True)
    a = max(alone)
    print(f"\n| | fps, best of {args.repeats} | ms/frame | fps, median | vs backbone (best) |"
          f"\n|---|---|---|---|---|")
    for name, values in (("backbone only", alone), ("replay", plain),
                         ("replay + label scoring", scored)):
        best = max(values)
        print(f"| {name} | {best:.2f} | {1000 / best:.0f} | {statistics.median(values):.2f} | "
              f"{best / a:.3f} |")
    for name, values in (("replay", plain), ("replay + label scoring", scored)):
        ratio = max(values) / a
        print(f"{name} / backbone-only = {ratio:.3f} (goal >= {GOAL}): "
              f"{'met' if ratio >= GOAL else 'NOT met'}")

if __name__ == "__main__":
    main()
