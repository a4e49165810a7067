"""A :class:`FrameResult` as the node's output messages, for rclpy and rosbags alike.

The live node and the bag replay publish the same four outputs. This module builds them
from plain fields and a :class:`MessageTypes` (the message classes of either library), so
both get byte-identical messages without importing ROS here. Every output carries the
input image's header unchanged.
"""

from __future__ import annotations

import array
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import NODE_NAME
from ..core.encodings import ImageFields, rgb_to_fields, scalar_to_fields
from ..core.pipeline import FrameResult

#: Output name -> ROS message type, in publishing order.
OUTPUT_TYPES: dict[str, str] = {
    "heatmap": "sensor_msgs/msg/Image",
    "overlay": "sensor_msgs/msg/Image",
    "top_k": "sensor_msgs/msg/PointCloud2",
    "top_k_poses": "geometry_msgs/msg/PoseArray",
}
#: PointCloud2 fields of ``top_k``, all float32, in this order.
CLOUD_FIELDS: tuple[str, ...] = ("x", "y", "z", "score", "u", "v")
POINTFIELD_FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32
_POINT_DTYPE = np.dtype([(name, "<f4") for name in CLOUD_FIELDS])

_TYPE_NAMES: dict[str, str] = {
    "Image": "sensor_msgs/msg/Image",
    "PointCloud2": "sensor_msgs/msg/PointCloud2",
    "PointField": "sensor_msgs/msg/PointField",
    "PoseArray": "geometry_msgs/msg/PoseArray",
    "Pose": "geometry_msgs/msg/Pose",
    "Point": "geometry_msgs/msg/Point",
    "Quaternion": "geometry_msgs/msg/Quaternion",
}


def output_topic(name: str, node_name: str = NODE_NAME) -> str:
    """Absolute topic of an output: ``~/heatmap`` of node ``affordance`` is
    ``/affordance/heatmap``."""
    if name not in OUTPUT_TYPES:
        raise KeyError(f"unknown output {name!r}; outputs: {', '.join(OUTPUT_TYPES)}")
    return f"/{node_name}/{name}"


@dataclass(frozen=True)
class MessageTypes:
    """The message classes to build outputs with, and how their ``uint8[]`` data is held
    (rclpy takes ``array.array('B')`` without a per-byte check; rosbags needs numpy)."""

    Image: type
    PointCloud2: type
    PointField: type
    PoseArray: type
    Pose: type
    Point: type
    Quaternion: type
    byte_array: Callable[[bytes], Any]

    @classmethod
    def from_typestore(cls, typestore: Any) -> MessageTypes:
        """rosbags message classes, e.g. ``get_typestore(Stores.ROS2_JAZZY)``."""
        classes = {attr: typestore.types[name] for attr, name in _TYPE_NAMES.items()}
        return cls(**classes, byte_array=lambda data: np.frombuffer(data, dtype=np.uint8))

    @classmethod
    def from_modules(cls, sensor_msgs: Any, geometry_msgs: Any) -> MessageTypes:
        """rclpy message classes from the ``sensor_msgs.msg`` and ``geometry_msgs.msg``
        modules (passed in, so this module never imports ROS)."""
        modules = {"sensor_msgs": sensor_msgs, "geometry_msgs": geometry_msgs}
        classes = {attr: getattr(modules[name.split("/")[0]], attr)
                   for attr, name in _TYPE_NAMES.items()}
        return cls(**classes, byte_array=lambda data: array.array("B", data))


@dataclass(frozen=True)
class CloudFields:
    """The sensor_msgs/PointCloud2 fields of the top-K points (one row, K points)."""

    width: int
    point_step: int
    data: bytes
    height: int = 1
    is_bigendian: bool = False
    is_dense: bool = False
    fields: tuple[tuple[str, int, int, int], ...] = tuple(
        (name, 4 * i, POINTFIELD_FLOAT32, 1) for i, name in enumerate(CLOUD_FIELDS))

    @property
    def row_step(self) -> int:
        return self.point_step * self.width


@dataclass
class Outputs:
    """The output messages of one frame; ``overlay`` is None when it was not wanted."""

    heatmap: Any
    overlay: Any | None
    top_k: Any
    top_k_poses: Any

    def items(self) -> list[tuple[str, Any]]:
        """(output name, message) pairs in publishing order, skipping a missing overlay."""
        return [(name, msg) for name in OUTPUT_TYPES
                if (msg := getattr(self, name)) is not None]


def heatmap_fields(result: FrameResult) -> ImageFields:
    """``~/heatmap``: 32FC1 in [0, 1], the input's size."""
    return scalar_to_fields(np.ascontiguousarray(result.heatmap, dtype=np.float32))


def overlay_fields(result: FrameResult) -> ImageFields | None:
    """``~/overlay``: bgr8 colour overlay, or None when the frame computed none."""
    return None if result.overlay is None else rgb_to_fields(result.overlay, "bgr8")


def cloud_points(result: FrameResult) -> np.ndarray:
    """(K,) structured float32 array x, y, z, score, u, v, best first (NaN xyz without depth)."""
    points = np.zeros(len(result.picks), dtype=_POINT_DTYPE)
    if len(result.picks):
        xyz = np.asarray(result.points, dtype=np.float32).reshape(len(result.picks), 3)
        points["x"], points["y"], points["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        points["score"] = [p.score for p in result.picks]
        points["u"] = [p.u for p in result.picks]
        points["v"] = [p.v for p in result.picks]
    return points


def cloud_fields(result: FrameResult) -> CloudFields:
    """``~/top_k``: the picks as an unorganised cloud, sorted by score."""
    points = cloud_points(result)
    return CloudFields(width=points.size, point_step=_POINT_DTYPE.itemsize,
                       data=points.tobytes())


def pose_positions(result: FrameResult) -> list[tuple[float, float, float]]:
    """``~/top_k_poses`` positions (orientation is identity: a point, not a grasp frame)."""
    return [tuple(float(c) for c in row) for row in np.asarray(result.points).reshape(-1, 3)]


def image_message(fields: ImageFields, header: Any, types: MessageTypes) -> Any:
    return types.Image(header=header, height=fields.height, width=fields.width,
                       encoding=fields.encoding, is_bigendian=fields.is_bigendian,
                       step=fields.step, data=types.byte_array(fields.data))


def cloud_message(fields: CloudFields, header: Any, types: MessageTypes) -> Any:
    point_fields = [types.PointField(name=name, offset=offset, datatype=datatype, count=count)
                    for name, offset, datatype, count in fields.fields]
    return types.PointCloud2(header=header, height=fields.height, width=fields.width,
                             fields=point_fields, is_bigendian=fields.is_bigendian,
                             point_step=fields.point_step, row_step=fields.row_step,
                             data=types.byte_array(fields.data), is_dense=fields.is_dense)


def pose_array_message(positions: list[tuple[float, float, float]], header: Any,
                       types: MessageTypes) -> Any:
    poses = [types.Pose(position=types.Point(x=x, y=y, z=z),
                        orientation=types.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
             for x, y, z in positions]
    return types.PoseArray(header=header, poses=poses)


def build_outputs(result: FrameResult, header: Any, types: MessageTypes) -> Outputs:
    """All output messages of a frame, each with ``header`` (the input's) unchanged."""
    overlay = overlay_fields(result)
    return Outputs(
        heatmap=image_message(heatmap_fields(result), header, types),
        overlay=None if overlay is None else image_message(overlay, header, types),
        top_k=cloud_message(cloud_fields(result), header, types),
        top_k_poses=pose_array_message(pose_positions(result), header, types),
    )
