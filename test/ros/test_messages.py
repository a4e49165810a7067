"""Output messages from a FrameResult: fields, values, headers, for rclpy and rosbags."""

from __future__ import annotations

import array
import math
from dataclasses import replace

import builtin_interfaces.msg
import geometry_msgs.msg
import numpy as np
import pytest
import sensor_msgs.msg
import std_msgs.msg
import visualization_msgs.msg
from rosbags.typesys import Stores, get_typestore

from affordance_ros.core import collision
from affordance_ros.core.encodings import image_to_rgb, rgb_to_fields
from affordance_ros.core.geometry import Intrinsics, deproject
from affordance_ros.core.grasps import Grasp
from affordance_ros.core.picks import GraspPoint
from affordance_ros.core.pipeline import FrameResult, Pipeline, PipelineSettings
from affordance_ros.core.rotation import frame_rotation, rotation_to_quaternion
from affordance_ros.ros import frames, messages
from affordance_ros.ros.frames import DepthBuffer, stamp_seconds

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
RCLPY_TYPES = messages.MessageTypes.from_modules(sensor_msgs.msg, geometry_msgs.msg,
                                                 visualization_msgs.msg, std_msgs.msg,
                                                 builtin_interfaces.msg)
APPROACH = (0.0, 0.6, 0.8)  # the grasp of the first pick: tilted away from the camera
CLOSING = (1.0, 0.0, 0.0)
BAG_TYPES = messages.MessageTypes.from_typestore(TYPESTORE)


def _result(with_overlay: bool = True, depth: bool = True) -> FrameResult:
    rng = np.random.default_rng(1)
    heat = rng.random((6, 8), dtype=np.float32)
    picks = [GraspPoint(1.0, 3.0, 0, 1, 5, 2), GraspPoint(0.5, 2.0, 1, 0, 1, 4)]
    points = np.array([[0.1, -0.2, 1.5], [np.nan, np.nan, np.nan]], dtype=np.float32)
    if not depth:
        points[:] = np.nan
    overlay = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8) if with_overlay else None
    grasps = [Grasp(picks[0], 5.5, 2.0, 0.0, 6.0, 2.0, 1.0),
              Grasp(picks[1], 1.0, 4.5, 0.3, 3.0, 1.5, 0.5)]
    if depth:  # the first pick has depth, the second none: its 3D fields stay NaN
        quaternion = rotation_to_quaternion(frame_rotation(APPROACH, CLOSING))
        grasps[0] = Grasp(picks[0], 5.5, 2.0, 0.0, 6.0, 2.0, 1.0, (0.1, -0.2, 1.5), APPROACH,
                          CLOSING, quaternion, 0.05, "free", 0.012, 0.02)
    return FrameResult(heat, heat[:2, :2], picks, points, None, overlay, grasps=grasps)


def _rotate(q, vector) -> np.ndarray:
    """``vector`` rotated by the unit quaternion ``q`` = (x, y, z, w)."""
    x, y, z, w = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return r @ np.asarray(vector, dtype=float)


def _rclpy_header():
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    return Header(stamp=Time(sec=12, nanosec=345), frame_id="cam")


def _bag_header():
    Header = TYPESTORE.types["std_msgs/msg/Header"]
    Time = TYPESTORE.types["builtin_interfaces/msg/Time"]
    return Header(stamp=Time(sec=12, nanosec=345), frame_id="cam")


def test_field_builders_hold_the_result():
    result = _result()
    heat = messages.heatmap_fields(result)
    assert (heat.encoding, heat.height, heat.width, heat.step) == ("32FC1", 6, 8, 32)
    np.testing.assert_array_equal(np.frombuffer(heat.data, "<f4").reshape(6, 8), result.heatmap)
    over = messages.overlay_fields(result)
    assert over.encoding == "bgr8"
    np.testing.assert_array_equal(image_to_rgb(_Plain(over)), result.overlay)
    cloud = messages.cloud_fields(result)
    n = len(messages.CLOUD_FIELDS)
    assert (cloud.width, cloud.height, cloud.point_step, cloud.row_step) == \
        (2, 1, 4 * n, 8 * n)
    assert not cloud.is_dense and not cloud.is_bigendian
    assert [f[0] for f in cloud.fields] == ["x", "y", "z", "score", "u", "v", "width",
                                            "width_px", "angle", "nx", "ny", "nz", "qx",
                                            "qy", "qz", "qw", "clearance"]
    assert [f[1] for f in cloud.fields] == list(range(0, 4 * n, 4))
    points = np.frombuffer(cloud.data, "<f4").reshape(2, n)
    quaternion = result.grasps[0].quaternion
    np.testing.assert_allclose(points[0], [0.1, -0.2, 1.5, 1.0, 5, 2, 0.05, 6.0, 0.0,
                                           *APPROACH, *quaternion, 0.012], rtol=1e-6)
    # Without depth: the 3D fields NaN, the 2D ones (score, u, v, width_px, angle) filled.
    assert np.isnan(points[1, :3]).all() and np.isnan(points[1, 6]) and \
        np.isnan(points[1, 9:]).all()
    np.testing.assert_allclose(points[1, [3, 4, 5, 7, 8]], [0.5, 1, 4, 3.0, 0.3], rtol=1e-6)
    assert messages.overlay_fields(_result(with_overlay=False)) is None


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
def test_grasps_are_nan_free_frames_with_z_approach_and_x_closing(flavour):
    """``~/grasps`` holds only the grasps with 3D fields (a pose is never NaN), each a unit
    quaternion turning z onto the approach and x onto the closing axis."""
    types, header = (RCLPY_TYPES, _rclpy_header()) if flavour == "rclpy" else \
        (BAG_TYPES, _bag_header())
    poses = messages.build_outputs(_result(), header, types).grasps.poses
    assert len(poses) == 1
    p, q = poses[0].position, poses[0].orientation
    assert (p.x, p.y, p.z) == pytest.approx((0.1, -0.2, 1.5))
    quaternion = (q.x, q.y, q.z, q.w)
    assert math.isclose(np.linalg.norm(quaternion), 1.0, abs_tol=1e-9)
    np.testing.assert_allclose(_rotate(quaternion, (0, 0, 1)), APPROACH, atol=1e-9)
    np.testing.assert_allclose(_rotate(quaternion, (1, 0, 0)), CLOSING, atol=1e-9)
    np.testing.assert_allclose(_rotate(quaternion, (0, 1, 0)), np.cross(APPROACH, CLOSING),
                               atol=1e-9)
    assert list(messages.build_outputs(_result(depth=False), header, types).grasps.poses) == []


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
def test_grasp_markers_clear_then_draw_a_gripper_per_3d_grasp(flavour):
    types, header = (RCLPY_TYPES, _rclpy_header()) if flavour == "rclpy" else \
        (BAG_TYPES, _bag_header())
    markers = messages.build_outputs(_result(), header, types, want_markers=True) \
        .grasp_markers.markers
    assert [m.action for m in markers] == [messages.MARKER_DELETEALL, messages.MARKER_ADD]
    gripper = markers[1]
    assert gripper.type == messages.MARKER_LINE_LIST and gripper.header is header
    assert (gripper.pose.orientation.w, gripper.pose.position.z) == \
        pytest.approx((_result().grasps[0].quaternion[3], 1.5))
    ends = np.array([(pt.x, pt.y, pt.z) for pt in gripper.points])
    assert len(ends) % 2 == 0 and np.isfinite(ends).all()
    # the gripper model at the grasp: its fingers' inner faces at the grasp's opening, their
    # tips as far beyond the origin as the check let them reach, the palm its width
    model = collision.Gripper()
    np.testing.assert_allclose(ends, model.outline(0.05, 0.02))
    faces = np.unique(np.round(np.abs(ends[ends[:, 2] > 0.02 - model.finger_length + 1e-9, 0]),
                               9))
    np.testing.assert_allclose(faces, [0.025, 0.025 + model.finger_thickness])
    assert ends[:, 2].max() == pytest.approx(0.02)
    assert ends[:, 0].max() - ends[:, 0].min() == pytest.approx(model.palm_width)
    assert (gripper.color.r, gripper.color.g) == pytest.approx((0.0, 1.0))  # score 1: green
    none = messages.build_outputs(_result(depth=False), header, types, want_markers=True)
    assert [m.action for m in none.grasp_markers.markers] == [messages.MARKER_DELETEALL]


@pytest.mark.parametrize("outcome", [collision.COLLIDES, collision.UNKNOWN])
def test_a_grasp_not_free_of_the_depth_stays_on_top_k_only(outcome):
    """A pick whose every candidate collides (or whose depth is unknown) keeps its fields on
    ``~/top_k``, its clearance 0 (NaN: unknown), and is on neither ``~/grasps`` nor the
    markers; a smaller gripper model draws smaller markers."""
    result = _result()
    clearance = 0.0 if outcome == collision.COLLIDES else math.nan
    blocked = replace(result.grasps[0], collision=outcome, clearance=clearance)
    result = replace(result, grasps=[blocked, result.grasps[1]])
    out = messages.build_outputs(result, _rclpy_header(), RCLPY_TYPES, want_markers=True)
    assert list(out.grasps.poses) == []
    assert [m.action for m in out.grasp_markers.markers] == [messages.MARKER_DELETEALL]
    n = len(messages.CLOUD_FIELDS)
    row = np.frombuffer(out.top_k.data, "<f4").reshape(2, n)[0]
    np.testing.assert_allclose(row[6], 0.05, rtol=1e-6)   # its width is still there
    np.testing.assert_equal(row[-1], np.float32(clearance))
    small = collision.Gripper(finger_length=0.03, palm_width=0.07)
    drawn = messages.build_outputs(replace(_result(), gripper=small), _rclpy_header(),
                                   RCLPY_TYPES, want_markers=True).grasp_markers.markers[1]
    ends = np.array([(pt.x, pt.y, pt.z) for pt in drawn.points])
    np.testing.assert_allclose(ends, small.outline(0.05, 0.02))


def test_message_modules_must_all_be_given():
    with pytest.raises(ValueError, match="visualization_msgs"):
        messages.MessageTypes.from_modules(sensor_msgs.msg, geometry_msgs.msg, std_msgs.msg,
                                           builtin_interfaces.msg)


class _Plain:
    def __init__(self, fields):
        self.__dict__.update(fields.__dict__)


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
def test_build_outputs_for_both_libraries(flavour):
    types, header = (RCLPY_TYPES, _rclpy_header()) if flavour == "rclpy" else \
        (BAG_TYPES, _bag_header())
    result = _result()
    out = messages.build_outputs(result, header, types)
    assert [name for name, _ in out.items()] == \
        [name for name in messages.OUTPUT_TYPES if name != "grasp_markers"]
    for _, msg in out.items():
        assert msg.header is header
    assert out.heatmap.encoding == "32FC1" and out.overlay.encoding == "bgr8"
    heat = np.frombuffer(bytes(out.heatmap.data), "<f4").reshape(6, 8)
    np.testing.assert_array_equal(heat, result.heatmap)
    container = array.array if flavour == "rclpy" else np.ndarray
    assert isinstance(out.heatmap.data, container) and isinstance(out.top_k.data, container)
    assert [f.name for f in out.top_k.fields] == list(messages.CLOUD_FIELDS)
    assert all(f.datatype == messages.POINTFIELD_FLOAT32 and f.count == 1
               for f in out.top_k.fields)
    assert out.top_k.is_dense is False
    poses = out.top_k_poses.poses
    assert len(poses) == 2
    assert (poses[0].position.x, poses[0].position.z) == pytest.approx((0.1, 1.5))
    assert np.isnan(poses[1].position.y) and poses[1].orientation.w == 1.0
    assert messages.build_outputs(_result(with_overlay=False), header, types).overlay is None


def test_rosbags_outputs_serialise_round_trip():
    out = messages.build_outputs(_result(), _bag_header(), BAG_TYPES, want_markers=True)
    assert [name for name, _ in out.items()] == list(messages.OUTPUT_TYPES)
    for name, msg in out.items():
        kind = messages.OUTPUT_TYPES[name]
        back = TYPESTORE.deserialize_cdr(TYPESTORE.serialize_cdr(msg, kind), kind)
        for stamped in back.markers if name == "grasp_markers" else [back]:
            assert stamped.header.stamp.nanosec == 345 and stamped.header.frame_id == "cam"
    assert messages.output_topic("top_k") == "/affordance/top_k"
    with pytest.raises(KeyError):
        messages.output_topic("nope")


def test_process_message_same_outputs_for_rclpy_and_rosbags(tiny_backbone, rng):
    """The frame path on an rclpy and a rosbags message gives identical bytes."""
    pipeline = Pipeline(tiny_backbone, settings=PipelineSettings.from_settings({"top_k": 3}))
    rgb = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    fields = rgb_to_fields(rgb, "bgr8")
    depth = np.full((30, 40), 2.0, dtype=np.float32)
    live = sensor_msgs.msg.Image(header=_rclpy_header())
    fields.fill(live)
    bag = TYPESTORE.types["sensor_msgs/msg/Image"](header=_bag_header(), **fields.as_dict())
    k = Intrinsics(50.0, 60.0, 20.0, 15.0)
    results = []
    for msg, types in ((live, RCLPY_TYPES), (bag, BAG_TYPES)):
        depth_msg = _Depth(depth)
        _, done = frames.process(pipeline, msg, types, depth_msg=depth_msg, intrinsics=k,
                                 want_overlay=True)
        result, out = done.result, done.messages
        results.append((result, out))
        assert out.heatmap.header is msg.header
    (r1, o1), (_, o2) = results
    for name in ("heatmap", "overlay", "top_k"):
        assert bytes(getattr(o1, name).data) == bytes(getattr(o2, name).data)
    assert [p.orientation.w for p in o1.grasps.poses] == \
        [p.orientation.w for p in o2.grasps.poses]
    u = np.array([p.u for p in r1.picks])
    v = np.array([p.v for p in r1.picks])
    np.testing.assert_allclose(r1.points, deproject(u, v, depth, k, (30, 40)))
    assert np.isfinite(r1.points).all()
    assert set(r1.timings) >= {"decode", "backbone", "post", "messages"}


class _Depth:
    def __init__(self, metres: np.ndarray) -> None:
        from affordance_ros.core.encodings import scalar_to_fields

        self.__dict__.update(scalar_to_fields(metres).__dict__)
        self.header = None


@pytest.mark.parametrize("weight", [float("nan"), float("inf"), 0.0])
def test_a_head_with_nothing_to_pick_gives_empty_top_k_on_every_path(tiny_backbone, rng,
                                                                      weight):
    """NaN or infinite weights (non-finite scores) or zero weights (one score everywhere):
    the shared frame path publishes no picks, says why, and the comparison tiles of
    `affordance heatmap` and the replay panels draw none."""
    import torch

    from affordance_ros.core.head import Head, HeadInfo, ScoringHead
    from affordance_ros.core.panels import comparison_tiles

    module = ScoringHead(tiny_backbone.feature_dim)
    with torch.no_grad():
        module.net.weight.fill_(weight)
        module.net.bias.fill_(1.0)
    head = Head(module, HeadInfo(tiny_backbone.spec, tiny_backbone.feature_dim, mode="full"))
    pipeline = Pipeline(tiny_backbone, head, PipelineSettings.from_settings({"top_k": 3}))
    rgb = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    msg = sensor_msgs.msg.Image(height=30, width=40, encoding="rgb8", step=120,
                                data=rgb.tobytes())
    _, done = frames.process(pipeline, msg, RCLPY_TYPES, want_overlay=True)
    result, outputs = done.result, done.messages
    assert result.picks == [] and result.points.shape == (0, 3)
    assert result.no_picks == ("constant scores" if weight == 0.0 else "non-finite scores")
    assert outputs.top_k.width == 0 and outputs.top_k.data.tobytes() == b""
    assert list(outputs.top_k_poses.poses) == []
    assert not result.heatmap.any()
    tiles, titles = comparison_tiles(pipeline, rgb, result)
    assert titles[-1] == "head" and tiles[-1].shape == rgb.shape
    assert Pipeline(tiny_backbone).process(rgb).no_picks == ""  # the baseline picks


def test_depth_mismatch_gives_nan_points_and_a_reason(tiny_backbone, rng):
    pipeline = Pipeline(tiny_backbone, settings=PipelineSettings.from_settings({"top_k": 2}))
    msg = sensor_msgs.msg.Image(header=_rclpy_header())
    rgb_to_fields(rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)).fill(msg)
    _, done = frames.process(pipeline, msg, RCLPY_TYPES,
                             depth_msg=_Depth(np.ones((10, 10), np.float32)),
                             intrinsics=Intrinsics(1, 1, 0, 0))
    assert np.isnan(done.result.points).all()


def test_depth_buffer_nearest_within_slop():
    buffer = DepthBuffer(size=3)
    for sec, nano in ((1, 0), (1, 500_000_000), (2, 0), (3, 0)):
        header = _rclpy_header()
        header.stamp.sec, header.stamp.nanosec = sec, nano
        buffer.add(type("M", (), {"header": header})())
    assert stamp_seconds(buffer.nearest(1.6, 0.2).header) == 1.5
    assert buffer.nearest(1.0, 0.2) is None  # (1, 0) fell out of the ring
    assert stamp_seconds(buffer.nearest(3.04, 0.05).header) == 3.0
    assert buffer.nearest(3.1, 0.05) is None


def _depth_at(seconds: float):
    header = _rclpy_header()
    header.stamp.sec, header.stamp.nanosec = int(seconds), round(seconds % 1 * 1e9)
    return type("M", (), {"header": header})()


def test_depth_buffer_keeps_the_partner_of_a_frame_in_flight():
    # A colour frame at 1.0 s is announced, then 20 newer depth frames arrive during its
    # slow forward: its partner must survive them, and go once the frame is released.
    buffer = DepthBuffer(size=3, limit=64)
    buffer.add(_depth_at(0.9))
    buffer.add(_depth_at(1.01))
    buffer.expect(1.0)
    for i in range(20):
        buffer.add(_depth_at(1.1 + 0.033 * i))
    assert stamp_seconds(buffer.nearest(1.0, 0.05).header) == pytest.approx(1.01)
    assert buffer.nearest(0.9, 0.01) is None  # 1.01 is nearer to every frame in flight
    buffer.release(1.0)
    assert buffer.nearest(1.0, 0.05) is None
    assert len(buffer._items) == 3


def test_depth_buffer_limit_bounds_a_frame_never_released():
    buffer = DepthBuffer(size=2, limit=5)
    buffer.expect(0.0)
    for i in range(50):
        buffer.add(_depth_at(0.01 * i))
    assert len(buffer._items) == 5
