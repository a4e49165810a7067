"""The frame-path commands: heatmap (image files), backbone, node."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

from ..config import parameters_help
from ..errors import AffordanceError
from .options import (
    OptionError,
    add_backbone_options,
    add_pipeline_options,
    check_writable,
    checked_option,
    pipeline_settings,
    warn,
)

if TYPE_CHECKING:
    from ..core.pipeline import FrameResult


def add_heatmap(parser: argparse.ArgumentParser, defaults: dict) -> None:
    parser.description = (
        "Write RGB | DINO-norm baseline | head panels (a head file of several "
        "tasks: one tile per task; with --task: RGB | task 1 | task 2 | ...) as "
        "PNGs, DIR/NAME_heatmap.png for each IMAGE NAME.EXT; images that share a "
        "NAME are numbered in the order given (NAME_heatmap.png, "
        "NAME_2_heatmap.png, ...).")
    parser.add_argument("images", nargs="+", type=Path, metavar="IMAGE",
                        help="image files (any format OpenCV reads)")
    parser.add_argument("-o", "--output", type=Path, default=Path("results"), metavar="DIR",
                        help="folder for the PNGs (default: %(default)s)")
    parser.add_argument("--max-pixels", type=int, default=defaults["max_pixels"], metavar="N",
                        help="refuse images of more pixels, PNG and JPEG from their header "
                             "before decoding (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="OUT.json",
                        help="write each image's picks and 2D grasps (pixels) as JSON, and "
                             "each task's of a --head file (under tasks)")
    parser.add_argument("--npy", type=Path, metavar="DIR",
                        help="write each image's heatmap (H x W float32 in [0, 1], the one "
                             "the picks come from) as DIR/NAME_heatmap.npy")
    parser.add_argument("--depth", action="append", type=Path, metavar="DEPTH.png",
                        help="the depth of each IMAGE, in order (repeat, one per image; "
                             "16-bit PNG of millimetres, 0 = none, as data directories keep "
                             "it): what a depth head needs (without it, such a head refuses)")
    add_pipeline_options(parser, defaults)
    parser.add_argument("--task", action="append", metavar="NAME",
                        help="a task of the head file to show, in order (repeat for several; "
                             "default: every task, beside the DINO-norm baseline)")
    parser.set_defaults(run=run_heatmap)


#: What the 2D fields of ``heatmap --json`` mean (written into the file).
GRASP_2D_FIELDS = ("u, v: grasp centre in pixels (u right, v down, pixel centres at "
                   "integers); angle: closing direction (finger motion), radians from +u "
                   "towards +v in (-pi/2, pi/2]; width_px: opening in pixels; elongation: "
                   "principal-axis ratio of the high-score region; score: heatmap value "
                   "at the pick")


def run_heatmap(args: argparse.Namespace, defaults: dict) -> int:
    from dataclasses import asdict

    from ..core.atomic import write_text
    from ..core.default_head import BASELINE
    from ..core.images import read_rgb, write_npy, write_png
    from ..core.panels import heatmap_panel
    from ..core.pipeline import build_pipeline
    from ..learn.depth import read_depth_m
    from ..learn.metrics import json_ready

    check_writable("-o", args.output, directory=True)  # bad input fails before loading
    check_writable("--json", args.json)
    check_writable("--npy", args.npy, directory=True)
    if args.task and args.head == BASELINE:
        raise OptionError("--task: needs a head file of the task, not the baseline")
    if args.depth and len(args.depth) != len(args.images):
        raise OptionError(f"--depth: given {len(args.depth)} times for {len(args.images)} "
                          "image(s); give one per image, in order")
    max_pixels = checked_option("max_pixels", args.max_pixels)
    frames = [read_rgb(path, max_pixels) for path in args.images]
    depths = [read_depth_m(path) for path in args.depth] if args.depth else \
        [None] * len(frames)
    names = heatmap_names(args.images)
    pipeline = build_pipeline(pipeline_settings(args, defaults), warn, args.task)
    print(f"backbone: {pipeline.backbone.describe()}; scorer: {pipeline.scorer_name()}")
    rows: list[dict] = []

    def write_report() -> None:
        report = {"backbone": pipeline.backbone.describe(), "scorer": pipeline.scorer_name(),
                  "settings": asdict(pipeline.settings.grasp), "fields": GRASP_2D_FIELDS,
                  "images": rows}
        text = json.dumps(json_ready(report), indent=2, allow_nan=False) + "\n"
        print(f"picks and grasps -> {write_text(args.json, text)}")

    try:
        for path, rgb, name, depth in zip(args.images, frames, names, depths, strict=True):
            image, result = heatmap_panel(pipeline, rgb, not args.task, depth)
            out = write_png(args.output / name, image)
            row = {"image": str(path), "width": rgb.shape[1], "height": rgb.shape[0],
                   "panel": str(out), **_picks_and_grasps(result)}
            if pipeline.tasks:  # each task's, as the node's ~/<task>/top_k (the first: above)
                tasks = pipeline.finish_tasks(rgb, result, pipeline.score_tasks(result.features))
                row["tasks"] = {task: _picks_and_grasps(r) for task, r in tasks.items()}
            if args.npy:
                row["heatmap_npy"] = str(write_npy(args.npy / f"{Path(name).stem}.npy",
                                                   result.heatmap))
            rows.append(row)
            best = result.grasps[0] if result.grasps else None
            where = (f" best (u,v)=({best.pick.u},{best.pick.v}), closing "
                     f"{math.degrees(best.angle):.0f} deg, {best.width_px:.0f} px"
                     if best else "")
            print(f"{path} -> {out} [{rgb.shape[1]}x{rgb.shape[0]}, "
                  f"{1000 * sum(result.timings.values()):.0f} ms]{where}")
    except AffordanceError:
        if args.json and rows:   # the images scored so far keep their picks
            write_report()
        raise
    if args.json:
        write_report()
    return 0


def _picks_and_grasps(result: FrameResult) -> dict[str, list]:
    from dataclasses import asdict

    return {"picks": [asdict(p) for p in result.picks],
            "grasps": [g.to_dict() for g in result.grasps]}


def add_backbone(parser: argparse.ArgumentParser, defaults: dict) -> None:
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION",
                                    help="prepare or info (ACTION --help for its options)")
    prepare = actions.add_parser("prepare", help="convert the embedded ViT-S/14 into the "
                                 "cache; with --engine onnxruntime (or auto) also export its "
                                 "ONNX graphs, and say what auto picks here")
    prepare.add_argument("--force", action="store_true", help="convert again")
    add_backbone_options(prepare, defaults)
    info = actions.add_parser("info", help="load a backbone and print what it is")
    add_backbone_options(info, defaults)
    parser.set_defaults(run=run_backbone)


def run_backbone(args: argparse.Namespace, defaults: dict) -> int:
    from ..core import embedded
    from ..core.backbone import Backbone, BackboneError

    if args.action == "prepare" and args.backbone == "embedded":
        try:
            print(embedded.prepare(force=args.force))
        except embedded.EmbeddedModelError as exc:
            raise BackboneError(str(exc)) from exc
    if args.action == "prepare" and args.engine == "torch":
        return 0
    backbone = Backbone(args.backbone, args.device, args.dtype, args.mode, args.input_size,
                        engine=args.engine)
    if args.action == "prepare":
        for precision in ("float32", "int8"):
            print(backbone.prepare_engine(precision))
    print(backbone.describe())
    return 0


def add_node(parser: argparse.ArgumentParser, defaults: dict) -> None:
    parser.description = (
        "Run the affordance node until Ctrl-C. Parameters default to "
        "config/affordance.yaml;\nROS arguments follow --ros-args, e.g. "
        "--ros-args --params-file affordance.yaml\n"
        "-r image:=/camera/color/image_raw -p head:=head.safetensors")
    parser.epilog = parameters_help(defaults)
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        metavar="ARG", help="remaps (-r), parameters (-p), --params-file")
    parser.set_defaults(run=run_node)


def run_node(args: argparse.Namespace, defaults: dict) -> int:
    from ..ros.entry_point import main as node_main

    return node_main(["affordance node", "--ros-args", *args.ros_args])


def heatmap_names(images: list[Path]) -> list[str]:
    """One PNG name per image, NAME_heatmap.png; an image whose NAME an earlier one has gets
    the first free NAME_<n>_heatmap.png (n = 2, 3, ...), so no panel overwrites another."""
    taken = {f"{path.stem}_heatmap.png" for path in images}
    names: list[str] = []
    for path in images:
        name = f"{path.stem}_heatmap.png"
        if name in names:
            number = 2
            while (name := f"{path.stem}_{number}_heatmap.png") in taken:
                number += 1
            taken.add(name)
            warn(f"{path}: an earlier IMAGE has the name {path.stem} too; writing {name}")
        names.append(name)
    return names
