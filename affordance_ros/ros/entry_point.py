"""``ros2 run affordance node`` and ``affordance node``: arguments checked, the node spun
until Ctrl-C or a lifecycle ``shutdown``, every thread joined on the way out.

Bad arguments (a missing or broken params file, a malformed remap or parameter rule) and a
node that cannot start are one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import re
import sys
from itertools import pairwise
from pathlib import Path

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.utilities import remove_ros_args

from ..config import ConfigError, load_defaults, parameters_help
from ..errors import AffordanceError
from .node import AffordanceNode
from .params import NodeError
from .transport import use_large_frame_transport

RCLError = _rclpy.RCLError

USAGE = """usage: {prog} [-h] [--ros-args [-r FROM:=TO] [-p NAME:=VALUE] [--params-file FILE]]

Run the affordance node until Ctrl-C: camera frames on `image` in; ~/heatmap, ~/overlay,
~/top_k, ~/top_k_poses, ~/grasps, ~/grasp_markers and /diagnostics out. A lifecycle node:
with autostart (the default) it configures and activates at start, with -p autostart:=false
it waits for lifecycle_msgs/srv/ChangeState on ~/change_state. Later ROS arguments override
earlier ones, so put --params-file before -p.
"""


def wants_help(argv: list[str]) -> bool:
    """``-h`` or ``--help`` among the arguments before any ROS arguments."""
    own = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    return "-h" in own or "--help" in own


def ros_arguments_problem(argv: list[str]) -> str | None:
    """What is wrong with the ROS arguments, in one line, or None. A ``--params-file`` that
    is missing or a directory is said plainly (rcl says "Error opening YAML file" or "Error
    parsing a event near line 0"); the rest is rcl's own parse, run before ``rclpy.init``,
    which would log a second line."""
    for flag, path in pairwise(argv):
        if flag == "--params-file":
            if Path(path).is_dir():
                return f"--params-file {path}: is a directory"
            if not Path(path).is_file():
                return f"--params-file {path}: no such file"
    try:
        remove_ros_args(argv)
    except RCLError as exc:
        return rcl_problem(exc)
    return None


def rcl_problem(exc: Exception) -> str:
    """An rcl error as one line, without rcl's prefixes and its C source locations."""
    text = re.sub(r",? at /\S+:\d+", "", str(exc))
    text = re.sub(r"^(failed to initialize rcl|Failed to parse ROS arguments): ", "", text)
    return " ".join(text.split())


def main(argv: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or its shutdown transition; ``argv`` as ``sys.argv`` (ROS
    arguments after --ros-args). ``--help`` lists the parameters."""
    argv = sys.argv if argv is None else argv
    if wants_help(argv):
        try:
            print(USAGE.format(prog=Path(argv[0]).name) + "\n" + parameters_help(load_defaults()))
        except ConfigError as exc:
            print(f"affordance node: error: {exc}", file=sys.stderr)
            return 2
        return 0
    node = None
    try:
        if problem := ros_arguments_problem(argv):
            raise NodeError(problem)
        profile = use_large_frame_transport()
        try:
            rclpy.init(args=argv)
        except RCLError as exc:
            raise NodeError(rcl_problem(exc)) from None
        node = AffordanceNode()
        node.get_logger().info(f"Fast DDS profile: {profile or 'the one set by the user'}")
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok() and not node.finalized:
            executor.spin_once(timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (AffordanceError, ParameterException) as exc:  # one line, never a traceback
        print(f"affordance node: error: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
