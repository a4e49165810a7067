"""Tests for affordance_ros.ros.scheduler: the node's frame rules, with plain threads, no DDS."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest

from affordance_ros.ros.scheduler import FrameScheduler, SchedulerError, Stages

TIMEOUT = 5.0


class Recorder:
    """Stages that log what ran, with a hook to hold the model on chosen messages."""

    def __init__(self, model: Callable[[str], str] | None = None) -> None:
        self.events: list[tuple[str, str]] = []
        self.published: list[str] = []
        self.dropped: list[str] = []
        self.failed: list[tuple[str, str]] = []
        self.lock = threading.Lock()
        self.published_event = threading.Condition(self.lock)
        self._model = model or (lambda frame: frame.upper())

    def _log(self, what: str, item: str) -> None:
        with self.lock:
            self.events.append((what, item))

    def stages(self, **overrides) -> Stages:
        def decode(message: str, received: float) -> str | None:
            self._log("decode", message)
            if message.startswith("bad"):
                raise ValueError(f"cannot decode {message}")
            return None if message.startswith("reject") else message

        def model(frame: str) -> str:
            self._log("model", frame)
            return self._model(frame)

        def publish(frame: str, result: str, received: float) -> None:
            self._log("publish", frame)
            if frame.startswith("unpublishable"):
                raise RuntimeError("publisher gone")
            with self.published_event:
                self.published.append(result)
                self.published_event.notify_all()

        def on_failed(item: str, exc: Exception) -> None:
            with self.lock:
                self.failed.append((item, str(exc)))

        def on_dropped(item: str) -> None:
            with self.lock:
                self.dropped.append(item)

        fields = dict(decode=decode, model=model, publish=publish, on_dropped=on_dropped,
                      on_failed=on_failed)
        fields.update(overrides)
        return Stages(**fields)

    def wait_published(self, count: int) -> None:
        with self.published_event:
            assert self.published_event.wait_for(lambda: len(self.published) >= count,
                                                 TIMEOUT), (self.published, self.events)


@pytest.fixture
def running():
    """Start schedulers and always stop them, even when a test fails."""
    started: list[FrameScheduler] = []

    def start(stages: Stages, workers: int = 1) -> FrameScheduler:
        scheduler = FrameScheduler(stages, workers, name="test")
        scheduler.start()
        started.append(scheduler)
        return scheduler

    yield start
    for scheduler in started:
        scheduler.stop()


def test_the_slot_keeps_only_the_newest_message(running) -> None:
    gate = threading.Event()
    recorder = Recorder(model=lambda frame: gate.wait(TIMEOUT) and frame.upper())
    scheduler = running(recorder.stages())
    scheduler.submit("a")
    deadline = time.monotonic() + TIMEOUT  # the worker is now held inside model("a")
    while ("model", "a") not in recorder.events and time.monotonic() < deadline:
        time.sleep(0.005)
    for message in ("b", "c", "d"):
        scheduler.submit(message)
    gate.set()
    recorder.wait_published(2)
    assert recorder.published == ["A", "D"]
    assert recorder.dropped == ["b", "c"]


def test_a_stale_result_is_dropped_so_output_never_goes_back(running) -> None:
    slow_started, release_slow = threading.Event(), threading.Event()

    def model(frame: str) -> str:
        if frame == "old":
            slow_started.set()
            release_slow.wait(TIMEOUT)
        return frame.upper()

    recorder = Recorder(model=model)
    scheduler = running(recorder.stages(), workers=2)
    scheduler.submit("old")
    assert slow_started.wait(TIMEOUT)
    scheduler.submit("new")  # the second worker takes it and finishes first
    recorder.wait_published(1)
    release_slow.set()
    deadline = time.monotonic() + TIMEOUT
    while "old" not in recorder.dropped and time.monotonic() < deadline:
        time.sleep(0.005)
    assert recorder.published == ["NEW"]
    assert recorder.dropped == ["old"]


def test_the_next_frame_is_decoded_before_a_result_is_handed_off(running) -> None:
    second_submitted = threading.Event()
    recorder = Recorder(model=lambda frame: (frame != "1" or second_submitted.wait(TIMEOUT))
                        and frame)
    scheduler = running(recorder.stages())
    scheduler.submit("1")
    deadline = time.monotonic() + TIMEOUT
    while ("model", "1") not in recorder.events and time.monotonic() < deadline:
        time.sleep(0.005)
    scheduler.submit("2")
    second_submitted.set()
    recorder.wait_published(2)
    events = recorder.events
    assert events.index(("decode", "2")) < events.index(("publish", "1"))


def test_call_runs_on_a_model_worker_and_returns_or_raises(running) -> None:
    recorder = Recorder()
    scheduler = running(recorder.stages(), workers=2)
    assert scheduler.call(lambda: threading.current_thread().name).startswith("test-model-")
    assert scheduler.call(lambda a, b: a + b, 2, 3) == 5
    with pytest.raises(KeyError, match="missing"):
        scheduler.call(lambda: {}["missing"])
    scheduler.submit("after")  # the worker outlived the failing job
    recorder.wait_published(1)


def test_a_failing_stage_costs_its_frame_only(running) -> None:
    recorder = Recorder(model=lambda frame: 1 / 0 if frame == "crash" else frame)
    scheduler = running(recorder.stages())
    for message in ("bad1", "reject1", "crash", "unpublishable", "ok"):
        scheduler.submit(message)
        time.sleep(0.05)  # one at a time, so none is dropped as replaced
    recorder.wait_published(1)
    assert recorder.published == ["ok"]
    assert [item for item, _ in recorder.failed] == ["bad1", "crash", "unpublishable"]
    assert "cannot decode bad1" in recorder.failed[0][1]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_call_never_hangs_once_stopped_or_without_workers(running) -> None:
    recorder = Recorder()
    scheduler = running(recorder.stages())
    scheduler.stop()
    with pytest.raises(SchedulerError, match="shutting down"):
        scheduler.call(lambda: 1)

    def setup(index: int) -> None:
        raise RuntimeError("cannot pin")

    broken = running(recorder.stages(worker_setup=setup))
    with pytest.raises(SchedulerError, match="no model worker is running"):
        broken.call(lambda: 1)


def test_stop_joins_every_thread_and_fails_waiting_jobs(running) -> None:
    gate, holding = threading.Event(), threading.Event()
    recorder = Recorder()
    scheduler = running(recorder.stages())

    def hold() -> None:
        holding.set()
        gate.wait(TIMEOUT)

    threading.Thread(target=lambda: scheduler.call(hold), daemon=True).start()
    assert holding.wait(TIMEOUT)   # the only worker is busy with the first job
    late = []
    caller = threading.Thread(target=lambda: late.append(_outcome(scheduler.call, int)))
    caller.start()
    deadline = time.monotonic() + TIMEOUT
    while not scheduler._jobs and time.monotonic() < deadline:   # the second job waits
        time.sleep(0.005)
    stopper = threading.Thread(target=scheduler.stop)
    stopper.start()
    # release the worker only once stopping has begun: released earlier, it may take the
    # waiting job before the stopper thread is scheduled
    assert scheduler._stop.wait(TIMEOUT)
    gate.set()
    stopper.join(TIMEOUT)
    caller.join(TIMEOUT)
    assert not stopper.is_alive() and not caller.is_alive()
    assert not any(thread.name.startswith("test-") for thread in threading.enumerate())
    assert late and isinstance(late[0], SchedulerError)


def _outcome(fn: Callable, *args):
    try:
        return fn(*args)
    except Exception as exc:
        return exc


def test_a_scheduler_needs_a_worker() -> None:
    with pytest.raises(SchedulerError, match="at least one"):
        FrameScheduler(Recorder().stages(), 0)


def test_settle_drops_the_pending_message_and_waits_for_the_frame_in_the_model(running):
    """What a node going inactive waits for: no forward in progress afterwards."""
    gate = threading.Event()
    recorder = Recorder(model=lambda frame: gate.wait(TIMEOUT) and frame.upper())
    scheduler = running(recorder.stages())
    assert scheduler.settle(0.0)  # nothing in flight
    scheduler.submit("a")
    deadline = time.monotonic() + TIMEOUT
    while ("model", "a") not in recorder.events and time.monotonic() < deadline:
        time.sleep(0.005)
    scheduler.submit("b")
    assert not scheduler.settle(0.1)  # "a" is still in the model
    assert recorder.dropped == ["b"]
    threading.Timer(0.2, gate.set).start()
    assert scheduler.settle(TIMEOUT)
    assert ("model", "b") not in recorder.events
    recorder.wait_published(1)
    assert recorder.published == ["A"]
