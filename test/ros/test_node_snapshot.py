"""The node's ~/snapshot over DDS (loopback, a private domain), on one executor thread as
``affordance node`` spins it: refusals, the files import-bag would write, views appended,
frames flowing while a snapshot is written; and the live half of the learning loop."""

from __future__ import annotations

import csv
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from node_harness import Collector, header, image_msg, overrides, ros_session
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_srvs.srv import Trigger

from affordance_ros import cli
from affordance_ros.core.encodings import scalar_to_fields
from affordance_ros.core.geometry import patch_labels
from affordance_ros.core.head import load_head
from affordance_ros.core.pipeline import Pipeline
from affordance_ros.learn.csvfiles import LABEL_COLUMNS
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.records import DataError
from affordance_ros.ros import snapshot_service
from affordance_ros.ros.node import AffordanceNode
from affordance_ros.rosbag import storage as bag_storage
from affordance_ros.synthetic import scenes

WAIT_S = 30.0


@pytest.fixture(scope="module")
def scene_frames() -> list[scenes.SceneFrame]:
    """Three distinct views of one synthetic tabletop, with depth and graspable masks."""
    return list(scenes.sequence(3, n_scenes=1, frames_per_scene=3, width=96, height=72,
                                sweep=3.0))


@pytest.fixture(scope="module")
def live(tiny_dinov2_dir, tmp_path_factory):
    tiny = str(tiny_dinov2_dir)
    data = tmp_path_factory.mktemp("snapshots") / "data"

    def make(context):
        return [AffordanceNode(context=context,
                               parameter_overrides=overrides(tiny, snapshot_dir=str(data))),
                AffordanceNode(context=context, namespace="/depthcam",
                               parameter_overrides=overrides(
                                   tiny, use_depth=True, use_compressed=True,
                                   image_reliability="reliable", snapshot_dir=str(data))),
                AffordanceNode(context=context, namespace="/idle",
                               parameter_overrides=overrides(tiny, snapshot_dir=str(data)))]

    with ros_session(make, single_threaded=True) as session:
        session.main, session.depthcam, session.idle = session.nodes
        session.out = Collector(session.client, "/affordance", outputs=("heatmap",))
        session.depth_out = Collector(session.client, "/depthcam/affordance",
                                      outputs=("heatmap",))
        session.image_pub = session.client.create_publisher(Image, "/image", 10)
        session.depth_pubs = (
            session.client.create_publisher(CompressedImage, "/depthcam/image/compressed", 10),
            session.client.create_publisher(Image, "/depthcam/depth", 10),
            session.client.create_publisher(CameraInfo, "/depthcam/camera_info", 10))
        session.params = AsyncParameterClient(session.client, "/affordance")
        session.services = {}
        yield session


_stamps = iter(range(5000, 10**7, 10))


def _wait(future, what: str):
    deadline = time.monotonic() + WAIT_S
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert future.done(), f"{what}: no answer in {WAIT_S} s"
    return future.result()


def _call_snapshot(live, node: str = "/affordance"):
    """Ask ``node``'s ~/snapshot; the future of its answer."""
    client = live.services.get(node)
    if client is None:
        client = live.services[node] = live.client.create_client(Trigger, f"{node}/snapshot")
        assert client.wait_for_service(timeout_sec=WAIT_S), f"{node}/snapshot not offered"
    return client.call_async(Trigger.Request())


def _snapshot(live, node: str = "/affordance") -> Trigger.Response:
    return _wait(_call_snapshot(live, node), f"{node}/snapshot")


def _show(live, rgb: np.ndarray) -> tuple[int, int]:
    """Publish ``rgb`` to the main node until its heatmap is out: the node's newest frame."""
    sec = next(_stamps)
    msg = image_msg(rgb, "rgb8", header(sec))
    live.out.wait((sec, 0), ("heatmap",), lambda: live.image_pub.publish(msg))
    return sec, 0


def _set(live, node, **values) -> None:
    results = node.set_parameters([Parameter(k, value=v) for k, v in values.items()])
    assert all(r.successful for r in results), [r.reason for r in results]


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not p.name.endswith(".lock")}


def test_refused_before_any_frame_has_arrived(live):
    answer = _snapshot(live, "/idle/affordance")
    assert not answer.success
    assert answer.message == "no frame has arrived on /idle/image yet"


@pytest.mark.parametrize("where", ["unset", "a file", "below a file", "read-only",
                                   "another input size"])
def test_refused_without_a_writable_snapshot_dir(live, scene_frames, tmp_path, where):
    if where == "read-only" and os.geteuid() == 0:
        pytest.skip("root writes into a read-only directory")
    _show(live, scene_frames[0].rgb)
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    read_only = tmp_path / "read_only"
    read_only.mkdir(mode=0o500)
    other = tmp_path / "other"
    other.mkdir()
    (other / "preprocessing.json").write_text('{"mode": "full", "input_size": 448}')
    root, reason = {
        "unset": ("", "snapshot_dir is not set (ros2 param set /affordance snapshot_dir "
                      "DATA_DIR)"),
        "a file": (str(blocker), f"{blocker}: not a directory"),
        "below a file": (str(blocker / "data"), f"cannot write {blocker / 'data'}: "
                                                "Not a directory"),
        "read-only": (str(read_only), "Permission denied"),
        "another input size": (str(other), "data was annotated with full 448px, not full "
                                           "224px"),
    }[where]
    kept = live.main.get_parameter("snapshot_dir").value
    _set(live, live.main, snapshot_dir=root)
    try:
        answer = _snapshot(live)
    finally:
        _set(live, live.main, snapshot_dir=kept)
    assert not answer.success and reason in answer.message, answer.message
    assert blocker.read_text() == "not a directory" and not any(read_only.iterdir())
    assert [p.name for p in other.iterdir()] == ["preprocessing.json"]


def test_bad_snapshot_parameters_are_refused_when_set(live):
    node = live.main
    for name, value, reason in [("snapshot_split", "test", "not one of train, eval"),
                                ("snapshot_object_id", "mug", "not <category>_<id>"),
                                ("snapshot_object_id", "mug 02", "not <category>_<id>")]:
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and reason in result.reason, (value, result.reason)
    assert node.get_parameter("snapshot_split").value == "train"
    assert node.get_parameter("snapshot_object_id").value == "object_01"


def test_snapshots_append_views_and_keep_the_split(live, scene_frames, tmp_path):
    root = tmp_path / "data"
    _set(live, live.main, snapshot_dir=str(root), snapshot_object_id="mug_02")
    try:
        answers = []
        for frame in scene_frames:
            _show(live, frame.rgb)
            answers.append(_snapshot(live))
        again = _snapshot(live)  # no new frame since
        _set(live, live.main, snapshot_split="eval")
        _show(live, scene_frames[0].rgb)
        other_split = _snapshot(live)
    finally:
        _set(live, live.main, snapshot_object_id="object_01", snapshot_split="train")
    assert [(a.success, a.message) for a in answers] == \
        [(True, f"images/mug_02_view{k}.png") for k in range(3)]
    assert not again.success
    assert again.message.endswith("already imported as images/mug_02_view2.png"), again.message
    assert not other_split.success and "is in the train split" in other_split.message
    data = DataDir(root)
    assert data.splits() == {"mug_02": "train"}
    for k, frame in enumerate(scene_frames):
        stored = cv2.imread(str(root / f"images/mug_02_view{k}.png"))[..., ::-1]
        assert np.array_equal(stored, frame.rgb)
    assert not (root / "depth").exists()  # use_depth false: colour only


def _depth_messages(frame: scenes.SceneFrame, sec: int):
    _, png = cv2.imencode(".png", frame.rgb[..., ::-1])
    colour = CompressedImage(header=header(sec, 500_000_000), format="png",
                             data=png.tobytes())
    depth = Image(header=header(sec, 502_000_000))
    scalar_to_fields(frame.depth_mm).fill(depth)
    fx, fy, cx, cy = frame.camera.k[0], frame.camera.k[4], frame.camera.k[2], frame.camera.k[5]
    info = CameraInfo(header=header(sec, 500_000_000), height=frame.camera.height,
                      width=frame.camera.width, distortion_model="plumb_bob", d=[0.0] * 5,
                      k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
    return colour, depth, info


def test_a_depth_snapshot_is_what_import_bag_writes_for_the_frame(live, scene_frames,
                                                                  tmp_path):
    """The same three messages snapshotted from the node and imported from a bag give the
    same files, byte for byte (the colour PNG kept as it came, depth, camera_info)."""
    frame = scene_frames[1]
    sec = next(_stamps)
    colour, depth, info = _depth_messages(frame, sec)
    colour_pub, depth_pub, info_pub = live.depth_pubs

    def send():
        info_pub.publish(info)
        depth_pub.publish(depth)
        time.sleep(0.05)  # depth before colour, as a driver interleaves them
        colour_pub.publish(colour)

    live.depth_out.wait((sec, 500_000_000), ("heatmap",), send)
    root = tmp_path / "snap"
    _set(live, live.depthcam, snapshot_dir=str(root), snapshot_object_id="bench_01")
    answer = _snapshot(live, "/depthcam/affordance")
    assert answer.success and answer.message == "images/bench_01_view0.png", answer.message

    bag = tmp_path / "bag"
    with bag_storage.BagWriter(bag) as writer:
        for topic, kind, msg in (("/cam/info", bag_storage.CAMERA_INFO_TYPE, info),
                                 ("/cam/depth", bag_storage.IMAGE_TYPE, depth),
                                 ("/cam/image/compressed", bag_storage.COMPRESSED_TYPE,
                                  colour)):
            writer.write(writer.connection(topic, kind), sec * 10**9, serialize_message(msg))
    imported = tmp_path / "imported"
    assert cli.main(["import-bag", str(bag), str(imported), "--image-topic",
                     "/cam/image/compressed", "--depth-topic", "/cam/depth",
                     "--camera-info-topic", "/cam/info", "--object-id", "bench_01"]) == 0
    snapped, from_bag = _files(root), _files(imported)
    assert snapped.pop("imports.csv") != from_bag.pop("imports.csv")  # the sources differ
    assert sorted(snapped) == ["camera_info/bench_01_view0.yaml", "depth/bench_01_view0.png",
                               "images/bench_01_view0.png", "object_split.csv"]
    assert snapped == from_bag
    assert snapped["images/bench_01_view0.png"] == colour.data.tobytes()

    colour, _, _ = _depth_messages(frame, sec + 5)  # no depth frame near this one
    live.depth_out.wait((sec + 5, 500_000_000), ("heatmap",),
                        lambda: colour_pub.publish(colour))
    answer = _snapshot(live, "/depthcam/affordance")
    assert answer.success and answer.message == "images/bench_01_view1.png (without depth: " \
        "none within depth_slop of the frame)", answer.message
    assert not (root / "depth" / "bench_01_view1.png").exists()
    assert (root / "camera_info" / "bench_01_view1.yaml").is_file()


def test_frames_keep_flowing_while_a_snapshot_is_written(live, scene_frames, tmp_path,
                                                         monkeypatch):
    """A snapshot held in its write: the node (on one executor thread) still takes new
    frames and publishes their heatmaps, and answers once the write is let go."""
    release, writing = threading.Event(), threading.Event()
    write = snapshot_service.write_snapshot

    def held(*args, **kwargs):
        writing.set()
        assert release.wait(WAIT_S)
        return write(*args, **kwargs)

    monkeypatch.setattr(snapshot_service, "write_snapshot", held)
    _set(live, live.main, snapshot_dir=str(tmp_path / "data"))
    _show(live, scene_frames[0].rgb)
    answer = _call_snapshot(live)
    try:
        assert writing.wait(WAIT_S)
        for frame in scene_frames[1:]:
            _show(live, frame.rgb)  # published while the write is held
        assert not answer.done()
    finally:
        release.set()
    assert _wait(answer, "snapshot").success


def _ground_truth(path: Path, images: dict[str, tuple[str, str, np.ndarray]]) -> Path:
    """The scenes' own graspable masks as patch labels (rater ``scene_gt``), outside the
    data directory: what the simulated rater answers from."""
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, LABEL_COLUMNS)
        writer.writeheader()
        for image_path, (object_id, split, mask) in images.items():
            grid = patch_labels(mask >= 128, "full", 224)
            writer.writerows({"image_path": image_path, "object_id": object_id,
                              "split": split, "row": r, "col": c, "label": int(grid[r, c]),
                              "rater_id": "scene_gt"}
                             for r in range(grid.shape[0]) for c in range(grid.shape[1]))
    return path


def test_live_loop_snapshots_to_a_trained_head_hot_swapped_into_the_same_node(
        live, scene_frames, tmp_path, tiny_dinov2_dir, tiny_backbone):
    """README workflow, live door: three snapshots over DDS from the running node (two of
    tabletop_01 as train, then `ros2 param set` to tabletop_02 as eval), simulated
    preferences, train, and `ros2 param set head` on the same node, which then publishes
    the new head's heatmaps. The frames are synthetic scenes, so their graspable masks are
    known: written as patch labels beside the data directory, they are the simulated
    rater's ground truth (a person painting the snapshots would give the same CSV)."""
    root = tmp_path / "data"
    assert live.params.wait_for_services(timeout_sec=WAIT_S)

    def ros2_param_set(**values) -> None:
        results = _wait(live.params.set_parameters(
            [Parameter(k, value=v) for k, v in values.items()]), "param set").results
        assert all(r.successful for r in results), [r.reason for r in results]

    ros2_param_set(snapshot_dir=str(root), snapshot_object_id="tabletop_01",
                   snapshot_split="train")
    truth: dict[str, tuple[str, str, np.ndarray]] = {}
    for k, frame in enumerate(scene_frames):
        if k == 2:
            ros2_param_set(snapshot_object_id="tabletop_02", snapshot_split="eval")
        _show(live, frame.rgb)
        answer = _snapshot(live)
        assert answer.success, answer.message
        object_id, split = live.main.get_parameter("snapshot_object_id").value, \
            live.main.get_parameter("snapshot_split").value
        truth[answer.message] = (object_id, split, frame.mask)
    assert list(truth) == ["images/tabletop_01_view0.png", "images/tabletop_01_view1.png",
                           "images/tabletop_02_view0.png"]
    gt = _ground_truth(tmp_path / "scene_gt.csv", truth)
    backbone = ["--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32"]
    head = tmp_path / "head.safetensors"
    assert cli.main(["collect", str(root), "--simulate-from", str(gt), "--pairs", "40",
                     "--rater-id", "sim_a", *backbone]) == 0
    assert cli.main(["train", str(root), *backbone, "--epochs", "5", "-o", str(head)]) == 0
    with open(root / "preferences_train.csv", newline="") as handle:
        prefs = list(csv.DictReader(handle))
    assert len(prefs) == 40 and {p["object_id"] for p in prefs} == {"tabletop_01"}

    ros2_param_set(head=str(head))  # the hot swap
    values = live.out.wait_diagnostics(lambda v: v["head"] != "dino-norm baseline",
                                       "affordance: frames")
    assert values["head"] == live.main.pipeline.scorer_name() == str(head)
    rgb = scene_frames[2].rgb
    sec, nsec = next(_stamps), 0
    msg = image_msg(rgb, "rgb8", header(sec))
    got = live.out.wait((sec, nsec), ("heatmap",), lambda: live.image_pub.publish(msg))
    heat = np.frombuffer(bytes(got["heatmap"].data), "<f4").reshape(rgb.shape[:2])
    expected = Pipeline(tiny_backbone, load_head(head)).process(rgb).heatmap
    baseline = Pipeline(tiny_backbone).process(rgb).heatmap
    assert not np.allclose(expected, baseline, atol=1e-3)
    np.testing.assert_allclose(heat, expected, atol=1e-5)
    ros2_param_set(head="")


def test_frames_with_the_same_stamp_are_told_apart_by_their_pixels(scene_frames, tmp_path):
    """A camera that leaves every stamp at zero: each new frame is a new view, the same
    frame again is still refused (``write_snapshot``: what the service's thread runs)."""
    from affordance_ros.ros.snapshot import write_snapshot

    root = tmp_path / "data"

    def snap(rgb: np.ndarray) -> str:
        return write_snapshot(root, "mug_02", "train", {"image": image_msg(rgb, "rgb8", header(0))},
                              "/affordance:/image@0.000000000", compressed=False,
                              max_pixels=None, mode="full", input_size=224)[0]

    assert [snap(frame.rgb) for frame in scene_frames[:2]] == \
        ["images/mug_02_view0.png", "images/mug_02_view1.png"]
    with pytest.raises(DataError, match="already imported as images/mug_02_view1"):
        snap(scene_frames[1].rgb)
