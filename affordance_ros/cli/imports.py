"""The commands that bring images into a data directory: import-umd (UMD-i object folders
with their labels) and import-images (photos, one sub-folder per object); import-bag, a
bag's frames, is with the other bag commands (:mod:`.bags`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .options import print_import


def add_import_umd(parser: argparse.ArgumentParser, defaults: dict) -> None:
    from ..learn.umd import AFFORDANCE_CHOICES

    parser.description = (
        "Copy UMD-i style <category>_<nn>/ folders into DATA_DIR (images, split, "
        "patch labels of one affordance, rater umd_gt; DATA_DIR is that task's). "
        "Importing into an existing DATA_DIR adds objects; an id already there, "
        "or a DATA_DIR of another task, is an error.")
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
    parser.add_argument("--affordance", default=AFFORDANCE_CHOICES[0],
                        choices=AFFORDANCE_CHOICES, type=lambda name: name.replace("-", "_"),
                        help="positive region: a label_rank channel's rank-1 region, or "
                             "graspable: grasp rank 1, else wrap-grasp rank 1 (default: "
                             "%(default)s)")
    parser.add_argument("--only-with-affordance", action="store_true",
                        help="skip the objects without the affordance (default: import them "
                             "with all-negative labels; graspable always skips them)")
    parser.set_defaults(run=run_import_umd)


def run_import_umd(args: argparse.Namespace, defaults: dict) -> int:
    from ..learn.umd import import_umd

    report = import_umd(args.source, args.data_dir, args.split, args.mode, args.grid_size,
                        args.seed, affordance=args.affordance,
                        only_with_affordance=args.only_with_affordance)
    print(report.summary())
    return 0


def add_import_images(parser: argparse.ArgumentParser, defaults: dict) -> None:
    parser.description = (
        "Copy JPEG / PNG photos (up to max_pixels, as the node; EXIF orientation kept) "
        "into DATA_DIR as "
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
    parser.set_defaults(run=run_import_images)


def run_import_images(args: argparse.Namespace, defaults: dict) -> int:
    from ..learn.datadir import DataDir
    from ..learn.import_images import import_images

    # Photos bring no labels: the preprocessing only reads the labels already there.
    recorded = DataDir(args.data_dir).preprocessing() or {}
    print_import(import_images(args.source, args.data_dir, args.split, args.category,
                                args.seed, recorded.get("mode", defaults["mode"]),
                                recorded.get("input_size", defaults["input_size"]),
                                max_pixels=defaults["max_pixels"]))
    return 0
