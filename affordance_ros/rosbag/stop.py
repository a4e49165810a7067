"""A polite stop for long bag work: the first Ctrl-C or SIGTERM asks, a second one insists."""

from __future__ import annotations

import signal
import threading
from typing import Any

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
