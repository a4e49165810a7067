"""The node's parameters: declared from :data:`~affordance_ros.config.PARAMETERS` with ROS
descriptors, checked beyond what a descriptor can say, and the run-time changes applied.

Kept out of the node class so it reads as its lifecycle; every function here takes the
node (an rclpy ``Node``) or plain values, and none creates a ROS entity.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..config import PARAMETERS, ParamSpec, load_defaults
from ..core.pipeline import Pipeline, PipelineSettings
from ..core.tasks import check_task
from ..errors import AffordanceError
from ..learn.dataimport import check_object_id
from ..learn.records import DataError
from .transport import QOS_OVERRIDES_PREFIX


class NodeError(AffordanceError, ValueError):
    """A node setting that cannot work (bad choice value, unusable parameter)."""


def parse_tasks(text: str) -> list[str]:
    """The ``tasks`` parameter as task names (empty: every task of the head file); a task
    name (core.tasks: lower-case letters, digits, _) is always a topic token
    (``~/<task>/heatmap``), anything else is a NodeError."""
    tasks = [task.strip() for task in text.split(",") if task.strip()]
    try:
        return [check_task(task, "parameter tasks:") for task in tasks]
    except ValueError as exc:
        raise NodeError(str(exc)) from None


def parameter_problem(name: str, value: Any) -> str | None:
    """What is wrong with ``value`` for the node parameter ``name`` beyond what its ROS
    descriptor says (choices, an integer step, an object id's form), in one line; None if
    nothing. Checked at configure and on every set."""
    try:
        PARAMETERS[name].check(value)
        if name == "snapshot_object_id":
            check_object_id(value, "snapshot_object_id")
        if name == "tasks":
            parse_tasks(value)
    except (DataError, NodeError) as exc:
        return str(exc)
    except ValueError as exc:
        return f"parameter {name}: {exc}"
    return None


def descriptor(name: str, spec: ParamSpec) -> ParameterDescriptor:
    """The ROS descriptor of a parameter: description (with choices), range, read-only."""
    text = spec.description
    if spec.choices:
        text += f" (one of: {', '.join(spec.choices)})"
    result = ParameterDescriptor(name=name, description=text, read_only=spec.read_only)
    if spec.low is not None:
        if spec.kind is int:
            result.integer_range = [IntegerRange(from_value=int(spec.low),
                                                 to_value=int(spec.high),
                                                 step=int(spec.step))]
        else:
            result.floating_point_range = [FloatingPointRange(from_value=float(spec.low),
                                                              to_value=float(spec.high),
                                                              step=float(spec.step))]
    return result


def declare_parameters(node: Node) -> None:
    """Declare every node parameter with its default from ``config/affordance.yaml``, and
    warn about given ones the node does not have (:func:`warn_unknown_parameters`)."""
    defaults = load_defaults()
    for name, spec in PARAMETERS.items():
        # `depth_slop: 0` in a params file (or `-p min_separation:=5`) is an integer, which
        # rclpy refuses for a double: it is taken as the float it means. (Overrides have
        # no public getter in rclpy; a test pins this.)
        given = node._parameter_overrides.get(name)
        if spec.kind is float and given is not None and \
                given.type_ == Parameter.Type.INTEGER:
            node.declare_parameter(name, float(given.value), descriptor(name, spec),
                                   ignore_override=True)
            continue
        node.declare_parameter(name, defaults[name], descriptor(name, spec))
    warn_unknown_parameters(node)


def warn_unknown_parameters(node: Node) -> None:
    """rclpy ignores a given parameter (-p, --params-file) that the node does not declare:
    name it, with the closest parameter there is (``-p topk:=10`` -> top_k)."""
    for name in sorted(n for n in node._parameter_overrides
                       if not node.has_parameter(n) and not n.startswith(QOS_OVERRIDES_PREFIX)):
        close = difflib.get_close_matches(name, PARAMETERS, n=1)
        hint = f"did you mean {close[0]}?" if close else \
            "`affordance node --help` lists the parameters"
        node.get_logger().warning(f"unknown parameter {name} ignored; {hint}")


def checked_settings(node: Node) -> dict[str, Any]:
    """Every node parameter's value now; NodeError naming the first that cannot work."""
    settings = {name: node.get_parameter(name).value for name in PARAMETERS}
    for name, value in settings.items():
        if problem := parameter_problem(name, value):
            raise NodeError(problem)
    return settings


@dataclass
class FrameSettings:
    """The settings the frame path reads on every frame, outside the pipeline."""

    publish_overlay: bool
    max_pixels: int
    depth_slop: float
    compressed: bool
    use_depth: bool

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> FrameSettings:
        return cls(bool(settings["publish_overlay"]), int(settings["max_pixels"]),
                   float(settings["depth_slop"]), bool(settings["use_compressed"]),
                   bool(settings["use_depth"]))

    def apply(self, changes: Mapping[str, Any], pipeline: Pipeline | None) -> None:
        """A run-time parameter change: to these settings and to the pipeline (None while
        unconfigured: it is built from the parameters at configure)."""
        if "publish_overlay" in changes:
            self.publish_overlay = bool(changes["publish_overlay"])
        if "max_pixels" in changes:
            self.max_pixels = int(changes["max_pixels"])
        if "depth_slop" in changes:
            self.depth_slop = float(changes["depth_slop"])
        if pipeline is not None and any(name in changes
                                        for name in PipelineSettings.PARAMETER_NAMES):
            # one new value, swapped whole: the next frame's finish reads it
            pipeline.settings = pipeline.settings.changed(changes)
