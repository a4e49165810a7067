"""Thread-safe counters behind the node's ``/diagnostics``: rates, drops, rejects, latency.

Pure Python (no ROS), so the arithmetic is tested on its own; the node only turns a
:meth:`FrameStats.period_figures` into a diagnostic_msgs/DiagnosticStatus (:mod:`.status`).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

LATENCY_WINDOW = 200  # frames the latency percentiles are taken over
#: Where a frame's latency goes, in order: waiting for a model worker, decoding, the
#: backbone and head, building and publishing the outputs.
STAGES = ("queue", "decode", "backbone", "output")


@dataclass(frozen=True)
class PeriodFigures:
    """The figures of one diagnostics period."""

    input_hz: float
    output_hz: float
    received: int
    published: int
    dropped: int
    lost: int
    rejected: int
    without_depth: int  # depth configured, but no depth frame within the slop or no K yet
    without_picks: int  # published with an empty top-K: non-finite or constant score map
    without_free_grasp: int  # picks with a 3D grasp left off ~/grasps: none free of the depth
    latency_p50_ms: float
    latency_p99_ms: float
    last_rejection: str
    stage_p50_ms: dict[str, float] = field(default_factory=dict)  # every one of STAGES
    stage_p99_ms: dict[str, float] = field(default_factory=dict)  # where the tail comes from

    def as_pairs(self) -> list[tuple[str, str]]:
        """(key, value) strings, the form of diagnostic_msgs/KeyValue."""
        return [
            ("input rate (Hz)", f"{self.input_hz:.2f}"),
            ("output rate (Hz)", f"{self.output_hz:.2f}"),
            ("frames received", str(self.received)),
            ("frames published", str(self.published)),
            ("dropped frames", str(self.dropped)),
            ("frames lost in transport", str(self.lost)),
            ("rejected messages", str(self.rejected)),
            ("frames without depth", str(self.without_depth)),
            ("frames without picks", str(self.without_picks)),
            ("picks without a free grasp", str(self.without_free_grasp)),
            ("latency p50 (ms)", f"{self.latency_p50_ms:.1f}"),
            ("latency p99 (ms)", f"{self.latency_p99_ms:.1f}"),
            *((f"{stage} {name} (ms)", f"{ms:.1f}") for stage in self.stage_p50_ms
              for name, ms in (("p50", self.stage_p50_ms[stage]),
                               ("p99", self.stage_p99_ms.get(stage, float("nan"))))),
            ("last rejection", self.last_rejection),
        ]


class FrameStats:
    """Counts what the node received, dropped, lost, rejected and published, how long frames
    took from arrival to publication and in each stage; rates are over the time since the
    last :meth:`period_figures`, percentiles over the last :data:`LATENCY_WINDOW` frames."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self.received = 0
        self.published = 0
        self.dropped = 0
        self.lost = 0
        self.rejected = 0
        self.without_depth = 0
        self.without_picks = 0
        self.without_free_grasp = 0
        self.last_rejection = ""
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._stages = {stage: deque(maxlen=LATENCY_WINDOW) for stage in STAGES}
        self._mark = (clock(), 0, 0)

    def on_received(self) -> None:
        with self._lock:
            self.received += 1

    def on_dropped(self) -> None:
        """A frame replaced by a newer one before a worker took it, or whose result came
        after a newer frame's."""
        with self._lock:
            self.dropped += 1

    def on_lost(self, count: int) -> None:
        """Frames the middleware reports lost before they reached the node."""
        with self._lock:
            self.lost += count

    def on_rejected(self, reason: str) -> None:
        with self._lock:
            self.rejected += 1
            self.last_rejection = reason

    def on_without_depth(self) -> None:
        """A frame published with NaN points: no depth frame within the slop, or no
        camera_info yet."""
        with self._lock:
            self.without_depth += 1

    def on_without_picks(self) -> None:
        """A frame published with no picks: its score map was non-finite or constant."""
        with self._lock:
            self.without_picks += 1

    def on_without_free_grasp(self, count: int) -> None:
        """Picks of a published frame whose 3D grasp ~/grasps leaves off: no candidate was
        free of the observed depth (core/collision.py)."""
        with self._lock:
            self.without_free_grasp += count

    def on_published(self, latency_s: float, stages_s: dict[str, float]) -> None:
        """A frame out, with its seconds per stage (any of :data:`STAGES`)."""
        with self._lock:
            self.published += 1
            self._latencies.append(latency_s)
            for stage, seconds in stages_s.items():
                if stage in self._stages:
                    self._stages[stage].append(seconds)

    def period_figures(self) -> PeriodFigures:
        """Figures since the previous call (rates) and over the latency window: one
        diagnostics period's."""
        with self._lock:
            now = self._clock()
            then, received, published = self._mark
            self._mark = (now, self.received, self.published)
            elapsed = max(now - then, 1e-9)
            latencies = np.array(self._latencies) * 1000.0
            p50, p99 = (np.percentile(latencies, [50, 99]) if latencies.size
                        else (float("nan"), float("nan")))
            stages = {stage: np.percentile(np.array(times) * 1000.0, [50, 99]) if times
                      else (float("nan"), float("nan")) for stage, times in self._stages.items()}
            return PeriodFigures(
                input_hz=(self.received - received) / elapsed,
                output_hz=(self.published - published) / elapsed, received=self.received,
                published=self.published, dropped=self.dropped, lost=self.lost,
                rejected=self.rejected, without_depth=self.without_depth,
                without_picks=self.without_picks,
                without_free_grasp=self.without_free_grasp,
                latency_p50_ms=float(p50), latency_p99_ms=float(p99),
                last_rejection=self.last_rejection,
                stage_p50_ms={stage: float(p[0]) for stage, p in stages.items()},
                stage_p99_ms={stage: float(p[1]) for stage, p in stages.items()})
