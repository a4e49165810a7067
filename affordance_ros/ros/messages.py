"""A :class:`FrameResult` as the node's output messages, for rclpy and rosbags alike.

The live node and the bag replay publish the same outputs. This module builds them
from plain fields and a :class:`MessageTypes` (the message classes of either library), so
both get byte-identical messages without importing ROS here. Every output carries the
input image's header unchanged.
"""

from __future__ import annotations

import array
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import NODE_NAME
from ..core.collision import Gripper
from ..core.draw import score_rgb
from ..core.encodings import ImageFields, rgb_to_fields, scalar_to_fields
from ..core.grasps import Grasp
from ..core.pipeline import FrameResult, planner_grasps

#: Output name -> ROS message type, in publishing order.
OUTPUT_TYPES: dict[str, str] = {
    "heatmap": "sensor_msgs/msg/Image",
    "overlay": "sensor_msgs/msg/Image",
    "top_k": "sensor_msgs/msg/PointCloud2",
    "top_k_poses": "geometry_msgs/msg/PoseArray",
    "grasps": "geometry_msgs/msg/PoseArray",
    "grasp_markers": "visualization_msgs/msg/MarkerArray",
}
#: PointCloud2 fields of ``top_k``, all float32, in this order: the pick (x, y, z, score,
#: u, v), then its grasp: width (m), width_px, angle (rad, in the image), the approach
#: (nx, ny, nz: the grasp frame's z), the frame's quaternion and its clearance (m: from
#: the gripper's swept volume to the nearest observed obstacle, core/collision.py; 0 where
#: no candidate is free, and then the pick is not on ``~/grasps``).
#: The 3D ones are NaN without depth (the clearance also where the depth is unknown).
CLOUD_FIELDS: tuple[str, ...] = ("x", "y", "z", "score", "u", "v", "width", "width_px",
                                 "angle", "nx", "ny", "nz", "qx", "qy", "qz", "qw",
                                 "clearance")
POINTFIELD_FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32
_POINT_DTYPE = np.dtype([(name, "<f4") for name in CLOUD_FIELDS])
#: Line width (m) of the grippers drawn on ``~/grasp_markers``.
MARKER_LINE_WIDTH = 0.003
MARKER_DELETEALL = 3  # visualization_msgs/Marker.DELETEALL
MARKER_LINE_LIST = 5  # visualization_msgs/Marker.LINE_LIST
MARKER_ADD = 0

_TYPE_NAMES: dict[str, str] = {
    "Image": "sensor_msgs/msg/Image",
    "PointCloud2": "sensor_msgs/msg/PointCloud2",
    "PointField": "sensor_msgs/msg/PointField",
    "PoseArray": "geometry_msgs/msg/PoseArray",
    "Pose": "geometry_msgs/msg/Pose",
    "Point": "geometry_msgs/msg/Point",
    "Quaternion": "geometry_msgs/msg/Quaternion",
    "Vector3": "geometry_msgs/msg/Vector3",
    "Marker": "visualization_msgs/msg/Marker",
    "MarkerArray": "visualization_msgs/msg/MarkerArray",
    "MeshFile": "visualization_msgs/msg/MeshFile",
    "CompressedImage": "sensor_msgs/msg/CompressedImage",
    "ColorRGBA": "std_msgs/msg/ColorRGBA",
    "Duration": "builtin_interfaces/msg/Duration",
}


#: The outputs each task of a multi-task head also gets, as ``~/<task>/<output>``.
TASK_OUTPUTS = ("heatmap", "top_k")


def output_type(name: str) -> str:
    """The message type of output ``name``: ``heatmap`` or a task's ``cut/heatmap``."""
    task, _, output = name.rpartition("/")
    if output not in OUTPUT_TYPES or (task and output not in TASK_OUTPUTS):
        raise KeyError(f"unknown output {name!r}; outputs: {', '.join(OUTPUT_TYPES)}, and "
                       f"<task>/{' and <task>/'.join(TASK_OUTPUTS)}")
    return OUTPUT_TYPES[output]


def output_topic(name: str, node_name: str = NODE_NAME) -> str:
    """Absolute topic of an output: ``~/heatmap`` of node ``affordance`` is
    ``/affordance/heatmap``, task ``cut``'s heatmap ``/affordance/cut/heatmap``."""
    output_type(name)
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
    Vector3: type
    Marker: type
    MarkerArray: type
    MeshFile: type
    CompressedImage: type
    ColorRGBA: type
    Duration: type
    byte_array: Callable[[bytes], Any]

    @classmethod
    def from_typestore(cls, typestore: Any) -> MessageTypes:
        """rosbags message classes, e.g. ``get_typestore(Stores.ROS2_JAZZY)``."""
        classes = {attr: typestore.types[name] for attr, name in _TYPE_NAMES.items()}
        return cls(**classes, byte_array=lambda data: np.frombuffer(data, dtype=np.uint8))

    @classmethod
    def from_modules(cls, *modules: Any) -> MessageTypes:
        """rclpy message classes from the ``msg`` modules of sensor_msgs, geometry_msgs,
        visualization_msgs, std_msgs and builtin_interfaces (passed in, so this module never
        imports ROS)."""
        by_package = {module.__name__.split(".")[0]: module for module in modules}
        if missing := {n.split("/")[0] for n in _TYPE_NAMES.values()} - set(by_package):
            raise ValueError(f"message modules missing: {', '.join(sorted(missing))}")
        classes = {attr: getattr(by_package[name.split("/")[0]], attr)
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
    grasps: Any
    grasp_markers: Any | None
    #: ``<task>/heatmap`` and ``<task>/top_k`` of each task scored.
    tasks: dict[str, Any] = field(default_factory=dict)

    def items(self) -> list[tuple[str, Any]]:
        """(output name, message) pairs in publishing order, skipping a missing overlay
        or markers, then the tasks' (``cut/heatmap``, ...)."""
        return [(name, msg) for name in OUTPUT_TYPES
                if (msg := getattr(self, name)) is not None] + list(self.tasks.items())


def heatmap_fields(result: FrameResult) -> ImageFields:
    """``~/heatmap``: 32FC1 in [0, 1], the input's size."""
    return scalar_to_fields(np.ascontiguousarray(result.heatmap, dtype=np.float32))


def overlay_fields(result: FrameResult) -> ImageFields | None:
    """``~/overlay``: bgr8 colour overlay, or None when the frame computed none."""
    return None if result.overlay is None else rgb_to_fields(result.overlay, "bgr8")


def cloud_points(result: FrameResult) -> np.ndarray:
    """(K,) structured float32 array of :data:`CLOUD_FIELDS`, best first (NaN 3D fields
    without depth; NaN grasp fields for a pick without a grasp)."""
    points = np.full(len(result.picks), np.nan, dtype=_POINT_DTYPE)
    if len(result.picks):
        xyz = np.asarray(result.points, dtype=np.float32).reshape(len(result.picks), 3)
        points["x"], points["y"], points["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        points["score"] = [p.score for p in result.picks]
        points["u"] = [p.u for p in result.picks]
        points["v"] = [p.v for p in result.picks]
    for row, grasp in zip(points, result.grasps, strict=False):
        row["width"], row["width_px"], row["angle"] = grasp.width, grasp.width_px, grasp.angle
        row["nx"], row["ny"], row["nz"] = grasp.approach
        row["qx"], row["qy"], row["qz"], row["qw"] = grasp.quaternion
        row["clearance"] = grasp.clearance
    return points


def cloud_fields(result: FrameResult) -> CloudFields:
    """``~/top_k``: the picks as an unorganised cloud, sorted by score."""
    points = cloud_points(result)
    return CloudFields(width=points.size, point_step=_POINT_DTYPE.itemsize,
                       data=points.tobytes())


def pose_positions(result: FrameResult) -> list[tuple[float, float, float]]:
    """``~/top_k_poses`` positions (orientation is identity: a point, not a grasp frame)."""
    return [tuple(float(c) for c in row) for row in np.asarray(result.points).reshape(-1, 3)]


def grasp_poses(result: FrameResult) -> list[Grasp]:
    """The 3D grasps free of the observed depth, best first: ``~/grasps`` and
    ``~/grasp_markers`` hold only these (a pick whose grasp collides or whose depth is
    unknown stays on ``~/top_k`` alone), so a pose is never NaN."""
    return planner_grasps(result.grasps)


def gripper_lines(grasp: Grasp, gripper: Gripper) -> list[tuple[float, float, float]]:
    """The gripper at a 3D grasp in its frame as line-list end points, at the model's
    dimensions (:meth:`.collision.Gripper.outline`): the fingers at the grasp's opening,
    their tips as far beyond the origin as the check let them reach."""
    tip = grasp.depth if math.isfinite(grasp.depth) else gripper.depth
    return gripper.outline(grasp.width, tip)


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


def pose_message(position: tuple[float, float, float],
                 quaternion: tuple[float, float, float, float], types: MessageTypes) -> Any:
    x, y, z = (float(c) for c in position)
    qx, qy, qz, qw = (float(c) for c in quaternion)
    return types.Pose(position=types.Point(x=x, y=y, z=z),
                      orientation=types.Quaternion(x=qx, y=qy, z=qz, w=qw))


def grasps_message(grasps: list[Grasp], header: Any, types: MessageTypes) -> Any:
    """``~/grasps``: each 3D grasp's frame (origin at the contact point, z = approach,
    x = closing), best first."""
    return types.PoseArray(header=header,
                           poses=[pose_message(g.position, g.quaternion, types) for g in grasps])


def _marker(header: Any, types: MessageTypes, *, ns: str, marker_id: int, kind: int,
            action: int, pose: Any, scale: float, rgb: tuple[float, float, float],
            points: list[tuple[float, float, float]]) -> Any:
    """A visualization_msgs/Marker with every field given (rosbags classes have no
    defaults)."""
    r, g, b = rgb
    return types.Marker(
        header=header, ns=ns, id=marker_id, type=kind, action=action, pose=pose,
        scale=types.Vector3(x=scale, y=0.0, z=0.0),
        color=types.ColorRGBA(r=r, g=g, b=b, a=1.0),
        lifetime=types.Duration(sec=0, nanosec=0), frame_locked=False,
        points=[types.Point(x=float(x), y=float(y), z=float(z)) for x, y, z in points],
        colors=[], texture_resource="",
        texture=types.CompressedImage(header=header, format="", data=types.byte_array(b"")),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=types.MeshFile(filename="", data=types.byte_array(b"")),
        mesh_use_embedded_materials=False)


def grasp_markers_message(grasps: list[Grasp], header: Any, types: MessageTypes,
                          gripper: Gripper) -> Any:
    """``~/grasp_markers``: a DELETEALL (so the last frame's markers vanish), then
    ``gripper`` at each grasp, coloured by its score, best first (id 0)."""
    identity = pose_message((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), types)
    markers = [_marker(header, types, ns="", marker_id=0, kind=MARKER_LINE_LIST,
                       action=MARKER_DELETEALL, pose=identity, scale=0.0,
                       rgb=(0.0, 0.0, 0.0), points=[])]
    markers += [_marker(header, types, ns="grasps", marker_id=i, kind=MARKER_LINE_LIST,
                        action=MARKER_ADD, pose=pose_message(g.position, g.quaternion, types),
                        scale=MARKER_LINE_WIDTH, rgb=score_rgb(g.score),
                        points=gripper_lines(g, gripper))
                for i, g in enumerate(grasps)]
    return types.MarkerArray(markers=markers)


def task_outputs(results: Mapping[str, FrameResult], header: Any, types: MessageTypes
                 ) -> dict[str, Any]:
    """``<task>/heatmap`` and ``<task>/top_k`` of each task's result: the messages of the
    main ``~/heatmap`` and ``~/top_k``."""
    out: dict[str, Any] = {}
    for task, result in results.items():
        out[f"{task}/heatmap"] = image_message(heatmap_fields(result), header, types)
        out[f"{task}/top_k"] = cloud_message(cloud_fields(result), header, types)
    return out


def build_outputs(result: FrameResult, header: Any, types: MessageTypes,
                  want_markers: bool = False,
                  tasks: Mapping[str, FrameResult] | None = None) -> Outputs:
    """All output messages of a frame, each with ``header`` (the input's) unchanged; the
    markers only when wanted (they are for a viewer); each of ``tasks``' topics."""
    overlay = overlay_fields(result)
    grasps = grasp_poses(result)
    return Outputs(
        heatmap=image_message(heatmap_fields(result), header, types),
        overlay=None if overlay is None else image_message(overlay, header, types),
        top_k=cloud_message(cloud_fields(result), header, types),
        top_k_poses=pose_array_message(pose_positions(result), header, types),
        grasps=grasps_message(grasps, header, types),
        grasp_markers=(grasp_markers_message(grasps, header, types, result.gripper)
                       if want_markers else None),
        tasks=task_outputs(tasks or {}, header, types),
    )
