"""How the node's messages travel: QoS of its inputs and outputs, matching a camera's
reliability, ``qos_overrides`` (REP-2003) and the Fast DDS large-frame profile.

Reliability of the image, depth and camera_info subscriptions follows ``image_reliability``
(``auto``: subscribe once a topic has publishers, reliable if they all are). An explicit
``qos_overrides.<topic>.subscription.reliability`` (params file or ``-p``) wins over that:
the input subscribes at once with it. Every other policy rclpy's
:class:`~rclpy.qos_overriding_options.QoSOverridingOptions` declares (history, depth,
reliability) can be overridden on every subscription and publisher of the node.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Callable, Iterable, MutableMapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSPolicyKind,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.qos_overriding_options import QoSOverridingOptions

from ..config import config_file

#: Parameters rclpy declares itself when an entity is created with QoSOverridingOptions
#: (REP-2003): given before the entity exists, they are not unknown.
QOS_OVERRIDES_PREFIX = "qos_overrides."

OUTPUT_DEPTH = 2
#: Input queue depth. The node's own scheduler keeps only the newest frame (and counts what
#: it drops); a depth of 1 let the middleware replace a frame unseen and uncounted whenever
#: the executor thread stalled for one frame period on a busy CPU (test_node_transport).
INPUT_DEPTH = 3
PUBLISHER_POLL_S = 0.25  # image_reliability auto: how often to look for a first publisher
LARGE_FRAMES_PROFILE = "fastdds_large_frames.xml"
#: Where Fast DDS looks for XML profiles: the variables (2.x reads the first, 3.x the second)
#: and the working directory.
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
FASTDDS_CWD_PROFILE = "DEFAULT_FASTRTPS_PROFILES.xml"
RELIABILITY = {"best_effort": ReliabilityPolicy.BEST_EFFORT,
               "reliable": ReliabilityPolicy.RELIABLE}
#: The policies a user may override on every entity (image_pipeline's choice, REP-2003).
OVERRIDABLE = (QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH, QoSPolicyKind.RELIABILITY)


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


def output_qos() -> QoSProfile:
    """Every output before overrides: reliable, volatile, the newest two."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=OUTPUT_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def input_qos(reliability: ReliabilityPolicy) -> QoSProfile:
    """An input before overrides: ``reliability``, volatile, :data:`INPUT_DEPTH`."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=INPUT_DEPTH,
                      reliability=reliability, durability=DurabilityPolicy.VOLATILE)


def overriding(reliability: bool = True) -> QoSOverridingOptions:
    """The overridable policies of an entity; without ``reliability`` for an input whose
    reliability is matched to its publishers (rclpy keeps a declared override parameter for
    the node's life, so the first match would otherwise pin every later activation)."""
    return QoSOverridingOptions([p for p in OVERRIDABLE
                                 if reliability or p != QoSPolicyKind.RELIABILITY])


def override_name(topic: str, entity: str, policy: str) -> str:
    """The parameter that overrides ``policy`` of a ``subscription`` or ``publisher`` on the
    fully qualified ``topic``."""
    return f"{QOS_OVERRIDES_PREFIX}{topic}.{entity}.{policy}"


def unmatched_overrides(given: Iterable[str], subscriptions: Iterable[str],
                        publishers: Iterable[str]) -> list[str]:
    """Each given ``qos_overrides.*`` parameter that no entity of the node reads (fully
    qualified topics), with the closest that would, in one line: rclpy ignores them."""
    entities = {(topic, entity) for entity, topics in (("subscription", subscriptions),
                                                       ("publisher", publishers))
                for topic in topics}
    policies = [policy.name.lower() for policy in OVERRIDABLE]
    known = [override_name(*entity, policy) for entity in entities for policy in policies]
    problems = []
    for name in sorted(n for n in given if n.startswith(QOS_OVERRIDES_PREFIX) and n not in known):
        entity, _, policy = name.removeprefix(QOS_OVERRIDES_PREFIX).rpartition(".")
        topic, _, kind = entity.rpartition(".")  # ROS topic names hold no dots
        if (topic, kind) in entities:
            problems.append(f"{name}: {policy} cannot be overridden, ignored (only "
                            f"{', '.join(policies)})")
            continue
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        problems.append(f"{name} matches no topic of the node, ignored{hint}")
    return problems


def reliability_override(node: Node, topic: str) -> ReliabilityPolicy | None:
    """The reliability given for ``topic``'s subscription (``qos_overrides`` in a params file
    or ``-p``), or None. Raises ValueError naming the parameter for a value that is not one."""
    name = override_name(node.resolve_topic_name(topic), "subscription", "reliability")
    given = node._parameter_overrides.get(name)  # no public getter before it is declared
    if given is None:
        return None
    try:
        return RELIABILITY[str(given.value).lower()]
    except KeyError:
        raise ValueError(f"parameter {name}: {given.value!r} is not one of "
                         f"{', '.join(RELIABILITY)}") from None


class QosProblems:
    """Incompatible-QoS events, logged once per topic with the policy and the fix."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self.topics: set[str] = set()

    def report(self, topic: str, event: Any, what: str) -> None:
        if topic in self.topics:
            return
        self.topics.add(topic)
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
        self._node.get_logger().error(f"incompatible QoS on {topic}: this {what} cannot be "
                                      f"matched with a peer (policy {policy}){hint}")


@dataclass(frozen=True)
class Input:
    """One input topic: its message class and what is called with each message."""

    topic: str
    kind: type
    callback: Callable[[Any], None]


class Subscriptions:
    """The node's inputs while it is active: :meth:`open` subscribes (each input with an
    explicit reliability override or a fixed ``image_reliability`` at once, the others once
    their topic has publishers), :meth:`close` destroys them all."""

    def __init__(self, node: Node, inputs: list[Input], reliability: str, image_topic: str,
                 problems: QosProblems, on_lost: Callable[[Any], None]) -> None:
        self._node, self.inputs, self._reliability = node, inputs, reliability
        self._image_topic, self._problems, self._on_lost = image_topic, problems, on_lost
        self.qos: dict[str, str] = {}  # topic -> the reliability it was subscribed with
        self.image: Any = None  # the image subscription once there is one
        self._created: list[Any] = []
        self._waiting: list[Input] = []
        self._poll: Any = None

    def open(self) -> None:
        """Subscribe (module docstring); ValueError for a malformed override."""
        for item in self.inputs:
            override = reliability_override(self._node, item.topic)
            if override is not None:
                self._subscribe(item, override, "override")
            elif self._reliability != "auto":
                self._subscribe(item, RELIABILITY[self._reliability], "")
            else:
                self._waiting.append(item)
        self._subscribe_published()
        for item in self._waiting:
            self._node.get_logger().info(
                f"waiting for a publisher on {self._node.resolve_topic_name(item.topic)} to "
                "match its reliability (image_reliability auto)")
        if self._waiting:
            self._poll = self._node.create_timer(PUBLISHER_POLL_S, self._subscribe_published)

    def close(self) -> None:
        """Destroy every subscription and the publisher poll."""
        if self._poll is not None:
            self._node.destroy_timer(self._poll)
        for subscription in self._created:
            self._node.destroy_subscription(subscription)
        self._created, self._waiting, self._poll, self.image = [], [], None, None
        self.qos.clear()

    def _subscribe_published(self) -> None:
        """``image_reliability`` auto: subscribe each waiting input once its topic has
        publishers, reliable if every one of them is, else best-effort (what rosbag2 does: a
        best-effort subscription to a reliable publisher makes its large frames best-effort
        too, and a reliable one cannot match a best-effort publisher)."""
        waiting = []
        for item in self._waiting:
            reliability = matched_reliability(self._node.get_publishers_info_by_topic(
                self._node.resolve_topic_name(item.topic)))
            if reliability is None:
                waiting.append(item)
            else:
                self._subscribe(item, reliability, "auto")
        self._waiting = waiting
        if not waiting and self._poll is not None:
            self._poll.cancel()

    def _subscribe(self, item: Input, reliability: ReliabilityPolicy, how: str) -> None:
        qos = input_qos(reliability)
        topic = item.topic
        events = SubscriptionEventCallbacks(
            incompatible_qos=lambda event: self._problems.report(topic, event, what),
            message_lost=self._on_lost if topic == self._image_topic else None)
        subscription = self._node.create_subscription(
            item.kind, topic, item.callback, qos, event_callbacks=events,
            qos_overriding_options=overriding(reliability=how != "auto"))
        name = subscription.qos_profile.reliability.name.lower()
        self.qos[topic] = f"{name} ({how})" if how else name
        what = f"subscription ({self.qos[topic]}, depth {subscription.qos_profile.depth})"
        self._created.append(subscription)
        if topic == self._image_topic:
            self.image = subscription
        self._node.get_logger().info(f"listening on {subscription.topic_name} ({what})")
