"""Offline replay: every image of a bag through the node's frame path into an output bag.

:func:`replay` runs each colour message through :func:`affordance_ros.ros.frames.process`
(decode, backbone and heads, finish: the stages the live node runs on its threads) and writes
a bag with the input topics plus the node's outputs (a multi-task head's
``/affordance/<task>/heatmap`` and ``/affordance/<task>/top_k`` included), each with the
input header and the input's receive time. With a labels topic, every frame is also scored
against its ground-truth mask (:mod:`affordance_ros.rosbag.report`), by each task.

The output bag is written beside the target and renamed into place when complete, so a bag at
the target path is always whole. Ctrl-C (SIGINT, KeyboardInterrupt) or SIGTERM finishes the
bag with what was processed; any other failure removes it.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.interfaces import Connection
from rosbags.rosbag2 import Reader

from ..core.depth_inputs import DepthInputError
from ..core.encodings import DEPTH_ENCODINGS, EncodingError, mask_to_uint8
from ..core.panels import comparison_tiles
from ..core.pipeline import FrameResult, Pipeline, planner_grasps, score_features
from ..learn import metrics
from ..ros import frames
from ..ros.frames import DepthBuffer, intrinsics_from_info, stamp_seconds
from ..ros.messages import MessageTypes, output_topic, output_type
from .report import FrameRecord, ReplayResult, ReplayTopics
from .stop import StopRequest
from .storage import (
    CAMERA_INFO_TYPE,
    COMPRESSED_TYPE,
    IMAGE_TYPE,
    TYPESTORE,
    BagError,
    BagWriter,
    deserialize,
    messages,
    open_bag,
    topic_types,
)

#: Images held back at most while waiting for a later depth / label frame to pair with.
MAX_PENDING = 64


def choose_topics(types: dict[str, str], image: str | None = None, depth: str | None = None,
                  camera_info: str | None = None, labels: str | None = None) -> ReplayTopics:
    """Check the requested topics against the bag; without ``image``, the bag's only colour
    image topic (Image or CompressedImage, not named as depth or labels)."""
    listing = ", ".join(f"{t} ({m})" for t, m in types.items()) or "none"
    if image is None:
        candidates = [t for t, m in types.items() if m in (IMAGE_TYPE, COMPRESSED_TYPE)
                      and t not in (depth, labels)]
        if not candidates:
            raise BagError(f"the bag has no sensor_msgs/Image or CompressedImage topic; "
                           f"topics: {listing}")
        if len(candidates) > 1:
            raise BagError(f"several image topics, choose one with --image-topic: "
                           f"{', '.join(candidates)}")
        image = candidates[0]
    wanted = {image: (IMAGE_TYPE, COMPRESSED_TYPE)}
    if depth:
        wanted[depth] = (IMAGE_TYPE,)
    if camera_info:
        wanted[camera_info] = (CAMERA_INFO_TYPE,)
    if labels:
        wanted[labels] = (IMAGE_TYPE,)
    for topic, allowed in wanted.items():
        if topic not in types:
            raise BagError(f"topic {topic} is not in the bag; topics: {listing}")
        if types[topic] not in allowed:
            raise BagError(f"topic {topic} is {types[topic]}, expected {' or '.join(allowed)}")
    if bool(depth) != bool(camera_info):
        raise BagError("depth needs both --depth-topic and --camera-info-topic")
    return ReplayTopics(image, types[image] == COMPRESSED_TYPE, depth, camera_info, labels)


def is_depth_encoding(encoding: str) -> bool:
    """Whether an Image encoding or a CompressedImage format is depth: 16UC1 or 32FC1, alone
    or before a ';' ("16UC1; compressedDepth png"), or any compressedDepth format."""
    return (encoding.split(";")[0].strip() in DEPTH_ENCODINGS
            or "compresseddepth" in encoding.lower())


def replay_topics(reader: Reader, path: str | Path, image: str | None = None,
                  depth: str | None = None, camera_info: str | None = None,
                  labels: str | None = None) -> ReplayTopics:
    """:func:`choose_topics` for replaying the open bag at ``path``, whose image topic must
    also hold colour images: depth there is refused, by name, before any frame is run (it
    would be every frame rejected)."""
    topics = choose_topics(topic_types(reader), image, depth, camera_info, labels)
    connections = [c for c in reader.connections if c.topic == topics.image]
    counted = sum(c.msgcount for c in connections)
    if counted == 0:
        raise BagError(f"{path}: image topic {topics.image} has no messages")
    with closing(messages(reader, path, connections)) as stream:
        item = next(stream, None)
    if item is None:   # metadata.yaml counts messages the storage file does not hold
        raise BagError(f"{path}: image topic {topics.image} has no readable messages "
                       f"(metadata.yaml counts {counted}); bag-reindex rebuilds it from "
                       f"the storage file")
    conn, _, raw = item
    first = deserialize(raw, conn.msgtype, conn.topic)
    encoding = first.format if topics.compressed else first.encoding
    if is_depth_encoding(encoding):
        raise BagError(f"topic {topics.image} holds depth images ({encoding}), not colour: "
                       f"give it as --depth-topic (with --camera-info-topic) and a colour "
                       f"topic as --image-topic")
    return topics


def label_mask(mask_msg: Any, shape: tuple[int, int], max_pixels: int | None = None
               ) -> np.ndarray:
    """HxW bool graspable mask (>= 128) from a mono8 / 8UC1 mask message
    (:func:`encodings.mask_to_uint8`); EncodingError unless it is the colour frame's
    ``shape``, so scoring and the panel can index with it."""
    mask = mask_to_uint8(mask_msg, max_pixels) >= 128
    if mask.shape != shape:
        raise EncodingError(f"label mask is {mask.shape[1]}x{mask.shape[0]}, colour is "
                            f"{shape[1]}x{shape[0]}")
    return mask


@dataclass(frozen=True)
class ReplayOptions:
    """How frames are matched and checked, and where panels go."""

    depth_slop: float = 0.05
    max_pixels: int | None = None
    png_dir: Path | None = None
    #: Colour stamp in ns -> that frame's graspable parts (:mod:`learn.parts`): the first grasp
    #: on ~/grasps of each frame with depth is scored against them (metrics.top_grasp_checks).
    parts: Mapping[int, Sequence[metrics.Rod]] | None = None


class Replayer:
    """The replay engine: routes a bag's messages, holds each image until its depth and
    label partners can be matched as the node would match them live, and runs it.

    An image waits (at most :data:`MAX_PENDING`) until the depth and label topics have moved
    past its stamp plus ``depth_slop``, or have no more messages. :meth:`run` is the one
    place that looks at a stop request: after each frame.
    """

    def __init__(self, pipeline: Pipeline, topics: ReplayTopics, counts: dict[str, int],
                 result: ReplayResult, options: ReplayOptions,
                 on_frame: Callable[[FrameRecord], None] | None = None) -> None:
        self.pipeline = pipeline
        self.topics = topics
        self.result = result
        self.options = options
        self._on_frame = on_frame
        self._types = MessageTypes.from_typestore(TYPESTORE)
        self._counts = counts
        self._buffers = {t: DepthBuffer(size=32) for t in (topics.depth, topics.labels) if t}
        self._latest = {t: -np.inf for t in self._buffers}
        self._seen = dict.fromkeys(self._buffers, 0)
        self._intrinsics = None
        self._pending: deque[tuple[int, Any]] = deque()

    def run(self, stream: Iterator[tuple[Connection, int, bytes]], writer: BagWriter,
            stop: StopRequest, advance: Callable[[], None] = lambda: None) -> None:
        """Copy ``stream`` into ``writer`` and process every image once due; stop after the
        frame in hand when ``stop`` is requested (``result.interrupted``). ``advance`` is
        called once per image, processed or rejected."""
        for log_time, msg in self._due(stream, writer):
            self._process(log_time, msg, writer)
            advance()
            if stop.requested:
                self.result.interrupted = True
                return

    def _due(self, stream: Iterator[tuple[Connection, int, bytes]], writer: BagWriter
             ) -> Iterator[tuple[int, Any]]:
        """The images of ``stream`` in order, each once its partners are in; every message
        is copied to ``writer`` as it is read."""
        for conn, log_time, raw in stream:
            writer.write(writer.connection(conn.topic, conn.msgtype, conn), log_time, raw)
            self._route(conn, log_time, raw)
            while self._pending and (len(self._pending) > MAX_PENDING or self._ready(
                    stamp_seconds(self._pending[0][1].header))):
                yield self._pending.popleft()
        while self._pending:
            yield self._pending.popleft()

    def _route(self, conn: Connection, log_time: int, raw: bytes) -> None:
        if conn.topic == self.topics.image:
            self._pending.append((log_time, deserialize(raw, conn.msgtype, conn.topic)))
        elif conn.topic == self.topics.camera_info:
            try:
                self._intrinsics = intrinsics_from_info(
                    deserialize(raw, conn.msgtype, conn.topic))
            except EncodingError as exc:
                self.result.rejected.append(f"{conn.topic}: {exc}")
        elif conn.topic in self._buffers:
            msg = deserialize(raw, conn.msgtype, conn.topic)
            self._buffers[conn.topic].add(msg)
            self._latest[conn.topic] = max(self._latest[conn.topic], stamp_seconds(msg.header))
            self._seen[conn.topic] += 1

    def _ready(self, stamp: float) -> bool:
        return all(self._seen[t] >= self._counts[t]
                   or self._latest[t] > stamp + self.options.depth_slop for t in self._buffers)

    def _partner(self, topic: str | None, stamp: float) -> Any:
        return self._buffers[topic].nearest(stamp, self.options.depth_slop) if topic else None

    def _process(self, log_time: int, msg: Any, writer: BagWriter) -> None:
        """One image through the frame path; its outputs into ``writer``, its record (and
        its metrics against the labels) into the result. A bad frame is listed, not raised."""
        stamp = stamp_seconds(msg.header)
        try:
            frame, done = frames.process(
                self.pipeline, msg, self._types, compressed=self.topics.compressed,
                depth_msg=self._partner(self.topics.depth, stamp), intrinsics=self._intrinsics,
                want_overlay=True, want_markers=True, max_pixels=self.options.max_pixels)
        except (EncodingError, DepthInputError) as exc:   # the latter: a depth head, no depth
            self.result.rejected.append(f"{self.topics.image} stamp {stamp:.3f}: {exc}")
            return
        frame_result = done.result
        for name, out in done.messages.items():  # the task topics too, as the node's
            writer.write_message(output_topic(name), output_type(name), log_time, out)
        record = FrameRecord(len(self.result.frames), stamp,
                             {k: 1000 * v for k, v in frame_result.timings.items()},
                             (frame_result.picks[0].u, frame_result.picks[0].v)
                             if frame_result.picks else None,
                             frame.depth_m is not None and frame.intrinsics is not None,
                             grasps_3d=sum(g.has_3d for g in frame_result.grasps),
                             grasps_free=sum(g.collision_free for g in frame_result.grasps))
        where = f"stamp {stamp:.3f} (frame {record.index})"
        rods = self.options.parts.get(msg.header.stamp.sec * 1_000_000_000
                                      + msg.header.stamp.nanosec) \
            if self.options.parts is not None and record.depth_used else None
        if rods:
            planned = planner_grasps(frame_result.grasps)   # what ~/grasps offers first
            record.grasp = metrics.top_grasp_checks(
                planned[0] if planned else None, rods,
                self.pipeline.settings.gripper.max_width)
        if frame.depth_error:  # the points are NaN; the node counts this as a rejection
            self.result.rejected.append(f"{self.topics.depth} {where}: {frame.depth_error}")
        mask = self._mask(stamp, frame.rgb.shape[:2], where)
        if mask is not None:
            labels = frame_result.features.geometry.graspable_patches(mask)
            record.metrics["baseline"] = metrics.patch_metrics(
                score_features(frame_result.features, None), labels)
            if self.pipeline.head is not None:
                record.metrics["head"] = metrics.patch_metrics(frame_result.scores, labels)
            for task, task_result in list(done.tasks.items())[1:]:  # the first is "head"
                record.metrics[f"task {task}"] = metrics.patch_metrics(task_result.scores,
                                                                       labels)
        if self.options.png_dir is not None:
            _write_panel(self.options.png_dir, record.index, self.pipeline, frame.rgb,
                         frame_result, mask)
        self.result.frames.append(record)
        if self._on_frame is not None:
            self._on_frame(record)

    def _mask(self, stamp: float, shape: tuple[int, int], where: str) -> np.ndarray | None:
        """The frame's ground-truth mask, or None (none near its stamp, or a bad one: that
        loses this frame's metrics, not the replay)."""
        label_msg = self._partner(self.topics.labels, stamp)
        if label_msg is None:
            return None
        try:
            return label_mask(label_msg, shape, self.options.max_pixels)
        except EncodingError as exc:
            self.result.rejected.append(f"{self.topics.labels} {where}: {exc}")
            return None


def replay(in_bag: str | Path, out_bag: str | Path, pipeline: Pipeline, *,
           image_topic: str | None = None, depth_topic: str | None = None,
           camera_info_topic: str | None = None, labels_topic: str | None = None,
           storage: str = "mcap", depth_slop: float = 0.05, max_pixels: int | None = None,
           png_dir: str | Path | None = None, progress: bool = True, overwrite: bool = False,
           on_frame: Callable[[FrameRecord], None] | None = None,
           parts: Mapping[int, Sequence[metrics.Rod]] | None = None) -> ReplayResult:
    """Replay a bag through the node's frame path into ``out_bag`` (an old bag there is
    replaced with ``overwrite``, once the new one is finished). ``on_frame`` is called after
    each frame; raising KeyboardInterrupt from it (or Ctrl-C) stops the replay and finishes
    the bag. With ``parts`` each frame's best 3D grasp is scored (:class:`ReplayOptions`)."""
    from tqdm import tqdm

    with open_bag(in_bag) as reader:
        topics = replay_topics(reader, in_bag, image_topic, depth_topic, camera_info_topic,
                               labels_topic)
        counts = {t: info.msgcount for t, info in reader.topics.items()}
        result = ReplayResult(str(in_bag), str(out_bag), topics, pipeline.backbone.describe(),
                              pipeline.scorer_name())
        engine = Replayer(pipeline, topics, counts, result,
                          ReplayOptions(depth_slop, max_pixels,
                                        Path(png_dir) if png_dir is not None else None, parts),
                          on_frame)
        bar = tqdm(total=counts[topics.image], unit="frame", desc="replay", disable=not progress)
        start = time.perf_counter()
        try:
            with StopRequest() as stop, BagWriter(out_bag, storage,
                                                     overwrite=overwrite) as writer:
                try:
                    engine.run(messages(reader, in_bag), writer, stop, lambda: bar.update(1))
                except KeyboardInterrupt:
                    result.interrupted = True
                result.counts = dict(writer.counts)
        finally:
            bar.close()
        result.wall_s = time.perf_counter() - start
    return result


def _write_panel(directory: Path, index: int, pipeline: Pipeline, frame: np.ndarray,
                 result: FrameResult, mask: np.ndarray | None) -> None:
    """RGB | norm baseline | head (| ground truth ``mask``, frame-sized) with the picks, one
    PNG per frame."""
    from ..core.images import panel, write_png

    tiles, titles = comparison_tiles(pipeline, frame, result)
    if mask is not None:
        truth = frame.copy()
        truth[mask] = (0.4 * truth[mask] + 0.6 * np.array([0, 255, 0])).astype(np.uint8)
        tiles.append(truth)
        titles.append("ground truth")
    write_png(directory / f"frame_{index:04d}.png", panel(tiles, titles, height=240))
