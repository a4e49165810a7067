"""Rosbag2 bags: offline replay through the node's frame path, and live play / record.

Reading and writing use the pure-Python ``rosbags`` library with the ROS 2 Jazzy typestore,
both storage formats (sqlite3 ``.db3`` and ``.mcap``), and no DDS: :func:`replay` runs every
image of a bag through :func:`frames.process_message` (decode, backbone, finish: the
stages the live node runs on its threads), and writes a bag with the input topics plus the
node's four outputs, each with the input header and the input's receive time.
:func:`play` and :func:`record` are the live doors (``ros2 bag play`` / ``ros2 bag record``
for machines without ros2cli); only they import rclpy, inside the functions.

Replay output bags are written into a hidden temporary directory beside the target and
renamed into place when complete, so a bag at the target path is always whole. Ctrl-C
(SIGINT, KeyboardInterrupt) or SIGTERM finishes the bag with what was processed; any other
failure removes it. :func:`record` writes its bag in place as it grows (``rosbag2`` does the
same), handing what arrived to the storage file every :data:`FLUSH_PERIOD_S`: a recorder
killed outright (SIGKILL, a crash) leaves a bag without ``metadata.yaml`` that
:func:`reindex` (``affordance bag-reindex``) rebuilds from what was flushed.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import sqlite3
import struct
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import closing, contextmanager, suppress
from dataclasses import asdict, dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

import apsw
import numpy as np
from rosbags.interfaces import Connection, ConnectionExtRosbag2
from rosbags.rosbag2 import (
    CompressionFormat,
    CompressionMode,
    Reader,
    ReaderError,
    StoragePlugin,
    Writer,
    WriterError,
)
from rosbags.rosbag2.storage_mcap import (
    McapWriter,
    Schema,
    decompress,
    get_msgdef,
    get_qos,
    read_bytes,
    read_sized,
    read_string,
)
from rosbags.typesys import Stores, get_typestore

from ..errors import AffordanceError

try:  # the zstd rosbags decompresses with: stdlib from Python 3.14, else the backport
    from compression import zstd
except ImportError:
    from backports import zstd

from ..core import atomic
from ..core.encodings import DEPTH_ENCODINGS, EncodingError, mask_to_uint8
from ..core.pipeline import FrameResult, Pipeline, comparison_tiles, score_features
from ..learn import metrics
from ..ros.frames import DepthBuffer, intrinsics_from_info, process_message, stamp_seconds
from ..ros.messages import OUTPUT_TYPES, MessageTypes, output_topic

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
STORAGES: dict[str, StoragePlugin] = {"mcap": StoragePlugin.MCAP,
                                      "sqlite3": StoragePlugin.SQLITE3}
#: The storage file suffix of each storage.
SUFFIXES: dict[str, str] = {".mcap": "mcap", ".db3": "sqlite3"}
#: The names in a rosbag2 bag directory.
_BAG_ENTRY = re.compile(r"metadata\.yaml|.+\.(mcap|db3|db3-journal|db3-wal|db3-shm|zstd)")
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
#: Images held back at most while waiting for a later depth / label frame to pair with.
MAX_PENDING = 64
#: Seconds between a recorder's flushes: what a killed recorder loses at most.
FLUSH_PERIOD_S = 1.0
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: How a zstd frame begins; CDR data begins with its encapsulation kind, 00 00 to 00 03.
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
#: What rosbags raises on damaged files (its sqlite3 storage reads through apsw).
_BAG_FAILURES = (ReaderError, WriterError, zstd.ZstdError, apsw.Error, sqlite3.Error, OSError,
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
    if path.is_dir() and not (path / "metadata.yaml").exists() and storage_files(path):
        raise BagError(f"{path}: an unfinished bag, {storage_files(path)[0].name} without "
                       f"metadata.yaml (a killed recorder leaves one); run affordance "
                       f"bag-reindex {path} to rebuild it")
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
def storage_files(path: Path) -> list[Path]:
    """The .mcap and .db3 files of a bag directory, sorted; none for anything else."""
    if not path.is_dir():
        return []
    return sorted(p for p in path.iterdir() if p.suffix in SUFFIXES and p.is_file())


def foreign_entries(path: Path) -> list[str]:
    """What in the directory ``path`` is no part of a rosbag2 bag (metadata.yaml, storage
    files, sqlite3 journals, zstd-compressed files); all of it for anything but a directory
    with a bag in it. A bag is replaced or rebuilt only when this is empty."""
    if path.is_symlink() or not path.is_dir():
        return [path.name]
    names = sorted(p.name for p in path.iterdir())
    if "metadata.yaml" not in names and not storage_files(path):
        return names or ["(empty)"]
    return [n for n in names if not _BAG_ENTRY.fullmatch(n)]


def check_output(path: Path, overwrite: bool = False, hint: str = "") -> None:
    """Refuse an output bag path that exists, unless ``overwrite`` and it is a bag (see
    :func:`foreign_entries`): nothing else is ever replaced. ``hint`` ends the refusal (how
    to allow it)."""
    if not os.path.lexists(path):
        return
    if not overwrite:
        raise BagError(f"{path} exists already; remove it or choose another output{hint}")
    if foreign := foreign_entries(path):
        raise BagError(f"{path} exists and is not a rosbag2 bag directory (it holds "
                       f"{_some(foreign)}); only a bag is overwritten")


def _some(names: list[str]) -> str:
    """The first three names, for a one-line message."""
    return ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")


class BagWriter:
    """A rosbag2 writer that never leaves a half-written bag unnoticed.

    By default it writes into ``.<name>.partial-*/<name>`` beside the target (so the storage
    file inside carries the final name) and renames it into place on close, over the old bag
    with ``overwrite``, which is kept until then. Leaving the ``with`` block normally or by
    KeyboardInterrupt finishes the bag; any other exception removes it.

    ``incremental`` (for recording) writes at ``path`` itself, :meth:`flush` hands what was
    written to the storage file, and an exception after the first message finishes the bag
    too: a process killed outright leaves what it flushed, for :func:`reindex`.
    """

    def __init__(self, path: str | Path, storage: str = "mcap", compress: bool = False, *,
                 overwrite: bool = False, incremental: bool = False) -> None:
        self.path = Path(path)
        self.compress = compress
        if storage not in STORAGES:
            raise BagError(f"storage {storage!r}: expected one of {', '.join(STORAGES)}")
        check_output(self.path, overwrite and not incremental)
        self.storage = storage
        self.overwrite = overwrite
        self.incremental = incremental
        self._tmp: Path | None = None
        self._writer: Writer | None = None
        self._connections: dict[tuple[str, str], Connection] = {}
        self._unflushed = 0
        self.counts: dict[str, int] = {}

    def __enter__(self) -> BagWriter:
        return self.open()

    def open(self) -> BagWriter:
        """Create the bag (in the thread that will write it: sqlite3 needs that)."""
        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            target = self.path
            if not self.incremental:
                self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-",
                                                  dir=parent))
                target = self._tmp / self.path.name
            self._writer = Writer(target, version=Writer.VERSION_LATEST,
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
        self._unflushed += 1

    def write_message(self, topic: str, msgtype: str, log_time_ns: int, msg: Any) -> None:
        """Serialise a rosbags message and write it."""
        self.write(self.connection(topic, msgtype), log_time_ns,
                   TYPESTORE.serialize_cdr(msg, msgtype))

    def flush(self) -> None:
        """Hand the messages written since the last flush to the storage file (mcap: the
        pending chunk, whole, to the file; sqlite3: a commit), so that a process killed later
        leaves them readable by :func:`salvage`. Not fsync: a power cut may lose them."""
        assert self._writer is not None
        if not self._unflushed:
            return
        storage = self._writer.storage
        try:
            if isinstance(storage, McapWriter):
                storage.close_chunk()
                storage.bio.flush()
            else:
                storage.conn.commit()
        except (OSError, sqlite3.Error) as exc:
            raise BagError(f"{self.path}: cannot write bag ({exc})") from exc
        self._unflushed = 0

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt) or (
                self.incremental and any(self.counts.values())):
            self.close()
        else:
            self.abort()
        return False

    def abort(self) -> None:
        """Drop the bag: nothing new appears at the target path."""
        if self._writer is not None:
            with suppress(Exception):
                self._writer.abort()
            if self.incremental:
                shutil.rmtree(self.path, ignore_errors=True)
        self._cleanup()

    def close(self) -> None:
        """Finish the bag and rename it into place."""
        assert self._writer is not None
        try:
            self._writer.close()
            if self._tmp is not None:
                self._move_into_place(self._tmp / self.path.name)
        except (OSError, WriterError) as exc:
            self._cleanup()
            raise BagError(f"{self.path}: cannot finish bag ({exc})") from exc
        self._cleanup()

    def _move_into_place(self, finished: Path) -> None:
        """Rename ``finished`` to the target; an old bag there (``overwrite``) is moved into
        the temporary directory first, and back if the rename fails."""
        assert self._tmp is not None
        if not (self.overwrite and os.path.lexists(self.path)):
            os.replace(finished, self.path)
            return
        old = self._tmp / "replaced"
        os.replace(self.path, old)
        try:
            os.replace(finished, self.path)
        except OSError:
            os.replace(old, self.path)
            raise

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None


#: What ends a recording or replay politely: Ctrl-C, and what timeout, systemd, docker and
#: launch send.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequest:
    """Turns the first SIGINT or SIGTERM into a polite request (checked between frames or
    messages); a second one interrupts at once. A no-op outside the main thread."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc) -> bool:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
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
    if sum(c.msgcount for c in connections) == 0:
        raise BagError(f"{path}: image topic {topics.image} has no messages")
    with closing(messages(reader, path, connections)) as stream:
        conn, _, raw = next(stream)
    first = deserialize(raw, conn.msgtype, conn.topic)
    encoding = first.format if topics.compressed else first.encoding
    if is_depth_encoding(encoding):
        raise BagError(f"topic {topics.image} holds depth images ({encoding}), not colour: "
                       f"give it as --depth-topic (with --camera-info-topic) and a colour "
                       f"topic as --image-topic")
    return topics


@dataclass
class FrameRecord:
    """One replayed frame: when, how long each stage took (ms), what it found."""

    index: int
    stamp: float
    timings_ms: dict[str, float]
    best_uv: tuple[int, int] | None
    depth_used: bool
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)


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
            "metrics": self.metric_means(), "per_frame": [asdict(f) for f in self.frames]})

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
           png_dir: str | Path | None = None, progress: bool = True, overwrite: bool = False,
           on_frame: Callable[[FrameRecord], None] | None = None) -> ReplayResult:
    """Replay a bag through the node's frame path into ``out_bag`` (an old bag there is
    replaced with ``overwrite``, once the new one is finished).

    Images wait (at most :data:`MAX_PENDING`) until the depth and label topics have moved
    past their stamp plus ``depth_slop``, so the nearest partner by stamp is found as the
    node would find it live. ``on_frame`` is called after each frame; raising
    KeyboardInterrupt from it (or Ctrl-C) stops the replay and finishes the bag.
    """
    from tqdm import tqdm

    types = MessageTypes.from_typestore(TYPESTORE)
    with open_bag(in_bag) as reader:
        topics = replay_topics(reader, in_bag, image_topic, depth_topic, camera_info_topic,
                               labels_topic)
        counts = {t: info.msgcount for t, info in reader.topics.items()}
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
            with StopRequest() as stop, BagWriter(out_bag, storage,
                                                     overwrite=overwrite) as writer:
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


# -- recovery: a bag whose writer was killed -------------------------------------------------
def salvage(path: Path) -> tuple[list[Connection], Iterator[tuple[Connection, int, bytes]]]:
    """The connections and the messages (connection, receive time ns, raw CDR) a storage file
    holds, read without the index and metadata its writer adds on close: every whole MCAP
    chunk up to where the file is cut or damaged, every committed sqlite3 transaction (an
    interrupted one is rolled back first). The MCAP list fills as the messages are read."""
    if path.suffix == ".db3":
        return _salvage_sqlite3(path)
    connections: list[Connection] = []
    return connections, _salvage_mcap(path, connections)


def _salvage_sqlite3(path: Path
                     ) -> tuple[list[Connection], Iterator[tuple[Connection, int, bytes]]]:
    try:  # a plain open rolls back the transaction a killed writer left in its journal
        with closing(sqlite3.connect(path)) as db:
            db.execute("SELECT count(*) FROM messages").fetchone()
        reader = Reader(path)
        reader.open()
    except _BAG_FAILURES as exc:
        raise BagError(f"{path}: not a readable sqlite3 bag file ({exc})") from exc

    def read() -> Iterator[tuple[Connection, int, bytes]]:
        try:  # without metadata.yaml, compressed messages are known by their zstd frames
            for conn, log_time, raw in messages(reader, path):
                yield conn, log_time, zstd.decompress(raw) if raw[:4] == ZSTD_MAGIC else raw
        finally:
            reader.close()

    return list(reader.connections), read()


def _mcap_records(bio: BinaryIO, end: int) -> Iterator[tuple[int, bytes]]:
    """(opcode, content) of each whole MCAP record from here to ``end``; stops at a cut one."""
    while bio.tell() + 9 <= end:
        opcode, size = struct.unpack("<BQ", bio.read(9))
        if bio.tell() + size > end:
            return
        yield opcode, bio.read(size)


def _salvage_mcap(path: Path, connections: list[Connection]
                  ) -> Iterator[tuple[Connection, int, bytes]]:
    """The messages of :func:`salvage` for an MCAP file (as rosbags and rosbag2 write it:
    schemas, channels and messages in chunks, then the summary section, which is skipped)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Connection] = {}

    def parse(opcode: int, body: bytes) -> Iterator[tuple[Connection, int, bytes]]:
        rec = BytesIO(body)
        if opcode == 0x06:  # chunk
            size, crc = struct.unpack("<16xQI", rec.read(28))
            compression = read_string(rec)
            data = decompress(read_sized(rec), compression, size, crc)
            for inner in _mcap_records(BytesIO(data), len(data)):
                yield from parse(*inner)
        elif opcode == 0x03:  # schema
            (key,) = struct.unpack("<H", rec.read(2))
            schemas[key] = Schema(key, read_string(rec), read_string(rec), read_string(rec))
        elif opcode == 0x04:  # channel
            key, schema_id = struct.unpack("<HH", rec.read(4))
            schema = schemas[schema_id]
            topic, encoding = read_string(rec), read_string(rec)
            channels[key] = Connection(key, topic, schema.name, get_msgdef(schema), "", 0,
                                       ConnectionExtRosbag2(encoding, get_qos(read_bytes(rec))),
                                       None)
            connections.append(channels[key])
        elif opcode == 0x05:  # message: channel, sequence, log time, publish time, data
            key, _, log_time, _ = struct.unpack("<HIQQ", rec.read(22))
            yield channels[key], log_time, rec.read()

    try:
        bio = path.open("rb")
    except OSError as exc:
        raise BagError(f"{path}: cannot read ({exc})") from exc
    with bio:
        if bio.read(8) != MCAP_MAGIC:
            raise BagError(f"{path}: not an MCAP file")
        for opcode, body in _mcap_records(bio, os.fstat(bio.fileno()).st_size):
            if opcode in (0x0F, 0x02):  # data end, footer: the summary section follows
                return
            try:  # a record that does not parse is damage: what follows is not trusted
                found = list(parse(opcode, body))
            except (*_BAG_FAILURES, RuntimeError):  # lz4 raises RuntimeErrors
                return
            yield from found


def reindex(path: str | Path) -> dict[str, int]:
    """Rebuild the bag directory ``path`` from its storage file, as ``ros2 bag reindex``
    does, for a recording whose writer was killed (no metadata.yaml; an MCAP file without
    its summary) or a bag whose metadata.yaml was lost: what :func:`salvage` reads goes into
    a new bag of the same storage, uncompressed, which replaces the old one once finished.
    Returns the message count per topic."""
    path = Path(path)
    if not path.is_dir():
        raise BagError(f"{path}: no such bag directory")
    if foreign := foreign_entries(path):
        raise BagError(f"{path}: not a bag directory (it holds {_some(foreign)}); only a "
                       f"bag is rebuilt")
    files = storage_files(path)
    if len(files) != 1:
        raise BagError(f"{path}: expected one .mcap or .db3 file, found "
                       f"{', '.join(f.name for f in files) or 'none'}")
    connections, stream = salvage(files[0])
    with BagWriter(path, SUFFIXES[files[0].suffix], overwrite=True) as writer:
        for conn, log_time, raw in stream:
            writer.write(writer.connection(conn.topic, conn.msgtype, conn), log_time, raw)
        for conn in connections:  # topics that had no message yet
            writer.connection(conn.topic, conn.msgtype, conn)
    return writer.counts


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

    if not (math.isfinite(rate) and rate > 0):
        raise BagError(f"rate must be a positive number, got {rate}")
    if not (math.isfinite(delay) and delay >= 0):
        raise BagError(f"delay must be a number of seconds >= 0, got {delay}")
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
    arrives, stamped with its receive time, until ``duration`` seconds, Ctrl-C or SIGTERM.
    The bag grows in place and is flushed every :data:`FLUSH_PERIOD_S` (see
    :class:`BagWriter` ``incremental``)."""
    qos_module = _rclpy().qos
    QoSProfile, ReliabilityPolicy = qos_module.QoSProfile, qos_module.ReliabilityPolicy

    if not topics:
        raise BagError("record needs at least one topic")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise BagError(f"duration must be a positive number of seconds, got {duration}")
    wanted = [t if t.startswith("/") else f"/{t}" for t in topics]
    subscriptions: dict[str, Any] = {}
    check_output(Path(out_bag))  # before starting ROS
    with _ros_node("affordance_record") as (node, executor), StopRequest() as stop, \
            BagWriter(out_bag, storage, incremental=True) as writer:
        log(f"recording {', '.join(wanted)} -> {out_bag}"
            + (f" for {duration} s" if duration else " until Ctrl-C"))
        end = time.monotonic() + duration if duration else float("inf")
        next_flush = time.monotonic() + FLUSH_PERIOD_S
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
            if time.monotonic() >= next_flush:
                writer.flush()
                next_flush = time.monotonic() + FLUSH_PERIOD_S
        silent = [t for t in wanted if t not in subscriptions]
        if silent:
            log(f"warning: never saw a publisher on {', '.join(silent)}")
        return {t: writer.counts.get(t, 0) for t in wanted}
