"""The affordance command: grasp affordance heatmaps from DINOv2 and human preferences.

Every subcommand takes its defaults from ``config/affordance.yaml`` and turns every
:class:`~affordance_ros.errors.AffordanceError` (and OSError) into one line on stderr and exit
status 2. Only the chosen subcommand's options are built, and each command imports what it
runs inside its run function, so ``affordance --help`` or ``affordance record`` never load
torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from ..config import ConfigError, load_defaults
from ..errors import AffordanceError
from .options import EXIT_USAGE


@dataclass(frozen=True)
class Command:
    """A subcommand: its name, its one-line help, and the module of ``cli`` that holds its
    ``add_<name>(parser, defaults)`` and ``run_<name>(args, defaults)``."""

    name: str
    help: str
    module: str

    def add_arguments(self, parser: argparse.ArgumentParser, defaults: dict) -> None:
        module = importlib.import_module(f"{__name__}.{self.module}")
        getattr(module, f"add_{self.name.replace('-', '_')}")(parser, defaults)


COMMANDS: tuple[Command, ...] = (
    Command('heatmap', "heatmap PNGs for image files", 'frames'),
    Command('backbone', "prepare or inspect the backbone", 'frames'),
    Command('collect', "collect pairwise preferences (GUI, or a simulated rater)", 'learning'),
    Command('serve', "collect pairwise preferences from many raters in their browsers", 'learning'),
    Command('paint', "paint graspable patches (GUI)", 'learning'),
    Command('import-umd', "import UMD-i object folders with ground-truth patch labels", 'imports'),
    Command('train', "train the scoring head on pairwise preferences", 'learning'),
    Command('evaluate', "tables 1-2: head vs DINO-norm baseline, agreement, panels", 'learning'),
    Command('crossval', "object-level k-fold cross-validation of head kinds, with intervals",
            'learning'),
    Command('import-images', "import a folder of photos, one sub-folder per object", 'imports'),
    Command('import-bag', "import the frames of a rosbag2 bag as views of one object id", 'bags'),
    Command('node', "run the ROS 2 node (what ros2 run affordance node starts)", 'frames'),
    Command('replay', "run a rosbag2 bag through the node's frame path, offline", 'bags'),
    Command('play', "publish a bag's messages over DDS (ros2 bag play)", 'bags'),
    Command('record', "write topics arriving over DDS to a bag (ros2 bag record)", 'bags'),
    Command('bag-reindex', "rebuild a killed recording's bag (ros2 bag reindex)", 'bags'),
)


def build_parser(defaults: dict, only: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``affordance`` parser, option defaults from ``defaults``; the options of the
    commands named in ``only`` (all of them when None), each command listed with its help."""
    parser = argparse.ArgumentParser(prog="affordance", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                help="one of these (COMMAND --help for its options)")
    for command in COMMANDS:
        # No abbreviations: `train --head mlp` would otherwise be --head-kind, where every
        # other command's --head is a head file.
        command_parser = sub.add_parser(command.name, help=command.help, allow_abbrev=False)
        if only is None or command.name in only:
            command.add_arguments(command_parser, defaults)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        defaults = load_defaults()
    except ConfigError as exc:
        print(f"affordance: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    chosen = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(defaults, only=[chosen] if chosen else []).parse_args(argv)
    try:
        return args.run(args, defaults)
    except (AffordanceError, OSError) as exc:  # one line, never a traceback
        print(f"affordance {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"affordance {args.command}: interrupted", file=sys.stderr)
        return 130
