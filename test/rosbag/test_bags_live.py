"""`affordance play` feeds the running node over DDS and `affordance record` captures its
output: the same heatmaps, with the bag's headers, as replaying the frames offline. A
recorder stopped by SIGTERM finishes its bag; one killed by SIGKILL leaves what it flushed,
which `affordance bag-reindex` makes a whole bag again."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest

from affordance_ros import cli
from affordance_ros.core.encodings import compressed_to_rgb
from affordance_ros.core.pipeline import Pipeline
from affordance_ros.ros.messages import CLOUD_FIELDS
from affordance_ros.rosbag import reindex as bag_reindex
from affordance_ros.rosbag import storage as bag_storage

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
        # image_reliability auto: the node subscribes once play's publishers appear
        _wait_for("the node", lambda: probe.count_publishers("/affordance/heatmap") > 0, procs)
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

    with bag_storage.open_bag(BAG) as reader:
        sent = {(m.header.stamp.sec, m.header.stamp.nanosec): m for m in (
            bag_storage.deserialize(raw, c.msgtype, c.topic) for c, _, raw in bag_storage.messages(
                reader, BAG, [c for c in reader.connections if c.topic == COLOUR]))}
    with bag_storage.open_bag(out) as reader:
        got: dict[str, list] = {}
        for c, _, raw in bag_storage.messages(reader, out):
            got.setdefault(c.topic, []).append(bag_storage.deserialize(raw, c.msgtype, c.topic))
    heatmaps, clouds = got["/affordance/heatmap"], got["/affordance/top_k"]
    assert len(heatmaps) >= 3 and len(clouds) >= 3  # a busy node drops stale frames
    pipeline = Pipeline(tiny_backbone)
    for heat in heatmaps[:3]:
        key = (heat.header.stamp.sec, heat.header.stamp.nanosec)
        assert key in sent and heat.header.frame_id == sent[key].header.frame_id
        expected = pipeline.process(compressed_to_rgb(sent[key])).heatmap
        values = np.frombuffer(heat.data.tobytes(), "<f4").reshape(heat.height, heat.width)
        np.testing.assert_array_equal(values, expected)
    xyz = [np.frombuffer(c.data.tobytes(), "<f4").reshape(-1, len(CLOUD_FIELDS))[:, :3]
           for c in clouds]
    # depth and camera_info paired live too (a best-effort depth frame may be lost)
    assert any(np.isfinite(points).all() for points in xyz)


CHATTER = "/bags_live/chatter"
#: Fewer than the recorder's subscription queue (100), so a stalled recorder loses none.
N_SENT = 60
#: How long a recorder may take to put the messages it received into its bag's file.
FLUSH_WAIT_S = 20.0


def _flushed(bag: Path, storage: str) -> int:
    """Messages a killed recorder would leave readable in ``bag``'s storage file now."""
    if storage == "sqlite3":
        try:
            with closing(sqlite3.connect(f"file:{bag / bag.name}.db3?mode=ro", uri=True)) as db:
                return db.execute("SELECT count(*) FROM messages").fetchone()[0]
        except sqlite3.Error:
            return 0
    try:
        return sum(1 for _ in bag_reindex.salvage(bag / f"{bag.name}.mcap")[1])
    except bag_storage.BagError:
        return 0


@pytest.fixture
def chatter(ros_env):
    """A reliable std_msgs/String publisher on CHATTER in this process (domain DOMAIN_ID)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    node = rclpy.create_node("bags_live_chatter", context=context)
    yield node.create_publisher(String, CHATTER, QoSProfile(
        depth=N_SENT, reliability=ReliabilityPolicy.RELIABLE)), String
    node.destroy_node()
    context.try_shutdown()


def _record_chatter(out: Path, storage: str, chatter, env) -> subprocess.Popen:
    """`affordance record CHATTER` fed N_SENT messages; returns once they are all in the
    bag's file, which a recorder flushes as it goes (so a SIGKILL leaves them readable)."""
    publisher, string = chatter
    recorder = _affordance("record", CHATTER, "-o", str(out), "--storage", storage, env=env)
    try:
        _wait_for("the recorder", lambda: publisher.get_subscription_count() > 0, [recorder])
        for i in range(N_SENT):
            publisher.publish(string(data=f"message {i}"))
            time.sleep(0.005)
        deadline = time.monotonic() + FLUSH_WAIT_S
        while (flushed := _flushed(out, storage)) < N_SENT:
            if recorder.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"{flushed} of {N_SENT} messages in {out}'s file")
            time.sleep(0.1)
    except BaseException:
        recorder.kill()
        print(recorder.communicate()[0])
        raise
    return recorder


def _chatter_in(bag: Path) -> list[str]:
    with bag_storage.open_bag(bag) as reader:
        return [bag_storage.deserialize(raw, c.msgtype, c.topic).data
                for c, _, raw in bag_storage.messages(reader, bag)]


def test_sigterm_finishes_the_recording_like_ctrl_c(tmp_path, ros_env, chatter):
    """What timeout, systemd, docker and launch send: the bag is finished in place."""
    out = tmp_path / "recorded"
    recorder = _record_chatter(out, "mcap", chatter, ros_env)
    recorder.terminate()
    log = recorder.communicate(timeout=WAIT_S)[0]
    assert recorder.returncode == 0, log
    assert f"{out}: {CHATTER} {N_SENT}" in log
    assert _chatter_in(out) == [f"message {i}" for i in range(N_SENT)]
    assert [p.name for p in tmp_path.iterdir()] == ["recorded"]   # no hidden leftovers


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_killed_recording_is_rebuilt_by_bag_reindex(tmp_path, ros_env, chatter, capsys,
                                                       storage):
    """SIGKILL: what was flushed is in the bag's file; reading says how to rebuild it, and
    `affordance bag-reindex` makes it a whole bag again, with every message."""
    out = tmp_path / "recorded"
    recorder = _record_chatter(out, storage, chatter, ros_env)
    recorder.kill()
    recorder.communicate(timeout=WAIT_S)
    with pytest.raises(bag_storage.BagError, match=f"affordance bag-reindex {out}"):
        bag_storage.open_bag(out).__enter__()
    assert cli.main(["bag-reindex", str(out)]) == 0
    assert capsys.readouterr().out.endswith(f"{CHATTER} {N_SENT}\n")
    assert _chatter_in(out) == [f"message {i}" for i in range(N_SENT)]
    assert [p.name for p in tmp_path.iterdir()] == ["recorded"]
