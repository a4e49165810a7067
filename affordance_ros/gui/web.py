"""``affordance serve``: the pairwise collector in a browser, for many raters at once.

One ASGI app (Starlette, served by uvicorn) and static pages (``static/collect.html``, and
``paint.html`` for the painter, with their scripts and style; no build step). Each rater
has a secret URL ``http://HOST:PORT/#<token>``: the fragment never reaches the server, its
logs or a Referer; the page sends it as ``Authorization: Bearer <token>`` with every API call, so a
cross-site form can post nothing. The token decides the rater: no request names one, so a
rater can neither read nor write another rater's session.

    GET  /                  the page (static, like /static/*: no token needed)
    GET  /api/state         progress and the current pair: its id and its pictures (one,
                            or image i then image j of a cross-image pair), each with
                            its image size and boxes
    POST /api/answer        {"pair": ID, "answer": "1" | "2" | "skip" | "quit"} -> state
    POST /api/resume        after "quit": a new session of the rater (it resumes) -> state
    GET  /api/image/ID/K    picture K (0, or 1 across images) of the rater's current
                            pair ID, as JPEG

    GET  /paint             the patch painter's page (static)
    GET  /api/paint/state   image K (?index=K; default: the rater's first unpainted one)
                            with its grid cells and the rater's saved marks
    POST /api/paint/save    {"index": K, "marked": "0110..."} (row-major, one per patch)
    GET  /api/paint/image/K the image, as JPEG

The sessions behind the routes (each rater's, the painter's) are in
:mod:`.web_sessions`; the client sends pair ids or image indices, never a path.
"""

from __future__ import annotations

import asyncio
import hashlib
import ipaddress
import json
import os
import re
import secrets
import signal
import socket
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path

from ..core.atomic import write_text
from ..learn.collect import check_rater_id
from ..learn.csvfiles import ascii_int
from ..learn.datadir import DataDir
from ..learn.records import DataError
from .web_sessions import ANSWERS, Collection, Painting, Rater, WebError

STATIC_DIR = Path(__file__).parent / "static"
#: Beside the CSVs: rater -> token, so a restarted server keeps every rater's URL.
TOKENS_FILE = ".serve_tokens.json"
TOKEN_BYTES = 16            # secrets.token_urlsafe(16): 22 URL-safe characters
MIN_TOKEN_CHARS = 16
MAX_BODY_BYTES = 8192       # an answer is about 60 bytes; painted marks one byte a patch
MAX_PAIR_ID_CHARS = 64
_TOKEN = re.compile(rf"[A-Za-z0-9_-]{{{MIN_TOKEN_CHARS},}}")
SECURITY_HEADERS = {
    "content-security-policy": "default-src 'none'; script-src 'self'; style-src 'self'; "
                               "img-src 'self' blob:; connect-src 'self'; "
                               "frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
    "x-frame-options": "DENY",
}


# -- raters and tokens -----------------------------------------------------------------------
def parse_raters(text: str) -> list[str]:
    """``alice,bob`` -> the rater ids, each checked as a session would (before any token is
    written for them)."""
    names = [name.strip() for name in text.split(",")]
    if not all(names):
        raise WebError(f"--raters {text!r}: an empty rater id")
    if len(set(names)) != len(names):
        raise WebError(f"--raters {text!r}: a rater is named twice")
    for name in names:
        check_rater_id(name, simulated=False)
    return names


def load_tokens(data: DataDir, raters: Sequence[str], renew: bool = False) -> dict[str, str]:
    """rater -> secret token: the ones in ``TOKENS_FILE`` (unless ``renew``), new ones for
    raters without; written back (mode 0600) when anything changed."""
    if not data.root.is_dir():
        raise WebError(f"{data.root}: no such data directory")
    path = data.root / TOKENS_FILE
    stored: dict[str, str] = {}
    if path.is_file():
        try:
            stored = json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise WebError(f"{path}: not JSON ({exc})") from None
        if not isinstance(stored, dict) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in stored.items()):
            raise WebError(f"{path}: expected an object of rater -> token strings")
    tokens = dict(stored)
    for name in raters:
        token = None if renew else stored.get(name)
        if token is not None and not _TOKEN.fullmatch(token):
            raise WebError(f"{path}: the token of {name!r} is not {MIN_TOKEN_CHARS}+ URL-safe "
                           "characters; fix it or serve with --new-tokens")
        tokens[name] = token or secrets.token_urlsafe(TOKEN_BYTES)
    if len({tokens[name] for name in raters}) < len(set(raters)):
        raise WebError(f"{path}: two raters have the same token; serve with --new-tokens")
    if tokens != stored:
        if not path.exists():  # created private: atomic writes keep an existing file's mode
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT, 0o600))
        write_text(path, json.dumps(tokens, indent=1, sort_keys=True) + "\n")
    return {name: tokens[name] for name in raters}


def _digest(token: str) -> bytes:
    """Tokens are looked up by hash, so the lookup time tells nothing about a token."""
    return hashlib.sha256(token.encode()).digest()


# -- HTTP ------------------------------------------------------------------------------------
def create_app(collection: Collection, painting: Painting | None = None):
    """The Starlette app over ``collection`` (which it closes at shutdown), with the
    painter's page and API when ``painting`` is given."""
    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.exceptions import HTTPException
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, Response
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    by_digest = {_digest(r.token): r for r in collection.raters.values()}
    locks = {name: asyncio.Lock() for name in collection.raters}

    def rater_of(request: Request) -> Rater:
        scheme, _, token = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise HTTPException(401, "a rater token is required (open the URL the server "
                                     "printed)", headers={"WWW-Authenticate": "Bearer"})
        rater = by_digest.get(_digest(token.strip()))
        if rater is None:
            raise HTTPException(403, "this rater token is not valid on this server")
        return rater

    def reply(body: dict, status: int = 200) -> Response:
        return JSONResponse(body, status, headers={"cache-control": "no-store"})

    def static_page(name: str):
        async def page(_request: Request) -> Response:
            return FileResponse(STATIC_DIR / name, headers={"cache-control": "no-cache"})
        return page

    async def json_body(request: Request) -> object:
        """The one reader of every endpoint's body: anything json.loads refuses, a nesting
        too deep for its recursion ("[[[[...]]]]" well under MAX_BODY_BYTES) included, is a
        400, not a 500 with a traceback in the log."""
        try:
            return await request.json()
        except (ValueError, RecursionError):
            raise HTTPException(400, "the body is not JSON") from None

    async def state(request: Request) -> Response:
        rater = rater_of(request)
        async with locks[rater.name]:
            return reply(collection.state(rater))

    async def answer(request: Request) -> Response:
        rater = rater_of(request)
        body = await json_body(request)
        if not (isinstance(body, dict) and isinstance(body.get("pair"), str)
                and 0 < len(body["pair"]) <= MAX_PAIR_ID_CHARS
                and isinstance(body.get("answer"), str) and body["answer"] in ANSWERS):
            raise HTTPException(400, 'expected {"pair": ID, "answer": "1" | "2" | "skip" | '
                                     '"quit"}')
        async with locks[rater.name]:
            try:
                status, out = await run_in_threadpool(collection.answer, rater, body["pair"],
                                                      body["answer"])
            except OSError as exc:  # not written: the pair stays current, the page retries
                raise HTTPException(503, f"the answer could not be saved: {exc}") from None
        return reply(out, status)

    async def resume(request: Request) -> Response:
        rater = rater_of(request)
        async with locks[rater.name]:
            return reply(await run_in_threadpool(collection.resume, rater))

    async def image(request: Request) -> Response:
        rater = rater_of(request)
        async with locks[rater.name]:
            images = collection.images_of(rater, request.path_params["pair"])
        if images is None:
            raise HTTPException(409, "not the rater's current pair")
        side = request.path_params["side"]
        if side not in [str(k) for k in range(len(images))]:
            raise HTTPException(404, f"the pair has no picture {side!r} (0..{len(images) - 1})")
        return await jpeg(images[int(side)])

    async def jpeg(image_path: str) -> Response:
        encoded = await run_in_threadpool(collection.jpeg, image_path)
        if encoded is None:
            raise HTTPException(404, "image outside the data directory's images/")
        return Response(encoded, media_type="image/jpeg", headers={"cache-control": "no-store"})

    def image_index(text: str) -> int:
        index = ascii_int(text)   # not isdecimal(): '٣' is decimal too
        if index is None or not 0 <= index < len(painting.images):
            raise HTTPException(404, f"no image {text!r} (0..{len(painting.images) - 1})")
        return index

    async def paint_state(request: Request) -> Response:
        rater = rater_of(request)
        text = request.query_params.get("index")
        async with locks[rater.name]:
            index = await run_in_threadpool(painting.first_unpainted, rater.name) \
                if text is None else image_index(text)
            return reply(await run_in_threadpool(painting.state, rater.name, index))

    async def paint_save(request: Request) -> Response:
        rater = rater_of(request)
        body = await json_body(request)
        if not (isinstance(body, dict) and isinstance(body.get("index"), int)
                and isinstance(body.get("marked"), str)):
            raise HTTPException(400, 'expected {"index": K, "marked": "0110..."}')
        index = image_index(str(body["index"]))
        async with locks[rater.name]:
            try:
                out = await run_in_threadpool(painting.save, rater.name, index, body["marked"])
            except (WebError, DataError) as exc:
                raise HTTPException(400, str(exc)) from None
            except OSError as exc:  # nothing replaced: the page keeps the marks and retries
                raise HTTPException(503, f"the marks could not be saved: {exc}") from None
        return reply(out)

    async def paint_image(request: Request) -> Response:
        rater_of(request)
        return await jpeg(painting.images[image_index(request.path_params["index"])])

    async def error(_request: Request, exc: Exception) -> Response:
        assert isinstance(exc, HTTPException)
        return JSONResponse({"error": exc.detail}, exc.status_code, headers=exc.headers)

    @asynccontextmanager
    async def lifespan(_app):
        yield
        collection.close()

    routes = [
        Route("/", static_page("collect.html")),
        Route("/api/state", state),
        Route("/api/answer", answer, methods=["POST"]),
        Route("/api/resume", resume, methods=["POST"]),
        Route("/api/image/{pair}/{side}", image),
        Mount("/static", StaticFiles(directory=STATIC_DIR)),
    ]
    if painting is not None:
        routes += [Route("/paint", static_page("paint.html")),
                   Route("/api/paint/state", paint_state),
                   Route("/api/paint/save", paint_save, methods=["POST"]),
                   Route("/api/paint/image/{index}", paint_image)]
    app = Starlette(routes=routes, exception_handlers={HTTPException: error},
                    lifespan=lifespan, max_body_size=MAX_BODY_BYTES)
    return SecurityHeaders(app)


class SecurityHeaders:
    """Adds :data:`SECURITY_HEADERS` to every response (pure ASGI middleware)."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                headers += [(k.encode(), v.encode()) for k, v in SECURITY_HEADERS.items()
                            if k.encode() not in present]
                message = dict(message, headers=headers)
            await send(message)

        await self.app(scope, receive, send_with_headers)


# -- serving ---------------------------------------------------------------------------------
def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def rater_urls(collection: Collection, host: str, port: int) -> dict[str, str]:
    """One URL per rater, ending in the rater's token (in the fragment)."""
    if host in ("0.0.0.0", "::", ""):
        host = socket.gethostname()
    shown = f"[{host}]" if ":" in host and not host.startswith("[") else host
    return {name: f"http://{shown}:{port}/#{rater.token}"
            for name, rater in collection.raters.items()}


def bind(host: str, port: int) -> socket.socket:
    """The listening socket (port 0: any free port)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    return socket.create_server((host.strip("[]"), port), family=family, backlog=256)


def _print(line: str) -> None:
    print(line, flush=True)   # at once, also into a pipe: a script waits for the URLs


def serve(collection: Collection, host: str, port: int, painting: Painting | None = None,
          out: Callable[[str], None] = _print,
          warn: Callable[[str], None] = lambda m: print(m, file=sys.stderr)) -> None:
    """Serve until Ctrl-C / SIGTERM, printing each rater's URL first (the socket listens
    already, so a client may connect as soon as it reads one)."""
    import torch
    import uvicorn

    # The online heads are tiny: one torch thread each (sampling._one_thread), and one
    # thread count for the whole process keeps its save/restore right across worker threads.
    torch.set_num_threads(1)
    sock = bind(host, port)
    port = sock.getsockname()[1]
    if not is_loopback(host):
        warn(f"serving on {host}: anyone who can reach port {port} can load the page, and "
             "tokens and answers travel unencrypted (plain http); prefer 127.0.0.1 behind "
             "an SSH tunnel or a TLS proxy")
    for name, url in rater_urls(collection, host, port).items():
        out(f"{name}: {url}")
    if painting is not None:
        out("the patch painter: the same URLs with /paint before the #")
    config = uvicorn.Config(create_app(collection, painting), log_level="warning",
                            access_log=False, timeout_graceful_shutdown=5)
    with _stop_quietly():
        uvicorn.Server(config).run(sockets=[sock])


@contextmanager
def _stop_quietly() -> Iterator[None]:
    """uvicorn stops gracefully on SIGINT / SIGTERM, then raises the signal again for the
    handler it found: here one that ignores it, so Ctrl-C or a kill ends serving normally
    (the caller prints its summary) rather than as an interrupt."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, lambda *_: None)
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
