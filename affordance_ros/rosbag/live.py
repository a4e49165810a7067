"""The live doors over DDS: play a bag's messages and record topics into a bag, as
``ros2 bag play`` / ``ros2 bag record`` do, for machines without ros2cli. The only module of
the bag tools that imports rclpy, and only inside its functions.

:func:`record` writes its bag in place as it grows (``rosbag2`` does the same), handing what
arrived to the storage file every :data:`FLUSH_PERIOD_S`: a recorder killed outright leaves
a bag that ``affordance bag-reindex`` rebuilds from what was flushed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .stop import StopRequest
from .storage import TYPESTORE, BagError, BagWriter, check_output, messages, open_bag, topic_types

#: Seconds between a recorder's flushes: what a killed recorder loses at most.
FLUSH_PERIOD_S = 1.0


def message_class(msgtype: str) -> type:
    """The installed rclpy message class of ``pkg/msg/Name``."""
    import importlib

    package, kind, name = [*msgtype.split("/"), "", ""][:3]
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError, ValueError) as exc:
        raise BagError(f"message type {msgtype} is not installed for rclpy ({exc})") from exc


def _rclpy() -> Any:
    try:
        import rclpy
        import rclpy.executors
        import rclpy.qos
    except ImportError as exc:
        raise BagError(f"play and record need rclpy (ROS 2 Jazzy): {exc}") from exc
    return rclpy


@contextmanager
def _ros_node(name: str):
    """An rclpy node with its own context and executor, shut down on exit."""
    rclpy = _rclpy()
    context = rclpy.Context()
    rclpy.init(context=context)
    node = executor = None
    try:
        node = rclpy.create_node(name, context=context)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        yield node, executor
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        context.try_shutdown()


def _sleep_until(deadline: float, stop: StopRequest) -> None:
    while not stop.requested and (left := deadline - time.monotonic()) > 0:
        time.sleep(min(left, 0.05))


def play(in_bag: str | Path, rate: float = 1.0, loop: bool = False, delay: float = 0.5,
         topics: list[str] | None = None, log: Callable[[str], None] = print) -> int:
    """Publish the bag's messages on their topics at recorded timing (scaled by ``rate``);
    the CDR bytes go out as stored. Returns the number of messages published."""
    qos_module = _rclpy().qos
    QoSProfile, ReliabilityPolicy = qos_module.QoSProfile, qos_module.ReliabilityPolicy

    if not (math.isfinite(rate) and rate > 0):
        raise BagError(f"rate must be a positive number, got {rate}")
    if not (math.isfinite(delay) and delay >= 0):
        raise BagError(f"delay must be a number of seconds >= 0, got {delay}")
    with open_bag(in_bag) as reader:
        connections = [c for c in reader.connections if not topics or c.topic in topics]
        missing = sorted(set(topics or ()) - {c.topic for c in connections})
        if missing:
            raise BagError(f"topics not in {in_bag}: {', '.join(missing)}; topics: "
                           f"{', '.join(topic_types(reader))}")
        if not connections or sum(c.msgcount for c in connections) == 0:
            raise BagError(f"{in_bag}: nothing to play (no messages)")
        classes = {c.topic: message_class(c.msgtype) for c in connections}
        published = 0
        with _ros_node("affordance_play") as (node, _), StopRequest() as stop:
            qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
            publishers = {t: node.create_publisher(cls, t, qos) for t, cls in classes.items()}
            log(f"playing {in_bag}: {', '.join(classes)} at {rate}x" + (" (loop)" if loop else ""))
            _sleep_until(time.monotonic() + delay, stop)  # let subscribers discover us
            while not stop.requested:
                first: int | None = None
                wall = time.monotonic()
                for conn, log_time, raw in messages(reader, in_bag, connections):
                    first = log_time if first is None else first
                    _sleep_until(wall + (log_time - first) / 1e9 / rate, stop)
                    if stop.requested:
                        break
                    publishers[conn.topic].publish(bytes(raw))
                    published += 1
                if not loop:
                    break
        return published


def record(out_bag: str | Path, topics: list[str], duration: float | None = None,
           storage: str = "mcap", log: Callable[[str], None] = print) -> dict[str, int]:
    """Subscribe to ``topics`` (types found by discovery) and write every message that
    arrives, stamped with its receive time, until ``duration`` seconds, Ctrl-C or SIGTERM.
    The bag grows in place and is flushed every :data:`FLUSH_PERIOD_S` (see
    :class:`BagWriter` ``incremental``)."""
    qos_module = _rclpy().qos
    QoSProfile, ReliabilityPolicy = qos_module.QoSProfile, qos_module.ReliabilityPolicy

    if not topics:
        raise BagError("record needs at least one topic")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise BagError(f"duration must be a positive number of seconds, got {duration}")
    wanted = [t if t.startswith("/") else f"/{t}" for t in topics]
    subscriptions: dict[str, Any] = {}
    check_output(Path(out_bag))  # before starting ROS
    with _ros_node("affordance_record") as (node, executor), StopRequest() as stop, \
            BagWriter(out_bag, storage, incremental=True) as writer:
        log(f"recording {', '.join(wanted)} -> {out_bag}"
            + (f" for {duration} s" if duration else " until Ctrl-C"))
        end = time.monotonic() + duration if duration else float("inf")
        next_flush = time.monotonic() + FLUSH_PERIOD_S
        clock = node.get_clock()

        def store(topic: str, msgtype: str) -> Callable[[bytes], None]:
            connection = writer.connection(topic, msgtype)
            return lambda raw: writer.write(connection, clock.now().nanoseconds, raw)

        while not stop.requested and time.monotonic() < end:
            if len(subscriptions) < len(wanted):
                found = dict(node.get_topic_names_and_types())
                for topic in wanted:
                    if topic in subscriptions or topic not in found:
                        continue
                    msgtype = found[topic][0]
                    if msgtype not in TYPESTORE.types:
                        raise BagError(f"topic {topic}: message type {msgtype} is unknown to "
                                       f"the ROS 2 Jazzy typestore")
                    reliable = all(
                        info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                        for info in node.get_publishers_info_by_topic(topic))
                    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE
                                     if reliable else ReliabilityPolicy.BEST_EFFORT)
                    subscriptions[topic] = node.create_subscription(
                        message_class(msgtype), topic, store(topic, msgtype), qos, raw=True)
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() >= next_flush:
                writer.flush()
                next_flush = time.monotonic() + FLUSH_PERIOD_S
        silent = [t for t in wanted if t not in subscriptions]
        if silent:
            log(f"warning: never saw a publisher on {', '.join(silent)}")
        return {t: writer.counts.get(t, 0) for t in wanted}
