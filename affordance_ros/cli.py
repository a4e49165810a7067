"""The affordance command: thin subcommands over the core modules.

Every subcommand takes its defaults from ``config/affordance.yaml`` and turns the core's
error classes into one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from .config import PARAMETERS, ConfigError, load_defaults
from .errors import AffordanceError

if TYPE_CHECKING:  # each subcommand imports what it needs, so `--help` stays fast
    from .learn.data import DataDir
    from .learn.dataimport import ImportReport

EXIT_USAGE = 2
DATA_DIR_HELP = "data directory: images/ and its CSVs (README, workflow step 1)"


class OptionError(AffordanceError, ValueError):
    """A command-line option value the command cannot use; the message names the option."""


def add_backbone_options(group: argparse._ActionsContainer, defaults: dict,
                         preprocessing_from_data: bool = False) -> None:
    """Backbone and preprocessing options; with ``preprocessing_from_data`` the mode and input
    size default to what the data directory recorded (see :func:`data_preprocessing`)."""
    group.add_argument("--backbone", default=defaults["backbone"],
                       help="embedded, HF id (facebook/dinov2-base) or HF model directory "
                            "(default: %(default)s)")
    group.add_argument("--device", default=defaults["device"],
                       help="auto|cpu|cuda[:N] (default: %(default)s)")
    group.add_argument("--dtype", default=defaults["dtype"],
                       choices=("auto", "float32", "bfloat16", "float16"),
                       help="backbone dtype (default: %(default)s)")
    recorded = " (default: recorded in DATA_DIR, else %s)" if preprocessing_from_data else \
        " (default: %s)"
    group.add_argument("--mode", default=None if preprocessing_from_data else defaults["mode"],
                       choices=("crop", "full"), help="preprocessing" + recorded % defaults["mode"])
    group.add_argument("--input-size", type=int,
                       default=None if preprocessing_from_data else defaults["input_size"],
                       help="model input side, multiple of 14" +
                       recorded % defaults["input_size"])


def data_preprocessing(args: argparse.Namespace, defaults: dict) -> DataDir:
    """The DataDir of ``args.data_dir`` for --mode/--input-size, defaulting to the recorded
    preprocessing, then the config; an explicit one that contradicts the record is refused."""
    from .learn.data import DataDir, grid_for

    recorded = DataDir(args.data_dir).preprocessing() or {}
    args.mode = args.mode or recorded.get("mode") or defaults["mode"]
    args.input_size = args.input_size or recorded.get("input_size") or defaults["input_size"]
    data = DataDir(args.data_dir, grid_for(args.input_size))
    data.check_preprocessing(args.mode, args.input_size)
    return data


def add_pipeline_options(parser: argparse.ArgumentParser, defaults: dict) -> None:
    """Backbone, head and preprocessing options shared by every frame-processing command."""
    group = parser.add_argument_group("pipeline (defaults from config/affordance.yaml)")
    add_backbone_options(group, defaults)
    group.add_argument("--head", default=defaults["head"] or None,
                       help="safetensors head file (default: "
                            f"{defaults['head'] or 'none, the DINO-norm baseline only'})")
    group.add_argument("--top-k", type=int, default=defaults["top_k"], metavar="K",
                       help="grasp points picked per image (default: %(default)s)")
    group.add_argument("--min-separation", type=float, default=defaults["min_separation"],
                       metavar="PX", help="pixels between top-K picks (default: %(default)s)")
    group.add_argument("--refine-radius", type=float, default=defaults["refine_radius"],
                       metavar="CELLS", help="edge-aware refinement of the heatmap before "
                       "picking, radius in patch cells; 0 = off (default: %(default)s)")
    group.add_argument("--gripper-max-width", type=float,
                       default=defaults["gripper_max_width"], metavar="M",
                       help="widest gripper opening, m (default: %(default)s)")
    group.add_argument("--grasp-margin", type=float, default=defaults["grasp_margin"],
                       metavar="M", help="added to each grasp's width, m (default: "
                       "%(default)s)")


def pipeline_settings(args: argparse.Namespace, defaults: dict) -> dict:
    """The parameter dict ``build_pipeline`` takes, from parsed options over the defaults;
    each option is checked against the node parameter's range, so ``--top-k 0`` is refused
    rather than silently used."""
    options = {"backbone": args.backbone, "head": args.head or "", "device": args.device,
               "dtype": args.dtype, "mode": args.mode, "input_size": args.input_size,
               "top_k": args.top_k, "min_separation": args.min_separation,
               "refine_radius": args.refine_radius, "gripper_max_width": args.gripper_max_width,
               "grasp_margin": args.grasp_margin}
    return dict(defaults, **{name: checked_option(name, value) for name, value in
                             options.items()})


def checked_option(name: str, value: object) -> object:
    """``value`` of the option for node parameter ``name``, checked against its range."""
    try:
        return PARAMETERS[name].check(value)
    except ValueError as exc:
        raise OptionError(f"--{name.replace('_', '-')}: {exc}") from None


def warn(message: str) -> None:
    print(f"affordance: warning: {message}", file=sys.stderr)


# -- heatmap ---------------------------------------------------------------------------------
def _add_heatmap(sub, defaults: dict) -> None:
    parser = sub.add_parser(
        "heatmap", help="heatmap PNGs for image files",
        description="Write RGB | DINO-norm baseline | head panels as PNGs, DIR/NAME_heatmap.png "
                    "for each IMAGE NAME.EXT; images that share a NAME are numbered in the "
                    "order given (NAME_heatmap.png, NAME_2_heatmap.png, ...).")
    parser.add_argument("images", nargs="+", type=Path, metavar="IMAGE",
                        help="image files (any format OpenCV reads)")
    parser.add_argument("-o", "--output", type=Path, default=Path("results"), metavar="DIR",
                        help="folder for the PNGs (default: %(default)s)")
    parser.add_argument("--max-pixels", type=int, default=defaults["max_pixels"], metavar="N",
                        help="refuse images of more pixels, PNG and JPEG from their header "
                             "before decoding (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="OUT.json",
                        help="write each image's picks and 2D grasps (pixels) as JSON")
    parser.add_argument("--npy", type=Path, metavar="DIR",
                        help="write each image's heatmap (H x W float32 in [0, 1], the one "
                             "the picks come from) as DIR/NAME_heatmap.npy")
    add_pipeline_options(parser, defaults)
    parser.set_defaults(run=_run_heatmap)


#: What the 2D fields of ``heatmap --json`` mean (written into the file).
GRASP_2D_FIELDS = ("u, v: grasp centre in pixels (u right, v down, pixel centres at "
                   "integers); angle: closing direction (finger motion), radians from +u "
                   "towards +v in (-pi/2, pi/2]; width_px: opening in pixels; elongation: "
                   "principal-axis ratio of the high-score region; score: heatmap value "
                   "at the pick")


def _run_heatmap(args: argparse.Namespace, defaults: dict) -> int:
    from dataclasses import asdict

    from .core.atomic import write_text
    from .core.images import read_rgb, write_npy, write_png
    from .core.pipeline import build_pipeline, heatmap_panel
    from .learn.metrics import json_ready

    check_writable("-o", args.output, directory=True)  # bad input fails before loading
    check_writable("--json", args.json)
    check_writable("--npy", args.npy, directory=True)
    max_pixels = checked_option("max_pixels", args.max_pixels)
    frames = [read_rgb(path, max_pixels) for path in args.images]
    names = heatmap_names(args.images)
    pipeline = build_pipeline(pipeline_settings(args, defaults), warn)
    print(f"backbone: {pipeline.backbone.describe()}; scorer: {pipeline.scorer_name()}")
    rows = []
    for path, rgb, name in zip(args.images, frames, names, strict=True):
        image, result = heatmap_panel(pipeline, rgb)
        out = write_png(args.output / name, image)
        row = {"image": str(path), "width": rgb.shape[1], "height": rgb.shape[0],
               "panel": str(out), "picks": [asdict(p) for p in result.picks],
               "grasps": [g.to_dict() for g in result.grasps]}
        if args.npy:
            row["heatmap_npy"] = str(write_npy(args.npy / f"{Path(name).stem}.npy",
                                               result.heatmap))
        rows.append(row)
        best = result.grasps[0] if result.grasps else None
        where = (f" best (u,v)=({best.pick.u},{best.pick.v}), closing "
                 f"{math.degrees(best.angle):.0f} deg, {best.width_px:.0f} px" if best else "")
        print(f"{path} -> {out} [{rgb.shape[1]}x{rgb.shape[0]}, "
              f"{1000 * sum(result.timings.values()):.0f} ms]{where}")
    if args.json:
        report = {"backbone": pipeline.backbone.describe(), "scorer": pipeline.scorer_name(),
                  "settings": asdict(pipeline.grasp_settings), "fields": GRASP_2D_FIELDS,
                  "images": rows}
        text = json.dumps(json_ready(report), indent=2, allow_nan=False) + "\n"
        print(f"picks and grasps -> {write_text(args.json, text)}")
    return 0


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


# -- backbone --------------------------------------------------------------------------------
def _add_backbone(sub, defaults: dict) -> None:
    parser = sub.add_parser("backbone", help="prepare or inspect the backbone")
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION",
                                    help="prepare or info (ACTION --help for its options)")
    prepare = actions.add_parser("prepare", help="convert the embedded ViT-S/14 into the cache")
    prepare.add_argument("--force", action="store_true", help="convert again")
    info = actions.add_parser("info", help="load a backbone and print what it is")
    add_backbone_options(info, defaults)
    parser.set_defaults(run=_run_backbone)


def _run_backbone(args: argparse.Namespace, defaults: dict) -> int:
    from .core import embedded
    from .core.backbone import Backbone, BackboneError

    if args.action == "prepare":
        try:
            print(embedded.prepare(force=args.force))
        except embedded.EmbeddedModelError as exc:
            raise BackboneError(str(exc)) from exc
        return 0
    backbone = Backbone(args.backbone, args.device, args.dtype, args.mode, args.input_size)
    print(backbone.describe())
    return 0


# -- collect ---------------------------------------------------------------------------------
def _add_collect(sub, defaults: dict) -> None:
    from .learn.sampling import (
        DEFAULT_OBJECTNESS_RATIO,
        DEFAULT_ONLINE_LR,
        DEFAULT_ONLINE_STEPS,
        DEFAULT_POOL_SIZE,
        DEFAULT_REGIME_WEIGHTS,
        SAMPLERS,
    )

    parser = sub.add_parser(
        "collect", help="collect pairwise preferences (GUI, or a simulated rater)",
        description="Show pairs of patches and append each answer to "
                    "DATA_DIR/preferences_train.csv; a rater's next session resumes. With "
                    "--simulate-from, a simulated rater answers from patch labels (no GUI).")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR", help=DATA_DIR_HELP)
    parser.add_argument("--rater-id", required=True, metavar="NAME",
                        help="who answers; simulated raters must be sim_*")
    parser.add_argument("--sampler", choices=SAMPLERS, default="active",
                        help="active (paper 3.4) or uniform random pairs (default: %(default)s)")
    parser.add_argument("--split", choices=("train", "eval"), default="train",
                        help="images of the objects in this split (default: %(default)s)")
    parser.add_argument("--pairs", type=int, metavar="N",
                        help="stop after N answers (GUI default: until q; required simulated)")
    parser.add_argument("--seed", type=int, default=0,
                        help="sampler and rater seed (default: %(default)s)")
    sim = parser.add_argument_group("simulated rater")
    sim.add_argument("--simulate-from", type=Path, metavar="LABELS_CSV",
                     help="answer from these patch labels instead of opening the GUI")
    sim.add_argument("--flip", type=float, default=0.0, metavar="P",
                     help="flip each simulated answer with probability P "
                          "(default: %(default)s)")
    overlap = parser.add_argument_group("inter-rater overlap")
    overlap.add_argument("--overlap-from", metavar="RATER",
                         help="also show pairs this rater answered, spread evenly over the "
                              "--pairs N answers (without --pairs: first)")
    overlap.add_argument("--overlap", type=int, default=100, metavar="N",
                         help="how many of --overlap-from's pairs (default: %(default)s)")
    act = parser.add_argument_group("active sampler")
    act.add_argument("--pool-size", type=int, default=DEFAULT_POOL_SIZE,
                     help="candidate pairs per query (default: %(default)s)")
    act.add_argument("--regimes", default=",".join(f"{w:g}" for w in DEFAULT_REGIME_WEIGHTS),
                     metavar="HH,HM,HB", help="weights of the high-vs-high, high-vs-mid and "
                     "high-vs-background regimes (default: %(default)s)")
    act.add_argument("--objectness-ratio", type=float, default=DEFAULT_OBJECTNESS_RATIO,
                     help="object patches: attention above this x the image mean "
                          "(default: %(default)s)")
    act.add_argument("--online-steps", type=int, default=DEFAULT_ONLINE_STEPS,
                     help="online head Adam steps per answer (default: %(default)s)")
    act.add_argument("--online-lr", type=float, default=DEFAULT_ONLINE_LR,
                     help="online head learning rate (default: %(default)s)")
    act.add_argument("--head", help="start the online head from this head file (default: a "
                                    "fresh linear head)")
    backbone = parser.add_argument_group("backbone")
    add_backbone_options(backbone, defaults, preprocessing_from_data=True)
    backbone.add_argument("--cache-dir", type=Path, metavar="DIR",
                          help="feature cache (default: DATA_DIR/.cache/features)")
    parser.set_defaults(run=_run_collect)


def _run_collect(args: argparse.Namespace, defaults: dict) -> int:
    from .core.head import load_head
    from .learn import collect
    from .learn.cache import BackboneSettings, FeatureCache, default_cache_dir
    from .learn.data import read_labels
    from .learn.rater import SimulatedRater, graspable_grids

    try:
        weights = tuple(float(w) for w in args.regimes.split(","))
    except ValueError:
        raise collect.CollectError(f"--regimes {args.regimes!r} is not HH,HM,HB numbers"
                                   ) from None
    data = data_preprocessing(args, defaults)
    options = collect.CollectOptions(args.sampler, args.split, args.pairs, args.seed,
                                     args.pool_size, weights, args.objectness_ratio,
                                     args.online_steps, args.online_lr, args.overlap_from,
                                     args.overlap)
    rater = None
    if args.simulate_from:
        if not args.pairs:
            raise collect.CollectError("--simulate-from needs --pairs N")
        labels = read_labels(args.simulate_from, data.grid, set(data.image_paths()))
        rater = SimulatedRater(graspable_grids(labels, data.grid), args.flip, args.seed)
    else:
        from .gui import check_interactive

        check_interactive()   # before the features are computed
    cache = FeatureCache(args.cache_dir or default_cache_dir(data), BackboneSettings(
        args.backbone, args.dtype, args.mode, args.input_size, args.device))
    initial = load_head(args.head) if args.head else None
    session = collect.start_session(data, cache, args.rater_id, options, initial, rater)
    if session.summary.resumed_from:
        print(f"{args.rater_id}: resuming at query_index {session.summary.resumed_from}")
    if rater is not None:
        summary = collect.run(session, rater.answer)
    else:
        from .gui import show
        from .gui.collector import CollectorWindow

        window = CollectorWindow(session, data)
        show()
        summary = window.session.summary
    print(f"{args.rater_id}: {summary.describe(rater is not None)} -> {data.preferences_path}")
    if rater is not None and rater.answered:
        print(f"{args.rater_id}: {rater.flipped} of {rater.answered} answers flipped "
              f"({100 * rater.flipped / rater.answered:.1f}%)")
    return 0


# -- serve -----------------------------------------------------------------------------------
def _add_serve(sub, defaults: dict) -> None:
    from .learn.sampling import SAMPLERS

    parser = sub.add_parser(
        "serve", help="collect pairwise preferences from many raters in their browsers",
        description="Serve the pairwise collector as a web page; print one secret URL per "
                    "rater. Every answer is appended to DATA_DIR/preferences_train.csv "
                    "(flushed) before the page gets the next pair; raters resume where "
                    "they stopped, across restarts.")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR")
    parser.add_argument("--raters", required=True, metavar="A,B,...",
                        help="who answers: one URL (and token) each")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default: %(default)s; any other warns)")
    parser.add_argument("--port", type=int, default=8080, help="0 = any free port "
                        "(default: %(default)s)")
    parser.add_argument("--sampler", choices=SAMPLERS, default="active",
                        help="active (paper 3.4) or uniform random pairs (default: %(default)s)")
    parser.add_argument("--split", choices=("train", "eval"), default="train",
                        help="images of the objects in this split (default: %(default)s)")
    parser.add_argument("--target", type=int, metavar="PAIRS",
                        help="answers wanted from each rater (default: no limit)")
    parser.add_argument("--overlap", type=int, default=0, metavar="N",
                        help="show each rater first N pairs other raters answered, for "
                             "agreement (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="sampler seed (each rater's "
                        "is derived from it and the rater id)")
    parser.add_argument("--head", help="start each online head from this head file")
    parser.add_argument("--new-tokens", action="store_true",
                        help="issue new tokens (and URLs) for these raters; old ones stop "
                             "working")
    backbone = parser.add_argument_group("backbone")
    add_backbone_options(backbone, defaults, preprocessing_from_data=True)
    backbone.add_argument("--cache-dir", type=Path, metavar="DIR",
                          help="feature cache (default: DATA_DIR/.cache/features)")
    parser.set_defaults(run=_run_serve)


def _run_serve(args: argparse.Namespace, defaults: dict) -> int:
    from .core.head import load_head
    from .gui import web
    from .learn import collect
    from .learn.cache import BackboneSettings, FeatureCache, default_cache_dir

    if not 0 <= args.port <= 65535:
        raise OptionError(f"--port {args.port}: not in 0..65535")
    names = web.parse_raters(args.raters)
    web.check_counts(args.target, args.overlap)   # before tokens are written for the raters
    data = data_preprocessing(args, defaults)
    cache = FeatureCache(args.cache_dir or default_cache_dir(data), BackboneSettings(
        args.backbone, args.dtype, args.mode, args.input_size, args.device))
    initial = load_head(args.head) if args.head else None
    options = collect.CollectOptions(args.sampler, args.split, seed=args.seed)
    tokens = web.load_tokens(data, names, args.new_tokens)
    collection = web.open_collection(data, cache, tokens, options, args.target, args.overlap,
                                     initial)
    try:
        web.serve(collection, args.host, args.port,
                  web.Painting(data, args.mode, args.input_size), warn=warn)
    finally:
        collection.close()
    for name, rater in collection.raters.items():
        print(f"{name}: {collection.answers(rater)} answers -> {data.preferences_path}")
    return 0


# -- paint -----------------------------------------------------------------------------------
def _add_paint(sub, defaults: dict) -> None:
    parser = sub.add_parser(
        "paint", help="paint graspable patches (GUI)",
        description="Mark each image's graspable patches; one row per patch goes to "
                    "DATA_DIR/affordance_eval_allobjects.csv when you move on. Resumable.")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR", help=DATA_DIR_HELP)
    parser.add_argument("--rater-id", required=True, metavar="NAME",
                        help="whose labels these are (the CSV's rater_id column)")
    parser.add_argument("--split", choices=("train", "eval", "all"), default="all",
                        help="images of these objects (default: %(default)s)")
    parser.add_argument("--mode", choices=("crop", "full"),
                        help="preprocessing whose patch grid is painted (default: recorded in "
                             f"DATA_DIR, else {defaults['mode']})")
    parser.add_argument("--input-size", type=int, help="model input side (default: recorded "
                        f"in DATA_DIR, else {defaults['input_size']})")
    parser.set_defaults(run=_run_paint)


def _run_paint(args: argparse.Namespace, defaults: dict) -> int:
    from .gui import check_interactive, show
    from .gui.painter import PainterWindow
    from .learn.collect import check_rater_id, split_images

    check_interactive()
    check_rater_id(args.rater_id, simulated=False)
    data = data_preprocessing(args, defaults)
    images = data.image_paths() if args.split == "all" else split_images(data, args.split)
    window = PainterWindow(data, args.rater_id, images, args.mode, args.input_size)
    show()
    print(f"{args.rater_id}: labels in {data.labels_path} (last image {window.image_path})")
    return 0


# -- import-umd ------------------------------------------------------------------------------
def _add_import_umd(sub, defaults: dict) -> None:
    parser = sub.add_parser(
        "import-umd", help="import UMD-i object folders with ground-truth patch labels",
        description="Copy UMD-i style <category>_<nn>/ folders into DATA_DIR (images, split, "
                    "patch labels of the primary grasp region, rater umd_gt). Importing into "
                    "an existing DATA_DIR adds objects; an id already there is an error.")
    parser.add_argument("source", type=Path, metavar="SRC",
                        help="folder of UMD-i <category>_<nn>/ object folders")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR",
                        help="data directory to create or add to")
    parser.add_argument("--split", required=True, choices=("train", "eval", "auto"),
                        help="split of every imported object, or auto: stratified by "
                             "category, about one third eval")
    parser.add_argument("--grid-size", type=int, default=defaults["input_size"],
                        metavar="PX", help="model input size the patch grid is for "
                                           "(default: %(default)s -> 16x16)")
    parser.add_argument("--mode", default=defaults["mode"], choices=("crop", "full"),
                        help="preprocessing the patch labels follow (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="auto split seed (default: %(default)s)")
    parser.set_defaults(run=_run_import_umd)


def _run_import_umd(args: argparse.Namespace, defaults: dict) -> int:
    from .learn.umd import import_umd

    report = import_umd(args.source, args.data_dir, args.split, args.mode, args.grid_size,
                        args.seed)
    print(report.summary())
    return 0


# -- import-images, import-bag ---------------------------------------------------------------
def _add_import_images(sub, defaults: dict) -> None:
    parser = sub.add_parser(
        "import-images", help="import a folder of photos, one sub-folder per object",
        description="Copy JPEG / PNG photos (any size; EXIF orientation kept) into DATA_DIR as "
                    "images/<category>_<id>_view<k>.jpg: each sub-folder of SRC is one object "
                    "instance, its photos the views. Prints and records (DATA_DIR/imports.csv) "
                    "where each image came from; all or nothing.")
    parser.add_argument("source", type=Path, metavar="SRC")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR")
    parser.add_argument("--split", choices=("train", "eval", "auto"), default="auto",
                        help="split of every object, or auto: stratified by category, about "
                             "one third eval (default: %(default)s)")
    parser.add_argument("--category", metavar="NAME",
                        help="object ids become NAME_<folder> (default: the folder names, "
                             "which must then be <category>_<id>)")
    parser.add_argument("--seed", type=int, default=0, help="auto split seed")
    parser.set_defaults(run=_run_import_images)


def _print_import(report: ImportReport) -> None:
    for source, image_path in report.mapping:
        print(f"{source} -> {image_path}")
    print(report.summary())


def _run_import_images(args: argparse.Namespace, defaults: dict) -> int:
    from .learn.data import DataDir
    from .learn.import_images import import_images

    # Photos bring no labels: the preprocessing only reads the labels already there.
    recorded = DataDir(args.data_dir).preprocessing() or {}
    _print_import(import_images(args.source, args.data_dir, args.split, args.category,
                                args.seed, recorded.get("mode", defaults["mode"]),
                                recorded.get("input_size", defaults["input_size"])))
    return 0


def _add_import_bag(sub, defaults: dict) -> None:
    from .rosbag.import_bag import DEFAULT_MIN_CHANGE

    parser = sub.add_parser(
        "import-bag", help="import the frames of a rosbag2 bag as views of one object id",
        description="Decode a bag's colour frames (sqlite3 or mcap, raw or compressed) into "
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
    parser.set_defaults(run=_run_import_bag)


def _run_import_bag(args: argparse.Namespace, defaults: dict) -> int:
    from .rosbag.import_bag import FrameChoice, import_bag

    data = data_preprocessing(args, defaults)
    choice = FrameChoice(args.start, args.end, args.every, args.max_frames, args.min_change)
    _print_import(import_bag(
        args.bag, data.root, args.object_id, args.split, image_topic=args.image_topic,
        depth_topic=args.depth_topic, camera_info_topic=args.camera_info_topic,
        labels_topic=args.labels_topic, choice=choice, depth_slop=args.depth_slop,
        mode=args.mode, input_size=args.input_size, max_pixels=defaults["max_pixels"]))
    return 0


# -- train -----------------------------------------------------------------------------------
def _add_train(sub, defaults: dict) -> None:
    from .learn.training import TrainConfig

    base = TrainConfig()
    parser = sub.add_parser(
        "train", help="train the scoring head on pairwise preferences",
        description="Bradley-Terry training of a fresh head on DATA_DIR's preferences (Adam, "
                    "shuffled pairs, best epoch on held-out pairs); features come from the "
                    "feature cache.")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR", help=DATA_DIR_HELP)
    parser.add_argument("--prefs", type=Path, metavar="CSV",
                        help="preferences CSV (default: DATA_DIR/preferences_train.csv)")
    parser.add_argument("--raters", metavar="A,B", help="only these raters' answers")
    parser.add_argument("--include-eval-objects", action="store_true",
                        help="also train on pairs of eval-split objects (left out by default, "
                             "so the eval split stays held out)")
    parser.add_argument("--kind", choices=("linear", "mlp"), default=base.kind,
                        help="head kind (default: %(default)s)")
    parser.add_argument("--hidden", type=int, default=base.hidden,
                        help="MLP hidden units (default: %(default)s)")
    parser.add_argument("-o", "--output", type=Path,
                        default=Path("results") / "pref_head.safetensors", metavar="HEAD",
                        help="head file to write (default: %(default)s)")
    parser.add_argument("--epochs", type=int, default=base.epochs,
                        help="passes over the training pairs (default: %(default)s)")
    parser.add_argument("--lr", type=float, default=base.lr,
                        help="Adam learning rate (default: %(default)s)")
    parser.add_argument("--batch-size", type=int, default=base.batch_size,
                        help="pairs per step (default: %(default)s)")
    parser.add_argument("--val-fraction", type=float, default=base.val_fraction,
                        help="held-out fraction of pairs (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=base.seed,
                        help="initialisation, shuffling and split seed (default: %(default)s)")
    parser.add_argument("--weight-decay", type=float, default=base.weight_decay,
                        help="Adam L2 penalty (default: %(default)s, the paper's)")
    parser.add_argument("--cache-dir", type=Path, metavar="DIR",
                        help="feature cache (default: DATA_DIR/.cache/features)")
    add_backbone_options(parser.add_argument_group("backbone"), defaults,
                         preprocessing_from_data=True)
    parser.set_defaults(run=_run_train)


def _run_train(args: argparse.Namespace, defaults: dict) -> int:
    from .core.head import save_head
    from .learn.cache import BackboneSettings, FeatureCache, default_cache_dir
    from .learn.data import some
    from .learn.training import SettingError, TrainConfig, train_data_dir

    try:
        config = TrainConfig(args.kind, args.hidden, args.epochs, args.lr, args.batch_size,
                             args.val_fraction, args.seed, args.weight_decay)
    except SettingError as exc:   # the options are named as the fields
        raise OptionError(f"--{exc.name.replace('_', '-')} {exc.value!r}: must be "
                          f"{exc.rule}") from None
    data = data_preprocessing(args, defaults)
    cache = FeatureCache(args.cache_dir or default_cache_dir(data), BackboneSettings(
        args.backbone, args.dtype, args.mode, args.input_size, args.device))
    raters = set(args.raters.split(",")) if args.raters else None
    head, summary = train_data_dir(data, cache, config, raters, args.prefs,
                                   include_eval=args.include_eval_objects)
    if summary["eval_pairs_left_out"]:
        objects = summary["eval_objects_left_out"]
        warn(f"left out {summary['eval_pairs_left_out']} pair(s) on {len(objects)} eval "
             f"object(s) ({some(objects)}) so the eval split stays held out; "
             "--include-eval-objects trains on them")
    path = save_head(head, args.output)
    val = summary["val_accuracy"]
    print(f"{config.kind} head on {summary['n_pairs']} pairs ({summary['n_val']} held out) of "
          f"{', '.join(summary['raters'])}: best epoch {summary['best_epoch']}/{config.epochs}"
          + (f", val accuracy {val:.3f}, val BT loss {summary['val_loss']:.3f}"
             if val is not None else "") + f" -> {path}")
    return 0


# -- evaluate --------------------------------------------------------------------------------
def _add_evaluate(sub, defaults: dict) -> None:
    parser = sub.add_parser(
        "evaluate", help="tables 1-2: head vs DINO-norm baseline, agreement, panels",
        description="Pairwise accuracy and BT loss on the preferences; per split score gap, "
                    "top-5/10 precision and AUROC on the patch labels; inter-rater agreement. "
                    "The backbone and preprocessing are the head's.")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR", help=DATA_DIR_HELP)
    parser.add_argument("--head", type=Path, required=True, metavar="HEAD",
                        help="safetensors head file to evaluate")
    parser.add_argument("--json", type=Path, metavar="OUT.json", help="write the report")
    parser.add_argument("--vis", type=Path, metavar="DIR",
                        help="write RGB | baseline | head panels and composite.png")
    parser.add_argument("--prefs", type=Path, metavar="CSV",
                        help="preferences CSV (default: DATA_DIR/preferences_train.csv)")
    parser.add_argument("--raters", metavar="A,B", help="only these raters' answers")
    parser.add_argument("--device", default=defaults["device"],
                        help="auto|cpu|cuda[:N] (default: %(default)s)")
    parser.add_argument("--dtype", choices=("auto", "float32", "bfloat16", "float16"),
                        help="backbone dtype (default: the one the head was trained with)")
    parser.add_argument("--cache-dir", type=Path, metavar="DIR",
                        help="feature cache (default: DATA_DIR/.cache/features)")
    parser.set_defaults(run=_run_evaluate)


def _run_evaluate(args: argparse.Namespace, defaults: dict) -> int:
    from .core.head import load_head
    from .core.pipeline import GraspSettings
    from .learn import evaluation
    from .learn.cache import BackboneSettings, FeatureCache, default_cache_dir
    from .learn.data import DataDir

    check_writable("--json", args.json)
    check_writable("--vis", args.vis, directory=True)
    head = load_head(args.head)
    info = head.info
    data = DataDir(args.data_dir, info.grid)
    data.check_preprocessing(info.mode, info.input_size)
    dtype = args.dtype or info.training.get("dtype") or defaults["dtype"]
    cache = FeatureCache(args.cache_dir or default_cache_dir(data), BackboneSettings(
        info.backbone, dtype, info.mode, info.input_size, args.device))
    raters = set(args.raters.split(",")) if args.raters else None
    result = evaluation.evaluate_data_dir(data, cache, head, args.prefs, raters,
                                          settings=GraspSettings.from_settings(defaults))
    print(evaluation.format_report(result.report))
    for line in evaluation.check_warnings(result.report):   # also on stderr, to be seen
        warn(line)
    if args.json:
        print(f"report -> {evaluation.write_json(args.json, result.report)}")
    if args.vis:
        written = evaluation.write_panels(data, result.splits, result.features, head,
                                          args.vis, result.per_image, defaults["top_k"],
                                          defaults["min_separation"])
        print(f"{len(written)} figures -> {args.vis}")
    return 0


# -- node ------------------------------------------------------------------------------------
def _add_node(sub, defaults: dict) -> None:
    parser = sub.add_parser(
        "node", help="run the ROS 2 node (what ros2 run affordance node starts)",
        description="Run the affordance node until Ctrl-C. Parameters default to "
                    "config/affordance.yaml; ROS arguments follow --ros-args, e.g. "
                    "--ros-args -r image:=/camera/color/image_raw -p head:=head.safetensors "
                    "--params-file affordance.yaml")
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        metavar="ARG", help="remaps (-r), parameters (-p), --params-file")
    parser.set_defaults(run=_run_node)


def _run_node(args: argparse.Namespace, defaults: dict) -> int:
    from .ros.node import main as node_main

    return node_main(["affordance node", "--ros-args", *args.ros_args])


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
    parser.add_argument("--labels-topic", help="mono8 (or 8UC1) ground-truth masks (255 = "
                        "graspable): "
                        "report top-5/10 precision, score gap, AUROC")
    parser.add_argument("--depth-slop", type=float, default=defaults["depth_slop"],
                        help="max stamp difference to pair depth / labels (s)")
    parser.add_argument("--parts", type=Path, metavar="PARTS.json",
                        help="ground-truth geometry of the graspable parts per frame: score "
                             "each frame's best 3D grasp against it (default: "
                             "IN_BAG/parts.json when there is one)")
    parser.add_argument("--report", type=Path, metavar="R.md", help="Markdown report")
    parser.add_argument("--json", type=Path, metavar="R.json", help="JSON report")
    parser.add_argument("--png-dir", type=Path, metavar="DIR", help="panel PNG per frame")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    add_pipeline_options(parser, defaults)
    parser.set_defaults(run=_run_replay)


def check_writable(option: str, path: Path | None, directory: bool = False) -> None:
    """Refuse now, naming the option, an output that could only fail after all the work (a
    whole bag replayed, a data directory evaluated): a file must not be an existing directory,
    and the nearest existing ancestor of the directory it goes in (``path`` itself when
    ``directory``; missing ones are made) must be a directory a file can be made in."""
    import tempfile

    if path is None:
        return
    if not directory and path.is_dir():
        raise OptionError(f"{option} {path}: is a directory")
    where = path if directory else path.parent
    while not where.exists() and where != where.parent:
        where = where.parent
    if not where.is_dir():
        raise OptionError(f"{option} {path}: {where} is not a directory")
    try:  # a probe, not os.access: root passes access() where making a file fails
        tempfile.TemporaryFile(dir=where).close()
    except OSError:
        raise OptionError(f"{option} {path}: {where} is not writable") from None


def _run_replay(args: argparse.Namespace, defaults: dict) -> int:
    from .core.pipeline import build_pipeline
    from .learn.metrics import GRASP_METRICS, format_metric
    from .learn.parts import PARTS_FILE, read_parts
    from .rosbag import bags

    with bags.open_bag(args.bag) as reader:  # a bad bag fails before the model loads
        bags.choose_topics(bags.topic_types(reader), args.image_topic, args.depth_topic,
                           args.camera_info_topic, args.labels_topic)
    beside = args.bag / PARTS_FILE
    parts_path = args.parts or (beside if beside.is_file() else None)
    parts = read_parts(parts_path) if parts_path else None
    if parts is not None and not args.depth_topic:
        warn(f"{parts_path}: without --depth-topic the grasps are 2D; none is scored")
    if args.output.exists():
        raise bags.BagError(f"{args.output} exists already; remove it or choose another output")
    check_writable("--report", args.report)
    check_writable("--json", args.json)
    check_writable("--png-dir", args.png_dir, directory=True)
    pipeline = build_pipeline(pipeline_settings(args, defaults), warn)
    print(f"backbone: {pipeline.backbone.describe()}; scorer: {pipeline.scorer_name()}")
    result = bags.replay(args.bag, args.output, pipeline, image_topic=args.image_topic,
                         depth_topic=args.depth_topic, camera_info_topic=args.camera_info_topic,
                         labels_topic=args.labels_topic, storage=args.storage,
                         depth_slop=args.depth_slop, max_pixels=defaults["max_pixels"],
                         png_dir=args.png_dir, parts=parts)
    bags.write_report(result, args.report, args.json)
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
    from .rosbag import bags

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
    from .rosbag import bags

    counts = bags.record(args.output, args.topics, args.duration, args.storage)
    print(f"{args.output}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 0


COMMANDS: list[Callable] = [_add_heatmap, _add_backbone, _add_collect, _add_serve, _add_paint,
                            _add_import_umd, _add_train, _add_evaluate,
                            _add_import_images, _add_import_bag,
                            _add_node, _add_replay, _add_play, _add_record]


def build_parser(defaults: dict) -> argparse.ArgumentParser:
    """The ``affordance`` parser with every subcommand, option defaults from ``defaults``."""
    parser = argparse.ArgumentParser(prog="affordance", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                help="one of these (COMMAND --help for its options)")
    for add in COMMANDS:
        add(sub, defaults)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        defaults = load_defaults()
    except ConfigError as exc:
        print(f"affordance: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    args = build_parser(defaults).parse_args(argv)
    try:
        return args.run(args, defaults)
    except (AffordanceError, OSError) as exc:  # one line, never a traceback
        print(f"affordance {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"affordance {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
