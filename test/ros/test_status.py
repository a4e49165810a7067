"""The node's /diagnostics status (ros.status): key-values, level and message by state."""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticStatus

from affordance_ros.core.pipeline import Pipeline
from affordance_ros.ros.diagnostics import FrameStats
from affordance_ros.ros.status import frames_status, unloaded_status
from affordance_ros.ros.workers import WorkerPlan


class _Clock:
    def __init__(self) -> None:
        self.now = 10.0

    def __call__(self) -> float:
        return self.now


def _figures(received: int, published: int):
    clock = _Clock()
    stats = FrameStats(clock)
    for _ in range(received):
        stats.on_received()
    for _ in range(published):
        stats.on_published(0.01, {"backbone": 0.005})
    clock.now += 1.0
    return stats.period_figures()


def test_unloaded_says_the_state_or_the_failure():
    ok = unloaded_status("affordance: frames", "unconfigured", "")
    assert (ok.level, ok.message) == (DiagnosticStatus.OK, "unconfigured: no model loaded")
    assert [(v.key, v.value) for v in ok.values] == [("state", "unconfigured")]
    failed = unloaded_status("affordance: frames", "unconfigured", "configure failed: x")
    assert (failed.level, failed.message) == (DiagnosticStatus.ERROR, "configure failed: x")
    assert [v.key for v in failed.values] == ["state", "last failure"]


def test_frames_warns_only_when_frames_come_in_and_none_go_out(tiny_backbone):
    pipeline, workers = Pipeline(tiny_backbone), WorkerPlan(2, 3)
    status = frames_status("affordance: frames", "active", "", _figures(4, 2), pipeline,
                           workers, "reliable", 1)
    values = {v.key: v.value for v in status.values}
    assert status.level == DiagnosticStatus.OK and status.name == "affordance: frames"
    assert status.message == "2.0 Hz out of 4.0 Hz in, 0 dropped, 0 rejected"
    assert (values["state"], values["model workers"], values["torch threads"]) == \
        ("active", "2", "3")
    assert (values["image QoS"], values["image publishers"]) == ("reliable", "1")
    assert values["head"] == "dino-norm baseline" and values["frames received"] == "4"
    assert values["preprocessing"] == f"{tiny_backbone.mode} {tiny_backbone.input_size}px"
    assert status.hardware_id == str(tiny_backbone.device)
    stalled = frames_status("n", "active", "", _figures(4, 0), pipeline, workers, "q", 0)
    assert stalled.level == DiagnosticStatus.WARN
    idle = frames_status("n", "inactive", "activate failed: y", _figures(4, 0), pipeline,
                         workers, "not subscribed (inactive)", 0)
    assert idle.level == DiagnosticStatus.OK
    assert idle.message == "inactive: no frames forwarded; 0.0 Hz out of 4.0 Hz in, " \
        "0 dropped, 0 rejected"
    assert [v.key for v in idle.values][:2] == ["state", "last failure"]
