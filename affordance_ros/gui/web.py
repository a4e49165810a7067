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

Each rater's server-side session is a :class:`collect.Session`, the one the desktop
collector and the simulated rater use: active (or random) sampler, online head, resume.
Answers run in a worker thread (the online head update and the next pair), one at a time
per rater, so other raters' requests go on meanwhile.

Nothing lost: all sessions append to ``preferences_train.csv`` through ONE appender behind
one lock (:class:`SharedAppender`); each row is flushed and fsynced before the reply. Each
pair shown gets a random id and an answer names the id it answers: the first answer to an
id is taken, a repeat (double click, browser retry) writes nothing and gets the current
state; an id the server does not know (a stale tab, another server run) gets 409 and the
current pair. So a kill -9 loses at most answers not yet acknowledged, and a restart
resumes each rater where the CSV stops.

The painter (:class:`Painting`) writes what the desktop painter writes, with its functions:
one row per patch of the image for the rater, replacing that image's rows (atomically,
under the labels file's lock).

Images are read only through the data directory's own image list (the client sends pair
ids or image indices, never a path), re-encoded as JPEG from the pixels the patch geometry
was computed on.
"""

from __future__ import annotations

import asyncio
import functools
import hashlib
import ipaddress
import json
import math
import os
import re
import secrets
import signal
import socket
import sys
import threading
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from ..core.atomic import write_text
from ..core.backbone import Features
from ..core.geometry import FrameGeometry, plan_geometry
from ..core.head import Head
from ..core.images import read_rgb
from ..errors import AffordanceError
from ..learn.cache import FeatureCache, data_features
from ..learn.collect import CollectOptions, Session, as_query, check_rater_id, split_images
from ..learn.csvfiles import PREFERENCE_COLUMNS, CsvAppender, ascii_int, next_query_index
from ..learn.datadir import DataDir
from ..learn.records import DataError, Preference
from ..learn.sampling import ActiveSampler, Pair, Query, RandomSampler
from . import pair_boxes, patch_box

STATIC_DIR = Path(__file__).parent / "static"
#: Beside the CSVs: rater -> token, so a restarted server keeps every rater's URL.
TOKENS_FILE = ".serve_tokens.json"
TOKEN_BYTES = 16            # secrets.token_urlsafe(16): 22 URL-safe characters
MIN_TOKEN_CHARS = 16
MAX_BODY_BYTES = 8192       # an answer is about 60 bytes; painted marks one byte a patch
MAX_PAIR_ID_CHARS = 64
JPEG_QUALITY = 92
IMAGE_CACHE = 256           # encoded images kept in memory
ANSWERS = {"1": 1, "2": 2, "skip": "skip", "quit": "quit"}
_TOKEN = re.compile(rf"[A-Za-z0-9_-]{{{MIN_TOKEN_CHARS},}}")
SECURITY_HEADERS = {
    "content-security-policy": "default-src 'none'; script-src 'self'; style-src 'self'; "
                               "img-src 'self' blob:; connect-src 'self'; "
                               "frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
    "x-frame-options": "DENY",
}


class WebError(AffordanceError, ValueError):
    """A web collection that cannot start (raters, tokens file); the message says why."""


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


# -- the shared log and the pairs answered so far --------------------------------------------
class SharedAppender(CsvAppender):
    """``preferences_train.csv`` for every rater's session: one file handle and one lock, so
    answers arriving together are written one whole row after the other. A session closes
    its log when it ends; this one stays open for the other raters until
    :meth:`close_shared`."""

    def __init__(self, path: str | Path, columns: Iterable[str]) -> None:
        super().__init__(path, columns)
        self.lock = threading.Lock()

    def append(self, row: dict | object) -> None:
        with self.lock:
            super().append(row)

    def close(self) -> None:
        """One session ended: the file stays open for the others."""

    def close_shared(self) -> None:
        with self.lock:
            super().close()


class AnsweredPairs:
    """Every answered pair, in answer order (the CSV's rows, then the answers served), so
    ``--overlap`` can show a rater pairs other raters answered."""

    def __init__(self, rows: Iterable[Preference]) -> None:
        self._lock = threading.Lock()
        self._answers: list[tuple[str, Query]] = []
        self._cursor: dict[str, int] = {}
        for row in rows:
            self.add(row.rater_id, as_query(row))   # a cross-image row: a cross-image pair

    def add(self, rater_id: str, query: Query) -> None:
        with self._lock:
            self._answers.append((rater_id, query))

    def shared(self, rater_id: str) -> int:
        """How many of the rater's answers were to pairs another rater had answered first."""
        earlier: set[Pair] = set()
        count = 0
        with self._lock:
            for who, query in self._answers:
                if who == rater_id:
                    count += query.unordered_pair in earlier
                else:
                    earlier.add(query.unordered_pair)
        return count

    def next_for(self, rater_id: str, base: ActiveSampler | RandomSampler,
                 features: Mapping[str, Features]) -> Query | None:
        """The oldest pair another rater answered that ``base`` has not shown, as ``base``
        shows it (scored and marked shown); None when there is none yet. A pair passed over
        (the rater's own, shown already, an image not sampled) stays passed over, so each
        rater's cursor only moves forward."""
        with self._lock:
            position = self._cursor.get(rater_id, 0)
            candidates = self._answers[position:]
        replay = None
        for who, query in candidates:
            position += 1
            replay = base.replayed(query, features) if who != rater_id else None
            if replay is not None:
                break
        with self._lock:
            self._cursor[rater_id] = position
        return replay


class OverlapFirst:
    """A rater's sampler that shows, first, ``count`` pairs other raters answered (for
    inter-rater agreement), then the base sampler's pairs. A replayed pair counts once it is
    answered; while no other rater's pair is new to this rater, the base sampler's pair is
    shown and the count waits for the next query."""

    def __init__(self, base: ActiveSampler | RandomSampler, pairs: AnsweredPairs,
                 rater_id: str, count: int) -> None:
        self.base = base
        self.pairs = pairs
        self.rater_id = rater_id
        self.remaining = count
        self._replays: set[Pair] = set()

    def next_pair(self, features_by_image: Mapping[str, Features]) -> Query:
        if self.remaining > 0:
            query = self.pairs.next_for(self.rater_id, self.base, features_by_image)
            if query is not None:
                self._replays.add(query.unordered_pair)
                return query
        return self.base.next_pair(features_by_image)

    def observe(self, query: Query, label: int, features_by_image: Mapping[str, Features]
                ) -> None:
        if query.unordered_pair in self._replays:
            self._replays.discard(query.unordered_pair)
            self.remaining -= 1
        self.base.observe(query, label, features_by_image)


# -- the raters' sessions --------------------------------------------------------------------
@dataclass
class Rater:
    """One rater: the token, the session (None once the target was reached before it
    opened) and the id of the pair on screen."""

    name: str
    token: str
    session: Session | None = None
    pair_id: str = ""
    answered: int = 0                       # answers so far, kept while no session is open
    done_ids: set[str] = field(default_factory=set)


def check_counts(target: int | None, overlap: int) -> None:
    if target is not None and target < 1:
        raise WebError(f"--target must be at least 1, got {target}")
    if overlap < 0:
        raise WebError(f"--overlap must be at least 0, got {overlap}")


def rater_seed(seed: int, name: str) -> int:
    """Each rater's sampler seed: raters with the same --seed still see different pairs,
    and a rater sees the same ones after a restart."""
    return zlib.crc32(f"{seed}:{name}".encode())


class Collection:
    """The raters' sessions over one data directory: everything but HTTP. Each rater's
    calls must come one at a time (the app holds a lock per rater); different raters' calls
    may run at once."""

    def __init__(self, data: DataDir, features: Mapping[str, Features], tokens: Mapping[str, str],
                 options: CollectOptions, target: int | None = None, overlap: int = 0,
                 initial: Head | None = None) -> None:
        check_counts(target, overlap)
        self.data = data
        self.features = features
        self.options = options
        self.target = target
        self.overlap = overlap
        self.initial = initial
        self.dim = next(iter(features.values())).tokens.shape[-1]
        # Opened before anything reads the CSV: it cuts off a row half-written by a crash.
        self.log = SharedAppender(data.preferences_path, PREFERENCE_COLUMNS)
        self.raters = {name: Rater(name, token) for name, token in tokens.items()}
        self._jpeg = functools.lru_cache(maxsize=IMAGE_CACHE)(self._encode)
        try:
            self.pairs = AnsweredPairs(data.preferences())
            for rater in self.raters.values():
                self._open(rater)
        except BaseException:  # a collection that cannot start leaves no open log behind
            self.close()
            raise

    def _open(self, rater: Rater) -> None:
        """A new session for the rater, resuming after its last row (none: target met)."""
        rater.answered = next_query_index(self.data.preferences_path, rater.name)
        rater.session = None
        pairs = None if self.target is None else self.target - rater.answered
        if pairs is not None and pairs <= 0:
            return
        sampler = self.options.new_sampler(self.dim, self.initial,
                                           rater_seed(self.options.seed, rater.name))
        if self.overlap:
            sampler = OverlapFirst(sampler, self.pairs, rater.name,
                                   max(0, self.overlap - self.pairs.shared(rater.name)))
        rater.session = Session(self.data, self.features, sampler, rater.name, pairs,
                                log=self.log)
        self._issue(rater)

    def _issue(self, rater: Rater) -> None:
        current = rater.session.current if rater.session is not None else None
        rater.pair_id = secrets.token_urlsafe(12) if current is not None else ""

    @staticmethod
    def status(rater: Rater) -> str:
        """open (a pair on screen), stopped (after quit), done (target reached)."""
        session = rater.session
        if session is None:
            return "done"
        if session.current is not None:
            return "open"
        return "stopped" if session.summary.stopped == "quit" else "done"

    @staticmethod
    def answers(rater: Rater) -> int:
        """The rater's answers so far, all sessions together."""
        return rater.session.next_index if rater.session is not None else rater.answered

    def state(self, rater: Rater) -> dict:
        """What the page shows: progress and the current pair with the collector's boxes."""
        session = rater.session
        out = {"rater": rater.name, "target": self.target, "status": self.status(rater),
               "answered": self.answers(rater),
               "skipped": session.summary.skipped if session is not None else 0,
               "pair": None}
        query = session.current if session is not None else None
        if query is not None:
            images = query.images
            geometries = [self.features[image].geometry for image in images]
            pictures = [{"image": image, "width": geo.width, "height": geo.height, "boxes": []}
                        for image, geo in zip(images, geometries, strict=True)]
            # patch_box is in imshow coordinates (pixel i centred at i); the page puts
            # pixel i at [i, i + 1].
            for mark in pair_boxes(query, geometries):
                x, y, w, h = mark.box
                pictures[mark.side]["boxes"].append({"label": mark.label, "colour": mark.colour,
                                                     "x": x + 0.5, "y": y + 0.5, "w": w, "h": h})
            u = query.pair_uncertainty
            out["pair"] = {"id": rater.pair_id, "images": pictures,
                           "uncertainty": None if math.isnan(u) else round(u, 3)}
        return out

    def answer(self, rater: Rater, pair_id: str, answer: str) -> tuple[int, dict]:
        """(HTTP status, state) for an answer to pair ``pair_id``: 200 once taken (or when
        it was taken before: nothing more is written), 409 for an id that is not the
        current pair's. The row is on disk when this returns."""
        if pair_id in rater.done_ids:
            return 200, self.state(rater)
        session = rater.session
        if session is None or session.current is None or pair_id != rater.pair_id:
            return 409, self.state(rater)
        query = session.current
        session.submit(ANSWERS[answer])
        rater.done_ids.add(pair_id)
        if answer in ("1", "2"):
            self.pairs.add(rater.name, query)
        self._issue(rater)
        return 200, self.state(rater)

    def resume(self, rater: Rater) -> dict:
        """After quit: a new session of the rater, resuming after its last answer. It reads
        the CSV while other raters append: each row goes in with one write, and a read that
        caught one half-written fails this call (the page retries it)."""
        if self.status(rater) == "stopped":
            self._open(rater)
        return self.state(rater)

    def images_of(self, rater: Rater, pair_id: str) -> tuple[str, ...] | None:
        """The pictures of the rater's current pair (its ``images``), if ``pair_id`` is that
        pair."""
        session = rater.session
        if session is None or session.current is None or pair_id != rater.pair_id:
            return None
        return session.current.images

    def jpeg(self, image_path: str) -> bytes | None:
        """The image as JPEG, or None when its file lies outside the images directory."""
        return self._jpeg(image_path)

    def _encode(self, image_path: str) -> bytes | None:
        file = self.data.image_file(image_path).resolve()
        if not file.is_relative_to(self.data.images_dir.resolve()):
            return None
        rgb = read_rgb(file)
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise OSError(f"{file}: JPEG encoding failed")
        return jpeg.tobytes()

    def close(self) -> None:
        for rater in self.raters.values():
            if rater.session is not None:
                rater.session.close()
        self.log.close_shared()


class Painting:
    """The patch painter over HTTP for the collection's raters: every image of the data
    directory on the preprocessing's grid, saved with the desktop painter's functions."""

    def __init__(self, data: DataDir, mode: str, input_size: int, patch_size: int = 14
                 ) -> None:
        self.data = data
        self.mode, self.input_size, self.patch_size = mode, input_size, patch_size
        self.images = data.image_paths()
        if not self.images:
            raise WebError(f"{data.images_dir}: no images to paint")
        self._geometry = functools.lru_cache(maxsize=IMAGE_CACHE)(self._plan)

    def _plan(self, image_path: str) -> FrameGeometry:
        rgb = read_rgb(self.data.image_file(image_path))
        geo = plan_geometry(rgb.shape[0], rgb.shape[1], self.mode, self.input_size,
                            self.patch_size)
        if geo.grid != self.data.grid:
            raise DataError(f"{image_path}: grid {geo.grid} of {self.mode} {self.input_size}px "
                            f"is not the data directory's {self.data.grid}")
        return geo

    def first_unpainted(self, rater: str) -> int:
        """Where the rater resumes: the first image without saved marks (else the first)."""
        from .painter import painted_grid

        for index, image in enumerate(self.images):
            if painted_grid(self.data, image, rater) is None:
                return index
        return 0

    def state(self, rater: str, index: int) -> dict:
        """Image ``index``: its size, every grid cell's box (row-major, in pixels as the
        collector's boxes) and the rater's saved marks ("0"/"1" a patch, "" if unsaved)."""
        from .painter import painted_grid

        image = self.images[index]
        geo = self._geometry(image)
        rows, cols = geo.grid
        cells = []
        for row in range(rows):
            for col in range(cols):
                x, y, w, h = patch_box(geo, row, col)
                cells.append([x + 0.5, y + 0.5, w, h])
        saved = painted_grid(self.data, image, rater)
        return {"rater": rater, "index": index, "count": len(self.images), "image": image,
                "width": geo.width, "height": geo.height, "rows": rows, "cols": cols,
                "cells": cells, "marked": "" if saved is None else
                "".join("1" if v else "0" for v in saved.ravel())}

    def save(self, rater: str, index: int, marked: str) -> dict:
        """Replace the rater's rows of image ``index`` by these marks; the saved state."""
        import numpy as np

        from .painter import save_image_labels

        grid = self.data.grid
        if len(marked) != grid[0] * grid[1] or marked.strip("01"):
            raise WebError(f"marked must be {grid[0] * grid[1]} characters 0 or 1")
        self.data.record_preprocessing(self.mode, self.input_size)
        save_image_labels(self.data, self.images[index], rater,
                          np.frombuffer(marked.encode(), np.uint8).reshape(grid) == ord("1"))
        return self.state(rater, index)


def open_collection(data: DataDir, cache: FeatureCache, tokens: Mapping[str, str],
                    options: CollectOptions, target: int | None = None, overlap: int = 0,
                    initial: Head | None = None) -> Collection:
    """The sessions of the raters in ``tokens`` on the options' split (features computed
    once, shared by all)."""
    if not tokens:
        raise WebError("no raters: give --raters NAME,NAME,...")
    check_counts(target, overlap)   # before the features, which may take a while
    data.check_preprocessing(cache.settings.mode, cache.settings.input_size)
    features = data_features(data, cache, split_images(data, options.split))
    if initial is not None:
        initial.check_compatible(cache.settings.spec,
                                 next(iter(features.values())).tokens.shape[-1])
    return Collection(data, features, tokens, options, target, overlap, initial)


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
