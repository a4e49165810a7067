"""Live-DDS helpers for the node tests: a private domain, an executor thread, a client node
that publishes frames and collects the node's outputs by input stamp."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import cv2
import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2
from std_msgs.msg import Header

#: A domain of this test run only (other engineers run DDS tests on the same machine).
DOMAIN_ID = os.getpid() % 200 + 20
WAIT_S = 30.0
RESEND_S = 0.25
OUTPUT_CLASSES = {"heatmap": Image, "overlay": Image, "top_k": PointCloud2,
                  "top_k_poses": PoseArray, "grasps": PoseArray}


def ros_environment() -> dict[str, str]:
    """Environment for this run's DDS traffic: private domain, loopback discovery only."""
    return {"ROS_DOMAIN_ID": str(DOMAIN_ID), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}


def overrides(backbone: str, **values: Any) -> list[Parameter]:
    """Parameters of a node under test: ``backbone`` on the CPU in float32, then ``values``."""
    values = {"backbone": backbone, "device": "cpu", "dtype": "float32", **values}
    return [Parameter(name, value=value) for name, value in values.items()]


def header(sec: int, nanosec: int = 0, frame_id: str = "camera_optical") -> Header:
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def stamp_key(msg: Any) -> tuple[int, int]:
    return msg.header.stamp.sec, msg.header.stamp.nanosec


def image_msg(rgb: np.ndarray, encoding: str, head: Header, pad: int = 0,
              bigendian: bool = False) -> Image:
    """An Image holding ``rgb`` in ``encoding`` (rows padded by ``pad`` bytes)."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    if encoding == "rgb8":
        pixels = rgb
    elif encoding == "bgr8":
        pixels = rgb[..., ::-1]
    elif encoding in ("rgba8", "bgra8"):
        colour = rgb if encoding == "rgba8" else rgb[..., ::-1]
        pixels = np.dstack([colour, np.full(rgb.shape[:2], 255, np.uint8)])
    elif encoding == "mono8":
        pixels = gray
    elif encoding == "mono16":
        pixels = gray.astype(np.dtype(">u2" if bigendian else "<u2")) * 257
    elif encoding == "yuv422":
        pixels = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_UYVY)
    elif encoding == "yuv422_yuy2":
        pixels = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_YUY2)
    elif encoding.startswith("bayer_"):
        pattern = encoding[len("bayer_"):-1]  # e.g. "rggb"
        channel = {"r": 0, "g": 1, "b": 2}
        pixels = np.empty(rgb.shape[:2], np.uint8)
        for i, letter in enumerate(pattern):
            dy, dx = divmod(i, 2)
            pixels[dy::2, dx::2] = rgb[dy::2, dx::2, channel[letter]]
    else:
        raise ValueError(f"no test encoder for {encoding}")
    rows = np.ascontiguousarray(pixels).reshape(rgb.shape[0], -1).view(np.uint8)
    if pad:
        rows = np.hstack([rows, np.zeros((rows.shape[0], pad), np.uint8)])
    msg = Image(header=head, height=rgb.shape[0], width=rgb.shape[1], encoding=encoding,
                is_bigendian=int(bigendian), step=rows.shape[1])
    msg.data = rows.tobytes()
    return msg


class Collector:
    """Subscribes to a node's outputs and diagnostics; keeps outputs by input stamp."""

    def __init__(self, client, prefix: str, outputs=tuple(OUTPUT_CLASSES)) -> None:
        self._cond = threading.Condition()
        self.by_stamp: dict[tuple[int, int], dict[str, Any]] = {}
        self.diagnostics: list[DiagnosticArray] = []
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.subscriptions = [
            client.create_subscription(OUTPUT_CLASSES[name], f"{prefix}/{name}",
                                       lambda msg, n=name: self._store(n, msg), qos)
            for name in outputs]
        self.subscriptions.append(client.create_subscription(
            DiagnosticArray, "/diagnostics", self._store_diagnostics, 10))

    def _store(self, name: str, msg: Any) -> None:
        with self._cond:
            self.by_stamp.setdefault(stamp_key(msg), {})[name] = msg
            self._cond.notify_all()

    def _store_diagnostics(self, msg: DiagnosticArray) -> None:
        with self._cond:
            self.diagnostics.append(msg)
            self._cond.notify_all()

    def wait(self, stamp: tuple[int, int], names, send: Callable[[], None],
             ready: Callable[[dict], bool] = lambda _: True,
             timeout: float = WAIT_S) -> dict[str, Any]:
        """Call ``send`` every RESEND_S until every output in ``names`` for ``stamp`` has
        arrived (and ``ready`` accepts them); best-effort inputs may lose the first try."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            send()
            with self._cond:
                self._cond.wait_for(lambda: self._complete(stamp, names, ready), RESEND_S)
                if self._complete(stamp, names, ready):
                    return dict(self.by_stamp[stamp])
        got = sorted(self.by_stamp.get(stamp, {}))
        raise AssertionError(f"outputs {sorted(names)} for stamp {stamp} not received in "
                             f"{timeout} s (got {got})")

    def _complete(self, stamp, names, ready) -> bool:
        got = self.by_stamp.get(stamp, {})
        return all(name in got for name in names) and ready(got)

    def wait_diagnostics(self, accept: Callable[[dict], bool], name: str,
                         timeout: float = WAIT_S) -> dict[str, str]:
        """Key/values of the first diagnostics status called ``name`` that ``accept`` takes."""
        deadline = time.monotonic() + timeout
        last: dict[str, str] | None = None
        while time.monotonic() < deadline:
            with self._cond:
                for array in self.diagnostics:
                    for status in array.status:
                        values = {kv.key: kv.value for kv in status.values}
                        if status.name == name:
                            if accept(values):
                                return values
                            last = values
                self._cond.wait(0.5)
        raise AssertionError(f"no /diagnostics status {name!r} matched in {timeout} s; "
                             f"the last one: {last}")


class Session:
    """A context, the nodes under test, a client node and an executor spinning them."""

    def __init__(self, context, nodes: list, client, executor, thread) -> None:
        self.context, self.nodes, self.client = context, nodes, client
        self.executor, self.thread = executor, thread


@contextmanager
def ros_session(make_nodes: Callable[[Any], list], single_threaded: bool = False
                ) -> Iterator[Session]:
    """Start a private-domain context with ``make_nodes(context)`` and a client node;
    tear everything down (threads joined) afterwards. ``single_threaded`` spins them on one
    thread, as ``affordance node`` does (a callback that blocks then blocks them all)."""
    os.environ.update(ros_environment())
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    nodes: list = []
    executor = None
    thread = None
    try:
        nodes = make_nodes(context)
        client = rclpy.create_node("affordance_test_client", context=context)
        nodes.append(client)
        executor = SingleThreadedExecutor(context=context) if single_threaded else \
            MultiThreadedExecutor(num_threads=2, context=context)
        for node in nodes:
            executor.add_node(node)
        thread = threading.Thread(target=executor.spin, name="test-executor", daemon=True)
        thread.start()
        yield Session(context, nodes[:-1], client, executor, thread)
    finally:
        if executor is not None:
            executor.shutdown()
        if thread is not None:
            thread.join(timeout=10)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
