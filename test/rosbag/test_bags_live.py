"""`affordance play` feeds the running node over DDS and `affordance record` captures its
output: the same heatmaps, with the bag's headers, as replaying the frames offline."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from affordance_ros.core.encodings import compressed_to_rgb
from affordance_ros.core.pipeline import Pipeline
from affordance_ros.rosbag import bags

rclpy = pytest.importorskip("rclpy")

REPO = Path(__file__).resolve().parents[2]
BAG = REPO / "bags" / "tabletop_demo"
COLOUR = "/camera/color/image_raw/compressed"
DEPTH = "/camera/aligned_depth_to_color/image_raw"
INFO = "/camera/color/camera_info"
#: A domain of this run only, apart from the node tests' range (20-219).
DOMAIN_ID = 222 + os.getpid() % 10
WAIT_S = 60.0


@pytest.fixture
def ros_env() -> dict[str, str]:
    return {**os.environ, "ROS_DOMAIN_ID": str(DOMAIN_ID),
            "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "PYTHONUNBUFFERED": "1"}


def _affordance(*args: str, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "affordance_ros.cli", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=REPO)


def _wait_for(what: str, condition, procs) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        for proc in procs:
            if proc.poll() is not None:
                pytest.fail(f"{proc.args[3]} exited while waiting for {what}: "
                            f"{proc.stdout.read()}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.2)


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.stdout.read()


def test_play_feeds_the_node_and_record_captures_its_output(tmp_path, ros_env,
                                                             tiny_dinov2_dir, tiny_backbone):
    out = tmp_path / "recorded"
    node = _affordance("node", "--ros-args", "-p", f"backbone:={tiny_dinov2_dir}",
                       "-p", "device:=cpu", "-p", "dtype:=float32", "-p", "mode:=full",
                       "-p", "use_compressed:=true", "-p", "use_depth:=true",
                       "-r", f"image/compressed:={COLOUR}", "-r", f"depth:={DEPTH}",
                       "-r", f"camera_info:={INFO}", env=ros_env)
    procs = [node]
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    try:
        probe = rclpy.create_node("bags_live_probe", context=context)
        _wait_for("the node", lambda: probe.count_publishers("/affordance/heatmap") > 0
                  and probe.count_subscribers(COLOUR) > 0, procs)
        recorder = _affordance("record", "/affordance/heatmap", "/affordance/top_k",
                               "-o", str(out), env=ros_env)
        procs.append(recorder)
        _wait_for("the recorder", lambda: probe.count_subscribers("/affordance/heatmap") > 0
                  and probe.count_subscribers("/affordance/top_k") > 0, procs)
        play = subprocess.run(
            [sys.executable, "-m", "affordance_ros.cli", "play", str(BAG), "--rate", "1",
             "--delay", "1", "--topics", COLOUR, DEPTH, INFO],
            env=ros_env, capture_output=True, text=True, timeout=WAIT_S, cwd=REPO)
        assert play.returncode == 0, play.stdout + play.stderr
        assert "published 90 messages" in play.stdout
        time.sleep(2.0)  # the last frames through the node and into the bag
        record_log = _stop(recorder)  # Ctrl-C: the recorder finishes its bag
        assert recorder.returncode == 0, record_log
        probe.destroy_node()
    finally:
        node_log = _stop(node)
        context.try_shutdown()
    assert "Traceback" not in node_log, node_log

    with bags.open_bag(BAG) as reader:
        sent = {(m.header.stamp.sec, m.header.stamp.nanosec): m for m in (
            bags.deserialize(raw, c.msgtype, c.topic) for c, _, raw in bags.messages(
                reader, BAG, [c for c in reader.connections if c.topic == COLOUR]))}
    with bags.open_bag(out) as reader:
        got: dict[str, list] = {}
        for c, _, raw in bags.messages(reader, out):
            got.setdefault(c.topic, []).append(bags.deserialize(raw, c.msgtype, c.topic))
    heatmaps, clouds = got["/affordance/heatmap"], got["/affordance/top_k"]
    assert len(heatmaps) >= 3 and len(clouds) >= 3  # a busy node drops stale frames
    pipeline = Pipeline(tiny_backbone)
    for heat in heatmaps[:3]:
        key = (heat.header.stamp.sec, heat.header.stamp.nanosec)
        assert key in sent and heat.header.frame_id == sent[key].header.frame_id
        expected = pipeline.process_frame(compressed_to_rgb(sent[key])).heatmap
        values = np.frombuffer(heat.data.tobytes(), "<f4").reshape(heat.height, heat.width)
        np.testing.assert_array_equal(values, expected)
    xyz = [np.frombuffer(c.data.tobytes(), "<f4").reshape(-1, 6)[:, :3] for c in clouds]
    # depth and camera_info paired live too (a best-effort depth frame may be lost)
    assert any(np.isfinite(points).all() for points in xyz)
