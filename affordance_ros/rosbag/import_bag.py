"""The frames of a bag into the learning loop: ``affordance import-bag``.

:func:`import_bag` (``affordance import-bag``): the frames of one colour topic of a rosbag2
bag (sqlite3 or MCAP; Image in any encoding the node decodes, or CompressedImage), decoded
by the node's own frame path (:func:`frames.decode`), all as views of ONE object id:
the unit of the train / eval split (a scene, a bin, a session). Which frames, in order:

1. ``start`` / ``end``: seconds after the bag's first message, by receive time (as
   ``ros2 bag play --start-offset`` counts); ``end`` is exclusive;
2. ``every``: at most one frame per so many seconds (receive time);
3. ``min_change``: a frame too like the last one kept is skipped (a camera standing still):
   the mean absolute difference of 64x48 grey thumbnails, 0 (identical) .. 1;
4. ``max_frames``: at most that many of what is left, spread evenly (first and last kept).

A frame that does not decode is skipped with its reason, as the node would reject it; a
frame with the header stamp of an earlier one is left out with a warning (a stamp is its
frame's source key in ``imports.csv``). Beside
each frame ``images/<stem>.<ext>`` (the compressed bytes themselves where they read back as
the frame the node decodes, else a lossless PNG): ``depth/<stem>.png`` (16-bit millimetres,
0 = no depth) of the depth frame nearest by stamp within ``depth_slop``, and
``camera_info/<stem>.yaml`` (the ``camera_calibration_parsers`` layout) of the camera_info
nearest by stamp. With a labels topic (mono8 / 8UC1 masks, >= 128 graspable), the mask
nearest by stamp within ``depth_slop`` becomes ``regions/<stem>.png`` (the pixel-level
ground truth ``evaluate``'s pixel metrics read, as ``import-umd`` writes it) and the frame's
patch labels (rater ``bag_gt``, the 30% rule of :func:`geometry.patch_labels`); a frame without a
mask, or a mask of another size, is an error: the masks do not match the frames. So is a
depth frame of another size than its colour frame, or a camera_info without a usable K.

Both write through :class:`dataimport.DataImport`: the data directory gets all of an import
or none of it, and ``imports.csv`` maps each source to its image. A frame's image, depth and
camera_info files are :func:`ros.snapshot.frame_files`, as the node's ``~/snapshot`` writes
them.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.rosbag2 import Reader
from tqdm import tqdm

from ..core.encodings import EncodingError
from ..core.geometry import patch_labels
from ..core.images import encode_png
from ..learn.datadir import REGIONS_DIR
from ..learn.dataimport import DataImport, ImportReport, check_object_id
from ..learn.records import SPLITS, DataError
from ..ros import frames
from ..ros.frames import stamp_seconds
from ..ros.snapshot import PartnerError, frame_files
from .replay import choose_topics, label_mask
from .report import ReplayTopics
from .storage import BagError, deserialize, messages, open_bag, topic_types

#: Mean absolute grey difference (0..1) under which a frame repeats the last one kept: sensor
#: noise averages out in the thumbnail, a camera moving over a scene changes it by more.
DEFAULT_MIN_CHANGE = 0.01
THUMBNAIL = (64, 48)
BAG_RATER = "bag_gt"


@dataclass(frozen=True)
class FrameChoice:
    """Which frames of a bag to import (see the module docstring for the order)."""

    start: float | None = None
    end: float | None = None
    every: float | None = None
    max_frames: int | None = None
    min_change: float = DEFAULT_MIN_CHANGE

    def check(self) -> None:
        if self.start is not None and self.start < 0:
            raise DataError(f"start {self.start:g} s: must be 0 or more")
        if self.end is not None and self.end <= (self.start or 0):
            raise DataError(f"end {self.end:g} s: must be after start {self.start or 0:g} s")
        if self.every is not None and self.every <= 0:
            raise DataError(f"every {self.every:g} s: must be positive")
        if self.max_frames is not None and self.max_frames < 1:
            raise DataError(f"max-frames {self.max_frames}: must be at least 1")
        if not 0 <= self.min_change <= 1:
            raise DataError(f"min-change {self.min_change:g}: must be in 0 .. 1")

    def window(self) -> str:
        return (f"{self.start or 0:g} s .. " + (f"{self.end:g} s" if self.end is not None
                                                 else "the end"))


def thumbnail(rgb: np.ndarray) -> np.ndarray:
    """The grey thumbnail (0..1) that :data:`DEFAULT_MIN_CHANGE` is measured on."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, THUMBNAIL, interpolation=cv2.INTER_AREA).astype(np.float32) / 255


@dataclass
class _Chosen:
    """A chosen frame: its index in the image topic, its header stamp and view number, and
    the partner message (topic, index in that topic) of each role."""

    index: int
    stamp: float
    header: Any
    view: int = 0
    parts: dict[str, tuple[str, int]] = field(default_factory=dict)


class _Stamps:
    """The header stamps of one partner topic, for nearest-stamp lookups."""

    def __init__(self) -> None:
        self.values: list[float] = []
        self._array: np.ndarray | None = None

    def nearest(self, stamp: float, slop: float | None) -> int | None:
        """Index (in the topic) of the message nearest ``stamp``; None beyond ``slop``.
        Call it only once every stamp is in :attr:`values`."""
        if not self.values:
            return None
        if self._array is None:
            self._array = np.asarray(self.values)
        gaps = np.abs(self._array - stamp)
        best = int(np.argmin(gaps))
        return best if slop is None or gaps[best] <= slop else None


def _indexed(reader: Reader, bag: Path, topics: set[str]) -> Iterator[tuple[Any, int, bytes, int]]:
    """(connection, receive time, raw, index of the message in its topic) in time order."""
    counters: dict[str, int] = defaultdict(int)
    connections = [c for c in reader.connections if c.topic in topics]
    for conn, log_time, raw in messages(reader, bag, connections):
        index = counters[conn.topic]
        counters[conn.topic] += 1
        yield conn, log_time, raw, index


def _choose(reader: Reader, bag: Path, topics: ReplayTopics, choice: FrameChoice, depth_slop: float,
            max_pixels: int | None, progress: bool) -> tuple[list[_Chosen], list[str]]:
    """Pass one: the frames to import, paired with their partners, and what was left out."""
    start_ns = reader.start_time
    low = start_ns + round((choice.start or 0) * 1e9)
    high = start_ns + round(choice.end * 1e9) if choice.end is not None else None
    partners = {t: _Stamps() for t in (topics.depth, topics.camera_info, topics.labels) if t}
    chosen: list[_Chosen] = []
    in_window = thinned = similar = 0
    rejected: list[str] = []
    #: Header stamps seen: a frame's source key is its stamp ("a frame imported twice is
    #: refused"), so a second frame with one is left out (its depth would pair arbitrarily).
    stamps: set[tuple[int, int]] = set()
    repeated: list[float] = []
    last_time: int | None = None
    last_thumb: np.ndarray | None = None
    with tqdm(total=reader.topics[topics.image].msgcount, desc="import-bag: choose",
              unit="frame", file=sys.stderr, disable=not progress) as bar:
        for conn, log_time, raw, index in _indexed(reader, bag, {topics.image, *partners}):
            msg = deserialize(raw, conn.msgtype, conn.topic)
            if conn.topic != topics.image:
                partners[conn.topic].values.append(stamp_seconds(msg.header))
                continue
            bar.update(1)
            if log_time < low or (high is not None and log_time >= high):
                continue
            in_window += 1
            key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
            if key in stamps:
                repeated.append(stamp_seconds(msg.header))
                continue
            stamps.add(key)
            if choice.every and last_time is not None and \
                    log_time - last_time < choice.every * 1e9:
                thinned += 1
                continue
            stamp = stamp_seconds(msg.header)
            try:
                rgb = frames.decode(msg, compressed=topics.compressed, max_pixels=max_pixels).rgb
            except EncodingError as exc:
                rejected.append(f"stamp {stamp:.3f}: {exc}")
                continue
            thumb = thumbnail(rgb)
            if last_thumb is not None and float(np.abs(thumb - last_thumb).mean()) < \
                    choice.min_change:
                similar += 1
                continue
            chosen.append(_Chosen(index, stamp, msg.header))
            last_time, last_thumb = log_time, thumb
    kept = len(chosen)
    if choice.max_frames is not None and kept > choice.max_frames:
        picks = np.unique(np.round(np.linspace(0, kept - 1, choice.max_frames)).astype(int))
        chosen = [chosen[i] for i in picks]
    what = [f"{topics.image}: {in_window} frames in {choice.window()}"]
    if thinned:
        what.append(f"{thinned} within --every {choice.every:g} s of the last kept")
    if similar:
        what.append(f"{similar} near-duplicates (change < {choice.min_change:g})")
    if repeated:
        what.append(f"{len(repeated)} with the stamp of an earlier frame")
    if rejected:
        what.append(f"{len(rejected)} undecodable")
    if kept > len(chosen):
        what.append(f"{kept - len(chosen)} beyond --max-frames {choice.max_frames}")
    notes = ["; ".join(what) + f"; {len(chosen)} imported"]
    notes += [f"rejected {topics.image} {line}" for line in rejected[:5]]
    if repeated:
        notes.append(f"warning: {len(repeated)} frames of {topics.image} repeat an earlier "
                     f"frame's stamp (first {repeated[0]:.3f}); each stamp is imported once, "
                     "its first frame")
    if not chosen:
        raise BagError(f"{bag}: no frame of {topics.image} to import ({notes[0]})")
    without_depth = 0
    for view, frame in enumerate(chosen):
        frame.view = view
        frame.parts["image"] = (topics.image, frame.index)
        roles = (("depth", topics.depth, depth_slop), ("camera_info", topics.camera_info, None),
                 ("labels", topics.labels, depth_slop))
        for role, topic, slop in roles:
            if topic is None:
                continue
            found = partners[topic].nearest(frame.stamp, slop)
            if found is not None:
                frame.parts[role] = (topic, found)
            elif role == "labels":
                raise BagError(f"labels topic {topic}: no mask within {depth_slop:g} s of the "
                               f"frame stamped {frame.stamp:.3f}; the masks do not match the "
                               "frames")
            elif role == "depth":
                without_depth += 1
            else:
                raise BagError(f"camera_info topic {topic} has no messages")
    if without_depth:
        notes.append(f"{without_depth} frames without a depth frame within {depth_slop:g} s "
                     "(no depth file)")
    return chosen, notes


def _stage_frame(batch: DataImport, object_id: str, frame: _Chosen, msgs: dict[str, Any],
                 topics: ReplayTopics, source: str, max_pixels: int | None) -> None:
    """Decode one chosen frame with its partners and stage its files and labels."""
    where = f"frame stamped {frame.stamp:.3f}"
    try:
        decoded, files = frame_files(msgs, topics.compressed, max_pixels)
    except PartnerError as exc:
        topic = topics.depth if exc.role == "depth" else topics.camera_info
        raise BagError(f"{topic} for the {where}: {exc.reason}") from None
    mask = None
    if "labels" in msgs:
        try:
            mask = label_mask(msgs["labels"], decoded.rgb.shape[:2], max_pixels)
        except EncodingError as exc:
            raise BagError(f"labels topic {topics.labels} for the {where}: {exc}; the masks "
                           "do not match the frames") from None
        files[REGIONS_DIR] = (encode_png(mask.astype(np.uint8) * 255), ".png")
    content, suffix = files.pop("images")
    image_path = batch.add_view(object_id, frame.view, content, suffix, source, files)
    if mask is not None:
        batch.add_labels(image_path, patch_labels(mask, batch.mode, batch.input_size),
                         BAG_RATER)


def _write(reader: Reader, bag: Path, batch: DataImport, object_id: str, topics: ReplayTopics,
           chosen: list[_Chosen], max_pixels: int | None, progress: bool) -> None:
    """Pass two: stage every chosen frame, holding each message it needs only until every
    frame that uses it is staged."""
    users: dict[tuple[str, int], list[_Chosen]] = defaultdict(list)
    for frame in chosen:
        for part in frame.parts.values():
            users[part].append(frame)
    left = {part: len(frames) for part, frames in users.items()}
    held: dict[tuple[str, int], Any] = {}
    identity = bag_identity(bag)
    with tqdm(total=len(chosen), desc="import-bag: write", unit="frame", file=sys.stderr,
              disable=not progress) as bar:
        for conn, _, raw, index in _indexed(reader, bag, {topic for topic, _ in users}):
            part = (conn.topic, index)
            if part not in users:
                continue
            held[part] = deserialize(raw, conn.msgtype, conn.topic)
            for frame in users.pop(part):
                if any(p not in held for p in frame.parts.values()):
                    continue  # staged when its last part arrives
                stamp = frame.header.stamp
                at = f"{topics.image}@{stamp.sec}.{stamp.nanosec:09d}"
                source = f"{identity}:{at}"
                typed = f"{bag}:{at}"   # how imports.csv named it before bag_identity
                if typed != source and typed in batch.imported:
                    raise DataError(f"{typed}: already imported as {batch.imported[typed]}")
                _stage_frame(batch, object_id, frame,
                             {role: held[p] for role, p in frame.parts.items()}, topics,
                             source, max_pixels)
                bar.update(1)
                for p in frame.parts.values():
                    left[p] -= 1
                    if not left[p]:
                        del held[p]


def bag_identity(bag: Path) -> Path:
    """One name for one bag, however it was given: its absolute path with links resolved,
    and the bag directory for its storage file (a bag opens as either), so the same frames
    are never imported twice by another path."""
    path = bag.resolve()
    if path.is_file() and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


def import_bag(bag: str | Path, destination: str | Path, object_id: str,
               split: str = "train", *, image_topic: str | None = None,
               depth_topic: str | None = None, camera_info_topic: str | None = None,
               labels_topic: str | None = None, choice: FrameChoice | None = None,
               depth_slop: float = 0.05, mode: str = "full", input_size: int = 224,
               max_pixels: int | None = None, progress: bool = True) -> ImportReport:
    """Import frames of a bag as views of ``object_id`` (see the module docstring)."""
    choice = choice or FrameChoice()
    choice.check()
    if split not in SPLITS:
        raise DataError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    if depth_slop < 0:
        raise DataError(f"depth slop {depth_slop:g} s: must be 0 or more")
    check_object_id(object_id, "object id")
    bag = Path(bag)
    batch = DataImport(destination, mode, input_size)
    with open_bag(bag) as reader:
        topics = choose_topics(topic_types(reader), image_topic, depth_topic, camera_info_topic,
                               labels_topic)
        if reader.topics[topics.image].msgcount == 0:
            raise BagError(f"{bag}: image topic {topics.image} has no messages")
        with batch:
            batch.check_new(object_id, bag)
            chosen, notes = _choose(reader, bag, topics, choice, depth_slop, max_pixels,
                                    progress)
            _write(reader, bag, batch, object_id, topics, chosen, max_pixels, progress)
            report = batch.commit({object_id: split})
    report.notes += notes
    return report
