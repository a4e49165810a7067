"""The bag commands: import-bag, replay, play, record, bag-reindex."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from ..config import PARAMETERS
from .options import (
    OptionError,
    add_pipeline_options,
    check_writable,
    checked_option,
    data_preprocessing,
    pipeline_settings,
    print_import,
    warn,
)

if TYPE_CHECKING:
    pass


def add_import_bag(parser: argparse.ArgumentParser, defaults: dict) -> None:
    from ..rosbag.import_bag import DEFAULT_MIN_CHANGE

    parser.description = (
        "Decode a bag's colour frames (sqlite3 or mcap, raw or compressed) into "
        "DATA_DIR as views of --object-id, the unit of the train / eval split (an "
        "object, a scene, a bin, a session), skipping near-duplicate frames; depth "
        "and camera_info partners go beside each frame, label masks become patch "
        "labels (rater bag_gt). All or nothing.")
    parser.add_argument("bag", type=Path, metavar="BAG")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR")
    parser.add_argument("--object-id", required=True, metavar="ID",
                        help="<category>_<id> of every imported frame (tabletop_01)")
    parser.add_argument("--split", choices=("train", "eval"), default="train",
                        help="split of the object (default: %(default)s)")
    parser.add_argument("--image-topic", help="Image or CompressedImage topic (default: the "
                        "only one in the bag)")
    parser.add_argument("--depth-topic", help="aligned depth (16UC1 mm or 32FC1 m)")
    parser.add_argument("--camera-info-topic", help="CameraInfo of the depth-aligned camera")
    parser.add_argument("--labels-topic", help="mono8 (or 8UC1) masks, 255 = graspable: "
                        "patch labels")
    frames = parser.add_argument_group("which frames (in this order)")
    frames.add_argument("--start", type=float, metavar="S",
                        help="seconds after the bag's first message (receive time)")
    frames.add_argument("--end", type=float, metavar="S", help="... up to this one, excluded")
    thin = frames.add_mutually_exclusive_group()
    thin.add_argument("--every", type=float, metavar="S", help="at most one frame per S seconds")
    frames.add_argument("--min-change", type=float, default=DEFAULT_MIN_CHANGE, metavar="X",
                        help="skip a frame whose 64x48 grey thumbnail differs from the last "
                             "kept one by less than X (mean absolute, 0..1; default: "
                             "%(default)s; 0 keeps every frame)")
    thin.add_argument("--max-frames", type=int, metavar="N",
                      help="at most N frames, spread evenly over what is left")
    parser.add_argument("--depth-slop", type=float, default=defaults["depth_slop"],
                        help="max stamp difference to pair depth / masks (s; default: "
                             "%(default)s)")
    parser.add_argument("--mode", choices=("crop", "full"),
                        help="preprocessing the patch labels follow (default: recorded in "
                             f"DATA_DIR, else {defaults['mode']})")
    parser.add_argument("--input-size", type=int, help="model input side the patch grid is "
                        f"for (default: recorded in DATA_DIR, else {defaults['input_size']})")
    parser.set_defaults(run=run_import_bag)


def run_import_bag(args: argparse.Namespace, defaults: dict) -> int:
    from ..rosbag.import_bag import FrameChoice, import_bag

    data = data_preprocessing(args, defaults)
    choice = FrameChoice(args.start, args.end, args.every, args.max_frames, args.min_change)
    print_import(import_bag(
        args.bag, data.root, args.object_id, args.split, image_topic=args.image_topic,
        depth_topic=args.depth_topic, camera_info_topic=args.camera_info_topic,
        labels_topic=args.labels_topic, choice=choice, depth_slop=args.depth_slop,
        mode=args.mode, input_size=args.input_size, max_pixels=defaults["max_pixels"]))
    return 0


def add_replay(parser: argparse.ArgumentParser, defaults: dict) -> None:
    parser.description = (
        "Replay every image of a bag (sqlite3 or mcap) through the node's frame "
        "path without DDS; write a bag with the input topics plus /affordance/"
        "{heatmap,overlay,top_k,top_k_poses,grasps,grasp_markers} (input headers and "
        "receive times), and a report. Ctrl-C or SIGTERM stops after the frame in hand and "
        "finishes the bag.")
    parser.add_argument("bag", type=Path, metavar="IN_BAG")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="OUT_BAG")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace OUT_BAG if it is a bag already (once the new one is "
                             "finished)")
    parser.add_argument("--image-topic", help="Image or CompressedImage colour topic "
                        "(default: the only one in the bag)")
    parser.add_argument("--depth-topic", help="aligned depth (16UC1 mm or 32FC1 m)")
    parser.add_argument("--camera-info-topic", help="CameraInfo for deprojecting top-K")
    parser.add_argument("--labels-topic", help="mono8 (or 8UC1) ground-truth masks (255 = "
                        "graspable): "
                        "report top-5/10 precision, score gap, AUROC")
    slop = PARAMETERS["depth_slop"]
    parser.add_argument("--depth-slop", type=float, default=defaults["depth_slop"],
                        help=f"max stamp difference to pair depth / labels (s, {slop.low:g} .. "
                             f"{slop.high:g}; default: %(default)s)")
    parser.add_argument("--parts", type=Path, metavar="PARTS.json",
                        help="ground-truth geometry of the graspable parts per frame: score "
                             "each frame's best 3D grasp against it (default: "
                             "IN_BAG/parts.json when there is one)")
    parser.add_argument("--report", type=Path, metavar="R.md", help="Markdown report")
    parser.add_argument("--json", type=Path, metavar="R.json", help="JSON report")
    parser.add_argument("--png-dir", type=Path, metavar="DIR", help="panel PNG per frame")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    add_pipeline_options(parser, defaults)
    parser.set_defaults(run=run_replay)


def run_replay(args: argparse.Namespace, defaults: dict) -> int:
    from ..core.pipeline import build_pipeline
    from ..learn.metrics import GRASP_METRICS, format_metric
    from ..learn.parts import PARTS_FILE, read_parts
    from ..rosbag import replay as bag_replay
    from ..rosbag import report as bag_report
    from ..rosbag import storage as bag_storage

    with bag_storage.open_bag(args.bag) as reader:  # a bad bag fails before the model loads
        bag_replay.replay_topics(reader, args.bag, args.image_topic, args.depth_topic,
                           args.camera_info_topic, args.labels_topic)
    beside = args.bag / PARTS_FILE
    parts_path = args.parts or (beside if beside.is_file() else None)
    parts = read_parts(parts_path) if parts_path else None
    if parts is not None and not args.depth_topic:
        warn(f"{parts_path}: without --depth-topic the grasps are 2D; none is scored")
    if args.output.resolve() == args.bag.resolve():
        raise OptionError(f"-o {args.output}: that is IN_BAG; choose another output")
    bag_storage.check_output(args.output, args.overwrite, hint=", or add --overwrite")
    check_writable("--report", args.report)
    check_writable("--json", args.json)
    check_writable("--png-dir", args.png_dir, directory=True)
    depth_slop = checked_option("depth_slop", args.depth_slop)
    pipeline = build_pipeline(pipeline_settings(args, defaults), warn)
    print(f"backbone: {pipeline.backbone.describe()}; scorer: {pipeline.scorer_name()}")
    result = bag_replay.replay(args.bag, args.output, pipeline, image_topic=args.image_topic,
                         depth_topic=args.depth_topic, camera_info_topic=args.camera_info_topic,
                         labels_topic=args.labels_topic, storage=args.storage,
                         depth_slop=depth_slop, max_pixels=defaults["max_pixels"],
                         png_dir=args.png_dir, overwrite=args.overwrite, parts=parts)
    bag_report.write_report(result, args.report, args.json)
    print(f"{len(result.frames)} frames in {result.wall_s:.1f} s ({result.fps():.2f} fps) -> "
          f"{args.output}" + (" (interrupted, bag finished)" if result.interrupted else ""))
    for line in result.rejected:
        warn(f"rejected {line}")
    for scorer, row in result.metric_means().items():
        print(f"{scorer}: " + ", ".join(f"{k}={v}" if k == "n_frames"
                                        else f"{k}={format_metric(v)}" for k, v in row.items()))
    if (grasp := result.grasp_means()) is not None:
        print(f"grasps against {parts_path}: " + ", ".join(
            f"{name}={format_metric(grasp[name])}" for name in GRASP_METRICS)
            + f", n_frames={grasp['n_frames']}")
    return 130 if result.interrupted else 0


def add_play(parser: argparse.ArgumentParser, defaults: dict) -> None:
    parser.description = (
        "Publish the messages of IN_BAG (sqlite3 or mcap) on their topics, as "
        "stored, at their recorded timing scaled by --rate, with reliable QoS; "
        "what ros2 bag play does, for machines without ros2cli. Ctrl-C or "
        "SIGTERM stops.")
    parser.add_argument("bag", type=Path, metavar="IN_BAG")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="speed factor, > 0 (default: %(default)s)")
    parser.add_argument("--loop", action="store_true", help="start over at the end")
    parser.add_argument("--delay", type=float, default=0.5,
                        help="seconds to wait for subscribers before the first message "
                             "(default: %(default)s)")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC",
                        help="only these topics (default: all)")
    parser.set_defaults(run=run_play)


def run_play(args: argparse.Namespace, defaults: dict) -> int:
    from ..rosbag import live as bag_live

    count = bag_live.play(args.bag, args.rate, args.loop, args.delay, args.topics)
    print(f"published {count} messages")
    return 0


def add_record(parser: argparse.ArgumentParser, defaults: dict) -> None:
    parser.description = (
        "Subscribe to each TOPIC once a publisher of it appears (its type from "
        "discovery; reliable QoS when every publisher is reliable) and write "
        "every message, stamped with its receive time, to OUT_BAG; what ros2 bag "
        "record does, for machines without ros2cli. Ctrl-C or SIGTERM (timeout, "
        "systemd, docker, launch) finishes the bag. The bag grows in place, "
        "flushed to its file about every second: after a SIGKILL or a crash, "
        "affordance bag-reindex OUT_BAG rebuilds it from what was flushed.")
    parser.add_argument("topics", nargs="+", metavar="TOPIC")
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="OUT_BAG",
                        help="bag directory to create")
    parser.add_argument("--duration", type=float, help="seconds (default: until Ctrl-C)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                        help="storage format (default: %(default)s)")
    parser.set_defaults(run=run_record)


def run_record(args: argparse.Namespace, defaults: dict) -> int:
    from ..rosbag import live as bag_live

    counts = bag_live.record(args.output, args.topics, args.duration, args.storage)
    print(f"{args.output}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 0


def add_bag_reindex(parser: argparse.ArgumentParser, defaults: dict) -> None:
    parser.description = (
        "Rebuild BAG from its one .mcap or .db3 file, for a recording whose "
        "recorder was killed (no metadata.yaml; an MCAP file without its index) "
        "or a bag whose metadata.yaml was lost: every whole MCAP chunk up to "
        "where the file is cut, every committed sqlite3 batch. The rebuilt bag "
        "(same storage, uncompressed) replaces BAG once it is finished.")
    parser.add_argument("bag", type=Path, metavar="BAG")
    parser.set_defaults(run=run_bag_reindex)


def run_bag_reindex(args: argparse.Namespace, defaults: dict) -> int:
    from ..rosbag import reindex as bag_reindex

    counts = bag_reindex.reindex(args.bag)
    print(f"{args.bag}: " + (", ".join(f"{t} {n}" for t, n in counts.items())
                             or "no messages"))
    return 0
