"""The node as a managed (lifecycle) node over real DDS: every transition through its
``change_state`` / ``get_state`` services, what each state creates and releases, nothing
forwarded while inactive, a configure that fails and then succeeds, ``autostart``.

Spun on one thread, as ``affordance node`` spins: a transition destroys entities, and
rclpy's MultiThreadedExecutor can meet a destroyed QoS-event handler while another of its
threads builds the wait set (InvalidHandle, which stops that executor; seen once in four
runs here)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from node_harness import Collector, header, image_msg, overrides, ros_session
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image
from std_srvs.srv import Trigger

from affordance_ros.core.head import Head, HeadInfo, ScoringHead, save_head
from affordance_ros.ros.node import AffordanceNode

CALL_S = 120.0  # a configure loads and traces the model on a shared 2-core machine


class Lifecycle:
    """A lifecycle manager's view of one node: its services, called as a manager would."""

    def __init__(self, client, node_name: str) -> None:
        self.change_client = client.create_client(ChangeState, f"{node_name}/change_state")
        self.state_client = client.create_client(GetState, f"{node_name}/get_state")
        assert self.change_client.wait_for_service(timeout_sec=30)
        assert self.state_client.wait_for_service(timeout_sec=30)

    @staticmethod
    def _call(client, request):
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _: done.set())
        assert done.wait(CALL_S), f"no answer from {client.srv_name}"
        return future.result()

    def change(self, transition: int) -> bool:
        return self._call(self.change_client,
                          ChangeState.Request(transition=Transition(id=transition))).success

    def state(self) -> str:
        return self._call(self.state_client, GetState.Request()).current_state.label


def _model_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("affordance-model")]


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    yy, xx = np.mgrid[0:48, 0:64].astype(np.uint8)
    return np.dstack([xx * 3, yy * 4, 200 - xx]).astype(np.uint8)


def _statuses(out: Collector, name: str) -> list:
    return [s for array in list(out.diagnostics) for s in array.status if s.name == name]


def _quiet(out: Collector, name: str, periods: int = 2, timeout: float = 30.0):
    """Wait for ``periods`` more /diagnostics statuses of the node (its own timer, so every
    frame sent before has had as many periods to get through); the last one's values."""
    target = len(_statuses(out, name)) + periods
    deadline = time.monotonic() + timeout
    while len(_statuses(out, name)) < target:
        assert time.monotonic() < deadline, f"no /diagnostics from {name}"
        time.sleep(0.05)
    return {kv.key: kv.value for kv in _statuses(out, name)[-1].values}


def _head_for(backbone_dir, path) -> str:
    import torch

    torch.manual_seed(0)
    info = HeadInfo(backbone=str(backbone_dir), feature_dim=32, mode="full", input_size=224)
    return str(save_head(Head(ScoringHead(32).eval(), info), path))


def test_every_transition_through_the_services(tiny_dinov2_dir, frame, tmp_path):
    """autostart:=false waits unconfigured (no model, no topics); configure loads the model
    and creates the publishers; activate subscribes; while inactive nothing is forwarded or
    published and /diagnostics says so; reactivate, cleanup and configure again, shutdown:
    each state's entities exist exactly while they should, and threads are joined."""
    head = _head_for(tiny_dinov2_dir, tmp_path / "head.safetensors")

    def make(context):
        return [AffordanceNode(context=context, namespace="/lc", parameter_overrides=overrides(
            str(tiny_dinov2_dir), autostart=False, diagnostics_period=0.2))]

    with ros_session(make, single_threaded=True) as session:
        node, client = session.nodes[0], session.client
        manager = Lifecycle(client, "/lc/affordance")
        out = Collector(client, "/lc/affordance", outputs=("heatmap", "top_k"))
        pub = client.create_publisher(Image, "/lc/image", 10)
        diagnostics = "lc/affordance: frames"
        snapshot = client.create_client(Trigger, "/lc/affordance/snapshot")

        # autostart false: idle until told
        assert manager.state() == "unconfigured"
        values = _quiet(out, diagnostics)
        assert values["state"] == "unconfigured"
        assert node.pipeline is None and not _model_threads()
        assert client.count_publishers("/lc/affordance/heatmap") == 0
        assert pub.get_subscription_count() == 0
        assert snapshot.wait_for_service(timeout_sec=10)
        refused = Lifecycle._call(snapshot, Trigger.Request())
        assert not refused.success and "unconfigured" in refused.message

        assert manager.change(Transition.TRANSITION_CONFIGURE)
        assert manager.state() == "inactive"
        assert node.pipeline is not None and _model_threads()
        assert client.count_publishers("/lc/affordance/heatmap") == 1
        assert pub.get_subscription_count() == 0  # inputs only while active
        _send_while_inactive(node, out, pub, frame, 1, diagnostics)
        # Inactive, the model is loaded: a head is hot-swapped (validated) as when active.
        refused = node.set_parameters([Parameter("head", value="/no/such.safetensors")])[0]
        assert not refused.successful and refused.reason.startswith("head kept: ")
        assert node.set_parameters([Parameter("head", value=head)])[0].successful
        assert node.pipeline.head is not None

        assert manager.change(Transition.TRANSITION_ACTIVATE)
        assert manager.state() == "active"
        _outputs(out, pub, frame, 2)
        forwards = node.forwards
        assert forwards >= 1

        assert manager.change(Transition.TRANSITION_DEACTIVATE)
        assert manager.state() == "inactive"
        assert _send_while_inactive(node, out, pub, frame, 3, diagnostics) == forwards
        refused = Lifecycle._call(snapshot, Trigger.Request())
        assert not refused.success and "inactive" in refused.message

        assert manager.change(Transition.TRANSITION_ACTIVATE)  # outputs again
        _outputs(out, pub, frame, 4)
        assert node.forwards > forwards

        assert manager.change(Transition.TRANSITION_DEACTIVATE)
        assert manager.change(Transition.TRANSITION_CLEANUP)
        assert manager.state() == "unconfigured"
        assert node.pipeline is None and not _model_threads()
        deadline = time.monotonic() + 10
        while client.count_publishers("/lc/affordance/heatmap") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert client.count_publishers("/lc/affordance/heatmap") == 0

        assert manager.change(Transition.TRANSITION_CONFIGURE)  # cleanup, then configure
        assert manager.change(Transition.TRANSITION_ACTIVATE)
        _outputs(out, pub, frame, 5)

        assert manager.change(Transition.TRANSITION_ACTIVE_SHUTDOWN)
        assert manager.state() == "finalized"
        assert node.finalized and node.pipeline is None and not _model_threads()


def _outputs(out: Collector, pub, frame: np.ndarray, sec: int) -> None:
    msg = image_msg(frame, "rgb8", header(sec))
    out.wait((sec, 0), ("heatmap", "top_k"), lambda: pub.publish(msg))


def _send_while_inactive(node, out: Collector, pub, frame: np.ndarray, sec: int,
                         diagnostics: str) -> int:
    """Frames sent while the node is inactive: none is forwarded (the node's counter) or
    published; /diagnostics goes on and says inactive. The forward count."""
    forwards = node.forwards
    msg = image_msg(frame, "rgb8", header(sec))
    for _ in range(5):
        pub.publish(msg)
    values = _quiet(out, diagnostics)
    assert values["state"] == "inactive"
    assert node.forwards == forwards
    assert (sec, 0) not in out.by_stamp
    status = _statuses(out, diagnostics)[-1]
    assert status.message.startswith("inactive: no frames forwarded"), status.message
    return node.forwards


def test_configure_fails_on_a_bad_head_then_succeeds_once_it_is_fixed(tiny_dinov2_dir,
                                                                       tmp_path):
    """A head that does not load: configure fails, says why in one line (log and
    diagnostics), keeps nothing running; the parameter fixed while unconfigured, configure
    succeeds with that head."""
    missing = tmp_path / "missing.safetensors"
    good = _head_for(tiny_dinov2_dir, tmp_path / "good.safetensors")

    def make(context):
        return [AffordanceNode(context=context, namespace="/bad", parameter_overrides=overrides(
            str(tiny_dinov2_dir), autostart=False, head=str(missing),
            diagnostics_period=0.2))]

    with ros_session(make, single_threaded=True) as session:
        node, client = session.nodes[0], session.client
        manager = Lifecycle(client, "/bad/affordance")
        out = Collector(client, "/bad/affordance", outputs=())
        assert not manager.change(Transition.TRANSITION_CONFIGURE)
        assert manager.state() == "unconfigured"
        assert node.pipeline is None and not _model_threads()
        assert str(missing) in node.last_failure and "\n" not in node.last_failure
        values = out.wait_diagnostics(lambda v: "last failure" in v, "bad/affordance: frames")
        assert values["last failure"].startswith("configure failed: ")
        assert str(missing) in values["last failure"]

        assert node.set_parameters([Parameter("head", value=good)])[0].successful
        assert manager.change(Transition.TRANSITION_CONFIGURE)
        assert manager.state() == "inactive"
        assert node.pipeline.head is not None and node.last_failure == ""


def test_an_error_in_a_transition_releases_everything(tiny_dinov2_dir, monkeypatch):
    """A transition that raises (not a refusal): error processing releases the model and
    joins the workers, and the node is unconfigured, ready to be configured again."""
    import rclpy
    from rclpy.lifecycle import TransitionCallbackReturn

    from affordance_ros.ros import transport

    def broken(_self) -> None:
        raise RuntimeError("the middleware is gone")

    monkeypatch.setattr(transport.Subscriptions, "open", broken)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=0)
    node = None
    try:
        node = AffordanceNode(context=context, namespace="/err", parameter_overrides=overrides(
            str(tiny_dinov2_dir), autostart=False, model_workers=2))
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert len(_model_threads()) == 2
        assert node.trigger_activate() == TransitionCallbackReturn.ERROR
        assert node.state == "unconfigured" and node.pipeline is None
        assert not _model_threads()
        monkeypatch.undo()
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_shutdown() == TransitionCallbackReturn.SUCCESS
        assert node.finalized and not _model_threads()
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_configure_refuses_a_depth_head_without_use_depth(tiny_dinov2_dir, tiny_backbone,
                                                          tmp_path, monkeypatch):
    """Every frame would be refused: configure fails in one line naming the head and the
    fix, before the (slow) backbone load, and nothing is left running; with use_depth it
    configures."""
    import rclpy
    from depth_heads import write_depth_heads
    from rclpy.lifecycle import TransitionCallbackReturn

    from affordance_ros.core import pipeline as pipeline_module

    path = write_depth_heads(tmp_path / "depth.safetensors", str(tiny_dinov2_dir),
                             tiny_backbone.feature_dim)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=0)
    nodes = []
    try:
        for use_depth in (False, True):
            nodes.append(AffordanceNode(
                context=context, namespace=f"/depth{int(use_depth)}",
                parameter_overrides=overrides(str(tiny_dinov2_dir), autostart=False,
                                              head=path, use_depth=use_depth)))
        refused, depth = nodes
        loads: list[tuple] = []
        monkeypatch.setattr(pipeline_module, "Backbone",
                            lambda *args, **kwargs: loads.append(args) or tiny_backbone)
        assert refused.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert loads == []   # refused before the backbone would load
        monkeypatch.undo()
        assert refused.pipeline is None and not _model_threads()
        assert f"{path}: a depth head scores from the depth, and use_depth is false" in \
            refused.last_failure and "\n" not in refused.last_failure
        assert depth.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert depth.pipeline.needs_depth()
        assert depth.trigger_shutdown() == TransitionCallbackReturn.SUCCESS
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
