"""The import commands' options (cli.imports): import-umd and import-images parse to their
runs, with the defaults of config/affordance.yaml (their imports: test/learn)."""

from __future__ import annotations

from pathlib import Path

from affordance_ros import cli
from affordance_ros.cli import imports
from affordance_ros.config import load_defaults


def _parse(argv: list[str]):
    return cli.build_parser(load_defaults(), only=[argv[0]]).parse_args(argv)


def test_import_umd_options():
    defaults = load_defaults()
    args = _parse(["import-umd", "src", "data", "--split", "auto", "--affordance",
                   "wrap-grasp"])
    assert args.run is imports.run_import_umd
    assert (args.source, args.data_dir, args.split) == (Path("src"), Path("data"), "auto")
    assert args.affordance == "wrap_grasp"   # the command line's dash, the task's underscore
    assert (args.grid_size, args.mode, args.seed) == (defaults["input_size"], defaults["mode"],
                                                     0)
    assert not args.only_with_affordance


def test_import_images_options():
    args = _parse(["import-images", "photos", "data", "--category", "mug"])
    assert args.run is imports.run_import_images
    assert (args.source, args.data_dir, args.split, args.category, args.seed) == \
        (Path("photos"), Path("data"), "auto", "mug", 0)
