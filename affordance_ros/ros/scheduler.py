"""The node's frame flow without ROS: a newest-frame slot, model workers, one output thread.

The node hands every message to :meth:`FrameScheduler.submit` and supplies three stages as
callables; this class owns the threads and the rules between them:

- The slot keeps only the newest message. One it replaces is dropped (``on_dropped``), so a
  slow model skips stale frames instead of building a backlog.
- A free model worker runs a job (:meth:`FrameScheduler.call`) first, else takes the newest
  message: ``decode`` it, then ``model`` it. A result is handed to the output thread only
  after the worker has decoded the next pending message, so the output thread, once woken,
  does not compete with that decode.
- The output thread runs ``publish`` in arrival order. A result that comes after a newer
  frame's (its worker was slowed down) is dropped as stale (``on_dropped``): what is
  published never goes back in time.
- :meth:`FrameScheduler.call` runs a function on a model worker between frames (the node
  keeps every torch call on the workers' threads, see :mod:`affordance_ros.ros.workers`) and
  returns its result or raises its error; it never hangs: it fails once the scheduler stops
  or no worker is alive.
- A stage that raises costs that frame only (``on_failed``); the threads go on.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from ..errors import AffordanceError

M = TypeVar("M")  # a message as it arrives
F = TypeVar("F")  # a decoded frame
R = TypeVar("R")  # a model result

#: How often blocked threads look at the stop flag (seconds).
POLL_S = 0.5


class SchedulerError(AffordanceError, RuntimeError):
    """Work that cannot be scheduled: stopping, or no model worker left running."""


@dataclass
class Stages(Generic[M, F, R]):
    """What the scheduler runs; every callable but ``publish`` runs on a model worker.

    ``decode(message, received)`` returns the frame, or None for a message it rejected (and
    reported itself); ``model(frame)`` the result; ``publish(frame, result, received)`` runs on
    the output thread. ``on_dropped(item)`` gets a replaced message or a stale frame,
    ``on_failed(item, exc)`` the frame (or message) a stage raised on. ``worker_setup(index)``
    runs first on each worker's thread (pinning it to its CPUs, say).
    """

    decode: Callable[[M, float], F | None]
    model: Callable[[F], R]
    publish: Callable[[F, R, float], None]
    on_dropped: Callable[[Any], None]
    on_failed: Callable[[Any, Exception], None]
    worker_setup: Callable[[int], None] | None = None


class FrameScheduler(Generic[M, F, R]):
    """Newest-frame slot, ``workers`` model threads and one output thread (module doc)."""

    def __init__(self, stages: Stages[M, F, R], workers: int, name: str = "frames") -> None:
        if workers < 1:
            raise SchedulerError(f"a scheduler needs at least one model worker, not {workers}")
        self._stages = stages
        lock = threading.Lock()
        self._cond = threading.Condition(lock)  # work for the model workers
        self._idle = threading.Condition(lock)  # a worker finished a frame (settle)
        self._busy = 0  # messages a worker took and has not finished the model stage of
        self._stop = threading.Event()
        self._pending: tuple[M, float] | None = None
        self._jobs: deque[tuple[Callable[[], Any], Future]] = deque()
        self._handoff: queue.Queue[tuple[F, R, float]] = queue.Queue(maxsize=workers)
        self._newest_published = float("-inf")  # arrival time of the last frame published
        self._workers = [threading.Thread(target=self._model_loop, args=(i,),
                                          name=f"{name}-model-{i}", daemon=True)
                         for i in range(workers)]
        self._output = threading.Thread(target=self._output_loop, name=f"{name}-output",
                                        daemon=True)

    # -- the node's side ---------------------------------------------------------------------
    @property
    def threads(self) -> tuple[threading.Thread, ...]:
        """The model workers and the output thread (alive from :meth:`start` to :meth:`stop`)."""
        return (*self._workers, self._output)

    def start(self) -> None:
        """Start the model workers and the output thread."""
        for thread in self.threads:
            thread.start()

    def submit(self, message: M) -> None:
        """Put ``message`` in the newest-frame slot (any older one there is dropped)."""
        with self._cond:
            replaced, self._pending = self._pending, (message, time.monotonic())
            self._cond.notify()
        if replaced is not None:
            self._stages.on_dropped(replaced[0])

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``fn(*args)`` on a model worker between frames; its result, or its error raised
        here. Waits at most for the frames in progress."""
        future: Future = Future()
        with self._cond:
            if self._stop.is_set():
                raise SchedulerError("the node is shutting down")
            self._jobs.append((lambda: fn(*args), future))
            self._cond.notify()
        while True:
            try:
                return future.result(timeout=POLL_S)
            except FutureTimeout:
                if not any(thread.is_alive() for thread in self._workers):
                    raise SchedulerError("no model worker is running (see the errors above)"
                                         ) from None

    def settle(self, timeout: float) -> bool:
        """Drop the pending message and wait, at most ``timeout`` seconds, until no model
        worker is in the middle of a frame (a node going inactive then does no more backbone
        work); whether it settled. A result already made still reaches ``publish``."""
        with self._cond:
            replaced, self._pending = self._pending, None
            settled = self._idle.wait_for(lambda: self._busy == 0 or self._stop.is_set(),
                                          timeout)
        if replaced is not None:
            self._stages.on_dropped(replaced[0])
        return settled

    def stop(self) -> None:
        """Stop and join every thread; jobs not run yet fail with :class:`SchedulerError`."""
        with self._cond:
            self._stop.set()
            self._cond.notify_all()
        for thread in self.threads:
            if thread.is_alive():
                thread.join()
        with self._cond:
            for _, future in self._jobs:
                future.set_exception(SchedulerError("the node is shutting down"))
            self._jobs.clear()

    # -- model workers -----------------------------------------------------------------------
    def _next_work(self, wait: bool) -> tuple[Any, Any] | None:
        """A job (run first) or the newest message; None once stopping, or at once when
        there is neither and ``wait`` is false."""
        with self._cond:
            while wait and self._pending is None and not self._jobs and \
                    not self._stop.is_set():
                self._cond.wait(POLL_S)
            if self._stop.is_set():
                return None
            if self._jobs:
                return self._jobs.popleft()
            item, self._pending = self._pending, None
            self._busy += item is not None
            return item

    def _finished(self) -> None:
        """A message taken by :meth:`_next_work` is through the model stage (or left it)."""
        with self._cond:
            self._busy -= 1
            self._idle.notify_all()

    def _model_loop(self, index: int) -> None:
        if self._stages.worker_setup is not None:
            self._stages.worker_setup(index)
        done: tuple[F, R, float] | None = None  # a result not handed off yet
        while (item := self._next_work(wait=done is None)) is not None or done is not None:
            if item is not None and isinstance(item[1], Future):
                self._hand_off(done)
                done = None
                _run_job(*item)
                continue
            frame = self._decode(*item) if item is not None else None
            self._hand_off(done)
            done = None
            if frame is not None:
                try:
                    done = (frame, self._stages.model(frame), item[1])
                except Exception as exc:  # one frame's failure never stops a worker
                    self._stages.on_failed(frame, exc)
            if item is not None:
                self._finished()

    def _decode(self, message: M, received: float) -> F | None:
        try:
            return self._stages.decode(message, received)
        except Exception as exc:  # a worker must outlive any message
            self._stages.on_failed(message, exc)
            return None

    def _hand_off(self, done: tuple[F, R, float] | None) -> None:
        while done is not None and not self._stop.is_set():
            try:
                self._handoff.put(done, timeout=POLL_S)
                return
            except queue.Full:
                continue

    # -- output thread -----------------------------------------------------------------------
    def _output_loop(self) -> None:
        while not self._stop.is_set():
            try:
                frame, result, received = self._handoff.get(timeout=POLL_S)
            except queue.Empty:
                continue
            if received < self._newest_published:  # a newer frame's worker finished first
                self._stages.on_dropped(frame)
                continue
            self._newest_published = received
            try:
                self._stages.publish(frame, result, received)
            except Exception as exc:  # one frame's failure never stops the output
                self._stages.on_failed(frame, exc)


def _run_job(job: Callable[[], Any], future: Future) -> None:
    try:
        future.set_result(job())
    except BaseException as exc:  # the caller re-raises it
        future.set_exception(exc)
