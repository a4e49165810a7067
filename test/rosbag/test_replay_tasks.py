"""A multi-task head through the one frame path: the bag replay writes every task's
``/affordance/<task>/heatmap`` and ``/affordance/<task>/top_k`` (and scores each task
against the labels), and the live node publishes the very same messages for the same
frames."""

from __future__ import annotations

import threading
import time

import pytest
from node_harness import image_msg, overrides, ros_session
from sensor_msgs.msg import Image, PointCloud2

from affordance_ros.config import load_defaults
from affordance_ros.core.encodings import rgb_to_fields, scalar_to_fields
from affordance_ros.core.head import Head, HeadFile, HeadInfo, ScoringHead, save_heads
from affordance_ros.core.pipeline import build_pipeline
from affordance_ros.ros.node import AffordanceNode
from affordance_ros.rosbag import replay as bag_replay
from affordance_ros.rosbag import storage as bag_storage
from affordance_ros.synthetic import scenes

Msg = bag_storage.TYPESTORE.types
IMAGE, LABELS = "/cam/image", "/cam/graspable"
TASKS = ("graspable", "cut", "scoop")
START_NS = 1_700_000_000 * 10**9
WAIT_S = 60.0


@pytest.fixture(scope="module")
def heads_path(tiny_backbone, tmp_path_factory) -> str:
    import torch

    heads = []
    for seed, task in enumerate(TASKS):
        torch.manual_seed(seed)
        info = HeadInfo(backbone=tiny_backbone.spec, feature_dim=tiny_backbone.feature_dim,
                        mode="full", input_size=224, task=task)
        heads.append(Head(ScoringHead(tiny_backbone.feature_dim).eval(), info))
    return str(save_heads(HeadFile(heads), tmp_path_factory.mktemp("heads") / "t.safetensors"))


@pytest.fixture(scope="module")
def scene_frames() -> list[scenes.SceneFrame]:
    return list(scenes.sequence(7, n_scenes=1, frames_per_scene=3, width=96, height=72,
                                sweep=3.0))


def _header(stamp_ns: int):
    return Msg["std_msgs/msg/Header"](
        stamp=Msg["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                 nanosec=stamp_ns % 10**9),
        frame_id="cam_optical")


def _stamp(i: int) -> int:
    return START_NS + i * 200_000_000


def _write_bag(path, frames) -> None:
    with bag_storage.BagWriter(path, "mcap") as writer:
        for i, frame in enumerate(frames):
            for topic, fields in ((IMAGE, rgb_to_fields(frame.rgb)),
                                  (LABELS, scalar_to_fields(frame.mask))):
                writer.write_message(topic, "sensor_msgs/msg/Image", _stamp(i) + 10**7,
                                     Msg["sensor_msgs/msg/Image"](header=_header(_stamp(i)),
                                                                  **fields.as_dict()))


def _settings(tiny_dinov2_dir, head: str) -> dict:
    return {**load_defaults(), "backbone": str(tiny_dinov2_dir), "device": "cpu",
            "dtype": "float32", "head": head}


@pytest.fixture(scope="module")
def replayed(tmp_path_factory, scene_frames, tiny_dinov2_dir, heads_path):
    folder = tmp_path_factory.mktemp("replay")
    _write_bag(folder / "in", scene_frames)
    pipeline = build_pipeline(_settings(tiny_dinov2_dir, heads_path))
    result = bag_replay.replay(folder / "in", folder / "out", pipeline, image_topic=IMAGE,
                               labels_topic=LABELS, progress=False)
    out: dict[str, list] = {}
    with bag_storage.open_bag(folder / "out") as reader:
        for conn, _, raw in bag_storage.messages(reader, folder / "out"):
            out.setdefault(conn.topic, []).append(
                bag_storage.deserialize(raw, conn.msgtype, conn.topic))
    return result, out


def test_replay_writes_each_task_topic_and_scores_each_task(replayed, scene_frames):
    result, out = replayed
    n = len(scene_frames)
    for task in TASKS:
        for name in ("heatmap", "top_k"):
            msgs = out[f"/affordance/{task}/{name}"]
            assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in msgs] == \
                [divmod(_stamp(i), 10**9) for i in range(n)]
    # The main task's topics are ~/heatmap's messages; another task's are its own.
    for main, first, other in zip(out["/affordance/heatmap"], out["/affordance/graspable/heatmap"],
                                  out["/affordance/cut/heatmap"], strict=True):
        assert bytes(main.data) == bytes(first.data) != bytes(other.data)
    means = result.metric_means()
    assert list(means) == ["baseline", "head", "task cut", "task scoop"]
    assert means["task cut"] != means["head"]
    assert "| task scoop |" in result.markdown()


def test_the_node_publishes_the_replays_task_messages(replayed, scene_frames, tiny_dinov2_dir,
                                                       heads_path):
    """The same frames into the live node, every task topic subscribed: each task message
    equals the replay's (header, size, encoding and data bytes)."""
    _, replay_out = replayed
    topics = [f"{task}/{name}" for task in TASKS for name in ("heatmap", "top_k")]
    got: dict[str, dict[int, object]] = {t: {} for t in topics}
    cond = threading.Condition()

    def store(topic: str, msg) -> None:
        with cond:
            got[topic][msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = msg
            cond.notify_all()

    settings = _settings(tiny_dinov2_dir, heads_path)

    def make(context):
        return [AffordanceNode(context=context, namespace="/tt", parameter_overrides=overrides(
            settings["backbone"], head=heads_path))]

    with ros_session(make) as session:
        node, client = session.nodes[0], session.client
        for topic in topics:
            kind = Image if topic.endswith("heatmap") else PointCloud2
            client.create_subscription(kind, f"/tt/affordance/{topic}",
                                       lambda m, t=topic: store(t, m), 10)
        deadline = time.monotonic() + WAIT_S
        while node.tasks_wanted() != list(TASKS) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert node.tasks_wanted() == list(TASKS)
        pub = client.create_publisher(Image, "/tt/image", 10)
        for i, frame in enumerate(scene_frames):
            msg = image_msg(frame.rgb, "rgb8", _rclpy_header(_stamp(i)))
            deadline = time.monotonic() + WAIT_S
            with cond:
                while not all(_stamp(i) in got[t] for t in topics):
                    assert time.monotonic() < deadline, f"frame {i}: got {got}"
                    pub.publish(msg)
                    cond.wait(0.5)
    for topic in topics:
        for i, bag_msg in enumerate(replay_out[f"/affordance/{topic}"]):
            live = got[topic][_stamp(i)]
            assert (live.header.stamp.sec, live.header.stamp.nanosec, live.header.frame_id) \
                == (bag_msg.header.stamp.sec, bag_msg.header.stamp.nanosec,
                    bag_msg.header.frame_id)
            assert (live.height, live.width) == (bag_msg.height, bag_msg.width)
            assert bytes(live.data) == bytes(bag_msg.data), (topic, i)


def _rclpy_header(stamp_ns: int):
    from node_harness import header

    return header(stamp_ns // 10**9, stamp_ns % 10**9, "cam_optical")
