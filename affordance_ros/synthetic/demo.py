"""The main job (``make demo``): learn graspability from simulated preferences, replay a bag.

1. prepare the embedded DINOv2 ViT-S/14 (offline conversion, cached);
2. render training scenes (``scenes``, other seeds than the demo bag) into a data directory
   with their ground-truth patch labels;
3. collect pairwise preferences from the simulated rater with the active sampler, and train
   the paper's linear head on them;
4. replay ``bags/tabletop_demo`` (held-out scenes) through the node's frame path with that
   head, writing the output bag, overlay panels and a report comparing the head with the
   DINO-norm baseline against the bag's ground-truth masks, and scoring each frame's best
   3D grasp against the bag's part geometry (``parts.json``);
5. draw the head's grasps as grippers on a demo frame;
6. score two real CC0 photos with the shipped head (``affordance_ros/heads/``, trained on
   real UMD-i tools, what the node runs without a ``head``): heatmap panels beside the
   baseline, and its grasps drawn on the coffee photo. The synthetic scenes' head is for
   rendered tabletops; on a real photo it grasps the saucer beside the cup.

``python -m affordance_ros.synthetic.demo --output results/demo``; everything it writes is under
``--output`` and is rebuilt on every run (deterministic on the CPU).
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from ..config import load_defaults
from ..core import atomic, draw, embedded
from ..core.backbone import Backbone
from ..core.default_head import SHIPPED_HEAD
from ..core.geometry import Intrinsics, patch_labels
from ..core.head import Head, load_heads, save_head
from ..core.images import panel, read_rgb, write_png
from ..core.panels import heatmap_panel
from ..core.pipeline import FrameResult, Pipeline, PipelineSettings
from ..learn import collect
from ..learn.cache import FeatureCache, default_cache_dir
from ..learn.csvfiles import LABEL_COLUMNS, SPLIT_COLUMNS, write_csv_atomic
from ..learn.datadir import DataDir, grid_for
from ..learn.metrics import GRASP_METRICS, format_metric
from ..learn.parts import PARTS_FILE, read_parts
from ..learn.records import PatchLabel
from ..learn.simulated_rater import SimulatedRater, graspable_grids
from ..learn.training import TrainConfig, train_data_dir
from ..ros import frames
from ..ros.frames import intrinsics_from_info
from ..rosbag.replay import replay
from ..rosbag.report import ReplayResult, write_report
from ..rosbag.storage import deserialize, messages, open_bag
from . import scenes

REPO = Path(__file__).resolve().parents[2]
DEMO_BAG = REPO / "bags" / "tabletop_demo"
TOPICS = {"image_topic": "/camera/color/image_raw/compressed",
          "depth_topic": "/camera/aligned_depth_to_color/image_raw",
          "camera_info_topic": "/camera/color/camera_info",
          "labels_topic": "/ground_truth/graspable_mask"}
#: Training scenes: a different seed from the bag's (bags/make_demo_bag.py uses 2026).
TRAIN_SEED, TRAIN_SCENES, TRAIN_VIEWS = 7, 24, 3
PAIRS, FLIP, RATER = 900, 0.1, "sim_demo"  # 900 pairs, as in the paper
#: Real photos (CC0, shipped inside scikit-image) for heatmaps beyond the synthetic scenes.
PHOTOS = tuple(Path(importlib.util.find_spec("skimage").origin).parent / "data" / name
               for name in ("coffee.png", "chelsea.png"))
LABEL_RATER = "scene_truth"
JPEG_QUALITY = 90
#: The demo-bag frame whose grasps are drawn (the README's figure of the bag shows it too).
GRASP_FRAME = 24
PICTURE_HEIGHT = 480


_START = time.perf_counter()


def log(message: str) -> None:
    print(f"[demo +{time.perf_counter() - _START:.0f}s] {message}", flush=True)


def make_scene_data(root: Path, mode: str, input_size: int, seed: int = TRAIN_SEED,
                    n_scenes: int = TRAIN_SCENES, views: int = TRAIN_VIEWS) -> DataDir:
    """A data directory of rendered scenes: one object id per scene (``tabletop_NN``), its
    views as JPEGs, patch labels from the graspable masks (30% rule), all in train."""
    data = DataDir(root, grid_for(input_size))
    data.images_dir.mkdir(parents=True, exist_ok=True)
    labels: list[PatchLabel] = []
    frames = scenes.sequence(seed, n_scenes, views, sweep=3.0)
    for index, frame in enumerate(frames):
        object_id = f"tabletop_{index // views:02d}"
        image_path = f"images/{object_id}_view{index % views}.jpg"
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        assert ok, "JPEG encoding failed"
        atomic.write_bytes(data.image_file(image_path), jpeg.tobytes())
        grid = patch_labels(frame.mask == 255, mode, input_size)
        labels += [PatchLabel(image_path, object_id, "train", r, c, int(grid[r, c]),
                              LABEL_RATER)
                   for r in range(grid.shape[0]) for c in range(grid.shape[1])]
    write_csv_atomic(data.labels_path, LABEL_COLUMNS, labels)
    write_csv_atomic(data.split_path, SPLIT_COLUMNS,
                     [{"object_id": f"tabletop_{s:02d}", "split": "train"}
                      for s in range(n_scenes)])
    data.record_preprocessing(mode, input_size)
    return data


def _remove(output: Path, names: tuple[str, ...]) -> None:
    """Clear what an earlier run left under ``output`` (and make sure it exists)."""
    for name in names:
        path = output / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    output.mkdir(parents=True, exist_ok=True)


def train_head(output: Path, backbone: Backbone, pairs: int = PAIRS,
               progress: bool = True) -> Head:
    """The demo's head, from scratch: training scenes rendered into ``output/data``,
    ``pairs`` simulated preferences collected with the active sampler, the linear head
    trained on them and saved as ``output/head.safetensors``."""
    _remove(output, ("data", "head.safetensors"))
    data = make_scene_data(output / "data", backbone.mode, backbone.input_size)
    log(f"training scenes: {len(data.image_paths())} views of {TRAIN_SCENES} scenes "
        f"-> {data.root}")

    cache = FeatureCache(default_cache_dir(data), backbone=backbone)
    rater = SimulatedRater(graspable_grids(data.labels(), data.grid), FLIP, seed=0)
    options = collect.CollectOptions(pairs=pairs, seed=0)
    session = collect.start_session(data, cache, RATER, options, None, rater)
    summary = collect.run(session, rater.answer)
    log(f"simulated rater {RATER}: {summary.answered} answers ({rater.flipped} flipped, "
        f"{summary.skipped} ties skipped) -> {data.preferences_path}")

    head, train = train_data_dir(data, cache, TrainConfig(), progress=progress)
    head_path = save_head(head, output / "head.safetensors")
    log(training_line(train, head_path))
    return head


def run(output: Path, pairs: int = PAIRS, progress: bool = True) -> ReplayResult:
    """The whole job; returns the replay result (its report is also on disk)."""
    defaults = load_defaults()
    mode, input_size = defaults["mode"], int(defaults["input_size"])
    _remove(output, ("replay_bag", "overlays", "report.md", "report.json", "grasps"))
    t0 = time.perf_counter()

    log(f"embedded backbone: {embedded.prepare()}")
    # The configured engine and dtype (auto: chosen per machine by the fidelity probe).
    backbone = Backbone("embedded", "cpu", defaults["dtype"], mode, input_size,
                        engine=defaults["engine"])
    log(f"backbone: {backbone.describe()}")
    head = train_head(output, backbone, pairs, progress)

    pipeline = Pipeline(backbone, head, PipelineSettings.from_settings(defaults))
    result = replay(DEMO_BAG, output / "replay_bag", pipeline, **TOPICS,
                    depth_slop=float(defaults["depth_slop"]),
                    png_dir=output / "overlays", progress=progress,
                    parts=read_parts(DEMO_BAG / PARTS_FILE))
    write_report(result, output / "report.md", output / "report.json")
    log(f"replayed {len(result.frames)} frames at {result.fps():.2f} fps -> "
        f"{output / 'replay_bag'}; report {output / 'report.md'}")
    rgb, depth, intrinsics = demo_bag_frame(GRASP_FRAME)
    path = write_png(output / "grasps" / "demo_frame.png", grasp_picture(
        pipeline, rgb, f"demo bag frame {GRASP_FRAME}", "synthetic-scene head", depth,
        intrinsics))
    log(f"grasps of the scenes' head on demo bag frame {GRASP_FRAME} -> {path}")
    photo_pictures(output, Pipeline(backbone, load_heads(SHIPPED_HEAD), pipeline.settings))
    _print_summary(result, time.perf_counter() - t0)
    return result


def photo_pictures(output: Path, shipped: Pipeline) -> None:
    """Step 6: each real photo's heatmap panel, and the first photo's grasps drawn from the
    same result (one forward a photo)."""
    first: tuple[np.ndarray, FrameResult] | None = None
    for photo in PHOTOS:
        rgb = read_rgb(photo)
        image, found = heatmap_panel(shipped, rgb)
        first = first or (rgb, found)
        log(f"real photo {photo.name}, shipped head -> "
            f"{write_png(output / 'photos' / photo.name, image)}")
    rgb, found = first
    path = write_png(output / "grasps" / f"{PHOTOS[0].stem}.png",
                     grasp_picture(shipped, rgb, f"{PHOTOS[0].name} (CC0)", "shipped head",
                                   result=found))
    log(f"grasps of the shipped head on {PHOTOS[0].name} -> {path}")


def demo_bag_frame(index: int) -> tuple[np.ndarray, np.ndarray | None, Intrinsics | None]:
    """Frame ``index`` of the demo bag as the replay decodes it: RGB, depth (m) and the
    intrinsics."""
    roles = {TOPICS[role]: role for role in ("image_topic", "depth_topic", "camera_info_topic")}
    seen, found = dict.fromkeys(roles, 0), {}
    with open_bag(DEMO_BAG) as reader:
        for conn, _, raw in messages(reader, DEMO_BAG):
            if conn.topic not in roles:
                continue
            if seen[conn.topic] == index:
                found[roles[conn.topic]] = deserialize(raw, conn.msgtype, conn.topic)
                if len(found) == len(roles):
                    break
            seen[conn.topic] += 1
    frame = frames.decode(found["image_topic"], compressed=True, depth_msg=found["depth_topic"],
                         intrinsics=intrinsics_from_info(found["camera_info_topic"]))
    return frame.rgb, frame.depth_m, frame.intrinsics


def grasp_picture(pipeline: Pipeline, rgb: np.ndarray, what: str, scorer: str,
                  depth: np.ndarray | None = None, intrinsics: Intrinsics | None = None,
                  result: FrameResult | None = None) -> np.ndarray:
    """The pipeline's grasps drawn as grippers on the frame, beside its heatmap with them,
    both drawn at 480 pixels high; titled with the head (``scorer``: which of the demo's two
    heads) and the best grasp (its width and approach with depth). ``result``: the frame's,
    where the caller has it already (None: processed here, with ``depth``)."""
    if result is None:
        result = pipeline.process(rgb, depth, intrinsics)
    best = result.grasps[0]
    detail = (f"best: {100 * best.width:.1f} cm wide, approach "
              f"({best.approach[0]:+.2f}, {best.approach[1]:+.2f}, {best.approach[2]:+.2f})"
              if best.has_3d else f"best: {best.width_px:.0f} px wide")
    scale = PICTURE_HEIGHT / rgb.shape[0]
    size = (round(rgb.shape[1] * scale), PICTURE_HEIGHT)
    big = cv2.resize(rgb, size, interpolation=cv2.INTER_LINEAR)
    heat = cv2.resize(result.heatmap, size, interpolation=cv2.INTER_LINEAR)
    tiles = [draw.draw_grasps(big.copy(), result.grasps, scale),
             draw.draw_grasps(draw.overlay(big, heat, pipeline.settings.overlay_alpha),
                              result.grasps, scale)]
    return panel(tiles, [f"{what}: grasps ({scorer})", detail],
                 height=PICTURE_HEIGHT)


def training_line(train: dict, head_path: Path) -> str:
    """The log line of the trained head; its val accuracy is None (n/a) when so few pairs
    were collected that none was held out."""
    return (f"linear head: {train['n_pairs']} pairs, val accuracy "
            f"{format_metric(train['val_accuracy'])} -> {head_path}")


def _print_summary(result: ReplayResult, seconds: float) -> None:
    means = result.metric_means()
    print("\nHeld-out demo bag (30 frames of unseen scenes), patch labels from the masks:")
    print(f"{'scorer':<22}{'top-5':>8}{'top-10':>8}{'gap':>8}{'AUROC':>8}")
    for scorer, name in (("baseline", "DINO-norm baseline"), ("head", "preference head")):
        row = means.get(scorer)
        if row:
            cells = "".join(f"{format_metric(row[m]):>8}"
                            for m in ("top5", "top10", "score_gap", "auroc"))
            print(f"{name:<22}{cells}")
    grasp = result.grasp_means()
    if grasp:
        print(f"\nGrasps: the head's best 3D grasp per frame against the parts' geometry "
              f"({grasp['n_frames']} frames; goals 0.95, 0.9, 0.9, 0.9):")
        print(f"{'top-1 on part':>14}{'axis ok':>10}{'width ok':>10}{'approach ok':>13}")
        print("".join(f"{format_metric(grasp[m]):>{w}}"
                      for m, w in zip(GRASP_METRICS, (14, 10, 10, 13), strict=True)))
    total = result.timing_stats().get("total", {})
    print(f"replay: {result.fps():.2f} fps, {total.get('mean', float('nan')):.0f} ms/frame "
          f"mean; whole demo {seconds:.0f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=Path("results/demo"))
    parser.add_argument("--pairs", type=int, default=PAIRS, help="simulated preferences")
    args = parser.parse_args(argv)
    run(args.output, args.pairs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
