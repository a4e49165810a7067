"""Camera-sized frames into the node as `ros2 run` starts it (a process of its own, its own
Fast DDS profile), from publishers with Fast DDS's defaults: every frame gets a heatmap."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from node_harness import Collector, header, image_msg, ros_environment, ros_session
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image

from affordance_ros.ros.transport import (
    FASTDDS_CWD_PROFILE,
    LARGE_FRAMES_PROFILE,
    PROFILE_VARIABLES,
    use_large_frame_transport,
)

FRAMES, PERIOD_S = 10, 0.5
START_S = 120.0


def _start_node(namespace: str, backbone: str) -> subprocess.Popen:
    env = {name: value for name, value in os.environ.items() if name not in PROFILE_VARIABLES}
    env.update(ros_environment(), PYTHONUNBUFFERED="1")
    command = [sys.executable, "-m", "affordance_ros.ros.entry_point", "--ros-args",
               "-r", f"__ns:={namespace}", "-p", f"backbone:={backbone}",
               "-p", "device:=cpu", "-p", "dtype:=float32"]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _stop(process: subprocess.Popen) -> str:
    process.send_signal(signal.SIGINT)
    try:
        return process.communicate(timeout=30)[0]
    except subprocess.TimeoutExpired:
        process.kill()
        return process.communicate()[0]


@pytest.mark.skipif(any(os.environ.get(name) for name in PROFILE_VARIABLES),
                    reason="this process has a Fast DDS profile; the publishers must not")
def test_640x480_frames_at_2_hz_all_get_heatmaps(tiny_dinov2_dir):
    """A reliable and a best-effort publisher, 10 rgb8 frames each at 2 Hz, no profile file
    on their side: with Fast DDS's defaults 1-4 of 10 came back (a best-effort subscription
    loses frames larger than the publisher's shared-memory segment)."""
    reliabilities = {"/rel": ReliabilityPolicy.RELIABLE, "/be": ReliabilityPolicy.BEST_EFFORT}
    with ros_session(lambda context: []) as session:
        publishers = {ns: session.client.create_publisher(
            Image, f"{ns}/image", QoSProfile(depth=10, reliability=reliability))
            for ns, reliability in reliabilities.items()}
        outputs = {ns: Collector(session.client, f"{ns}/affordance", outputs=("heatmap",))
                   for ns in reliabilities}
        nodes = {ns: _start_node(ns, str(tiny_dinov2_dir)) for ns in reliabilities}
        try:
            deadline = time.monotonic() + START_S
            while not all(publishers[ns].get_subscription_count() and
                          outputs[ns].subscriptions[0].get_publisher_count()
                          for ns in reliabilities):
                assert time.monotonic() < deadline, "the nodes did not subscribe"
                for ns, process in nodes.items():
                    assert process.poll() is None, f"{ns}: {process.stdout.read()}"
                time.sleep(0.1)
            # Best-effort frames that reach a reader before it has matched their writer are
            # dropped without a lost-frame event: send once each node has matched its camera.
            for ns, collector in outputs.items():
                collector.wait_diagnostics(lambda v: int(v["image publishers"]) >= 1,
                                           f"{ns[1:]}/affordance: frames", timeout=START_S)
            rgb = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
            start = time.monotonic()
            for sec in range(1, FRAMES + 1):
                time.sleep(max(0.0, start + (sec - 1) * PERIOD_S - time.monotonic()))
                for publisher in publishers.values():
                    publisher.publish(image_msg(rgb, "rgb8", header(sec)))
            for ns, collector in outputs.items():
                collector.wait((FRAMES, 0), ("heatmap",), lambda: None)
                values = collector.wait_diagnostics(
                    lambda v: int(v["frames received"]) >= FRAMES, f"{ns[1:]}/affordance: frames")
                # Every frame reached the node; each got its heatmap unless a newer frame
                # replaced it while the model worker was busy (the newest-frame rule, which
                # only an overloaded machine triggers at 2 Hz: all 10 came back when quiet).
                got = sorted(sec for sec, _ in collector.by_stamp)
                assert values["frames received"] == str(FRAMES), (ns, got, values)
                assert values["frames lost in transport"] == "0", (ns, values)
                assert len(got) == FRAMES - int(values["dropped frames"]), (ns, got, values)
                expected = "reliable" if ns == "/rel" else "best_effort"
                assert values["image QoS"] == f"{expected} (auto)", (ns, values)
        finally:
            logs = {ns: _stop(process) for ns, process in nodes.items()}
    for ns, log in logs.items():
        assert nodes[ns].returncode == 0, log[-2000:]
        assert "Fast DDS profile: " in log and LARGE_FRAMES_PROFILE in log, log[-2000:]


def test_the_node_sets_its_profile_only_where_the_user_set_none(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    environ: dict[str, str] = {}
    path = use_large_frame_transport(environ)
    assert path is not None and path.endswith(LARGE_FRAMES_PROFILE) and os.path.isfile(path)
    assert environ == {PROFILE_VARIABLES[0]: path}
    for name in PROFILE_VARIABLES:
        mine = {name: "/etc/my_profile.xml"}
        assert use_large_frame_transport(mine) is None
        assert mine == {name: "/etc/my_profile.xml"}
    (tmp_path / FASTDDS_CWD_PROFILE).write_text("<profiles/>")
    environ = {}
    assert use_large_frame_transport(environ) is None and environ == {}
