"""The live node over real DDS (loopback, a private domain): outputs and headers for every
encoding, hot-swapping heads, parameters, depth deprojection, QoS events, diagnostics."""

from __future__ import annotations

import functools
import threading
import time

import cv2
import numpy as np
import pytest
from node_harness import Collector, header, image_msg, overrides, ros_session
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from visualization_msgs.msg import MarkerArray

from affordance_ros.config import load_defaults
from affordance_ros.core import collision
from affordance_ros.core.default_head import SHIPPED_HEAD, load_setting
from affordance_ros.core.encodings import COLOUR_ENCODINGS, scalar_to_fields
from affordance_ros.core.geometry import Intrinsics
from affordance_ros.core.head import Head, HeadFile, HeadInfo, ScoringHead, save_head, save_heads
from affordance_ros.core.pipeline import Pipeline
from affordance_ros.core.support import support_plane
from affordance_ros.ros import messages
from affordance_ros.ros.messages import CLOUD_FIELDS
from affordance_ros.ros.node import TORCH_THREADS, AffordanceNode
from affordance_ros.ros.scheduler import SchedulerError

ALL = ("heatmap", "overlay", "top_k", "top_k_poses", "grasps")
N_FIELDS = len(CLOUD_FIELDS)
K = (80.0, 90.0, 30.0, 22.0)  # fx, fy, cx, cy of the depth camera
INTRINSICS = Intrinsics(*K)
H, W = 48, 64


_overrides = functools.partial(overrides, top_k=3, min_separation=0.0)


@pytest.fixture(scope="module")
def live(tiny_dinov2_dir):
    tiny = str(tiny_dinov2_dir)

    def make(context):
        return [AffordanceNode(context=context, parameter_overrides=_overrides(tiny)),
                AffordanceNode(context=context, namespace="/depthcam",
                               parameter_overrides=_overrides(
                                   tiny, use_depth=True, use_compressed=True,
                                   image_reliability="reliable")),
                AffordanceNode(context=context, namespace="/embedded",
                               parameter_overrides=_overrides("embedded"))]

    with ros_session(make) as session:
        session.main, session.depthcam, session.embedded = session.nodes
        session.out = Collector(session.client, "/affordance")
        session.depth_out = Collector(session.client, "/depthcam/affordance",
                                      outputs=("heatmap", "top_k", "top_k_poses", "grasps"))
        session.image_pub = session.client.create_publisher(Image, "/image", 10)
        session.params = AsyncParameterClient(session.client, "/affordance")
        yield session


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    """A smooth colour frame (so Bayer/YUV round trips stay close to it)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    rgb = np.stack([xx * 4, yy * 5, 255 - xx * 2 - yy * 2], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


_stamps = iter(range(1000, 10**7, 10))  # 10 s apart: depth offsets never collide


def _send(live, msg, publisher=None, collector=None, names=ALL, **kwargs) -> dict:
    sec = next(_stamps)
    msg.header = header(sec, 123, "camera_optical")
    publisher = publisher or live.image_pub
    return (collector or live.out).wait((sec, 123), names, lambda: publisher.publish(msg),
                                        **kwargs)


def _heat(msg) -> np.ndarray:
    assert msg.encoding == "32FC1" and msg.step == msg.width * 4
    return np.frombuffer(bytes(msg.data), "<f4").reshape(msg.height, msg.width)


def _cloud(msg) -> np.ndarray:
    assert [f.name for f in msg.fields] == list(CLOUD_FIELDS)
    assert all(f.datatype == 7 and f.count == 1 for f in msg.fields)
    step = 4 * N_FIELDS
    assert msg.point_step == step and msg.row_step == step * msg.width and not msg.is_dense
    return np.frombuffer(bytes(msg.data), "<f4").reshape(msg.width, N_FIELDS)


@pytest.mark.parametrize("encoding", COLOUR_ENCODINGS)
def test_every_encoding_gives_all_outputs_with_the_input_header(live, frame, encoding):
    got = _send(live, image_msg(frame, encoding, header(0)))
    for name in ALL:
        assert got[name].header.frame_id == "camera_optical"
        assert got[name].header.stamp.nanosec == 123
    heat = _heat(got["heatmap"])
    assert heat.shape == (H, W) and 0.0 <= heat.min() and heat.max() <= 1.0
    overlay = got["overlay"]
    assert (overlay.encoding, overlay.height, overlay.width, overlay.step) == \
        ("bgr8", H, W, W * 3)
    cloud = _cloud(got["top_k"])
    assert cloud.shape[0] == 3 and np.isnan(cloud[:, :3]).all()
    assert list(cloud[:, 3]) == sorted(cloud[:, 3], reverse=True)
    assert len(got["top_k_poses"].poses) == 3
    assert list(got["grasps"].poses) == []  # no depth: no grasp frame to publish


def test_colour_orders_padding_and_endianness_give_the_same_heatmap(live, frame,
                                                                    tiny_backbone):
    expected = Pipeline(tiny_backbone).process(frame).heatmap
    variants = [image_msg(frame, "rgb8", header(0)), image_msg(frame, "bgr8", header(0)),
                image_msg(frame, "rgba8", header(0)), image_msg(frame, "bgra8", header(0)),
                image_msg(frame, "rgb8", header(0), pad=5)]
    for msg in variants:
        np.testing.assert_allclose(_heat(_send(live, msg)["heatmap"]), expected, atol=1e-5)
    mono = [_heat(_send(live, image_msg(frame, "mono16", header(0), bigendian=big))["heatmap"])
            for big in (False, True)]
    np.testing.assert_array_equal(mono[0], mono[1])


def _head(path, backbone: str, feature_dim: int, seed: int) -> str:
    import torch

    torch.manual_seed(seed)
    module = ScoringHead(feature_dim).eval()
    info = HeadInfo(backbone=backbone, feature_dim=feature_dim, mode="full", input_size=224)
    return str(save_head(Head(module, info), path))


def _set(live, name: str, value):
    future = live.params.set_parameters([Parameter(name, value=value)])
    deadline = time.monotonic() + 20
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert future.done(), f"set {name} got no answer"
    return future.result().results[0]


def test_head_hot_swap_good_and_bad(live, frame, tiny_dinov2_dir, tiny_backbone, tmp_path):
    assert live.params.wait_for_services(timeout_sec=20)
    tiny = str(tiny_dinov2_dir)
    good = _head(tmp_path / "good.safetensors", tiny, 32, seed=1)
    result = _set(live, "head", good)
    assert result.successful, result.reason
    from affordance_ros.core.head import load_head

    expected = Pipeline(tiny_backbone, load_head(good)).process(frame).heatmap
    baseline = Pipeline(tiny_backbone).process(frame).heatmap
    assert not np.allclose(expected, baseline, atol=1e-3)
    heat = _heat(_send(live, image_msg(frame, "rgb8", header(0)))["heatmap"])
    np.testing.assert_allclose(heat, expected, atol=1e-5)

    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a head at all")
    bad = {
        _head(tmp_path / "dim.safetensors", tiny, 16, seed=2): "feature dim",
        _head(tmp_path / "other.safetensors", "facebook/dinov2-small", 32, seed=3): "backbone",
        str(garbage): "safetensors",
        str(tmp_path / "missing.safetensors"): "no such head file",
    }
    for path, why in bad.items():
        result = _set(live, "head", path)
        assert not result.successful and why in result.reason, (path, result.reason)
    assert live.main.get_parameter("head").value == good
    heat = _heat(_send(live, image_msg(frame, "rgb8", header(0)))["heatmap"])
    np.testing.assert_allclose(heat, expected, atol=1e-5)

    for value in ("baseline", good, ""):  # "" is the shipped head: the tiny one falls back
        assert _set(live, "head", value).successful
        heat = _heat(_send(live, image_msg(frame, "rgb8", header(0)))["heatmap"])
        np.testing.assert_allclose(heat, baseline if value != good else expected, atol=1e-5)
        assert live.main.pipeline.head is None or value == good


def test_a_head_with_nothing_to_pick_publishes_an_empty_top_k(live, frame):
    """A head with NaN weights (or a constant map) swapped in: the heatmap still goes out,
    the top-K and poses go out empty, and diagnostics count the frame."""
    import torch

    node = live.main
    module = ScoringHead(32)
    with torch.no_grad():
        module.net.weight.fill_(float("nan"))
    broken = Head(module, HeadInfo(node.pipeline.backbone.spec, 32, mode="full"), "nan.st")
    before, kept = node.stats.without_picks, node.pipeline.head
    node.pipeline.set_head(broken)  # as a hot swap would, had loading let the file through
    try:
        got = _send(live, image_msg(frame, "rgb8", header(0)))
    finally:
        node.pipeline.set_head(kept)
    assert not _heat(got["heatmap"]).any()
    assert got["top_k"].width == 0 and _cloud(got["top_k"]).shape == (0, N_FIELDS)
    assert len(got["top_k_poses"].poses) == 0
    assert node.stats.without_picks == before + 1
    values = live.out.wait_diagnostics(
        lambda v: int(v["frames without picks"]) >= before + 1, "affordance: frames")
    assert int(values["frames without picks"]) == before + 1


def test_parameters_ranges_read_only_and_run_time_changes(live, frame):
    assert live.params.wait_for_services(timeout_sec=20)
    assert not _set(live, "backbone", "embedded").successful  # read-only
    assert not _set(live, "top_k", 0).successful  # below the range
    assert not _set(live, "overlay_alpha", 2.0).successful
    assert _set(live, "grasp_margin", 0.02).successful  # grasp settings: every next frame
    assert live.main.pipeline.settings.grasp_margin == 0.02
    assert _set(live, "grasp_margin", 0.01).successful
    assert not _set(live, "depth_max", 0.5).successful  # below the range
    assert _set(live, "depth_max", 3.0).successful   # depth range: every next frame
    assert live.main.pipeline.settings.depth_max == 3.0
    assert _set(live, "depth_max", 10.0).successful
    assert _set(live, "top_k", 2).successful
    try:
        got = _send(live, image_msg(frame, "rgb8", header(0)))
        assert _cloud(got["top_k"]).shape[0] == 2 and len(got["top_k_poses"].poses) == 2
    finally:
        assert _set(live, "top_k", 3).successful
    future = live.params.describe_parameters(["input_size", "dtype", "min_separation"])
    while not future.done():
        time.sleep(0.02)
    size, dtype, separation = future.result().descriptors
    assert size.read_only and size.integer_range[0].step == 14
    assert "float32" in dtype.description and dtype.read_only
    assert separation.floating_point_range[0].to_value == 1000.0 and not separation.read_only


def test_overlay_only_computed_while_someone_subscribes(live, frame, monkeypatch):
    node = live.depthcam
    finish, overlays = node.pipeline.finish, []

    def recorded(*args, **kwargs):
        result = finish(*args, **kwargs)
        overlays.append(result.overlay is not None)
        return result

    monkeypatch.setattr(node.pipeline, "finish", recorded)
    image_pub, _, _ = _depth_inputs(live)
    _, png = cv2.imencode(".png", frame[..., ::-1])

    def send_frame() -> None:
        _send(live, CompressedImage(format="png", data=png.tobytes()), image_pub,
              live.depth_out, names=("heatmap",))

    assert not node.overlay_wanted()
    send_frame()
    assert overlays == [False]
    # Kept until the session ends (see test_incompatible_qos_is_reported_once_per_topic).
    live.client.create_subscription(Image, "/depthcam/affordance/overlay", lambda _: None, 10)
    deadline = time.monotonic() + 10
    while not node.overlay_wanted() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert node.overlay_wanted()
    send_frame()
    assert overlays == [False, True]


def test_grasp_markers_only_computed_while_someone_subscribes(live, frame, monkeypatch):
    node = live.depthcam
    build, built = messages.grasp_markers_message, []

    def recorded(*args, **kwargs):
        built.append(True)
        return build(*args, **kwargs)

    monkeypatch.setattr(messages, "grasp_markers_message", recorded)
    frame = _disc()   # picks mid-frame, on a handle: free grasps to draw
    depth = _depth_message(_handle_depth())
    assert not node.markers_wanted()
    _send_with_depth(live, frame, depth, ready=_finite)
    assert built == []
    received: list[MarkerArray] = []
    # Kept until the session ends (see test_incompatible_qos_is_reported_once_per_topic).
    live.client.create_subscription(MarkerArray, "/depthcam/affordance/grasp_markers",
                                    received.append, 10)
    deadline = time.monotonic() + 10
    while not node.markers_wanted() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert node.markers_wanted()
    _send_with_depth(live, frame, depth, ready=_finite)
    assert built
    deadline = time.monotonic() + 10
    while not received and time.monotonic() < deadline:
        time.sleep(0.05)
    markers = received[-1].markers
    assert markers[0].action == messages.MARKER_DELETEALL and len(markers) > 1
    assert all(m.type == messages.MARKER_LINE_LIST for m in markers[1:])


def _depth_inputs(live):
    if not hasattr(live, "depth_pubs"):
        client = live.client
        live.depth_pubs = (client.create_publisher(CompressedImage,
                                                   "/depthcam/image/compressed", 10),
                           client.create_publisher(Image, "/depthcam/depth", 10),
                           client.create_publisher(CameraInfo, "/depthcam/camera_info", 10))
    return live.depth_pubs


def _send_with_depth(live, frame, depth_msg, depth_offset_s: float = 0.0, ready=None):
    """Colour (png) + depth + camera_info; depth stamped ``depth_offset_s`` from colour."""
    image_pub, depth_pub, info_pub = _depth_inputs(live)
    fx, fy, cx, cy = K
    info = CameraInfo(height=H, width=W, k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
    _, png = cv2.imencode(".png", frame[..., ::-1])
    colour = CompressedImage(format="png", data=png.tobytes())
    sec = next(_stamps)
    colour.header = header(sec, 500_000_000)
    depth_sec = sec + 0.5 + depth_offset_s
    depth_msg.header = header(int(depth_sec), round((depth_sec % 1) * 1e9))
    info.header = colour.header

    def send():
        info_pub.publish(info)
        depth_pub.publish(depth_msg)
        time.sleep(0.05)  # depth before colour, as a driver would interleave them
        image_pub.publish(colour)

    return live.depth_out.wait((sec, 500_000_000), ("heatmap", "top_k", "top_k_poses", "grasps"),
                               send, ready=ready or (lambda _: True))


def _settle(stats, quiet_s: float = 0.5, timeout_s: float = 10.0) -> None:
    """Wait until the node has received nothing new for ``quiet_s`` and published or
    dropped everything it received: ``Collector.wait`` resends a frame until its outputs
    arrive, so copies may still be in flight when it returns."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        seen = stats.received
        time.sleep(quiet_s)
        if stats.received == seen and stats.received <= stats.published + stats.dropped:
            return


def _depth_message(values: np.ndarray) -> Image:
    msg = Image()
    scalar_to_fields(values).fill(msg)
    return msg


def _finite(got) -> bool:
    return bool(np.isfinite(_cloud(got["top_k"])[:, :3]).all())


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
def test_depth_deprojection_matches_hand_computed_points(live, frame, encoding):
    vv, uu = np.mgrid[0:H, 0:W]
    depth_mm = (600 + 7 * uu + 3 * vv).astype(np.uint16)
    values = depth_mm if encoding == "16UC1" else depth_mm.astype(np.float32) / 1000.0
    got = _send_with_depth(live, frame, _depth_message(values), ready=_finite)
    cloud = _cloud(got["top_k"])
    fx, fy, cx, cy = K
    for x, y, z, _, u, v in cloud[:, :6]:
        depth = depth_mm[int(v), int(u)] / 1000.0
        np.testing.assert_allclose([x, y, z], [(u - cx) * depth / fx, (v - cy) * depth / fy,
                                               depth], rtol=1e-5)
    positions = [(p.position.x, p.position.y, p.position.z) for p in got["top_k_poses"].poses]
    np.testing.assert_allclose(positions, cloud[:, :3], rtol=1e-6)
    assert got["top_k"].header.frame_id == "camera_optical"
    # ~/grasps over DDS: a NaN-free unit-quaternion frame per 3D grasp free of the depth
    # (a plane: nothing stands on it between the fingers, so none here; see below)
    grasps = got["grasps"].poses
    assert np.isfinite(cloud[:, CLOUD_FIELDS.index("width")]).all()
    assert len(grasps) == np.count_nonzero(cloud[:, CLOUD_FIELDS.index("clearance")] > 0)
    for pose in grasps:
        q = (pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w)
        assert np.isfinite(q).all() and np.linalg.norm(q) == pytest.approx(1.0, abs=1e-6)
        assert np.isfinite([pose.position.x, pose.position.y, pose.position.z]).all()
    assert got["grasps"].header.frame_id == "camera_optical"


def _disc() -> np.ndarray:
    """A bright disc mid-frame: the tiny model's picks land on it (33, 23), (32, 22), (33,
    22), away from the frame's edges."""
    yy, xx = np.mgrid[0:H, 0:W]
    grey = np.where(np.hypot(xx - 32, yy - 24) < 8, 230, 30).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


def _handle_depth(walls: tuple[slice, ...] = ()) -> np.ndarray:
    """Depth (m) seen straight down on a table 0.6 m away: a handle 2 cm high under the
    disc's picks (columns 32-34, 2.3 cm wide) and boxes 15 cm tall at ``walls`` columns."""
    depth = np.full((H, W), 0.6, np.float32)
    depth[:, 32:35] = 0.58
    for columns in walls:
        depth[:, columns] = 0.45
    return depth


def _pose_frame(pose) -> tuple[np.ndarray, np.ndarray]:
    q = pose.orientation
    rotation = np.column_stack([_rotated((q.x, q.y, q.z, q.w), axis) for axis in np.eye(3)])
    return np.array([pose.position.x, pose.position.y, pose.position.z]), rotation


def _rotated(q, vector) -> np.ndarray:
    x, y, z, w = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return r @ vector


def test_grasps_carry_only_grasps_free_of_a_neighbour(live):
    """A tall box beside the handle: straight down, the palm meets it; ~/grasps carries the
    grasps the check chose instead (tilted away from it), each free of the depth. In a slot
    narrower than the fingers no grasp is free: ~/grasps is empty, ~/top_k keeps the picks
    (clearance 0) and /diagnostics counts them."""
    support = support_plane(_handle_depth(), INTRINSICS)
    gripper = collision.Gripper.from_settings(load_defaults())
    beside = _handle_depth((slice(39, 50),))   # its near face 4 px (2.9 cm) from the handle
    got = _send_with_depth(live, _disc(), _depth_message(beside), ready=_finite)
    cloud, poses = _cloud(got["top_k"]), got["grasps"].poses
    assert len(poses) == len(cloud) == 3
    assert (cloud[:, CLOUD_FIELDS.index("clearance")] > 0).all()
    for pose, row in zip(poses, cloud, strict=True):   # all free: the same order
        origin, rotation = _pose_frame(pose)
        assert rotation[0, 2] > 0.3   # the hand comes in from the side away from the box
        width = np.array([row[CLOUD_FIELDS.index("width")]])   # its own (a wider candidate)
        checked = collision.check(beside, INTRINSICS, origin, rotation[None], width, gripper,
                                  support)
        assert checked.outcome[0] == collision.FREE
        down = np.column_stack([np.cross((0.0, 0.0, 1.0), rotation[:, 1]), rotation[:, 1],
                                (0.0, 0.0, 1.0)])   # the same grasp straight down
        assert collision.check(beside, INTRINSICS, origin, down[None], width, gripper,
                               support).outcome[0] == collision.COLLIDES
    stats = live.depthcam.stats
    _settle(stats)
    before = stats.without_free_grasp
    slot = _handle_depth((slice(20, 31), slice(35, 50)))   # 1 px (7.5 mm) either side
    got = _send_with_depth(live, _disc(), _depth_message(slot), ready=_finite)
    cloud = _cloud(got["top_k"])
    assert list(got["grasps"].poses) == [] and len(cloud) == 3
    assert np.isfinite(cloud[:, CLOUD_FIELDS.index("width")]).all()
    assert (cloud[:, CLOUD_FIELDS.index("clearance")] == 0).all()
    _settle(stats)
    risen = stats.without_free_grasp - before
    assert risen >= 3 and risen % 3 == 0   # 3 a frame (a resent copy counts again)
    values = live.depth_out.wait_diagnostics(
        lambda kv: int(kv["picks without a free grasp"]) >= before + 3,
        "depthcam/affordance: frames")
    assert int(values["picks without a free grasp"]) >= before + 3


def test_depth_published_just_after_its_colour_frame_is_used(live, frame):
    """Drivers publish colour and depth in either order: depth is matched after the
    backbone, so a partner arriving just after its colour frame is not missed."""
    image_pub, depth_pub, info_pub = _depth_inputs(live)
    fx, fy, cx, cy = K
    info = CameraInfo(height=H, width=W, k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
    _, png = cv2.imencode(".png", frame[..., ::-1])
    colour = CompressedImage(format="png", data=png.tobytes())
    depth = _depth_message(np.ones((H, W), np.float32))
    for _ in range(5):  # a new stamp per try: a resend would find the depth already buffered
        sec = next(_stamps)
        colour.header = depth.header = info.header = header(sec, 500_000_000)
        sent: list[bool] = []

        def send(sent: list[bool] = sent) -> None:
            if not sent:
                sent.append(True)
                info_pub.publish(info)
                image_pub.publish(colour)
                depth_pub.publish(depth)

        try:
            got = live.depth_out.wait((sec, 500_000_000), ("top_k",), send, timeout=5)
        except AssertionError:
            continue  # best-effort input lost in transport; try again
        assert _finite(got)
        return
    pytest.fail("no colour frame got through in 5 tries")


def test_depth_out_of_slop_wrong_size_or_invalid_gives_nan(live, frame):
    ones = np.ones((H, W), np.float32)
    assert _finite(_send_with_depth(live, frame, _depth_message(ones), ready=_finite))
    stats = live.depthcam.stats
    for depth_msg, offset in ((_depth_message(ones), 1.0),
                              (_depth_message(np.ones((H // 2, W), np.float32)), 0.0),
                              (_depth_message(np.zeros((H, W), np.uint16)), 0.0)):
        _settle(stats)   # resent copies of the last frame are counted before we look
        without, rejected = stats.without_depth, stats.rejected
        got = _send_with_depth(live, frame, depth_msg, depth_offset_s=offset)
        assert np.isnan(_cloud(got["top_k"])[:, :3]).all()
        assert all(np.isnan(p.position.z) for p in got["top_k_poses"].poses)
        assert list(got["grasps"].poses) == []
        # out of slop: counted as without depth; wrong size: rejected; zeros: neither
        assert (stats.without_depth - without, stats.rejected - rejected) == \
            {1.0: (1, 0)}.get(offset, (0, int(depth_msg.height != H)))
    # every colour frame let go of its depth partner: nothing is kept for it
    assert not live.depthcam._depth._expected


def test_jpeg_input_is_accepted(live, frame):
    image_pub, _, _ = _depth_inputs(live)
    _, jpeg = cv2.imencode(".jpg", frame[..., ::-1])
    msg = CompressedImage(format="rgb8; jpeg compressed bgr8", data=jpeg.tobytes())
    got = _send(live, msg, image_pub, live.depth_out, names=("heatmap", "top_k"))
    assert _heat(got["heatmap"]).shape == (H, W)


def test_incompatible_qos_is_reported_once_per_topic(live):
    transient = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
    best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
    # Both stay until the session ends: destroying an entity while the shared executor
    # waits on it makes rclpy raise InvalidHandle in the executor thread, which then stops
    # serving every node of the session (the later tests saw no outputs at all).
    live.client.create_subscription(Image, "/affordance/heatmap", lambda _: None, transient)
    live.client.create_publisher(Image, "/depthcam/depth", best_effort)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and not (
            "~/heatmap" in live.main.qos_problems.topics
            and "depth" in live.depthcam.qos_problems.topics):
        time.sleep(0.1)
    assert "~/heatmap" in live.main.qos_problems.topics
    assert "depth" in live.depthcam.qos_problems.topics


def test_diagnostics_report_rates_rejections_and_setup(live, frame, tiny_dinov2_dir):
    bad = Image(height=H, width=W, encoding="32FC1", step=W * 4, data=bytes(H * W * 4))
    for _ in range(3):
        live.image_pub.publish(bad)
        time.sleep(0.05)
    _send(live, image_msg(frame, "rgb8", header(0)))
    values = live.out.wait_diagnostics(
        lambda v: int(v["rejected messages"]) >= 1 and int(v["frames published"]) >= 1,
        "affordance: frames")
    assert "depth encoding '32FC1'" in values["last rejection"]
    assert values["device"] == "cpu" and values["dtype"] == "float32"
    assert values["backbone"] == str(tiny_dinov2_dir)
    assert values["preprocessing"] == "full 224px"
    node = live.main
    assert values["head"] == node.pipeline.scorer_name()
    assert float(values["latency p99 (ms)"]) >= float(values["latency p50 (ms)"]) > 0
    assert float(values["backbone p50 (ms)"]) > 0
    assert values["frames without depth"] == "0"  # no depth configured
    assert (values["model workers"], values["torch threads"]) == \
        (str(node.workers.workers), str(node.workers.threads))
    for key in ("dropped frames", "frames lost in transport"):  # counters, as integers
        int(values[key])
    for key in ("input rate (Hz)", "output rate (Hz)"):
        float(values[key])


def test_embedded_backbone_end_to_end(live, frame):
    pub = live.client.create_publisher(Image, "/embedded/image", 10)
    collector = Collector(live.client, "/embedded/affordance", outputs=("heatmap",))
    big = cv2.resize(frame, (160, 120))
    got = _send(live, image_msg(big, "rgb8", header(0)), pub, collector, names=("heatmap",))
    heat = _heat(got["heatmap"])
    assert heat.shape == (120, 160) and 0.9 < heat.max() <= 1.0
    values = collector.wait_diagnostics(lambda v: v["backbone"] == "embedded",
                                        "embedded/affordance: frames")
    # No head parameter: the shipped head, named as such.
    assert values["head"] == f"shipped head {SHIPPED_HEAD}"
    expected = Pipeline(live.embedded.pipeline.backbone, load_setting("")).process(big)
    np.testing.assert_allclose(heat, expected.heatmap, atol=1e-5)


def test_the_shipped_head_falls_back_on_another_backbone_warning_once(tiny_dinov2_dir, capfd):
    """No head parameter on a backbone the shipped head does not fit: the baseline, with one
    warning saying how to train a head; head 'baseline' gives it with its own line only."""
    import rclpy

    for value, wanted, unwanted in (("", "affordance train DATA_DIR --backbone", "'baseline':"),
                                    ("baseline", "head 'baseline':", "affordance train")):
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=0)
        node = None
        try:
            node = AffordanceNode(context=context, namespace="/fallback", parameter_overrides=
                                  overrides(str(tiny_dinov2_dir), head=value))
            assert node.pipeline.head is None
        finally:
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown(context=context)
        err = capfd.readouterr().err
        assert err.count(wanted) == 1 and unwanted not in err, err
        assert "scorer dino-norm baseline" in err, err


def test_parameter_values_are_the_yaml_defaults(live):
    from affordance_ros.config import load_defaults

    defaults = load_defaults()
    node = live.embedded
    for name in ("mode", "input_size", "publish_overlay", "depth_slop", "max_pixels"):
        assert node.get_parameter(name).value == defaults[name]


def test_every_torch_call_runs_on_a_model_worker(frame, tiny_dinov2_dir, tmp_path,
                                                 monkeypatch):
    """Loading, the dtype probe, each forward, the head's scores and a hot-swapped head's
    loading all run on the model workers: torch on any other thread gets one more OpenMP
    pool than there are cores, and on a 2-core CPU that doubled the forward time."""
    import threading

    from affordance_ros.core import backbone, head
    from affordance_ros.ros import node

    calls: list[tuple[str, str]] = []

    def recorded(what, fn):
        def wrapper(*args, **kwargs):
            calls.append((what, threading.current_thread().name))
            return fn(*args, **kwargs)
        return wrapper

    monkeypatch.setattr(node, "build_pipeline", recorded("build", node.build_pipeline))
    monkeypatch.setattr(node, "load_setting", recorded("load head", node.load_setting))
    monkeypatch.setattr(backbone.Backbone, "_choose_dtype",
                        recorded("dtype probe", backbone.Backbone._choose_dtype))
    monkeypatch.setattr(backbone.Backbone, "forward",
                        recorded("forward", backbone.Backbone.forward))
    monkeypatch.setattr(head.Head, "score_features",   # what every frame path scores with
                        recorded("head score", head.Head.score_features))
    tiny = str(tiny_dinov2_dir)
    first = _head(tmp_path / "first.safetensors", tiny, 32, seed=4)
    second = _head(tmp_path / "second.safetensors", tiny, 32, seed=5)

    def make(context):
        return [AffordanceNode(context=context, namespace="/threads",
                               parameter_overrides=_overrides(tiny, head=first, dtype="auto",
                                                              model_workers=2))]

    with ros_session(make) as session:
        out = Collector(session.client, "/threads/affordance", outputs=("heatmap",))
        publisher = session.client.create_publisher(Image, "/threads/image", 10)
        msg = image_msg(frame, "rgb8", header(1))
        out.wait((1, 0), ("heatmap",), lambda: publisher.publish(msg))
        assert session.nodes[0].set_parameters([Parameter("head", value=second)])[0].successful
        msg.header = header(2)
        out.wait((2, 0), ("heatmap",), lambda: publisher.publish(msg))
    assert {what for what, _ in calls} == {"build", "dtype probe", "forward", "head score",
                                           "load head"}
    workers = {"affordance-model-0", "affordance-model-1"}
    assert {thread for _, thread in calls} <= workers, calls


def test_a_result_behind_a_newer_frame_is_dropped(frame, tiny_dinov2_dir):
    """With two workers a slowed one can finish after a newer frame: its result is dropped
    (counted), so output stamps keep arrival order."""
    from affordance_ros.ros import frames

    tiny = str(tiny_dinov2_dir)

    def make(context):
        return [AffordanceNode(context=context, namespace="/order",
                               parameter_overrides=_overrides(tiny, model_workers=2))]

    with ros_session(make) as session:
        node = session.nodes[0]
        out = Collector(session.client, "/order/affordance", outputs=("heatmap",))

        def result(sec: int, received: float) -> tuple:
            decoded = frames.decode(image_msg(frame, "rgb8", header(sec)))
            return (decoded, node._infer(decoded), received)

        now = time.monotonic()
        for sec, received in ((2, now + 2), (1, now + 1), (3, now + 3)):
            node._scheduler._handoff.put(result(sec, received))
        out.wait((3, 0), ("heatmap",), lambda: None)
        assert (2, 0) in out.by_stamp and (1, 0) not in out.by_stamp
        assert node.stats.dropped == 1


def test_workers_planned_for_bfloat16_warn_when_the_probe_keeps_float32(
        tiny_dinov2_dir, monkeypatch, capfd):
    """dtype=auto plans two CPU workers where bfloat16 is native; if the probe then keeps
    float32 (which scales with threads), the node says how to get the lower latency."""
    from affordance_ros.core import backbone

    monkeypatch.setattr(backbone, "native_bfloat16", lambda _device: True)
    monkeypatch.setattr(backbone, "AUTO_DTYPE_MIN_COSINE", 2.0)  # no cosine reaches it
    tiny = str(tiny_dinov2_dir)

    def make(context):
        return [AffordanceNode(context=context, namespace="/planned",
                               parameter_overrides=_overrides(tiny, dtype="auto",
                                                              engine="torch"))]

    with ros_session(make) as session:
        planned = session.nodes[0]
        assert planned.pipeline.backbone.dtype_name == "float32"
        several = planned.workers.workers > 1
    assert several == (min(2, TORCH_THREADS) == 2)
    err = capfd.readouterr().err
    assert ("not the bfloat16 the 2 model workers" in err) == several, err
    assert ("model_workers:=1" in err) == several


def test_a_node_that_fails_to_start_leaves_no_worker_running(tiny_dinov2_dir, monkeypatch):
    import rclpy
    import torch

    def broken(_self) -> None:
        raise RuntimeError("no publishers today")

    monkeypatch.setattr(AffordanceNode, "_make_publishers", broken)
    threads, before = torch.get_num_threads(), set(threading.enumerate())
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=0)
    try:
        with pytest.raises(RuntimeError, match="no publishers today"):
            AffordanceNode(context=context, namespace="/broken",
                           parameter_overrides=_overrides(str(tiny_dinov2_dir),
                                                          model_workers=2))
    finally:
        rclpy.try_shutdown(context=context)
    assert not [t for t in set(threading.enumerate()) - before
                if t.name.startswith("affordance-model")]
    assert torch.get_num_threads() == threads


def test_a_worker_outlives_any_decode_error_and_a_job_never_hangs(frame, tiny_dinov2_dir):
    tiny = str(tiny_dinov2_dir)

    def make(context):
        return [AffordanceNode(context=context, namespace="/sturdy",
                               parameter_overrides=_overrides(tiny))]

    with ros_session(make) as session:
        node = session.nodes[0]
        out = Collector(session.client, "/sturdy/affordance", outputs=("heatmap",))
        publisher = session.client.create_publisher(Image, "/sturdy/image", 10)
        decode, failures = node._decode, []

        def flaky(msg):
            if not failures:
                failures.append(msg)
                raise MemoryError("no room for this frame")
            return decode(msg)

        node._decode = flaky
        bad = image_msg(frame, "rgb8", header(1))
        deadline = time.monotonic() + 10
        while not failures and time.monotonic() < deadline:
            publisher.publish(bad)
            time.sleep(0.1)
        assert failures
        msg = image_msg(frame, "rgb8", header(2))
        out.wait((2, 0), ("heatmap",), lambda: publisher.publish(msg))
        assert "no room for this frame" in node.stats.last_rejection
        assert all(thread.is_alive() for thread in node._scheduler._workers)
        # With every worker gone, a job (a head swap, say) fails instead of waiting forever.
        node._scheduler.stop()
        node._scheduler._stop.clear()
        answer: list = []

        def job() -> None:
            try:
                node._scheduler.call(lambda: 1)
            except SchedulerError as exc:
                answer.append(str(exc))

        waiter = threading.Thread(target=job, daemon=True)
        waiter.start()
        waiter.join(5)
        assert answer == ["no model worker is running (see the errors above)"]


def test_an_integer_given_for_a_float_parameter_is_taken_as_that_float(tiny_dinov2_dir):
    """`depth_slop: 0` in a params file, `-p min_separation:=5`: rclpy would refuse them."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=0)
    node = None
    try:
        node = AffordanceNode(context=context, namespace="/ints", parameter_overrides=overrides(
            str(tiny_dinov2_dir), depth_slop=0, min_separation=5))
        assert node.get_parameter("depth_slop").value == 0.0
        assert node.get_parameter("min_separation").value == 5.0
        assert node.pipeline.settings.min_separation == 5.0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_an_unknown_parameter_is_warned_with_the_closest_name(tiny_dinov2_dir, capfd):
    """rclpy ignores `-p topk:=10` silently; the node names it and what was meant."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=0)
    node = None
    try:
        node = AffordanceNode(context=context, namespace="/unknown",
                              parameter_overrides=overrides(str(tiny_dinov2_dir), topk=10,
                                                            zzzz=1, top_k=4))
        assert node.get_parameter("top_k").value == 4
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    err = capfd.readouterr().err
    assert "unknown parameter topk ignored; did you mean top_k?" in err, err
    assert "unknown parameter zzzz ignored; `affordance node --help` lists" in err, err
    assert "unknown parameter top_k" not in err and "use_sim_time" not in err


def test_the_model_is_warmed_up_before_any_subscription(tiny_dinov2_dir, monkeypatch):
    """The first forward traces the model, the second optimises the trace: both happen at
    start-up, so the first camera frame is not the slow one (it came out after the second
    frame's result and was dropped as stale)."""
    from affordance_ros.core import backbone

    events: list[str] = []
    forward, subscribe = backbone.Backbone.forward, AffordanceNode.create_subscription

    def recorded_forward(self, pixels):
        events.append("forward")
        return forward(self, pixels)

    def recorded_subscribe(self, kind, topic, *args, **kwargs):
        events.append(f"subscribe {topic}")
        return subscribe(self, kind, topic, *args, **kwargs)

    monkeypatch.setattr(backbone.Backbone, "forward", recorded_forward)
    monkeypatch.setattr(AffordanceNode, "create_subscription", recorded_subscribe)
    tiny = str(tiny_dinov2_dir)

    def make(context):
        return [AffordanceNode(context=context, namespace="/warm",
                               parameter_overrides=_overrides(tiny, image_reliability="reliable"))]

    with ros_session(make) as session:
        first = events.index("subscribe image")
        assert events[:first].count("forward") >= 2, events
        assert session.nodes[0].pipeline.backbone._traces  # the frames' input shape


def test_auto_reliability_follows_the_publishers(tiny_dinov2_dir):
    """image_reliability auto: each input subscribes once its topic has a publisher,
    reliable when every publisher is (a reliable camera's frames then travel reliably),
    best-effort when any is not (a reliable subscription could not match it)."""
    tiny = str(tiny_dinov2_dir)

    def make(context):
        return [AffordanceNode(context=context, namespace="/auto",
                               parameter_overrides=_overrides(tiny, use_depth=True))]

    with ros_session(make) as session:
        node = session.nodes[0]
        assert node.get_parameter("image_reliability").value == "auto"
        assert node.input_qos == {}  # no publisher yet: nothing to match
        client = session.client
        client.create_publisher(Image, "/auto/image",
                                QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        for reliability in (ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT):
            client.create_publisher(Image, "/auto/depth",
                                    QoSProfile(depth=1, reliability=reliability))
        deadline = time.monotonic() + 15
        while len(node.input_qos) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert node.input_qos == {"image": "reliable (auto)", "depth": "best_effort (auto)"}
        out = Collector(client, "/auto/affordance", outputs=())
        values = out.wait_diagnostics(lambda v: True, "auto/affordance: frames")
        assert values["image QoS"] == "reliable (auto)"


def _task_head(backbone, task: str, seed: int) -> Head:
    import torch

    torch.manual_seed(seed)
    info = HeadInfo(backbone=backbone.spec, feature_dim=backbone.feature_dim, mode="full",
                    input_size=224, task=task)
    return Head(ScoringHead(backbone.feature_dim).eval(), info)


def _cut_and_graspable_node(tiny_dinov2_dir, path: str, namespace: str):
    """A ros_session maker: one node on ``path`` with ``tasks:=cut,graspable``."""
    def make(context):
        return [AffordanceNode(context=context, namespace=namespace,
                               parameter_overrides=_overrides(str(tiny_dinov2_dir), head=path,
                                                              tasks="cut,graspable"))]
    return make


def test_a_task_topic_publishes_only_while_subscribed(tiny_dinov2_dir, tiny_backbone, frame,
                                                      tmp_path):
    """``tasks`` picks and orders the head file's tasks (the first is the main one); a
    task's ``~/<task>/heatmap`` is scored and published only while someone subscribes."""
    heads = [_task_head(tiny_backbone, task, seed)
             for seed, task in enumerate(("graspable", "cut", "scoop"))]
    path = str(save_heads(HeadFile(heads), tmp_path / "tasks.safetensors"))

    with ros_session(_cut_and_graspable_node(tiny_dinov2_dir, path, "/tasks")) as session:
        node = session.nodes[0]
        assert node.pipeline.tasks == ("cut", "graspable")
        wanted: list[list[str]] = []
        run = node.pipeline.infer_tasks

        def recorded(rgb, timings, tasks, depth_m=None):
            wanted.append(list(tasks))
            return run(rgb, timings, tasks, depth_m)

        node.pipeline.infer_tasks = recorded
        out = Collector(session.client, "/tasks/affordance", outputs=("heatmap",))
        pub = session.client.create_publisher(Image, "/tasks/image", 10)
        sec = next(_stamps)
        before = image_msg(frame, "rgb8", header(sec, 7))
        out.wait((sec, 7), ("heatmap",), lambda: pub.publish(before))
        assert wanted and all(w == [] for w in wanted)  # no task topic subscribed: not scored
        received: list[Image] = []
        session.client.create_subscription(Image, "/tasks/affordance/graspable/heatmap",
                                           received.append, 10)
        sec = next(_stamps)
        msg = image_msg(frame, "rgb8", header(sec, 7))
        deadline = time.monotonic() + 10
        while not node.tasks_wanted() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert node.tasks_wanted() == ["graspable"]
        out.wait((sec, 7), ("heatmap",), lambda: pub.publish(msg))
        deadline = time.monotonic() + 10
        while not received and time.monotonic() < deadline:
            time.sleep(0.05)
        got = received[0]
        assert (got.header.stamp.sec, got.header.stamp.nanosec) == (sec, 7)
        expected = Pipeline(tiny_backbone, HeadFile(heads).select(["graspable"]))
        np.testing.assert_allclose(_heat(got), expected.process(frame).heatmap,
                                   atol=1e-5)
        assert ["graspable"] in wanted and all(w in ([], ["graspable"]) for w in wanted)
        # Nobody on ~/cut/...: the main task is published on ~/heatmap only.
        assert node.pipeline.tasks[0] not in node.tasks_wanted()


def test_a_head_swap_keeps_the_tasks_chosen(tiny_dinov2_dir, tiny_backbone, frame, tmp_path):
    """``tasks:=cut,graspable``, then ``head`` set again (retrain, then swap): the swapped
    file runs cut as the main task and graspable beside it, as at start; a file without a
    chosen task is refused, naming the task, and the running head is kept."""
    def task_head(task: str, seed: int) -> Head:
        return _task_head(tiny_backbone, task, seed)

    both = HeadFile([task_head("graspable", 0), task_head("cut", 1)])
    path = str(save_heads(both, tmp_path / "tasks.safetensors"))
    lacking = str(save_heads(HeadFile([task_head("graspable", 2)]),
                             tmp_path / "graspable.safetensors"))

    with ros_session(_cut_and_graspable_node(tiny_dinov2_dir, path, "/swap")) as session:
        node = session.nodes[0]
        assert node.pipeline.tasks == ("cut", "graspable")
        save_heads(HeadFile([task_head("graspable", 3), task_head("cut", 4)]), path)
        assert node.set_parameters([Parameter("head", value=path)])[0].successful
        assert node.pipeline.tasks == ("cut", "graspable")
        swapped = node.pipeline.heads
        result = node.set_parameters([Parameter("head", value=lacking)])[0]
        assert not result.successful
        assert result.reason == f"head kept: {lacking}: no task 'cut' (its tasks: graspable)"
        assert node.pipeline.heads is swapped and node.get_parameter("head").value == path
    expected = Pipeline(tiny_backbone, HeadFile([task_head("cut", 4)])).process(frame)
    got = Pipeline(tiny_backbone, swapped).process(frame)
    np.testing.assert_allclose(got.heatmap, expected.heatmap, atol=1e-6)


def test_a_camera_info_with_a_nan_k_is_refused_and_the_last_good_one_kept(live):
    """Like an all-zero K (was: a NaN fx was stored, and every later frame failed in its
    grasps until a good K came)."""
    node = live.depthcam
    fx, fy, cx, cy = K
    node._on_camera_info(CameraInfo(height=H, width=W,
                                    k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]))
    good = node._intrinsics
    for bad_fx in (float("nan"), -fx, 0.0):
        node._on_camera_info(CameraInfo(height=H, width=W,
                                        k=[bad_fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]))
        assert node._intrinsics is good, bad_fx


@pytest.mark.parametrize(("engine", "dtype"), (("onnxruntime", "float32"),
                                               ("onnxruntime", "int8"), ("auto", "auto")))
def test_hot_swap_and_diagnostics_on_every_engine(frame, tiny_dinov2_dir, tmp_path, engine,
                                                  dtype, monkeypatch):
    """The torch engine is the live fixture's; here the other engines swap heads the same
    way, and /diagnostics says which engine runs and what the int8 probe found (auto as on
    a CPU without native bfloat16, where the int8 probe decides)."""
    from affordance_ros.core import backbone as backbone_module

    monkeypatch.setattr(backbone_module, "native_bfloat16", lambda _device: False)
    from types import SimpleNamespace

    from affordance_ros.core.head import load_head

    tiny = str(tiny_dinov2_dir)

    def make(context):
        return [AffordanceNode(context=context, namespace="/engines",
                               parameter_overrides=_overrides(tiny, engine=engine,
                                                              dtype=dtype))]

    with ros_session(make) as session:
        backbone = session.nodes[0].pipeline.backbone
        live = SimpleNamespace(
            out=Collector(session.client, "/engines/affordance"),
            image_pub=session.client.create_publisher(Image, "/engines/image", 10),
            params=AsyncParameterClient(session.client, "/engines/affordance"))
        assert live.params.wait_for_services(timeout_sec=20)
        assert backbone.engine_name == "onnxruntime"
        good = _head(tmp_path / "good.safetensors", tiny, 32, seed=1)
        assert _set(live, "head", good).successful
        expected = Pipeline(backbone, load_head(good)).process(frame).heatmap
        heat = _heat(_send(live, image_msg(frame, "rgb8", header(0)))["heatmap"])
        np.testing.assert_allclose(heat, expected, atol=1e-5)
        assert not _set(live, "head", str(tmp_path / "missing.safetensors")).successful
        assert _set(live, "head", "").successful
        heat = _heat(_send(live, image_msg(frame, "rgb8", header(0)))["heatmap"])
        np.testing.assert_allclose(heat, Pipeline(backbone).process(frame).heatmap, atol=1e-5)
        values = live.out.wait_diagnostics(lambda v: "engine" in v,
                                           "engines/affordance: frames")
        assert (values["engine"], values["dtype"]) == ("onnxruntime", backbone.dtype_name)
        if dtype == "auto":
            assert values["engine probe"].startswith("int8 probe passed: top-5 ")
        else:
            assert values["engine probe"] == "not run"


# -- every head kind, and depth heads with and without depth ----------------------------------
def _set_on(live, node: str, name: str, value):
    if not hasattr(live, "clients"):
        live.clients = {}
    client = live.clients.setdefault(node, AsyncParameterClient(live.client, node))
    assert client.wait_for_services(timeout_sec=20)
    future = client.set_parameters([Parameter(name, value=value)])
    deadline = time.monotonic() + 20
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert future.done(), f"set {name} on {node} got no answer"
    return future.result().results[0]


@pytest.mark.parametrize("kind", ["linear", "mlp", "neighbour", "context", "depth",
                                  "neighbour_depth"])
def test_every_head_kind_runs_in_the_node_with_depth(live, tiny_dinov2_dir, tiny_backbone,
                                                     tmp_path, kind):
    """A head of each kind, hot-swapped into the RGB-D node: its heatmap over DDS is the
    pipeline's on the same colour and depth (a depth head's from the depth's geometry)."""
    from depth_heads import metres, scene_frame, write_depth_heads

    from affordance_ros.core.head import load_heads

    scene = scene_frame(width=W, height=H)
    path = write_depth_heads(tmp_path / f"{kind}.safetensors", str(tiny_dinov2_dir),
                             tiny_backbone.feature_dim, (("graspable", kind),), seed=7) \
        if kind != "mlp" else _mlp_head(tmp_path / "mlp.safetensors", str(tiny_dinov2_dir),
                                        tiny_backbone.feature_dim)
    try:
        result = _set_on(live, "/depthcam/affordance", "head", path)
        assert result.successful, result.reason
        got = _send_with_depth(live, scene.rgb, _depth_message(scene.depth_mm))
        expected = Pipeline(tiny_backbone, load_heads(path)).process(
            scene.rgb, metres(scene.depth_mm), INTRINSICS)
        np.testing.assert_allclose(_heat(got["heatmap"]), expected.heatmap, atol=1e-5)
    finally:
        assert _set_on(live, "/depthcam/affordance", "head", "").successful


def _mlp_head(path, backbone: str, dim: int) -> str:
    import torch

    torch.manual_seed(8)
    info = HeadInfo(backbone=backbone, feature_dim=dim, kind="mlp", hidden=8, mode="full",
                    input_size=224)
    return str(save_head(Head(ScoringHead(dim, "mlp", 8).eval(), info), path))


def test_a_depth_head_refuses_a_frame_without_depth_counted_in_diagnostics(
        live, tiny_dinov2_dir, tiny_backbone, tmp_path):
    """No depth frame within the slop: nothing is published for the frame (no score on
    zeros), and the one-line reason is a rejection in /diagnostics; the next frame with
    depth is scored again (a file whose main task is a depth head, another task RGB)."""
    from depth_heads import scene_frame, write_depth_heads

    scene = scene_frame(width=W, height=H)
    path = write_depth_heads(tmp_path / "tasks.safetensors", str(tiny_dinov2_dir),
                             tiny_backbone.feature_dim, (("graspable", "depth"),
                                                         ("cut", "linear")))
    node, stats = "/depthcam/affordance", live.depthcam.stats
    image_pub, _, info_pub = _depth_inputs(live)
    try:
        assert _set_on(live, node, "head", path).successful
        before, published = stats.rejected, stats.published
        _, png = cv2.imencode(".png", scene.rgb[..., ::-1])
        colour = CompressedImage(format="png", data=png.tobytes())
        colour.header = header(next(_stamps), 500_000_000)
        fx, fy, cx, cy = K
        info_pub.publish(CameraInfo(header=colour.header, height=H, width=W,
                                    k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]))
        image_pub.publish(colour)   # and no depth
        values = live.depth_out.wait_diagnostics(
            lambda v: int(v["rejected messages"]) > before, "depthcam/affordance: frames")
        reason = values["last rejection"]
        assert "has a depth head: the frame has no depth, so the frame is not scored" in \
            reason and "\n" not in reason
        assert stats.published == published
        assert (colour.header.stamp.sec, 500_000_000) not in live.depth_out.by_stamp
        # A depth message the node cannot use: one rejection, naming the depth, not two.
        before = stats.rejected
        _, depth_pub, _ = _depth_inputs(live)
        bad = _depth_message(scene.depth_mm[::2, ::2])
        bad.header = colour.header = header(next(_stamps), 500_000_000)
        info_pub.publish(CameraInfo(header=colour.header, height=H, width=W,
                                    k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]))
        depth_pub.publish(bad)
        time.sleep(0.05)
        image_pub.publish(colour)
        values = live.depth_out.wait_diagnostics(
            lambda v: int(v["rejected messages"]) > before, "depthcam/affordance: frames")
        assert values["last rejection"].startswith("depth:"), values["last rejection"]
        assert stats.rejected == before + 1
        got = _send_with_depth(live, scene.rgb, _depth_message(scene.depth_mm))
        assert np.isfinite(_heat(got["heatmap"])).all()
    finally:
        assert _set_on(live, node, "head", "").successful


def test_a_depth_head_is_refused_by_a_node_without_depth(live, tiny_dinov2_dir, tiny_backbone,
                                                         tmp_path):
    """Without use_depth every frame would be refused: the swap is, with the reason, and
    the running head stays."""
    from depth_heads import write_depth_heads

    path = write_depth_heads(tmp_path / "depth.safetensors", str(tiny_dinov2_dir),
                             tiny_backbone.feature_dim, (("graspable", "linear"),
                                                         ("cut", "neighbour_depth")))
    before = live.main.pipeline.scorer_name()
    result = _set(live, "head", path)
    assert not result.successful
    assert result.reason == (f"head kept: {path}: a neighbour_depth head scores from the "
                             "depth, and use_depth is false (start the node with "
                             "use_depth:=true)")
    assert live.main.pipeline.scorer_name() == before
