"""The web collector's sessions behind ``affordance serve``'s routes (gui/web.py): the
raters' pairwise sessions and the painter, everything but HTTP.

Each rater's server-side session is a :class:`collect.Session`, the one the desktop
collector and the simulated rater use: active (or random) sampler, online head, resume.
Answers run in a worker thread (the online head update and the next pair), one at a time
per rater, so other raters' requests go on meanwhile.

Nothing lost: all sessions append to ``preferences_train.csv`` through ONE appender behind
one lock (:class:`~affordance_ros.learn.csvfiles.SharedAppender`); each row is flushed and
fsynced before the reply. Each pair shown gets a random id and an answer names the id it
answers: the first answer to an id is taken, a repeat (double click, browser retry) writes
nothing and gets the current state; an id the server does not know (a stale tab, another
server run) gets 409 and the current pair. So a kill -9 loses at most answers not yet
acknowledged, and a restart resumes each rater where the CSV stops.

The painter (:class:`Painting`) writes what the desktop painter writes, with its functions:
one row per patch of the image for the rater, replacing that image's rows (atomically,
under the labels file's lock).

Images are read only through the data directory's own image list, re-encoded as JPEG from
the pixels the patch geometry was computed on.
"""

from __future__ import annotations

import functools
import math
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2

from ..core.backbone import Features
from ..core.geometry import FrameGeometry, plan_geometry
from ..core.head import Head
from ..core.images import read_rgb
from ..errors import AffordanceError
from ..learn.cache import FeatureCache, data_features
from ..learn.collect import CollectOptions, Session, split_images
from ..learn.csvfiles import PREFERENCE_COLUMNS, SharedAppender, next_query_index
from ..learn.datadir import DataDir
from ..learn.overlap import AnsweredPairs, OverlapFirst, check_counts, rater_seed
from ..learn.records import DataError
from . import pair_boxes, patch_box

JPEG_QUALITY = 92
IMAGE_CACHE = 256           # encoded images kept in memory
ANSWERS = {"1": 1, "2": 2, "skip": "skip", "quit": "quit"}


class WebError(AffordanceError, ValueError):
    """A web collection that cannot start (raters, tokens file); the message says why."""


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
