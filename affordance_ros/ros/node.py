"""The rclpy lifecycle node ``affordance``: a camera topic in, a heatmap and top-K grasps out.

A managed node (REP-2002, :mod:`rclpy.lifecycle`); what each transition creates and releases:

- configure: the parameters checked, the model workers (a
  :class:`~affordance_ros.ros.scheduler.FrameScheduler`, :mod:`affordance_ros.ros.workers`)
  started, the backbone and head loaded, traced and warmed up on them, the output publishers
  created; a failure releases all of it, stays unconfigured and says why in one line;
- activate: the input subscriptions (:mod:`affordance_ros.ros.transport`), frames flow;
- deactivate: the subscriptions destroyed, a frame still in the workers is neither forwarded
  nor published; ``/diagnostics`` goes on and says ``inactive``;
- cleanup: the publishers, the workers (joined) and the model with its traces released;
- shutdown (and error processing): all of the above from any state, every thread joined.

With ``autostart`` (the default) the node configures and activates itself at start.
``/diagnostics``, the parameters and ``~/snapshot`` (:mod:`.snapshot_service`) live in every
state; ``~/snapshot`` refuses, saying why, unless the node is active, and a head set while
unconfigured is loaded by the next configure. The frame path is :mod:`.frames` (the bag
replay's too); the parameters are :mod:`.params`.
"""

from __future__ import annotations

import ctypes
import gc
import time
from typing import Any

import builtin_interfaces.msg
import geometry_msgs.msg
import numpy as np
import sensor_msgs.msg
import std_msgs.msg
import torch
import visualization_msgs.msg
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter

from ..config import NODE_NAME, PARAMETERS
from ..core.backbone import candidate_dtype, resolve_device
from ..core.default_head import BASELINE, load_setting
from ..core.depth_inputs import DepthInputError
from ..core.encodings import EncodingError
from ..core.head import HeadError, HeadFile
from ..core.pipeline import Pipeline, build_pipeline, running_head
from . import frames
from .diagnostics import FrameStats
from .frames import (
    DepthBuffer,
    Frame,
    ModelResult,
    attach_depth,
    intrinsics_from_info,
    stamp_seconds,
)
from .messages import OUTPUT_TYPES, TASK_OUTPUTS, MessageTypes, output_type
from .params import (
    FrameSettings,
    NodeError,
    checked_settings,
    declare_parameters,
    parameter_problem,
    parse_tasks,
)
from .scheduler import FrameScheduler, SchedulerError, Stages
from .snapshot_service import SnapshotJob, SnapshotService, snapshot_job
from .status import frames_status, unloaded_status
from .transport import (
    LARGE_FRAMES_PROFILE,
    Input,
    QosProblems,
    Subscriptions,
    output_qos,
    overriding,
    unmatched_overrides,
)
from .workers import WorkerPlan, pin_current_thread, plan_workers, process_cpus

WARN_THROTTLE_S = 5.0
#: torch's thread count when this module loaded (OMP_NUM_THREADS, else the cores): what a
#: node shares out among its workers, even after another node in the process changed it.
TORCH_THREADS = torch.get_num_threads()
WARM_UP_FORWARDS = 2
DEPTH_RING = 8
SETTLE_S = 30.0  # deactivate waits at most this long for a forward in progress
_OUTPUT_CLASSES = {"sensor_msgs/msg/Image": sensor_msgs.msg.Image,
                   "sensor_msgs/msg/PointCloud2": sensor_msgs.msg.PointCloud2,
                   "geometry_msgs/msg/PoseArray": geometry_msgs.msg.PoseArray,
                   "visualization_msgs/msg/MarkerArray": visualization_msgs.msg.MarkerArray}
SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


def _trim_heap() -> None:
    """Hand freed heap pages back to the system: glibc keeps them for reuse, so without this
    cleanup gives back little of the model (bench/node_lifecycle.py measures it)."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: the pages stay until reused
        pass


class AffordanceNode(LifecycleNode):
    """The lifecycle (module docstring), the callbacks and the stages the workers run."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        declare_parameters(self)
        self.state = "unconfigured"
        self.last_failure = ""  # why the last transition failed, for the log and diagnostics
        self.forwards = 0       # model-stage runs: none while inactive
        self.stats = FrameStats()
        self.qos_problems = QosProblems(self)
        self.pipeline: Pipeline | None = None
        self.workers: WorkerPlan | None = None
        self._scheduler: FrameScheduler | None = None
        self._frame_settings: FrameSettings | None = None
        self._tasks: tuple[str, ...] = ()  # the tasks configure chose: a hot swap keeps them
        self._inputs: Subscriptions | None = None
        self._publishers_by_output: dict[str, Any] = {}
        self._configure_error: Exception | None = None
        self._autostarting = False
        self._threads_before = torch.get_num_threads()
        self._types = MessageTypes.from_modules(sensor_msgs.msg, geometry_msgs.msg,
                                                visualization_msgs.msg, std_msgs.msg,
                                                builtin_interfaces.msg)
        self._forget_frames()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10,
                                                      qos_overriding_options=overriding())
        self.create_timer(float(self.get_parameter("diagnostics_period").value),
                          self._publish_diagnostics)
        self._snapshot = SnapshotService(self, self._snapshot_job)
        if self.get_parameter("autostart").value:
            self._autostart()

    def _autostart(self) -> None:
        """Configure and activate; a failure is raised, not logged (``affordance node``
        exits with it, in one line)."""
        self._autostarting = True
        if self.trigger_configure() != SUCCESS:
            error = self._configure_error or NodeError(self.last_failure)
            self.destroy_node()
            raise error
        if self.trigger_activate() != SUCCESS:
            self.destroy_node()
            raise NodeError(self.last_failure)
        self._autostarting = False

    @property
    def finalized(self) -> bool:
        """Shut down (the lifecycle's end): ``affordance node`` then exits."""
        return self.state == "finalized"

    # -- the transitions ---------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except Exception as exc:  # any failure: nothing is kept, and it is said in one line
            self._release()
            self._configure_error = exc
            return self._failed("configure", exc)
        self._configure_error, self.last_failure = None, ""
        self.state = "inactive"
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._inputs = self._make_subscriptions()
        try:
            self._inputs.open()
        except ValueError as exc:  # a malformed qos_overrides value
            self._close_subscriptions()
            return self._failed("activate", exc)
        self._warn_unmatched_overrides()
        self.state, self.last_failure = "active", ""
        return super().on_activate(state)  # enables the lifecycle publishers

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.state = "inactive"  # read by the stages: nothing more is forwarded or published
        self._close_subscriptions()
        if not self._scheduler.settle(SETTLE_S):  # inactive: no backbone work once it returns
            self.get_logger().warning(f"a forward still runs {SETTLE_S:.0f} s after deactivate")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.state = "unconfigured"
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_everything()
        return super().on_shutdown(state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """A transition raised: release everything, back to unconfigured."""
        self.get_logger().error(f"error in a transition from {state.label}: releasing all")
        self._close_subscriptions()
        self._release()
        self.state = "unconfigured"
        return super().on_error(state)

    def destroy_node(self) -> None:
        """Stop and join every thread before the node's handles go away."""
        self._stop_everything()
        super().destroy_node()

    def _failed(self, transition: str, exc: Exception) -> TransitionCallbackReturn:
        self.last_failure = f"{transition} failed: {exc}".splitlines()[0]
        if not self._autostarting:
            self.get_logger().error(self.last_failure)
        return FAILURE

    # -- what configure creates and cleanup releases -----------------------------------------
    def _configure(self) -> None:
        settings = checked_settings(self)
        if settings["head"] == BASELINE:
            self._warn_baseline()
        device = resolve_device(settings["device"])
        # Planned before any torch work (every pool must fit the cores), so from the dtype
        # asked for: auto counts as bfloat16 where it is native, unless the probe refuses it.
        bfloat16 = candidate_dtype(settings["dtype"], device, settings["engine"]) == "bfloat16"
        try:
            self.workers = plan_workers(int(settings["model_workers"]), device, TORCH_THREADS,
                                        process_cpus(), bfloat16)
        except ValueError as exc:
            raise NodeError(str(exc)) from exc
        if self.workers.oversubscribes(device, TORCH_THREADS):
            self.get_logger().warning(
                f"{self.workers.describe()} on {TORCH_THREADS} cores: more torch threads "
                "than cores slow every forward down (model_workers:=0 plans for the cores)")
        # Process-wide (torch has one count, which each new thread takes up when it first
        # runs torch): the model workers start with it; restored by cleanup.
        torch.set_num_threads(self.workers.threads)
        self._frame_settings = FrameSettings.from_settings(settings)
        self._scheduler = FrameScheduler(Stages(
            decode=self._take_frame, model=self._infer,
            publish=self._publish, on_dropped=self._on_dropped, on_failed=self._on_failed,
            worker_setup=self._pin_worker), self.workers.workers, name="affordance")
        self._scheduler.start()  # the pipeline is built on a model worker: torch stays there
        self._tasks = tuple(parse_tasks(str(settings["tasks"])))
        self.pipeline = self._scheduler.call(build_pipeline, settings, self.get_logger().warning,
                                             self._tasks, self._refuse_depth_head)
        self._scheduler.call(self._warm_up)
        if bfloat16 and self.pipeline.backbone.dtype_name != "bfloat16" and \
                self.workers.workers > 1:
            self.get_logger().warning(
                f"the forward runs in {self.pipeline.backbone.dtype_name}, not the bfloat16 "
                f"the {self.workers.describe()} were planned for; one worker on all the "
                f"cores gives lower latency in {self.pipeline.backbone.dtype_name} "
                "(model_workers:=1)")
        self._make_publishers()
        self.get_logger().info(f"backbone {self.pipeline.backbone.describe()}, "
                               f"{self.workers.describe()}; scorer "
                               f"{self.pipeline.scorer_name()}")

    def _make_publishers(self) -> None:
        """``~/<output>`` and each task's ``~/<task>/heatmap`` and ``~/<task>/top_k``:
        lifecycle publishers (silent unless active), each with ``qos_overrides``."""
        names = [*OUTPUT_TYPES, *(f"{task}/{name}" for task in self.pipeline.tasks
                                  for name in TASK_OUTPUTS)]
        for name in names:
            kind = _OUTPUT_CLASSES[output_type(name)]
            self._publishers_by_output[name] = self.create_lifecycle_publisher(
                kind, f"~/{name}", output_qos(), qos_overriding_options=overriding(),
                event_callbacks=PublisherEventCallbacks(
                    incompatible_qos=lambda event, n=name: self.qos_problems.report(
                        f"~/{n}", event, "publisher (reliable, volatile)")))

    def _release(self) -> None:
        """Publishers destroyed, workers joined, the model and its traces let go."""
        for publisher in self._publishers_by_output.values():
            self.destroy_lifecycle_publisher(publisher)
        self._publishers_by_output = {}
        if self._scheduler is not None:
            self._scheduler.stop()
        self._scheduler, self.pipeline, self.workers, self._frame_settings = None, None, None, None
        self._forget_frames()
        gc.collect()  # the backbone's traces hold reference cycles
        _trim_heap()
        torch.set_num_threads(self._threads_before)

    def _stop_everything(self) -> None:
        self._close_subscriptions()
        self._release()
        self._snapshot.close()  # a snapshot being written is finished
        self.state = "finalized"

    def _forget_frames(self) -> None:
        self._depth = DepthBuffer(DEPTH_RING)
        self._intrinsics = None
        self._newest_image: Any = None        # what ~/snapshot writes, with
        self._newest_camera_info: Any = None  # the newest usable camera_info

    # -- what activate creates and deactivate releases ---------------------------------------
    def _make_subscriptions(self) -> Subscriptions:
        image = self._image_topic
        inputs = [Input(image, sensor_msgs.msg.CompressedImage if self._frame_settings.compressed
                        else sensor_msgs.msg.Image, self._on_image)]
        if self._frame_settings.use_depth:
            inputs += [Input("depth", sensor_msgs.msg.Image, self._on_depth),
                       Input("camera_info", sensor_msgs.msg.CameraInfo, self._on_camera_info)]
        return Subscriptions(self, inputs, str(self.get_parameter("image_reliability").value),
                             image, self.qos_problems, self._on_lost)

    def _warn_unmatched_overrides(self) -> None:
        """A ``qos_overrides`` parameter for a topic the node does not have (a typo, a
        remapped name) is named, as an unknown parameter is."""
        inputs = [self.resolve_topic_name(item.topic) for item in self._inputs.inputs]
        outputs = [p.topic_name for p in (*self._publishers_by_output.values(),
                                          self._diagnostics_pub)]
        for problem in unmatched_overrides(self._parameter_overrides, inputs, outputs):
            self.get_logger().warning(problem)

    def _close_subscriptions(self) -> None:
        if self._inputs is not None:
            self._inputs.close()

    @property
    def input_qos(self) -> dict[str, str]:
        """Input topic -> the reliability it is subscribed with (empty while inactive)."""
        return {} if self._inputs is None else dict(self._inputs.qos)

    @property
    def _image_topic(self) -> str:
        settings = self._frame_settings
        return "image/compressed" if settings is not None and settings.compressed else "image"

    # -- callbacks (executor thread: keep them trivial) -------------------------------------
    def _on_image(self, msg: Any) -> None:
        if self.state != "active":
            return
        self._newest_image = msg
        self.stats.on_received()
        if self._frame_settings.use_depth:
            self._depth.expect(stamp_seconds(msg.header))
        self._scheduler.submit(msg)

    def _on_dropped(self, item: Any) -> None:
        """A frame replaced by a newer one, or a result behind a newer frame's (the
        scheduler's rules): counted, its depth partner let go."""
        self.stats.on_dropped()
        self._forget(item.header)

    def _on_failed(self, item: Any, exc: Exception) -> None:
        self._forget(item.header)
        if isinstance(exc, DepthInputError):   # a depth head on a frame without depth
            if not getattr(item, "depth_error", None):   # else its depth's reason counted
                self._reject(str(exc))
        else:
            self._frame_failed(exc)

    def _forget(self, header: Any) -> None:
        """A colour frame leaves without being paired: its depth partner need not be kept."""
        if self._frame_settings is not None and self._frame_settings.use_depth:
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

    def _snapshot_job(self) -> SnapshotJob | str:
        """What ~/snapshot writes (the messages taken now, on the executor), or why not."""
        if self.state != "active":
            return (f"the node is {self.state}: no frames arrive until it is active "
                    f"(ros2 lifecycle set {self.get_fully_qualified_name()} activate)")
        msgs: dict[str, Any] = {"image": self._newest_image}
        partners: tuple[str, ...] = ()
        if self._frame_settings.use_depth and self._newest_image is not None:
            partners = ("depth", "camera_info")
            depth = self._depth.nearest(stamp_seconds(self._newest_image.header),
                                        self._frame_settings.depth_slop)
            if depth is not None:
                msgs["depth"] = depth
            if self._newest_camera_info is not None:
                msgs["camera_info"] = self._newest_camera_info
        backbone = self.pipeline.backbone
        return snapshot_job(self, msgs, self._image_topic, partners=partners,
                            compressed=self._frame_settings.compressed,
                            max_pixels=self._frame_settings.max_pixels, mode=backbone.mode,
                            input_size=backbone.input_size)

    def _warm_up(self) -> None:
        """Forwards on a blank frame before any subscription (on a model worker): the first
        forward traces the model for its input shape, the only one it sees (every frame is
        resized to the input size), and the second optimises the trace. A first camera frame
        that paid for both could finish after the next one and be dropped as stale."""
        side = self.pipeline.backbone.input_size
        blank = np.zeros((side, side, 3), np.uint8)
        for _ in range(WARM_UP_FORWARDS):   # the backbone alone: a depth head needs depth
            self.pipeline.backbone.features([blank])

    def _depth_problem(self, heads: HeadFile | None) -> str | None:
        """Why ``heads`` cannot run here: a depth head without ``use_depth`` would refuse
        every frame, so it is refused at load, as a head of another backbone is."""
        if heads is None or self._frame_settings is None or self._frame_settings.use_depth or \
                not heads.needs_depth():
            return None
        kinds = sorted({h.info.kind for h in heads if h.needs_depth})
        return (f"{heads.source}: a {'/'.join(kinds)} head scores from the depth, and "
                "use_depth is false (start the node with use_depth:=true)")

    def _refuse_depth_head(self, heads: HeadFile | None) -> None:
        """:meth:`_depth_problem` at configure, as a NodeError before the backbone loads."""
        if problem := self._depth_problem(heads):
            raise NodeError(problem)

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
        return frames.decode(msg, compressed=self._frame_settings.compressed,
                             max_pixels=self._frame_settings.max_pixels)

    def _attach_depth(self, frame: Frame) -> None:
        """Pair the latest intrinsics and the nearest depth frame by stamp, looked up once
        the forward pass is done so a depth frame published just after its colour frame is
        not missed (before it for a depth head, whose inputs come from the depth)."""
        frame.paired = True
        if not self._frame_settings.use_depth:
            return
        stamp = stamp_seconds(frame.header)
        try:
            depth_msg = self._depth.nearest(stamp, self._frame_settings.depth_slop)
        finally:
            self._depth.release(stamp)
        frame.intrinsics = self._intrinsics
        attach_depth(frame, depth_msg, self._frame_settings.max_pixels)
        if frame.depth_error:
            self._reject(f"depth: {frame.depth_error}")
        elif depth_msg is None or frame.intrinsics is None:
            self.stats.on_without_depth()

    def _take_frame(self, msg: Any, received: float) -> Frame | None:
        """The decoded message (None if rejected, or once the node is no longer active: it
        is not forwarded), with how long it waited; any other failure is the scheduler's to
        report (:meth:`_on_failed`)."""
        if self.state != "active":
            self._forget(msg.header)
            return None
        start = time.monotonic()
        try:
            frame = self._decode(msg)
        except EncodingError as exc:
            self._forget(msg.header)
            self._reject(str(exc))
            return None
        frame.timings["queue"] = start - received
        return frame

    def _infer(self, frame: Frame) -> ModelResult:
        """Features, the main scores and the scores of the tasks subscribed to, from one
        forward."""
        self.forwards += 1
        tasks = self.tasks_wanted()
        if self.pipeline.needs_depth(tasks):   # its depth now, not after the forward
            self._attach_depth(frame)
        return frames.infer(self.pipeline, frame, tasks)

    def tasks_wanted(self) -> list[str]:
        """The tasks whose ``~/<task>/...`` topics (created at configure) someone
        subscribes to."""
        publishers = self._publishers_by_output
        return [task for task in self.pipeline.tasks
                if any(f"{task}/{name}" in publishers and
                       publishers[f"{task}/{name}"].get_subscription_count()
                       for name in TASK_OUTPUTS)]

    def _publish(self, frame: Frame, model: ModelResult, received: float) -> None:
        """The output stage: depth, heatmap, picks and messages, published (the scheduler
        calls it in arrival order and has already dropped stale results); nothing once the
        node is no longer active."""
        output_start = time.monotonic()
        try:
            if not frame.paired:
                self._attach_depth(frame)
            if self.state != "active":
                return
            done = frames.finish(self.pipeline, frame, model, self._types,
                                 self.overlay_wanted(), self.markers_wanted())
            for name, msg in done.messages.items():
                self._publishers_by_output[name].publish(msg)
        except Exception as exc:  # never let one frame stop the node (depth already let go)
            self._frame_failed(exc)
            return
        result = done.result
        if blocked := sum(g.has_3d and not g.collision_free for g in result.grasps):
            self.stats.on_without_free_grasp(blocked)
        if result.no_picks:
            self.stats.on_without_picks()
            self.get_logger().warning(
                f"no grasp points published: {result.no_picks} from "
                f"{self.pipeline.scorer_name()}", throttle_duration_sec=WARN_THROTTLE_S)
        finished = time.monotonic()
        self.stats.on_published(finished - received,
                                {**result.timings, "output": finished - output_start})

    def _frame_failed(self, exc: Exception) -> None:
        self.stats.on_rejected(f"processing failed: {exc}")
        self.get_logger().error(f"frame processing failed: {type(exc).__name__}: {exc}",
                                throttle_duration_sec=WARN_THROTTLE_S)

    def overlay_wanted(self) -> bool:
        """Overlay enabled and subscribed to (it costs a colour map and a blend)."""
        return self._frame_settings.publish_overlay and \
            self._publishers_by_output["overlay"].get_subscription_count() > 0

    def markers_wanted(self) -> bool:
        """``~/grasp_markers`` subscribed to (they are for a viewer, not a planner)."""
        return self._publishers_by_output["grasp_markers"].get_subscription_count() > 0

    # -- parameters --------------------------------------------------------------------------
    def _warn_baseline(self) -> None:
        self.get_logger().warning("head 'baseline': publishing the DINO feature-norm baseline "
                                  "(an empty head runs the shipped one)")

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validate every change first (loading a new head while configured), then apply
        them all; unconfigured, the next configure reads them."""
        changes: dict[str, Any] = {}
        head = None
        for param in params:
            if param.name in PARAMETERS and \
                    (problem := parameter_problem(param.name, param.value)):
                return SetParametersResult(successful=False, reason=problem)
        pipeline = self.pipeline
        for param in params:
            if param.name not in PARAMETERS:
                continue
            if param.name == "head" and param.value != BASELINE and pipeline is not None:
                try:
                    head = self._scheduler.call(self._load_head, param.value)
                except (HeadError, SchedulerError) as exc:
                    return SetParametersResult(successful=False,
                                               reason=f"head kept: {exc}")
                if problem := self._depth_problem(head):
                    return SetParametersResult(successful=False, reason=f"head kept: {problem}")
            changes[param.name] = param.value
        if "head" in changes and pipeline is not None:
            pipeline.set_head(head)
            if changes["head"] == BASELINE:
                self._warn_baseline()
            else:
                self.get_logger().info(f"head swapped: now {pipeline.scorer_name()}")
        if self._frame_settings is not None:
            self._frame_settings.apply(changes, pipeline)
        return SetParametersResult(successful=True)

    def _load_head(self, value: str) -> HeadFile | None:
        """The head file ``value`` names, with the ``tasks`` chosen at configure (a file
        lacking one is refused, as at configure; empty: the shipped one, None where it does
        not fit the backbone), checked against the backbone and warned about as at configure
        (:func:`~affordance_ros.core.pipeline.running_head`)."""
        return running_head(load_setting(value, self._tasks), self.pipeline.backbone,
                            self.get_logger().warning)

    # -- diagnostics -------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        """Frames while configured (rates, drops, setup); the state in every state
        (:mod:`.status`)."""
        name = f"{self.get_fully_qualified_name().lstrip('/')}: frames"
        pipeline, workers = self.pipeline, self.workers
        if pipeline is None or workers is None:
            status = unloaded_status(name, self.state, self.last_failure)
        else:
            subscription = None if self._inputs is None else self._inputs.image
            image_qos = self.input_qos.get(
                self._image_topic, "waiting for a publisher" if self.state == "active"
                else "not subscribed (inactive)")
            status = frames_status(name, self.state, self.last_failure,
                                   self.stats.period_figures(), pipeline, workers, image_qos,
                                   subscription.get_publisher_count() if subscription else 0)
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)
