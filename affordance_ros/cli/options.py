"""Options and checks shared by the commands, each defined once (defaults from
``config/affordance.yaml``, ranges from :data:`affordance_ros.config.PARAMETERS`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from ..config import PARAMETERS
from ..errors import AffordanceError

if TYPE_CHECKING:
    from ..learn.cache import BackboneSettings
    from ..learn.datadir import DataDir
    from ..learn.dataimport import ImportReport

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
    group.add_argument("--engine", default=defaults["engine"],
                       choices=PARAMETERS["engine"].choices,
                       help="where the backbone forward runs (default: %(default)s)")
    group.add_argument("--dtype", default=defaults["dtype"],
                       choices=PARAMETERS["dtype"].choices,
                       help="backbone precision (default: %(default)s)")
    recorded = " (default: recorded in DATA_DIR, else %s)" if preprocessing_from_data else \
        " (default: %s)"
    group.add_argument("--mode", default=None if preprocessing_from_data else defaults["mode"],
                       choices=("crop", "full"), help="preprocessing" + recorded % defaults["mode"])
    group.add_argument("--input-size", type=int,
                       default=None if preprocessing_from_data else defaults["input_size"],
                       help="model input side, multiple of 14" +
                       recorded % defaults["input_size"])


def backbone_settings(args: argparse.Namespace) -> BackboneSettings:
    """What the backbone options (:func:`add_backbone_options`) make of the features: the
    feature cache's key, built in one place so no command drops an option."""
    from ..learn.cache import BackboneSettings

    return BackboneSettings(args.backbone, args.dtype, args.mode, args.input_size, args.device,
                            args.engine)


def data_preprocessing(args: argparse.Namespace, defaults: dict) -> DataDir:
    """The DataDir of ``args.data_dir`` for --mode/--input-size, defaulting to the recorded
    preprocessing, then the config; an explicit one that contradicts the record is refused."""
    from ..learn.datadir import DataDir, grid_for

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
    group.add_argument("--head", default=defaults["head"], metavar="HEAD",
                       help="safetensors head file, or 'baseline' for the DINO-norm baseline "
                            f"only (default: {defaults['head'] or 'the shipped head'})")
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
    group.add_argument("--depth-min", type=float, default=defaults["depth_min"], metavar="M",
                       help="nearer depths count as none, m (default: %(default)s)")
    group.add_argument("--depth-max", type=float, default=defaults["depth_max"], metavar="M",
                       help="farther depths count as none, m (default: %(default)s)")


def pipeline_settings(args: argparse.Namespace, defaults: dict) -> dict:
    """The parameter dict ``build_pipeline`` takes, from parsed options over the defaults;
    each option is checked against the node parameter's range, so ``--top-k 0`` is refused
    rather than silently used."""
    options = {"backbone": args.backbone, "head": args.head, "device": args.device,
               "engine": args.engine, "dtype": args.dtype, "mode": args.mode,
               "input_size": args.input_size,
               "top_k": args.top_k, "min_separation": args.min_separation,
               "refine_radius": args.refine_radius, "gripper_max_width": args.gripper_max_width,
               "grasp_margin": args.grasp_margin, "depth_min": args.depth_min,
               "depth_max": args.depth_max}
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


def add_cache_option(group: argparse._ActionsContainer) -> None:
    """``--cache-dir``: where the backbone features of a data directory's images are kept."""
    group.add_argument("--cache-dir", type=Path, metavar="DIR",
                       help="feature cache (default: DATA_DIR/.cache/features)")


def print_import(report: ImportReport) -> None:
    """Where each imported image came from, then the import's summary."""
    for source, image_path in report.mapping:
        print(f"{source} -> {image_path}")
    print(report.summary())
