"""The web collector's app on a real uvicorn server in a thread, for HTTP and browser tests."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from affordance_ros.gui import web, web_sessions


@contextmanager
def serving(collection: web_sessions.Collection, painting: web_sessions.Painting | None = None
            ) -> Iterator[str]:
    """The app on a free loopback port in a thread; yields its base URL."""
    import uvicorn

    sock = web.bind("127.0.0.1", 0)
    app = web.create_app(collection, painting)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        while not server.started and thread.is_alive():
            thread.join(0.02)
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(10)
