"""Rosbag2 bags: offline replay through the node's frame path, and live play / record.

Reading and writing use the pure-Python ``rosbags`` library with the ROS 2 Jazzy typestore,
both storage formats (sqlite3 ``.db3`` and ``.mcap``), and no DDS: :func:`replay` runs every
image of a bag through :func:`frames.process_message` (decode, backbone, finish: the
stages the live node runs on its threads), and writes a bag with the input topics plus the
node's four outputs, each with the input header and the input's receive time.
:func:`play` and :func:`record` are the live doors (``ros2 bag play`` / ``ros2 bag record``
for machines without ros2cli); only they import rclpy, inside the functions.

Output bags are written into a hidden temporary directory beside the target and renamed
into place when complete, so a bag at the target path is always whole. Ctrl-C (SIGINT or
KeyboardInterrupt) finishes the bag with what was processed; any other failure removes it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import struct
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import apsw
import numpy as np
from rosbags.interfaces import Connection
from rosbags.rosbag2 import (
    CompressionFormat,
    CompressionMode,
    Reader,
    ReaderError,
    StoragePlugin,
    Writer,
    WriterError,
)
from rosbags.typesys import Stores, get_typestore

from ..errors import AffordanceError

try:  # the zstd rosbags decompresses with: stdlib from Python 3.14, else the backport
    from compression.zstd import ZstdError
except ImportError:
    from backports.zstd import ZstdError

from ..core import atomic
from ..core.encodings import EncodingError, mask_to_uint8
from ..core.pipeline import FrameResult, Pipeline, comparison_tiles, score_features
from ..learn import metrics
from ..ros.frames import DepthBuffer, intrinsics_from_info, process_message, stamp_seconds
from ..ros.messages import OUTPUT_TYPES, MessageTypes, output_topic

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
STORAGES: dict[str, StoragePlugin] = {"mcap": StoragePlugin.MCAP,
                                      "sqlite3": StoragePlugin.SQLITE3}
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
#: Images held back at most while waiting for a later depth / label frame to pair with.
MAX_PENDING = 64
#: What rosbags raises on damaged files (its sqlite3 storage reads through apsw).
_BAG_FAILURES = (ReaderError, WriterError, ZstdError, apsw.Error, sqlite3.Error, OSError,
                 struct.error, EOFError, KeyError, IndexError, ValueError, AssertionError)


class BagError(AffordanceError, RuntimeError):
    """A bag that cannot be read or written, or lacks what was asked for; one line."""



# -- reading -----------------------------------------------------------------------------------
@contextmanager
def open_bag(path: str | Path) -> Iterator[Reader]:
    """An open rosbags Reader (a bag directory, or a bare .mcap / .db3 file)."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    try:
        reader = Reader(path)
        reader.open()
    except (FileNotFoundError, *_BAG_FAILURES) as exc:
        raise BagError(f"{path}: not a readable rosbag2 bag ({exc})") from exc
    try:
        yield reader
    finally:
        with suppress(Exception):
            reader.close()


def topic_types(reader: Reader) -> dict[str, str]:
    """Topic -> message type of an open bag, sorted by topic."""
    return {topic: info.msgtype or "?" for topic, info in sorted(reader.topics.items())}


def messages(reader: Reader, path: str | Path, connections: list[Connection] | None = None
             ) -> Iterator[tuple[Connection, int, bytes]]:
    """(connection, receive time ns, raw CDR) in time order; a damaged file is a BagError."""
    stream = reader.messages(connections or reader.connections)
    while True:
        try:
            item = next(stream)
        except StopIteration:
            return
        except _BAG_FAILURES as exc:
            raise BagError(f"{path}: corrupt or truncated bag ({type(exc).__name__}: {exc})"
                           ) from exc
        yield item


def deserialize(raw: bytes | memoryview, msgtype: str, topic: str) -> Any:
    """A rosbags message from CDR bytes; unknown types and damaged data are BagErrors."""
    if msgtype not in TYPESTORE.types:
        raise BagError(f"topic {topic}: message type {msgtype} is unknown to the ROS 2 Jazzy "
                       f"typestore")
    try:
        return TYPESTORE.deserialize_cdr(raw, msgtype)
    except Exception as exc:  # rosbags raises assorted errors on short or garbled CDR
        raise BagError(f"topic {topic}: a {msgtype} message could not be decoded "
                       f"({type(exc).__name__}: {exc})") from exc


# -- writing -----------------------------------------------------------------------------------
class BagWriter:
    """A rosbag2 writer that only ever leaves a complete bag at ``path``.

    Writes into ``.<name>.partial-*/<name>`` beside the target (so the storage file inside
    carries the final name) and renames it into place on close. Leaving the ``with`` block
    normally or by KeyboardInterrupt finishes the bag; any other exception removes it.
    """

    def __init__(self, path: str | Path, storage: str = "mcap", compress: bool = False) -> None:
        self.path = Path(path)
        self.compress = compress
        if storage not in STORAGES:
            raise BagError(f"storage {storage!r}: expected one of {', '.join(STORAGES)}")
        if self.path.exists():
            raise BagError(f"{self.path} exists already; remove it or choose another output")
        self.storage = storage
        self._tmp: Path | None = None
        self._writer: Writer | None = None
        self._connections: dict[tuple[str, str], Connection] = {}
        self.counts: dict[str, int] = {}

    def __enter__(self) -> BagWriter:
        return self.open()

    def open(self) -> BagWriter:
        """Create the temporary bag (in the thread that will write it: sqlite3 needs that)."""
        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-", dir=parent))
            self._writer = Writer(self._tmp / self.path.name, version=Writer.VERSION_LATEST,
                                  storage_plugin=STORAGES[self.storage])
            if self.compress:  # zstd chunks in mcap, zstd messages in sqlite3
                self._writer.set_compression(
                    CompressionMode.STORAGE if self.storage == "mcap" else CompressionMode.MESSAGE,
                    CompressionFormat.ZSTD)
            self._writer.open()
        except (OSError, WriterError) as exc:
            self._cleanup()
            raise BagError(f"{self.path}: cannot create bag ({exc})") from exc
        return self

    def connection(self, topic: str, msgtype: str, like: Connection | None = None,
                   msgdef: str | None = None, rihs01: str | None = None) -> Connection:
        """The connection for (topic, type), added on first use. The message definition
        comes from ``msgdef`` + ``rihs01``, else from ``like`` (an input connection, whose QoS
        is copied too: types outside the typestore survive), else from the typestore."""
        key = (topic, msgtype)
        if key not in self._connections:
            assert self._writer is not None
            if msgdef is None and like is not None and like.msgdef.data and like.digest:
                msgdef, rihs01 = like.msgdef.data, like.digest
            kwargs: dict[str, Any] = {"msgdef": msgdef, "rihs01": rihs01}
            if msgdef is None or rihs01 is None:
                if msgtype not in TYPESTORE.types:
                    raise BagError(f"topic {topic}: message type {msgtype} is unknown to the "
                                   f"ROS 2 Jazzy typestore and no definition was given")
                kwargs = {"typestore": TYPESTORE}
            qos = like.ext.offered_qos_profiles if like is not None else []
            self._connections[key] = self._writer.add_connection(
                topic, msgtype, offered_qos_profiles=qos, **kwargs)
            self.counts.setdefault(topic, 0)
        return self._connections[key]

    def write(self, connection: Connection, log_time_ns: int, raw: bytes | memoryview) -> None:
        assert self._writer is not None
        self._writer.write(connection, int(log_time_ns), raw)
        self.counts[connection.topic] += 1

    def write_message(self, topic: str, msgtype: str, log_time_ns: int, msg: Any) -> None:
        """Serialise a rosbags message and write it."""
        self.write(self.connection(topic, msgtype), log_time_ns,
                   TYPESTORE.serialize_cdr(msg, msgtype))

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            self.close()
        else:
            self.abort()
        return False

    def abort(self) -> None:
        """Drop the temporary bag: nothing appears at the target path."""
        if self._writer is not None:
            with suppress(Exception):
                self._writer.abort()
        self._cleanup()

    def close(self) -> None:
        """Finish the bag and rename it into place."""
        assert self._writer is not None and self._tmp is not None
        try:
            self._writer.close()
            os.replace(self._tmp / self.path.name, self.path)
        except (OSError, WriterError) as exc:
            self._cleanup()
            raise BagError(f"{self.path}: cannot finish bag ({exc})") from exc
        self._cleanup()

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None


class StopRequest:
    """Turns the first SIGINT into a polite request (checked between frames or messages);
    a second one interrupts at once. A no-op outside the main thread."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc) -> bool:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


# -- replay ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReplayTopics:
    """Which input topics play which role."""

    image: str
    compressed: bool = False
    depth: str | None = None
    camera_info: str | None = None
    labels: str | None = None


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


@dataclass
class FrameRecord:
    """One replayed frame: when, how long each stage took (ms), what it found."""

    index: int
    stamp: float
    timings_ms: dict[str, float]
    best_uv: tuple[int, int] | None
    depth_used: bool
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)
    grasp: dict[str, float] = field(default_factory=dict)  # the best grasp against the
    #                                                        frame's parts, when they are known


@dataclass
class ReplayResult:
    """What a replay did; ``summary()`` is the JSON report."""

    input: str
    output: str
    topics: ReplayTopics
    backbone: str
    scorer: str
    frames: list[FrameRecord] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    interrupted: bool = False
    wall_s: float = 0.0

    def metric_means(self) -> dict[str, dict[str, float | None]]:
        """Per scorer, each metric averaged over the labelled frames (None if undefined)."""
        out: dict[str, dict[str, float | None]] = {}
        for scorer in ("baseline", "head"):
            rows = [f.metrics[scorer] for f in self.frames if scorer in f.metrics]
            if rows:
                out[scorer] = {name: metrics.finite_or_none(np.nanmean([r[name] for r in rows]))
                               if any(np.isfinite(r[name]) for r in rows) else None
                               for name in rows[0]}
                out[scorer]["n_frames"] = len(rows)
        return out

    def grasp_means(self) -> dict[str, float | None] | None:
        """Each grasp metric averaged over the frames scored against part geometry (the
        checks of the part, over the frames whose best grasp is on one); None without."""
        rows = [f.grasp for f in self.frames if f.grasp]
        if not rows:
            return None
        out: dict[str, float | None] = {
            name: metrics.finite_or_none(np.nanmean([r[name] for r in rows]))
            if any(np.isfinite(r[name]) for r in rows) else None
            for name in metrics.GRASP_METRICS}
        out["n_frames"] = len(rows)
        return out

    def timing_stats(self) -> dict[str, dict[str, float]]:
        stages = sorted({k for f in self.frames for k in f.timings_ms})
        stats = {}
        for stage in [*stages, "total"]:
            values = np.array([f.timings_ms.get(stage, 0.0) if stage != "total"
                               else sum(f.timings_ms.values()) for f in self.frames])
            if values.size:
                stats[stage] = {"mean": float(values.mean()),
                                "p50": float(np.percentile(values, 50)),
                                "p90": float(np.percentile(values, 90)),
                                "max": float(values.max())}
        return stats

    def fps(self) -> float:
        return len(self.frames) / self.wall_s if self.wall_s > 0 else float("nan")

    def summary(self) -> dict:
        """The JSON report; undefined values (a frame's metrics, fps) are None, so it stays
        valid JSON."""
        return metrics.json_ready({
            "input": self.input, "output": self.output, "topics": asdict(self.topics),
            "backbone": self.backbone, "scorer": self.scorer,
            "frames": len(self.frames), "rejected": self.rejected,
            "interrupted": self.interrupted, "wall_s": self.wall_s, "fps": self.fps(),
            "output_counts": self.counts, "timing_ms": self.timing_stats(),
            "metrics": self.metric_means(), "grasps": self.grasp_means(),
            "per_frame": [asdict(f) for f in self.frames]})

    def markdown(self) -> str:
        lines = [f"# Replay of `{self.input}`", "",
                 f"- output bag: `{self.output}`" + (" (interrupted: partial)"
                                                      if self.interrupted else ""),
                 f"- image topic: `{self.topics.image}`"
                 + (f", depth `{self.topics.depth}`" if self.topics.depth else "")
                 + (f", labels `{self.topics.labels}`" if self.topics.labels else ""),
                 f"- backbone: {self.backbone}; scorer: {self.scorer}",
                 f"- frames: {len(self.frames)} in {self.wall_s:.2f} s ({self.fps():.2f} fps)"
                 + (f"; rejected {len(self.rejected)}" if self.rejected else ""), ""]
        means = self.metric_means()
        if means:
            lines += ["## Against the ground-truth graspable masks", "",
                      "Patch labels: a patch is graspable when >= 30% of its pixels are in the "
                      "mask. Score gap on per-frame min-max normalised scores.", "",
                      "| scorer | top-5 precision | top-10 precision | score gap | AUROC |",
                      "|---|---|---|---|---|"]
            names = {"baseline": "DINO-norm baseline", "head": self.scorer}
            for scorer, row in means.items():
                cells = " | ".join(metrics.format_metric(row[m])
                                   for m in ("top5", "top10", "score_gap", "auroc"))
                lines.append(f"| {names[scorer]} | {cells} |")
            lines.append("")
        grasp = self.grasp_means()
        if grasp:
            lines += ["## Grasps against the part geometry", "",
                      f"The best grasp of each of {grasp['n_frames']} frames with depth: on a "
                      "graspable part (within 1 cm of its surface); of those on one, closing "
                      "axis within 30 deg of perpendicular to the part's axis, width between "
                      "its diameter and the gripper's opening, approach within 30 deg of its "
                      "inward surface normal.", "",
                      "| top-1 on part | axis ok | width ok | approach ok |", "|---|---|---|---|",
                      "| " + " | ".join(metrics.format_metric(grasp[m])
                                        for m in metrics.GRASP_METRICS) + " |", ""]
        stats = self.timing_stats()
        if stats:
            lines += ["## Timing (ms per frame)", "", "| stage | mean | p50 | p90 | max |",
                      "|---|---|---|---|---|"]
            lines += [f"| {stage} | {s['mean']:.1f} | {s['p50']:.1f} | {s['p90']:.1f} | "
                      f"{s['max']:.1f} |" for stage, s in stats.items()]
            stages = [k for k in stats if k != "total"]
            lines += ["", "## Per frame", "",
                      "| frame | stamp (s) | " + " | ".join(stages) + " | total | best (u,v) |",
                      "|---" * (len(stages) + 4) + "|"]
            for f in self.frames:
                cells = " | ".join(f"{f.timings_ms.get(s, 0.0):.1f}" for s in stages)
                lines.append(f"| {f.index} | {f.stamp:.3f} | {cells} | "
                             f"{sum(f.timings_ms.values()):.1f} | {f.best_uv} |")
        if self.rejected:
            lines += ["", "## Rejected frames", ""] + [f"- {r}" for r in self.rejected]
        return "\n".join(lines) + "\n"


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


def replay(in_bag: str | Path, out_bag: str | Path, pipeline: Pipeline, *,
           image_topic: str | None = None, depth_topic: str | None = None,
           camera_info_topic: str | None = None, labels_topic: str | None = None,
           storage: str = "mcap", depth_slop: float = 0.05, max_pixels: int | None = None,
           png_dir: str | Path | None = None, progress: bool = True,
           on_frame: Callable[[FrameRecord], None] | None = None,
           parts: Mapping[int, Sequence[metrics.Rod]] | None = None) -> ReplayResult:
    """Replay a bag through the node's frame path into ``out_bag``.

    Images wait (at most :data:`MAX_PENDING`) until the depth and label topics have moved
    past their stamp plus ``depth_slop``, so the nearest partner by stamp is found as the
    node would find it live. ``on_frame`` is called after each frame; raising
    KeyboardInterrupt from it (or Ctrl-C) stops the replay and finishes the bag. ``parts``
    (colour stamp in ns -> that frame's graspable parts, :mod:`learn.parts`): the best grasp
    of each frame with depth is scored against them (:func:`metrics.top_grasp_checks`).
    """
    from tqdm import tqdm

    types = MessageTypes.from_typestore(TYPESTORE)
    with open_bag(in_bag) as reader:
        topics = choose_topics(topic_types(reader), image_topic, depth_topic, camera_info_topic,
                               labels_topic)
        counts = {t: info.msgcount for t, info in reader.topics.items()}
        if counts[topics.image] == 0:
            raise BagError(f"{in_bag}: image topic {topics.image} has no messages")
        result = ReplayResult(str(in_bag), str(out_bag), topics, pipeline.backbone.describe(),
                              pipeline.scorer_name())
        buffers = {t: DepthBuffer(size=32) for t in (topics.depth, topics.labels) if t}
        latest = {t: -np.inf for t in buffers}
        seen = dict.fromkeys(buffers, 0)
        intrinsics = None
        pending: deque[tuple[int, Any]] = deque()
        bar = tqdm(total=counts[topics.image], unit="frame", desc="replay", disable=not progress)
        start = time.perf_counter()

        def ready(stamp: float) -> bool:
            return all(seen[t] >= counts[t] or latest[t] > stamp + depth_slop for t in buffers)

        def process(log_time: int, msg: Any) -> None:
            stamp = stamp_seconds(msg.header)
            depth_msg = buffers[topics.depth].nearest(stamp, depth_slop) if topics.depth else None
            try:
                frame, frame_result, outputs = process_message(
                    pipeline, msg, types, compressed=topics.compressed, depth_msg=depth_msg,
                    intrinsics=intrinsics, want_overlay=True, max_pixels=max_pixels)
            except EncodingError as exc:
                result.rejected.append(f"{topics.image} stamp {stamp:.3f}: {exc}")
                bar.update(1)
                return
            for name, out in outputs.items():
                writer.write_message(output_topic(name), OUTPUT_TYPES[name], log_time, out)
            record = FrameRecord(len(result.frames), stamp,
                                 {k: 1000 * v for k, v in frame_result.timings.items()},
                                 (frame_result.picks[0].u, frame_result.picks[0].v)
                                 if frame_result.picks else None,
                                 frame.depth_m is not None and frame.intrinsics is not None)
            where = f"stamp {stamp:.3f} (frame {record.index})"
            rods = parts.get(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec) \
                if parts is not None and record.depth_used else None
            if rods:
                record.grasp = metrics.top_grasp_checks(
                    frame_result.grasps[0] if frame_result.grasps else None, rods,
                    pipeline.gripper_max_width)
            if frame.depth_error:  # the points are NaN; the node counts this as a rejection
                result.rejected.append(f"{topics.depth} {where}: {frame.depth_error}")
            label_msg = (buffers[topics.labels].nearest(stamp, depth_slop)
                         if topics.labels else None)
            mask = None
            if label_msg is not None:
                try:  # a bad mask loses this frame's metrics, not the replay
                    mask = label_mask(label_msg, frame.rgb.shape[:2], max_pixels)
                except EncodingError as exc:
                    result.rejected.append(f"{topics.labels} {where}: {exc}")
            if mask is not None:
                labels = frame_result.features.geometry.graspable_patches(mask)
                record.metrics["baseline"] = metrics.patch_metrics(
                    score_features(frame_result.features, None), labels)
                if pipeline.head is not None:
                    record.metrics["head"] = metrics.patch_metrics(frame_result.scores, labels)
            if png_dir is not None:
                _write_panel(Path(png_dir), record.index, pipeline, frame.rgb, frame_result,
                             mask)
            result.frames.append(record)
            bar.update(1)
            if on_frame is not None:
                on_frame(record)

        try:
            with StopRequest() as stop, BagWriter(out_bag, storage) as writer:
                try:
                    for conn, log_time, raw in messages(reader, in_bag):
                        writer.write(writer.connection(conn.topic, conn.msgtype, conn),
                                     log_time, raw)
                        if conn.topic == topics.image:
                            pending.append((log_time, deserialize(raw, conn.msgtype,
                                                                  conn.topic)))
                        elif conn.topic == topics.camera_info:
                            info = deserialize(raw, conn.msgtype, conn.topic)
                            try:
                                intrinsics = intrinsics_from_info(info)
                            except EncodingError as exc:
                                result.rejected.append(f"{conn.topic}: {exc}")
                        elif conn.topic in buffers:
                            msg = deserialize(raw, conn.msgtype, conn.topic)
                            buffers[conn.topic].add(msg)
                            latest[conn.topic] = max(latest[conn.topic],
                                                     stamp_seconds(msg.header))
                            seen[conn.topic] += 1
                        while pending and (len(pending) > MAX_PENDING or ready(
                                stamp_seconds(pending[0][1].header))):
                            process(*pending.popleft())
                            if stop.requested:
                                raise KeyboardInterrupt
                    while pending:
                        process(*pending.popleft())
                        if stop.requested:
                            raise KeyboardInterrupt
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


def write_report(result: ReplayResult, markdown: str | Path | None = None,
                 json_path: str | Path | None = None) -> None:
    """The replay report as Markdown and / or JSON (strict: no NaN tokens), each written
    atomically."""
    for path, text in ((markdown, result.markdown()),
                       (json_path, json.dumps(result.summary(), indent=2, allow_nan=False)
                        + "\n")):
        if path is not None:
            atomic.write_text(path, text)


# -- live: play and record over DDS (the only rclpy users here) --------------------------------
def message_class(msgtype: str) -> type:
    """The installed rclpy message class of ``pkg/msg/Name``."""
    import importlib

    package, kind, name = [*msgtype.split("/"), "", ""][:3]
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError, ValueError) as exc:
        raise BagError(f"message type {msgtype} is not installed for rclpy ({exc})") from exc


def _rclpy() -> Any:
    try:
        import rclpy
        import rclpy.executors
        import rclpy.qos
    except ImportError as exc:
        raise BagError(f"play and record need rclpy (ROS 2 Jazzy): {exc}") from exc
    return rclpy


@contextmanager
def _ros_node(name: str):
    """An rclpy node with its own context and executor, shut down on exit."""
    rclpy = _rclpy()
    context = rclpy.Context()
    rclpy.init(context=context)
    node = executor = None
    try:
        node = rclpy.create_node(name, context=context)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        yield node, executor
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        context.try_shutdown()


def _sleep_until(deadline: float, stop: StopRequest) -> None:
    while not stop.requested and (left := deadline - time.monotonic()) > 0:
        time.sleep(min(left, 0.05))


def play(in_bag: str | Path, rate: float = 1.0, loop: bool = False, delay: float = 0.5,
         topics: list[str] | None = None, log: Callable[[str], None] = print) -> int:
    """Publish the bag's messages on their topics at recorded timing (scaled by ``rate``);
    the CDR bytes go out as stored. Returns the number of messages published."""
    qos_module = _rclpy().qos
    QoSProfile, ReliabilityPolicy = qos_module.QoSProfile, qos_module.ReliabilityPolicy

    if rate <= 0:
        raise BagError(f"rate must be positive, got {rate}")
    with open_bag(in_bag) as reader:
        connections = [c for c in reader.connections if not topics or c.topic in topics]
        missing = sorted(set(topics or ()) - {c.topic for c in connections})
        if missing:
            raise BagError(f"topics not in {in_bag}: {', '.join(missing)}; topics: "
                           f"{', '.join(topic_types(reader))}")
        if not connections or sum(c.msgcount for c in connections) == 0:
            raise BagError(f"{in_bag}: nothing to play (no messages)")
        classes = {c.topic: message_class(c.msgtype) for c in connections}
        published = 0
        with _ros_node("affordance_play") as (node, _), StopRequest() as stop:
            qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
            publishers = {t: node.create_publisher(cls, t, qos) for t, cls in classes.items()}
            log(f"playing {in_bag}: {', '.join(classes)} at {rate}x" + (" (loop)" if loop else ""))
            _sleep_until(time.monotonic() + delay, stop)  # let subscribers discover us
            while not stop.requested:
                first: int | None = None
                wall = time.monotonic()
                for conn, log_time, raw in messages(reader, in_bag, connections):
                    first = log_time if first is None else first
                    _sleep_until(wall + (log_time - first) / 1e9 / rate, stop)
                    if stop.requested:
                        break
                    publishers[conn.topic].publish(bytes(raw))
                    published += 1
                if not loop:
                    break
        return published


def record(out_bag: str | Path, topics: list[str], duration: float | None = None,
           storage: str = "mcap", log: Callable[[str], None] = print) -> dict[str, int]:
    """Subscribe to ``topics`` (types found by discovery) and write every message that
    arrives, stamped with its receive time, until ``duration`` seconds or Ctrl-C."""
    qos_module = _rclpy().qos
    QoSProfile, ReliabilityPolicy = qos_module.QoSProfile, qos_module.ReliabilityPolicy

    if not topics:
        raise BagError("record needs at least one topic")
    wanted = [t if t.startswith("/") else f"/{t}" for t in topics]
    subscriptions: dict[str, Any] = {}
    with _ros_node("affordance_record") as (node, executor), StopRequest() as stop, \
            BagWriter(out_bag, storage) as writer:
        log(f"recording {', '.join(wanted)} -> {out_bag}"
            + (f" for {duration} s" if duration else " until Ctrl-C"))
        end = time.monotonic() + duration if duration else float("inf")
        clock = node.get_clock()

        def store(topic: str, msgtype: str) -> Callable[[bytes], None]:
            connection = writer.connection(topic, msgtype)
            return lambda raw: writer.write(connection, clock.now().nanoseconds, raw)

        while not stop.requested and time.monotonic() < end:
            if len(subscriptions) < len(wanted):
                found = dict(node.get_topic_names_and_types())
                for topic in wanted:
                    if topic in subscriptions or topic not in found:
                        continue
                    msgtype = found[topic][0]
                    if msgtype not in TYPESTORE.types:
                        raise BagError(f"topic {topic}: message type {msgtype} is unknown to "
                                       f"the ROS 2 Jazzy typestore")
                    reliable = all(
                        info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                        for info in node.get_publishers_info_by_topic(topic))
                    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE
                                     if reliable else ReliabilityPolicy.BEST_EFFORT)
                    subscriptions[topic] = node.create_subscription(
                        message_class(msgtype), topic, store(topic, msgtype), qos, raw=True)
            executor.spin_once(timeout_sec=0.05)
        silent = [t for t in wanted if t not in subscriptions]
        if silent:
            log(f"warning: never saw a publisher on {', '.join(silent)}")
        return {t: writer.counts.get(t, 0) for t in wanted}
