"""The ``affordance`` command: thin subcommands over the core modules.

Every subcommand takes its defaults from ``config/affordance.yaml`` and turns the core's
error classes into one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from .config import ConfigError, load_defaults

EXIT_USAGE = 2


def add_pipeline_options(parser: argparse.ArgumentParser, defaults: dict) -> None:
    """Backbone, head and preprocessing options shared by every frame-processing command."""
    group = parser.add_argument_group("pipeline (defaults from config/affordance.yaml)")
    group.add_argument("--backbone", default=defaults["backbone"],
                       help="embedded, HF id (facebook/dinov2-base) or HF dir")
    group.add_argument("--head", default=defaults["head"] or None,
                       help="safetensors head; none = DINO-norm baseline only")
    group.add_argument("--device", default=defaults["device"], help="auto|cpu|cuda[:N]")
    group.add_argument("--dtype", default=defaults["dtype"],
                       choices=("auto", "float32", "bfloat16", "float16"))
    group.add_argument("--mode", default=defaults["mode"], choices=("crop", "full"))
    group.add_argument("--input-size", type=int, default=defaults["input_size"],
                       help="model input side, multiple of 14 (default: %(default)s)")
    group.add_argument("--top-k", type=int, default=defaults["top_k"])
    group.add_argument("--min-separation", type=float, default=defaults["min_separation"],
                       help="pixels between top-K picks")


def pipeline_settings(args: argparse.Namespace, defaults: dict) -> dict:
    """The parameter dict ``build_pipeline`` takes, from parsed options over the defaults."""
    return dict(defaults, backbone=args.backbone, head=args.head or "", device=args.device,
                dtype=args.dtype, mode=args.mode, input_size=args.input_size,
                top_k=args.top_k, min_separation=args.min_separation)


def warn(message: str) -> None:
    print(f"affordance: warning: {message}", file=sys.stderr)


# -- heatmap ---------------------------------------------------------------------------------
def _add_heatmap(sub, defaults: dict) -> None:
    parser = sub.add_parser("heatmap", help="heatmap PNGs for image files",
                            description="Write RGB | DINO-norm baseline | head panels as PNGs.")
    parser.add_argument("images", nargs="+", type=Path, metavar="IMAGE")
    parser.add_argument("-o", "--output", type=Path, default=Path("results"), metavar="DIR")
    add_pipeline_options(parser, defaults)
    parser.set_defaults(run=_run_heatmap)


def _run_heatmap(args: argparse.Namespace, defaults: dict) -> int:
    from . import heatmap as hm
    from .images import panel, read_rgb, write_png
    from .pipeline import build_pipeline, score_features

    frames = [read_rgb(path) for path in args.images]  # fail on a bad file before loading
    pipeline = build_pipeline(pipeline_settings(args, defaults), warn)
    print(f"backbone: {pipeline.backbone.describe()}; scorer: {pipeline.scorer_name()}")
    for path, rgb in zip(args.images, frames, strict=True):
        result = pipeline.process_frame(rgb, want_overlay=True)
        geo = result.features.geometry
        tiles, titles = [rgb], ["RGB"]
        if pipeline.head is not None:
            baseline = hm.heatmap(score_features(result.features, None), geo)
            tiles.append(hm.overlay(rgb, baseline))
            titles.append("DINO-norm baseline")
        tiles.append(result.overlay)
        titles.append("head" if pipeline.head is not None else "DINO-norm baseline")
        out = write_png(args.output / f"{path.stem}_heatmap.png", panel(tiles, titles))
        best = result.picks[0] if result.picks else None
        where = f" best (u,v)=({best.u},{best.v})" if best else ""
        print(f"{path} -> {out} [{rgb.shape[1]}x{rgb.shape[0]}, "
              f"{1000 * sum(result.timings.values()):.0f} ms]{where}")
    return 0


# -- backbone --------------------------------------------------------------------------------
def _add_backbone(sub, defaults: dict) -> None:
    parser = sub.add_parser("backbone", help="prepare or inspect the backbone")
    actions = parser.add_subparsers(dest="action", required=True)
    prepare = actions.add_parser("prepare", help="convert the embedded ViT-S/14 into the cache")
    prepare.add_argument("--force", action="store_true", help="convert again")
    info = actions.add_parser("info", help="load a backbone and print what it is")
    info.add_argument("--backbone", default=defaults["backbone"])
    info.add_argument("--device", default=defaults["device"])
    info.add_argument("--dtype", default=defaults["dtype"])
    parser.set_defaults(run=_run_backbone)


def _run_backbone(args: argparse.Namespace, defaults: dict) -> int:
    from . import embedded
    from .backbone import Backbone, BackboneError

    if args.action == "prepare":
        try:
            print(embedded.prepare(force=args.force))
        except embedded.EmbeddedModelError as exc:
            raise BackboneError(str(exc)) from exc
        return 0
    backbone = Backbone(args.backbone, args.device, args.dtype, defaults["mode"],
                        int(defaults["input_size"]))
    print(backbone.describe())
    return 0


# -- bags: replay, play, record --------------------------------------------------------------
def _add_replay(sub, defaults: dict) -> None:
    parser = sub.add_parser(
        "replay", help="run a rosbag2 bag through the node's frame path, offline",
        description="Replay every image of a bag (sqlite3 or mcap) through the node's frame "
                    "path without DDS; write a bag with the input topics plus /affordance/"
                    "{heatmap,overlay,top_k,top_k_poses} (input headers and receive times), "
                    "and a report.")
    parser.add_argument("bag", type=Path, metavar="IN_BAG")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="OUT_BAG")
    parser.add_argument("--image-topic", help="Image or CompressedImage topic (default: the "
                        "only one in the bag)")
    parser.add_argument("--depth-topic", help="aligned depth (16UC1 mm or 32FC1 m)")
    parser.add_argument("--camera-info-topic", help="CameraInfo for deprojecting top-K")
    parser.add_argument("--labels-topic", help="mono8 ground-truth masks (255 = graspable): "
                        "report top-5/10 precision, score gap, AUROC")
    parser.add_argument("--depth-slop", type=float, default=defaults["depth_slop"],
                        help="max stamp difference to pair depth / labels (s)")
    parser.add_argument("--report", type=Path, metavar="R.md", help="Markdown report")
    parser.add_argument("--json", type=Path, metavar="R.json", help="JSON report")
    parser.add_argument("--png-dir", type=Path, metavar="DIR", help="panel PNG per frame")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    add_pipeline_options(parser, defaults)
    parser.set_defaults(run=_run_replay)


def _run_replay(args: argparse.Namespace, defaults: dict) -> int:
    from . import bags
    from .pipeline import build_pipeline

    with bags.open_bag(args.bag) as reader:  # a bad bag fails before the model loads
        bags.choose_topics(bags.topic_types(reader), args.image_topic, args.depth_topic,
                           args.camera_info_topic, args.labels_topic)
    if args.output.exists():
        raise bags.BagError(f"{args.output} exists already; remove it or choose another output")
    pipeline = build_pipeline(pipeline_settings(args, defaults), warn)
    print(f"backbone: {pipeline.backbone.describe()}; scorer: {pipeline.scorer_name()}")
    result = bags.replay(args.bag, args.output, pipeline, image_topic=args.image_topic,
                         depth_topic=args.depth_topic, camera_info_topic=args.camera_info_topic,
                         labels_topic=args.labels_topic, storage=args.storage,
                         depth_slop=args.depth_slop, max_pixels=defaults["max_pixels"],
                         png_dir=args.png_dir)
    bags.write_report(result, args.report, args.json)
    print(f"{len(result.frames)} frames in {result.wall_s:.1f} s ({result.fps():.2f} fps) -> "
          f"{args.output}" + (" (interrupted, bag finished)" if result.interrupted else ""))
    for line in result.rejected:
        warn(f"rejected {line}")
    for scorer, row in result.metric_means().items():
        print(f"{scorer}: " + ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                                        for k, v in row.items()))
    return 130 if result.interrupted else 0


def _add_play(sub, defaults: dict) -> None:
    parser = sub.add_parser("play", help="publish a bag's messages over DDS (ros2 bag play)")
    parser.add_argument("bag", type=Path, metavar="IN_BAG")
    parser.add_argument("--rate", type=float, default=1.0, help="speed factor")
    parser.add_argument("--loop", action="store_true", help="start over at the end")
    parser.add_argument("--delay", type=float, default=0.5,
                        help="seconds to wait for subscribers before the first message")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    parser.set_defaults(run=_run_play)


def _run_play(args: argparse.Namespace, defaults: dict) -> int:
    from . import bags

    count = bags.play(args.bag, args.rate, args.loop, args.delay, args.topics)
    print(f"published {count} messages")
    return 0


def _add_record(sub, defaults: dict) -> None:
    parser = sub.add_parser("record", help="write topics arriving over DDS to a bag "
                                           "(ros2 bag record)")
    parser.add_argument("topics", nargs="+", metavar="TOPIC")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="OUT_BAG")
    parser.add_argument("--duration", type=float, help="seconds (default: until Ctrl-C)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    parser.set_defaults(run=_run_record)


def _run_record(args: argparse.Namespace, defaults: dict) -> int:
    from . import bags

    counts = bags.record(args.output, args.topics, args.duration, args.storage)
    print(f"{args.output}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 0


# -- node ------------------------------------------------------------------------------------
def _add_node(sub, defaults: dict) -> None:
    parser = sub.add_parser(
        "node", help="run the ROS 2 node (what `ros2 run affordance node` starts)",
        description="Run the affordance node until Ctrl-C. Parameters default to "
                    "config/affordance.yaml; ROS arguments follow --ros-args, e.g. "
                    "--ros-args -r image:=/camera/color/image_raw -p head:=head.safetensors "
                    "--params-file affordance.yaml")
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        metavar="ARG", help="remaps (-r), parameters (-p), --params-file")
    parser.set_defaults(run=_run_node)


def _run_node(args: argparse.Namespace, defaults: dict) -> int:
    from .node import main as node_main

    return node_main(["affordance node", "--ros-args", *args.ros_args])


COMMANDS: list[Callable] = [_add_heatmap, _add_backbone, _add_node, _add_replay, _add_play,
                            _add_record]


def user_errors() -> tuple[type[BaseException], ...]:
    """The core's error classes: each becomes one line and exit 2, never a traceback."""
    from .backbone import BackboneError
    from .bags import BagError
    from .head import HeadError
    from .images import ImageFileError

    return (ConfigError, BackboneError, BagError, HeadError, ImageFileError)


def main(argv: list[str] | None = None) -> int:
    try:
        defaults = load_defaults()
    except ConfigError as exc:
        print(f"affordance: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    parser = argparse.ArgumentParser(prog="affordance", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub, defaults)
    args = parser.parse_args(argv)
    try:
        return args.run(args, defaults)
    except user_errors() as exc:
        print(f"affordance {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"affordance {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
