"""One camera message (with optional depth and camera_info) through the pipeline to output
messages: the frame path shared by the live node and the bag replay.

Works on duck-typed messages (rclpy or rosbags), so a replayed frame takes exactly the
code path of a live one. The path has three stages, each with one name wherever it appears:
:func:`decode` (a message to a frame), :func:`infer` (the backbone and the scorers of the
main task and the tasks asked for: all the torch work, handed on as a :class:`ModelResult`)
and :func:`finish` (``Pipeline.finish`` for each task, numpy and OpenCV only, then the
output messages, the task topics' included); :func:`process` runs the three in a row. The
node runs :func:`infer` on its model workers and :func:`finish` on another thread, so that
torch runs only on threads whose OpenMP pools together fit the cores
(:mod:`affordance_ros.ros.workers`).
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.backbone import Features
from ..core.encodings import EncodingError, compressed_to_rgb, depth_to_metres, image_to_rgb
from ..core.geometry import Intrinsics
from ..core.pipeline import FrameResult, Pipeline
from .messages import MessageTypes, Outputs, build_outputs


def stamp_seconds(header: Any) -> float:
    """A std_msgs/Header stamp as float seconds."""
    return float(header.stamp.sec) + float(header.stamp.nanosec) * 1e-9


def intrinsics_from_info(msg: Any) -> Intrinsics:
    """Pinhole intrinsics from a sensor_msgs/CameraInfo-like message (its ``k``)."""
    try:
        return Intrinsics.from_k(msg.k)
    except (AttributeError, TypeError, ValueError) as exc:
        raise EncodingError(f"camera_info: {exc}") from exc


@dataclass
class Frame:
    """A decoded input frame; ``depth_error`` says why given depth was not used."""

    header: Any
    rgb: np.ndarray
    depth_m: np.ndarray | None = None
    intrinsics: Intrinsics | None = None
    depth_error: str | None = None
    timings: dict[str, float] = field(default_factory=dict)
    paired: bool = False   # the node looked its depth partner up (found or not)


def decode(image_msg: Any, *, compressed: bool = False, depth_msg: Any = None,
           intrinsics: Intrinsics | None = None,
                 max_pixels: int | None = None) -> Frame:
    """Decode a colour message (raises EncodingError) and its depth (never raises: a bad
    depth frame only makes the points NaN, and ``depth_error`` says why)."""
    start = time.perf_counter()
    decode = compressed_to_rgb if compressed else image_to_rgb
    frame = Frame(image_msg.header, decode(image_msg, max_pixels), intrinsics=intrinsics)
    attach_depth(frame, depth_msg, max_pixels)
    frame.timings["decode"] = time.perf_counter() - start
    return frame


def attach_depth(frame: Frame, depth_msg: Any, max_pixels: int | None = None) -> Frame:
    """Decode the depth message matched to ``frame`` into it; separate from decoding the
    colour so a live caller can match depth late, after the backbone, when a depth frame
    published just after its colour frame has had time to arrive."""
    if depth_msg is None:
        return frame
    try:
        depth_m = depth_to_metres(depth_msg, max_pixels)
    except EncodingError as exc:
        frame.depth_error = str(exc)
        return frame
    if depth_m.shape != frame.rgb.shape[:2]:
        frame.depth_error = (f"depth is {depth_m.shape[1]}x{depth_m.shape[0]}, colour is "
                             f"{frame.rgb.shape[1]}x{frame.rgb.shape[0]}")
    else:
        frame.depth_m = depth_m
    return frame


@dataclass
class ModelResult:
    """What the model stage hands on: the frame's features, the main scorer's patch scores
    and the patch scores of each task asked for (head-file order)."""

    features: Features
    scores: np.ndarray
    tasks: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class FrameOutputs:
    """What :func:`finish` gives: the main result, each task's result (the main task's is
    ``result`` itself) and every output message, ``~/<task>/...`` included."""

    result: FrameResult
    tasks: dict[str, FrameResult]
    messages: Outputs


def infer(pipeline: Pipeline, frame: Frame, tasks: Iterable[str] = ()) -> ModelResult:
    """The model stage: one forward, the main scorer and ``tasks``' heads (a depth head
    with the frame's depth: attached before this stage, :attr:`Frame.paired`)."""
    return ModelResult(*pipeline.infer_tasks(frame.rgb, frame.timings, tasks,
                                             frame.depth_m))


def finish(pipeline: Pipeline, frame: Frame, model: ModelResult, types: MessageTypes,
           want_overlay: bool = False, want_markers: bool = False) -> FrameOutputs:
    """Heatmap, picks, points and the output messages (input header unchanged), and each
    task's heatmap and top-K (``model.tasks``)."""
    result = pipeline.finish(frame.rgb, model.features, model.scores, frame.depth_m,
                             frame.intrinsics, want_overlay, frame.timings)
    tasks = pipeline.finish_tasks(frame.rgb, result, model.tasks)
    start = time.perf_counter()
    outputs = build_outputs(result, frame.header, types, want_markers, tasks)
    result.timings["messages"] = time.perf_counter() - start
    return FrameOutputs(result, tasks, outputs)


def process(pipeline: Pipeline, image_msg: Any, types: MessageTypes, *,
            compressed: bool = False, depth_msg: Any = None,
            intrinsics: Intrinsics | None = None, want_overlay: bool = False,
            want_markers: bool = False, max_pixels: int | None = None,
            tasks: Iterable[str] | None = None) -> tuple[Frame, FrameOutputs]:
    """One image message (plus the depth frame matched to it) -> the decoded frame and its
    outputs, for ``tasks`` (None: every task of the head file); EncodingError if the colour
    cannot be decoded."""
    frame = decode(image_msg, compressed=compressed, depth_msg=depth_msg,
                   intrinsics=intrinsics, max_pixels=max_pixels)
    model = infer(pipeline, frame, pipeline.tasks if tasks is None else tasks)
    return frame, finish(pipeline, frame, model, types, want_overlay, want_markers)


class DepthBuffer:
    """Depth messages, to pair a colour frame with the nearest one by stamp.

    Keeps the newest ``size`` and, beyond them (up to ``limit``), any older one that a colour
    frame announced with :meth:`expect` may still pair with, so a slow forward does not lose
    its partner to newer depth frames. Without announcements it is a plain ring."""

    def __init__(self, size: int = 8, limit: int = 64) -> None:
        self._items: deque[tuple[float, Any]] = deque()
        self._size, self._limit = size, max(size, limit)
        self._expected: Counter[float] = Counter()  # stamps of colour frames in flight
        self._lock = threading.Lock()  # filled by a subscription, read by the workers

    def add(self, msg: Any) -> None:
        with self._lock:
            self._items.append((stamp_seconds(msg.header), msg))
            self._prune()

    def expect(self, stamp: float) -> None:
        """A colour frame stamped ``stamp`` will ask for its partner: keep what it may pair
        with until :meth:`release`."""
        with self._lock:
            self._expected[stamp] += 1

    def release(self, stamp: float) -> None:
        """The colour frame stamped ``stamp`` is paired, dropped or rejected."""
        with self._lock:
            self._expected[stamp] -= 1
            if self._expected[stamp] <= 0:
                del self._expected[stamp]
            self._prune()

    def nearest(self, stamp: float, slop: float) -> Any | None:
        """The depth message closest to ``stamp`` if within ``slop`` seconds, else None."""
        with self._lock:
            best = min(self._items, key=lambda item: abs(item[0] - stamp), default=None)
        return best[1] if best is not None and abs(best[0] - stamp) <= slop else None

    def _prune(self) -> None:
        """Drop the oldest message while more than ``size`` are kept and the next one is at
        least as near to every expected stamp."""
        while len(self._items) > self._size and (
                len(self._items) > self._limit or all(
                    abs(self._items[1][0] - s) <= abs(self._items[0][0] - s)
                    for s in self._expected)):
            self._items.popleft()
