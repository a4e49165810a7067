"""FrameStats: counters, rates since the last period, latency and backbone percentiles."""

from __future__ import annotations

import math

from affordance_ros.ros.diagnostics import LATENCY_WINDOW, STAGES, FrameStats


class _Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_rates_counts_and_percentiles():
    clock = _Clock()
    stats = FrameStats(clock)
    empty = stats.period_figures()
    assert empty.received == 0 and math.isnan(empty.latency_p50_ms)
    assert math.isnan(empty.stage_p50_ms["backbone"])
    for i in range(20):
        stats.on_received()
        if i % 2:
            stats.on_dropped()
    for latency in range(1, 11):
        stats.on_published(latency / 1000.0, {"queue": latency / 2000.0, "backbone": 0.05,
                                              "decode": 0.001, "post": 0.002})
    stats.on_lost(3)
    stats.on_rejected("bad encoding 'x'")
    stats.on_without_depth()
    stats.on_without_picks()
    stats.on_without_picks()
    clock.now += 2.0
    figures = stats.period_figures()
    assert (figures.input_hz, figures.output_hz) == (10.0, 5.0)
    assert (figures.received, figures.published, figures.dropped, figures.lost,
            figures.rejected) == (20, 10, 10, 3, 1)
    assert figures.latency_p50_ms == 5.5 and 9.9 < figures.latency_p99_ms <= 10.0
    assert figures.stage_p50_ms["backbone"] == 50.0
    assert figures.last_rejection == "bad encoding 'x'"
    pairs = dict(figures.as_pairs())
    assert pairs["dropped frames"] == "10" and pairs["latency p50 (ms)"] == "5.5"
    assert pairs["frames without depth"] == "1" and pairs["frames without picks"] == "2"
    assert (pairs["queue p50 (ms)"], pairs["decode p50 (ms)"]) == ("2.8", "1.0")
    assert (pairs["queue p99 (ms)"], pairs["backbone p99 (ms)"]) == ("5.0", "50.0")
    assert pairs["output p50 (ms)"] == pairs["output p99 (ms)"] == "nan"
    assert "post p50 (ms)" not in pairs
    assert [key for key, _ in figures.as_pairs() if key.split()[0] in STAGES
            and key.endswith("(ms)")] == \
        [f"{stage} {p} (ms)" for stage in STAGES for p in ("p50", "p99")]
    clock.now += 1.0
    later = stats.period_figures()  # rates restart from the previous period
    assert later.input_hz == 0.0 and later.received == 20


def test_latency_window_keeps_only_recent_frames():
    stats = FrameStats(_Clock())
    for _ in range(LATENCY_WINDOW):
        stats.on_published(1.0, {"backbone": 1.0})
    for _ in range(LATENCY_WINDOW):
        stats.on_published(0.001, {"backbone": 0.002})
    figures = stats.period_figures()
    assert figures.latency_p99_ms == 1.0 and figures.stage_p50_ms["backbone"] == 2.0
    assert figures.published == 2 * LATENCY_WINDOW
