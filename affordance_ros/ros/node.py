"""The rclpy node ``affordance``: a camera topic in, a heatmap and top-K grasp points out.

A thin shell over :mod:`affordance_ros.ros.frames` (the frame path the bag replay also runs):
parameters, QoS, publishers, subscriptions, the hot swap and diagnostics. Its threads are a
:class:`~affordance_ros.ros.scheduler.FrameScheduler`: subscriptions hand it the newest
message; model workers (two on a CPU with a bfloat16 forward, else one:
:mod:`affordance_ros.ros.workers`) decode it and run the backbone and the head; an output
thread builds and publishes the messages, so a slow model drops stale frames (counted)
instead of building a backlog. Every torch call of the node (loading the model, the dtype
probe, each forward, loading a hot-swapped head) runs on a model worker, whose torch threads
are its share of the cores. The core count is torch's default (set OMP_NUM_THREADS to change
it). ``~/snapshot`` writes the newest frame into a data directory on a thread of its own
(:meth:`AffordanceNode._on_snapshot`), so neither the executor nor a model worker waits on
the disk.
"""

from __future__ import annotations

import difflib
import functools
import os
import re
import sys
import time
from collections.abc import Callable, MutableMapping
from concurrent.futures import ThreadPoolExecutor
from itertools import pairwise
from pathlib import Path
from typing import Any

import builtin_interfaces.msg
import geometry_msgs.msg
import numpy as np
import rclpy
import sensor_msgs.msg
import std_msgs.msg
import torch
import visualization_msgs.msg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSPolicyKind,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.task import Future
from rclpy.utilities import remove_ros_args
from std_srvs.srv import Trigger

from ..config import (
    NODE_NAME,
    PARAMETERS,
    ConfigError,
    ParamSpec,
    config_file,
    load_defaults,
    parameters_help,
)
from ..core.backbone import candidate_dtype, resolve_device
from ..core.encodings import EncodingError
from ..core.head import Head, HeadError, load_head
from ..core.pipeline import Pipeline, build_pipeline
from ..core.tasks import check_task
from ..errors import AffordanceError
from ..learn.data import DataError
from ..learn.dataimport import check_object_id
from . import frames
from .diagnostics import FrameStats
from .frames import (
    DepthBuffer,
    Frame,
    attach_depth,
    intrinsics_from_info,
    stamp_seconds,
)
from .messages import OUTPUT_TYPES, MessageTypes, task_outputs
from .scheduler import FrameScheduler, SchedulerError, Stages
from .snapshot import write_snapshot
from .workers import WorkerPlan, pin_current_thread, plan_workers, process_cpus

WARN_THROTTLE_S = 5.0
#: torch's thread count when this module loaded (OMP_NUM_THREADS, else the cores): what a
#: node shares out among its workers, even after another node in the process changed it.
TORCH_THREADS = torch.get_num_threads()
OUTPUT_DEPTH = 2
#: Input queue depth. The node's own scheduler keeps only the newest frame (and counts what
#: it drops); a depth of 1 let the middleware replace a frame unseen and uncounted whenever
#: the executor thread stalled for one frame period on a busy CPU (test_node_transport).
INPUT_DEPTH = 3
WARM_UP_FORWARDS = 2
PUBLISHER_POLL_S = 0.25  # image_reliability auto: how often to look for a first publisher
LARGE_FRAMES_PROFILE = "fastdds_large_frames.xml"
#: Where Fast DDS looks for XML profiles: the variables (2.x reads the first, 3.x the second)
#: and the working directory.
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
FASTDDS_CWD_PROFILE = "DEFAULT_FASTRTPS_PROFILES.xml"
DEPTH_RING = 8
_RELIABILITY = {"best_effort": ReliabilityPolicy.BEST_EFFORT,
                "reliable": ReliabilityPolicy.RELIABLE}
_OUTPUT_CLASSES = {"sensor_msgs/msg/Image": sensor_msgs.msg.Image,
                   "sensor_msgs/msg/PointCloud2": sensor_msgs.msg.PointCloud2,
                   "geometry_msgs/msg/PoseArray": geometry_msgs.msg.PoseArray,
                   "visualization_msgs/msg/MarkerArray": visualization_msgs.msg.MarkerArray}


RCLError = _rclpy.RCLError


def parse_tasks(text: str) -> list[str]:
    """The ``tasks`` parameter as task names (empty: every task of the head file); a task
    name (core.tasks: lower-case letters, digits, _) is always a topic token
    (``~/<task>/heatmap``), anything else is a NodeError."""
    tasks = [task.strip() for task in text.split(",") if task.strip()]
    try:
        return [check_task(task, "parameter tasks:") for task in tasks]
    except ValueError as exc:
        raise NodeError(str(exc)) from None


def matched_reliability(publishers: list[Any]) -> ReliabilityPolicy | None:
    """The subscription reliability that matches every publisher (TopicEndpointInfo): reliable
    only if all of them are; None while there are none."""
    if not publishers:
        return None
    reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers)
    return ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT


def use_large_frame_transport(environ: MutableMapping[str, str] = os.environ) -> str | None:
    """Point this process's Fast DDS at config/fastdds_large_frames.xml unless the user chose
    a profile (a variable or ./DEFAULT_FASTRTPS_PROFILES.xml): the file, or None. With Fast
    DDS's defaults a camera frame larger than the sender's 512 KiB shared-memory segment is
    lost by a best-effort reader most of the time; the profile has the node's readers take
    frames over UDP into a large receive buffer, whatever the camera driver's settings.
    Read when the first node creates the process's participant, so set before that."""
    if any(environ.get(name) for name in PROFILE_VARIABLES) or \
            Path(FASTDDS_CWD_PROFILE).is_file():
        return None
    path = str(config_file(LARGE_FRAMES_PROFILE))
    environ[PROFILE_VARIABLES[0]] = path
    return path


class NodeError(AffordanceError, ValueError):
    """A node setting that cannot work (bad choice value, unusable parameter)."""


def parameter_problem(name: str, value: Any) -> str | None:
    """What is wrong with ``value`` for the node parameter ``name`` beyond what its ROS
    descriptor says (choices, an integer step, an object id's form), in one line; None if
    nothing. Checked at start-up and on every set."""
    try:
        PARAMETERS[name].check(value)
        if name == "snapshot_object_id":
            check_object_id(value, "snapshot_object_id")
    except DataError as exc:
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


class AffordanceNode(Node):
    """Parameters, QoS, the newest-frame model workers, outputs and diagnostics."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        defaults = load_defaults()
        for name, spec in PARAMETERS.items():
            # `depth_slop: 0` in a params file (or `-p min_separation:=5`) is an integer, which
            # rclpy refuses for a double: it is taken as the float it means. (Overrides have
            # no public getter in rclpy; a test pins this.)
            given = self._parameter_overrides.get(name)
            if spec.kind is float and given is not None and \
                    given.type_ == Parameter.Type.INTEGER:
                self.declare_parameter(name, float(given.value), descriptor(name, spec),
                                       ignore_override=True)
                continue
            self.declare_parameter(name, defaults[name], descriptor(name, spec))
        self._warn_unknown_parameters()
        settings = {name: self.get_parameter(name).value for name in PARAMETERS}
        for name in PARAMETERS:
            if problem := parameter_problem(name, settings[name]):
                raise NodeError(problem)
        if not settings["head"]:
            self._warn_baseline()
        self._threads_before = torch.get_num_threads()
        device = resolve_device(settings["device"])
        # Planned before any torch work (every pool must fit the cores), so from the dtype
        # asked for: auto counts as bfloat16 where it is native, unless the probe refuses it.
        bfloat16 = candidate_dtype(settings["dtype"], device, settings["engine"]) == "bfloat16"
        try:
            self.workers: WorkerPlan = plan_workers(
                int(settings["model_workers"]), device, TORCH_THREADS, process_cpus(),
                bfloat16)
        except ValueError as exc:
            raise NodeError(str(exc)) from exc
        if self.workers.oversubscribes(device, TORCH_THREADS):
            self.get_logger().warning(
                f"{self.workers.describe()} on {TORCH_THREADS} cores: more torch threads "
                "than cores slow every forward down (model_workers:=0 plans for the cores)")
        # Process-wide (torch has one count, which each new thread takes up when it first
        # runs torch): the model workers start with it; restored when the node stops.
        torch.set_num_threads(self.workers.threads)
        # Decodes and writes snapshots (no torch); its thread starts with the first one.
        self._snapshot_writer = ThreadPoolExecutor(1, thread_name_prefix="affordance-snapshot")
        self._scheduler: FrameScheduler = FrameScheduler(Stages(
            decode=self._take_frame, model=self._infer,
            publish=self._publish, on_dropped=self._on_dropped, on_failed=self._on_failed,
            worker_setup=self._pin_worker), self.workers.workers, name="affordance")
        self._scheduler.start()  # the pipeline is built on a model worker: torch stays there
        try:
            self._set_up(settings, bfloat16)
        except BaseException:  # no worker may outlive a node that failed to start
            self._stop_threads()
            raise
        self.get_logger().info(f"backbone {self.pipeline.backbone.describe()}, "
                               f"{self.workers.describe()}; scorer "
                               f"{self.pipeline.scorer_name()}")

    def _set_up(self, settings: dict[str, Any], bfloat16: bool) -> None:
        """The pipeline (built on a model worker), the state and the ROS entities."""
        self.pipeline: Pipeline = self._scheduler.call(
            build_pipeline, settings, self.get_logger().warning,
            parse_tasks(str(settings["tasks"])))
        self._scheduler.call(self._warm_up)
        if bfloat16 and self.pipeline.backbone.dtype_name != "bfloat16" and \
                self.workers.workers > 1:
            self.get_logger().warning(
                f"the forward runs in {self.pipeline.backbone.dtype_name}, not the bfloat16 "
                f"the {self.workers.describe()} were planned for; one worker on all the "
                f"cores gives lower latency in {self.pipeline.backbone.dtype_name} "
                "(model_workers:=1)")
        self.stats = FrameStats()
        self.qos_incompatible: set[str] = set()
        self._types = MessageTypes.from_modules(sensor_msgs.msg, geometry_msgs.msg,
                                                visualization_msgs.msg, std_msgs.msg,
                                                builtin_interfaces.msg)
        self._publish_overlay = bool(settings["publish_overlay"])
        self._max_pixels = int(settings["max_pixels"])
        self._depth_slop = float(settings["depth_slop"])
        self._compressed = bool(settings["use_compressed"])
        self._use_depth = bool(settings["use_depth"])
        self._depth = DepthBuffer(DEPTH_RING)
        self._intrinsics = None
        self._newest_image: Any = None        # what ~/snapshot writes, with
        self._newest_camera_info: Any = None  # the newest usable camera_info

        self._make_publishers()
        self._make_subscriptions(settings["image_reliability"])
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_timer(float(settings["diagnostics_period"]), self._publish_diagnostics)
        # A group of its own: while a snapshot is written, the image callback (the node's
        # default group) goes on.
        self.create_service(Trigger, "~/snapshot", self._on_snapshot,
                            callback_group=MutuallyExclusiveCallbackGroup())

    # -- wiring ------------------------------------------------------------------------------
    def _make_publishers(self) -> None:
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=OUTPUT_DEPTH,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self._publishers_by_output = {
            name: self.create_publisher(
                _OUTPUT_CLASSES[kind], f"~/{name}", qos,
                event_callbacks=PublisherEventCallbacks(
                    incompatible_qos=lambda event, n=name: self._incompatible(
                        f"~/{n}", event, "publisher (reliable, volatile)")))
            for name, kind in OUTPUT_TYPES.items()}
        #: task -> its (heatmap, top_k) publishers, for the tasks scored at start.
        self._task_publishers = {
            task: tuple(self.create_publisher(_OUTPUT_CLASSES[OUTPUT_TYPES[name]],
                                              f"~/{task}/{name}", qos)
                        for name in ("heatmap", "top_k"))
            for task in self.pipeline.tasks}
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def _make_subscriptions(self, reliability: str) -> None:
        """The inputs with the reliability asked for; with ``auto``, each input as soon as
        its topic has publishers (:meth:`_subscribe_published`)."""
        self._image_topic = "image/compressed" if self._compressed else "image"
        inputs = [(self._image_topic, sensor_msgs.msg.CompressedImage if self._compressed
                   else sensor_msgs.msg.Image, self._on_image)]
        if self._use_depth:
            inputs += [("depth", sensor_msgs.msg.Image, self._on_depth),
                       ("camera_info", sensor_msgs.msg.CameraInfo, self._on_camera_info)]
        self.input_qos: dict[str, str] = {}  # topic -> the reliability it was subscribed with
        self._waiting: list[tuple[str, type, Callable[[Any], None]]] = []
        self._image_subscription = None
        self._publisher_poll = None
        if reliability != "auto":
            for topic, kind, callback in inputs:
                self._subscribe(topic, kind, callback, _RELIABILITY[reliability], auto=False)
            return
        self._waiting = inputs
        self._subscribe_published()
        for topic, _, _ in self._waiting:
            self.get_logger().info(f"waiting for a publisher on {self.resolve_topic_name(topic)} "
                                   "to match its reliability (image_reliability auto)")
        if self._waiting:
            self._publisher_poll = self.create_timer(PUBLISHER_POLL_S,
                                                     self._subscribe_published)

    def _subscribe_published(self) -> None:
        """``image_reliability`` auto: subscribe each waiting input once its topic has
        publishers, reliable if every one of them is, else best-effort (what rosbag2 does: a
        best-effort subscription to a reliable publisher makes its large frames best-effort
        too, and a reliable one cannot match a best-effort publisher)."""
        waiting = []
        for topic, kind, callback in self._waiting:
            reliability = matched_reliability(
                self.get_publishers_info_by_topic(self.resolve_topic_name(topic)))
            if reliability is None:
                waiting.append((topic, kind, callback))
            else:
                self._subscribe(topic, kind, callback, reliability, auto=True)
        self._waiting = waiting
        if not waiting and self._publisher_poll is not None:
            self._publisher_poll.cancel()

    def _subscribe(self, topic: str, kind: type, callback: Callable[[Any], None],
                   reliability: ReliabilityPolicy, auto: bool) -> None:
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=INPUT_DEPTH,
                         reliability=reliability,
                         durability=DurabilityPolicy.VOLATILE)
        name = reliability.name.lower()
        self.input_qos[topic] = f"{name} (auto)" if auto else name
        what = f"subscription ({self.input_qos[topic]}, depth {INPUT_DEPTH})"
        events = SubscriptionEventCallbacks(
            incompatible_qos=lambda event: self._incompatible(topic, event, what),
            message_lost=self._on_lost if topic == self._image_topic else None)
        subscription = self.create_subscription(kind, topic, callback, qos,
                                                event_callbacks=events)
        if topic == self._image_topic:
            self._image_subscription = subscription
        self.get_logger().info(f"listening on {subscription.topic_name} ({what})")

    def _incompatible(self, topic: str, event: Any, what: str) -> None:
        """Log an incompatible-QoS pairing once per topic, saying which policy and the fix."""
        if topic in self.qos_incompatible:
            return
        self.qos_incompatible.add(topic)
        try:
            policy = QoSPolicyKind(event.last_policy_kind).name
        except ValueError:
            policy = str(event.last_policy_kind)
        hint = ""
        if what.startswith("subscription (reliable (auto)"):
            hint = ("; a best-effort publisher came after the reliable ones it was matched to: "
                    "restart the node, or set image_reliability:=best_effort")
        elif what.startswith("subscription (reliable"):
            hint = "; set image_reliability:=auto (or best_effort) to match any camera driver"
        self.get_logger().error(f"incompatible QoS on {topic}: this {what} cannot be "
                                f"matched with a peer (policy {policy}){hint}")

    # -- callbacks (executor thread: keep them trivial) -------------------------------------
    def _on_image(self, msg: Any) -> None:
        self._newest_image = msg
        self.stats.on_received()
        if self._use_depth:
            self._depth.expect(stamp_seconds(msg.header))
        self._scheduler.submit(msg)

    def _on_dropped(self, item: Any) -> None:
        """A frame replaced by a newer one, or a result behind a newer frame's (the
        scheduler's rules): counted, its depth partner let go."""
        self.stats.on_dropped()
        self._forget(item.header)

    def _on_failed(self, item: Any, exc: Exception) -> None:
        self._forget(item.header)
        self._frame_failed(exc)

    def _forget(self, header: Any) -> None:
        """A colour frame leaves without being paired: its depth partner need not be kept."""
        if self._use_depth:
            self._depth.release(stamp_seconds(header))

    def _on_lost(self, event: Any) -> None:
        self.stats.on_lost(event.total_count_change)
        self.get_logger().warning(
            f"{event.total_count} frames lost in transport so far: a best-effort frame is lost "
            f"with any of its fragments; with the node's own {LARGE_FRAMES_PROFILE} they come "
            "over UDP into a receive buffer that net.core.rmem_max may cap below a frame "
            "(see the README), or have the camera publish reliably (image_reliability auto "
            "then subscribes reliably)", throttle_duration_sec=WARN_THROTTLE_S)

    def _on_depth(self, msg: Any) -> None:
        self._depth.add(msg)

    def _on_camera_info(self, msg: Any) -> None:
        try:
            self._intrinsics = intrinsics_from_info(msg)
        except EncodingError as exc:
            self._reject(str(exc))
            return
        self._newest_camera_info = msg

    # -- ~/snapshot --------------------------------------------------------------------------
    async def _on_snapshot(self, request: Trigger.Request, response: Trigger.Response
                           ) -> Trigger.Response:
        """Write the newest colour frame (with its depth and camera_info under use_depth) into
        ``snapshot_dir`` as the next view of ``snapshot_object_id``; answer with its image
        path, or refuse (success false) saying why. The messages are taken here, on the
        executor; the snapshot thread decodes and writes them while this coroutine waits
        without holding the executor (the thread wakes it), so frames, parameters and
        diagnostics go on meanwhile."""
        job = self._snapshot_job()
        if isinstance(job, str):
            return self._snapshot_refused(response, job)
        root, write = job
        done: Future = Future()
        executor = self.executor

        def run() -> None:
            try:
                done.set_result(write())
            except Exception as exc:  # answered below, whatever it is
                done.set_exception(exc)
            if executor is not None:
                executor.wake()

        self._snapshot_writer.submit(run)
        try:
            image_path, partners = await done
        except (AffordanceError, OSError) as exc:
            return self._snapshot_refused(response, snapshot_error(exc))
        except Exception as exc:
            self.get_logger().error(f"snapshot failed: {type(exc).__name__}: {exc}")
            return self._snapshot_refused(response, f"{type(exc).__name__}: {exc}")
        missing = [p for p in ("depth", "camera_info") if self._use_depth and p not in partners]
        response.success = True
        response.message = image_path + (f" (without {' and '.join(missing)}: none within "
                                         f"depth_slop of the frame)" if missing else "")
        self.get_logger().info(f"snapshot: {response.message} in {root}")
        return response

    def _snapshot_refused(self, response: Trigger.Response, reason: str) -> Trigger.Response:
        response.success, response.message = False, reason
        self.get_logger().warning(f"snapshot refused: {reason}")
        return response

    def _snapshot_job(self) -> tuple[str, Callable[[], tuple[str, list[str]]]] | str:
        """The data directory and the write ~/snapshot is to run (the messages it writes
        taken now), or why it refuses."""
        root = str(self.get_parameter("snapshot_dir").value)
        if not root:
            return ("snapshot_dir is not set (ros2 param set "
                    f"{self.get_fully_qualified_name()} snapshot_dir DATA_DIR)")
        image = self._newest_image
        if image is None:
            return f"no frame has arrived on {self.resolve_topic_name(self._image_topic)} yet"
        msgs = {"image": image}
        if self._use_depth:
            depth = self._depth.nearest(stamp_seconds(image.header), self._depth_slop)
            if depth is not None:
                msgs["depth"] = depth
            if self._newest_camera_info is not None:
                msgs["camera_info"] = self._newest_camera_info
        stamp = image.header.stamp
        source = (f"{self.get_fully_qualified_name()}:{self.resolve_topic_name(self._image_topic)}"
                  f"@{stamp.sec}.{stamp.nanosec:09d}")
        backbone = self.pipeline.backbone
        return root, functools.partial(
            write_snapshot, root, str(self.get_parameter("snapshot_object_id").value),
            str(self.get_parameter("snapshot_split").value), msgs, source,
            compressed=self._compressed, max_pixels=self._max_pixels, mode=backbone.mode,
            input_size=backbone.input_size)

    def _warm_up(self) -> None:
        """Forwards on a blank frame before any subscription (on a model worker): the first
        forward traces the model for its input shape, the only one it sees (every frame is
        resized to the input size), and the second optimises the trace. A first camera frame
        that paid for both could finish after the next one and be dropped as stale."""
        side = self.pipeline.backbone.input_size
        blank = np.zeros((side, side, 3), np.uint8)
        for _ in range(WARM_UP_FORWARDS):
            self.pipeline.infer(blank, {})

    def _reject(self, reason: str) -> None:
        self.stats.on_rejected(reason)
        self.get_logger().warning(f"rejected message: {reason}",
                                  throttle_duration_sec=WARN_THROTTLE_S)

    # -- the stages the scheduler runs (ros.scheduler: threads and their rules) ------------
    def _pin_worker(self, worker: int) -> None:
        if problem := pin_current_thread(self.workers.cpus_of(worker)):
            self.get_logger().warning(f"model worker {worker} not pinned: {problem}")

    def _decode(self, msg: Any) -> Frame:
        """Colour only: depth is matched after the backbone (see :meth:`_attach_depth`)."""
        return frames.decode(msg, compressed=self._compressed, max_pixels=self._max_pixels)

    def _attach_depth(self, frame: Frame) -> None:
        """Pair the latest intrinsics and the nearest depth frame by stamp, looked up once
        the forward pass is done so a depth frame published just after its colour frame is
        not missed."""
        if not self._use_depth:
            return
        stamp = stamp_seconds(frame.header)
        try:
            depth_msg = self._depth.nearest(stamp, self._depth_slop)
        finally:
            self._depth.release(stamp)
        frame.intrinsics = self._intrinsics
        attach_depth(frame, depth_msg, self._max_pixels)
        if frame.depth_error:
            self._reject(f"depth: {frame.depth_error}")
        elif depth_msg is None or frame.intrinsics is None:
            self.stats.on_without_depth()

    def _take_frame(self, msg: Any, received: float) -> Frame | None:
        """The decoded message (None if rejected), with how long it waited; any other
        failure is the scheduler's to report (:meth:`_on_failed`)."""
        start = time.monotonic()
        try:
            frame = self._decode(msg)
        except EncodingError as exc:
            self._forget(msg.header)
            self._reject(str(exc))
            return None
        frame.timings["queue"] = start - received
        return frame

    def _infer(self, frame: Frame) -> tuple[Any, Any, dict[str, np.ndarray]]:
        """Features, the main scores and the scores of the tasks subscribed to, from one
        forward."""
        return self.pipeline.infer_tasks(frame.rgb, frame.timings, self.tasks_wanted())

    def tasks_wanted(self) -> list[str]:
        """The tasks whose ``~/<task>/...`` topics someone subscribes to."""
        return [task for task, pubs in self._task_publishers.items()
                if any(pub.get_subscription_count() > 0 for pub in pubs)]

    def _publish_tasks(self, frame: Frame, features: Any, main: Any,
                       task_scores: dict[str, np.ndarray]) -> None:
        """Each subscribed task's heatmap and top-K (the main task's reuse its result)."""
        main_task = next(iter(self.pipeline.tasks), None)
        for task, scores in task_scores.items():
            result = main if task == main_task else self.pipeline.finish(
                frame.rgb, features, scores, frame.depth_m, frame.intrinsics, guide=main.guide)
            for pub, msg in zip(self._task_publishers[task],
                                task_outputs(result, frame.header, self._types), strict=True):
                pub.publish(msg)

    def _publish(self, frame: Frame, model_result: tuple[Any, Any, dict[str, np.ndarray]],
                 received: float) -> None:
        """The output stage: depth, heatmap, picks and messages, published (the scheduler
        calls it in arrival order and has already dropped stale results)."""
        output_start = time.monotonic()
        try:
            self._attach_depth(frame)
            features, scores, task_scores = model_result
            result, outputs = frames.finish(self.pipeline, frame, features, scores, self._types,
                                            self.overlay_wanted(), self.markers_wanted())
            for name, msg in outputs.items():
                self._publishers_by_output[name].publish(msg)
            self._publish_tasks(frame, features, result, task_scores)
        except Exception as exc:  # never let one frame stop the node (depth already let go)
            self._frame_failed(exc)
            return
        if result.no_picks:
            self.stats.on_without_picks()
            self.get_logger().warning(
                f"no grasp points published: {result.no_picks} from "
                f"{self.pipeline.scorer_name()}", throttle_duration_sec=WARN_THROTTLE_S)
        done = time.monotonic()
        self.stats.on_published(done - received,
                                {**result.timings, "output": done - output_start})

    def _frame_failed(self, exc: Exception) -> None:
        self.stats.on_rejected(f"processing failed: {exc}")
        self.get_logger().error(f"frame processing failed: {type(exc).__name__}: {exc}",
                                throttle_duration_sec=WARN_THROTTLE_S)

    def overlay_wanted(self) -> bool:
        """Overlay enabled and subscribed to (it costs a colour map and a blend)."""
        return self._publish_overlay and \
            self._publishers_by_output["overlay"].get_subscription_count() > 0

    def markers_wanted(self) -> bool:
        """``~/grasp_markers`` subscribed to (they are for a viewer, not a planner)."""
        return self._publishers_by_output["grasp_markers"].get_subscription_count() > 0

    # -- parameters --------------------------------------------------------------------------
    def _warn_unknown_parameters(self) -> None:
        """rclpy ignores a given parameter (-p, --params-file) that the node does not declare:
        name it, with the closest parameter there is (``-p topk:=10`` -> top_k)."""
        for name in sorted(n for n in self._parameter_overrides if not self.has_parameter(n)):
            close = difflib.get_close_matches(name, PARAMETERS, n=1)
            hint = f"did you mean {close[0]}?" if close else \
                "`affordance node --help` lists the parameters"
            self.get_logger().warning(f"unknown parameter {name} ignored; {hint}")

    def _warn_baseline(self) -> None:
        self.get_logger().warning("no head set: publishing the DINO feature-norm baseline "
                                  "(set -p head:=/path/head.safetensors)")

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validate every change first (loading a new head), then apply them all."""
        changes: dict[str, Any] = {}
        head = None
        for param in params:
            if param.name in PARAMETERS and \
                    (problem := parameter_problem(param.name, param.value)):
                return SetParametersResult(successful=False, reason=problem)
        for param in params:
            if param.name not in PARAMETERS:
                continue
            if param.name == "head" and param.value:
                try:
                    head = self._scheduler.call(self._load_head, param.value)
                except (HeadError, SchedulerError) as exc:
                    return SetParametersResult(successful=False,
                                               reason=f"head kept: {exc}")
                backbone = self.pipeline.backbone
                if head.preprocessing_differs(backbone.mode, backbone.input_size):
                    self.get_logger().warning(
                        f"head {head.source} was trained with {head.info.mode} "
                        f"{head.info.input_size}px, running with {backbone.mode} "
                        f"{backbone.input_size}px")
            changes[param.name] = param.value
        if "head" in changes:
            self.pipeline.set_head(head)
            if head is None:
                self._warn_baseline()
            else:
                self.get_logger().info(f"head swapped: now {self.pipeline.scorer_name()}")
        self._apply(changes)
        return SetParametersResult(successful=True)

    def _load_head(self, path: str) -> Head:
        head = load_head(path)
        head.check_compatible(self.pipeline.backbone.spec, self.pipeline.backbone.feature_dim)
        return head

    def _apply(self, changes: dict[str, Any]) -> None:
        if "top_k" in changes:
            self.pipeline.top_k = int(changes["top_k"])
        if "min_separation" in changes:
            self.pipeline.min_separation = float(changes["min_separation"])
        for name in ("refine_radius", "gripper_max_width", "grasp_margin"):
            if name in changes:  # read by every frame's finish (Pipeline.grasp_settings)
                setattr(self.pipeline, name, float(changes[name]))
        if "overlay_alpha" in changes:
            self.pipeline.overlay_alpha = float(changes["overlay_alpha"])
        if "publish_overlay" in changes:
            self._publish_overlay = bool(changes["publish_overlay"])
        if "max_pixels" in changes:
            self._max_pixels = int(changes["max_pixels"])
        if "depth_slop" in changes:
            self._depth_slop = float(changes["depth_slop"])

    # -- diagnostics -------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        snap = self.stats.snapshot()
        backbone = self.pipeline.backbone
        values = [*snap.as_pairs(),
                  ("device", str(backbone.device)), ("dtype", backbone.dtype_name),
                  ("engine", backbone.engine_name),
                  ("engine probe", backbone.probe.describe() if backbone.probe else "not run"),
                  ("model workers", str(self.workers.workers)),
                  ("torch threads", str(self.workers.threads)),
                  ("backbone", backbone.spec),
                  ("preprocessing", f"{backbone.mode} {backbone.input_size}px"),
                  ("head", self.pipeline.scorer_name()),
                  ("image QoS", self.input_qos.get(self._image_topic,
                                                   "waiting for a publisher")),
                  # Matched on the node's side: a best-effort frame sent before its writer
                  # is matched here is dropped by the middleware without a lost-frame event.
                  ("image publishers", str(self._image_subscription.get_publisher_count()
                                           if self._image_subscription else 0))]
        level = DiagnosticStatus.OK if snap.output_hz > 0 or snap.input_hz == 0 \
            else DiagnosticStatus.WARN
        status = DiagnosticStatus(
            level=level, name=f"{self.get_fully_qualified_name().lstrip('/')}: frames",
            hardware_id=str(backbone.device),
            message=f"{snap.output_hz:.1f} Hz out of {snap.input_hz:.1f} Hz in, "
                    f"{snap.dropped} dropped, {snap.rejected} rejected",
            values=[KeyValue(key=k, value=v) for k, v in values])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)

    def _stop_threads(self) -> None:
        self._scheduler.stop()
        self._snapshot_writer.shutdown(wait=True)  # a snapshot being written is finished
        torch.set_num_threads(self._threads_before)

    def destroy_node(self) -> None:
        """Stop and join the worker threads before the node's handles go away."""
        self._stop_threads()
        super().destroy_node()


USAGE = """usage: {prog} [-h] [--ros-args [-r FROM:=TO] [-p NAME:=VALUE] [--params-file FILE]]

Run the affordance node until Ctrl-C: camera frames on `image` in; ~/heatmap, ~/overlay,
~/top_k, ~/top_k_poses, ~/grasps, ~/grasp_markers and /diagnostics out. Later ROS
arguments override earlier ones, so put --params-file before -p.
"""


def snapshot_error(exc: Exception) -> str:
    """A failed snapshot's reason in one line: a file-system error names the path."""
    if isinstance(exc, OSError) and exc.strerror:
        where = f" {exc.filename}" if exc.filename else ""
        return f"cannot write{where}: {exc.strerror}"
    return next(iter(str(exc).splitlines()), type(exc).__name__)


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
    """Run the node until Ctrl-C; ``argv`` as ``sys.argv`` (ROS arguments after --ros-args).
    Bad arguments (a missing or broken params file, a malformed remap or parameter rule)
    are one line on stderr and exit 2; ``--help`` lists the parameters."""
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
        executor.spin()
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
