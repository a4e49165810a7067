"""The preference collection loop, one for the GUI and the simulated rater alike.

A :class:`Session` shows the sampler's pairs one at a time and takes answers: 1 (patch i
fits the data directory's task better: :attr:`Session.question`, "Which patch looks more
graspable?", "Which region looks better to cut with?"), 2 (patch j), ``"skip"`` or
``"quit"``. Every accepted answer is appended
to ``preferences_train.csv`` at once (flushed and fsynced, so a killed session loses
nothing already answered) and then trains the sampler's online head. A new session of the
same rater resumes: its ``query_index`` continues after the rater's last row, the rater's
earlier answers are replayed into the sampler (same online head, no pair shown twice).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from ..core.backbone import Features
from ..core.head import Head
from ..core.tasks import question_for
from ..errors import AffordanceError
from .cache import FeatureCache, data_features
from .csvfiles import PREFERENCE_COLUMNS, CsvAppender, next_query_index, rater_problem
from .datadir import DataDir
from .records import Preference
from .sampling import (
    DEFAULT_CROSS_SHARE,
    DEFAULT_OBJECTNESS_RATIO,
    DEFAULT_ONLINE_LR,
    DEFAULT_ONLINE_STEPS,
    DEFAULT_POOL_SIZE,
    DEFAULT_REGIME_WEIGHTS,
    ActiveSampler,
    OverlapSampler,
    Query,
    RandomSampler,
    Sampler,
    build_sampler,
    check_cross_share,
    check_online,
    check_pool_size,
    check_ratio,
    check_weights,
)
from .simulated_rater import SIM_PREFIX, SimulatedRater, check_sim_rater_id

ANSWERS = (1, 2, "skip", "quit")
#: How many of the other rater's pairs an overlap session shows, when not told.
DEFAULT_OVERLAP = 100
#: A simulated session gives up after this many queries per wanted answer (all ties).
MAX_QUERIES_PER_ANSWER = 50


class CollectError(AffordanceError, ValueError):
    """A collection session that cannot start or go on; the message says why."""


@dataclass
class Summary:
    """What a session did."""

    shown: int = 0
    answered: int = 0
    skipped: int = 0
    resumed_from: int = 0
    stopped: str = ""   # "done" (pairs reached), "quit", "exhausted" (query limit)

    def describe(self, simulated: bool) -> str:
        """``N answers, what the skips were; why it ended``, for the session's last line."""
        why = "ties or unlabelled patches" if simulated else "skipped by the rater (k)"
        skips = f"{self.skipped} pair(s) not written: {why}" if self.skipped else "none skipped"
        ended = {"done": f"done: the {self.answered} answers asked for",
                 "quit": "ended by quit (q)",
                 "exhausted": f"gave up after {self.shown} pairs shown "
                              f"({MAX_QUERIES_PER_ANSWER} per answer asked for)",
                 }.get(self.stopped, "ended: the window was closed")
        return f"{self.answered} answers, {skips}; {ended}"


def split_images(data: DataDir, split: str) -> list[str]:
    """The images whose object is in ``split`` per object_split.csv."""
    splits = data.splits()
    images = [p for p in data.image_paths() if splits.get(data.object_id(p)) == split]
    if not images:
        raise CollectError(f"{data.root}: no images of split {split!r} (images/ and "
                           f"{data.split_path.name})")
    return images


def as_query(preference: Preference) -> Query:
    return Query(preference.image_path, preference.row_i, preference.col_i,
                 preference.row_j, preference.col_j, preference.pair_uncertainty,
                 preference.pool_mean_uncertainty, "replay", preference.image_path_j)


class Session:
    """One rater's collection session over ``features`` (image_path -> Features).

    ``pairs`` answers end it (None: only "quit" or the query limit does); ``max_queries``
    bounds the pairs shown (None: unbounded). ``log`` is the preferences appender when the
    caller opened it already (the session closes it); else the session opens its own. Call
    :meth:`submit` with each answer to :attr:`current`; it is None once the session is over.
    :attr:`question` is what to ask the rater: the question of the data directory's task.
    """

    def __init__(self, data: DataDir, features: Mapping[str, Features], sampler: Sampler,
                 rater_id: str, pairs: int | None = None, max_queries: int | None = None,
                 log: CsvAppender | None = None) -> None:
        if not rater_id or "," in rater_id or rater_id.strip() != rater_id:
            raise CollectError(f"rater id {rater_id!r} must be non-empty, without commas or "
                               "surrounding spaces")
        if pairs is not None and pairs < 1:
            raise CollectError(f"pairs must be at least 1, got {pairs}")
        if not features:
            raise CollectError("no images to collect preferences on")
        self.data = data
        self.question = question_for(data.task())
        self.features = features
        self.sampler = sampler
        self.rater_id = rater_id
        self.pairs = pairs
        self.max_queries = max_queries
        # Opening the log first cuts off a row half-written by a crash, before it is read.
        self._log = log if log is not None else CsvAppender(data.preferences_path,
                                                            PREFERENCE_COLUMNS)
        try:
            self.next_index = next_query_index(data.preferences_path, rater_id)
            self.summary = Summary(resumed_from=self.next_index)
            self._resume()
            self.current: Query | None = None
            self._advance()
        except BaseException:  # a session that cannot start leaves no open log behind
            self._log.close()
            raise

    def _resume(self) -> None:
        """Replay this rater's earlier answers (on these images) into the sampler."""
        if self.next_index == 0:
            return
        base = self.sampler.base if isinstance(self.sampler, OverlapSampler) else self.sampler
        earlier = self.data.preferences(raters={self.rater_id})
        for row in sorted(earlier, key=lambda p: p.query_index):
            if row.on(self.features):
                base.observe(as_query(row), row.label, self.features)

    def _advance(self) -> None:
        over = (self.pairs is not None and self.summary.answered >= self.pairs)
        if over:
            self.summary.stopped = "done"
        elif self.max_queries is not None and self.summary.shown >= self.max_queries:
            self.summary.stopped = "exhausted"
            over = True
        if over:
            self.close()
            return
        self.current = self.sampler.next_pair(self.features)
        self.summary.shown += 1

    def submit(self, answer: int | str) -> Query | None:
        """Take the answer to :attr:`current` and return the next query (None: over)."""
        if self.current is None:
            raise CollectError("the session is over")
        if answer not in ANSWERS:
            raise CollectError(f"answer must be one of {ANSWERS}, got {answer!r}")
        query = self.current
        if answer == "quit":
            self.summary.stopped = "quit"
            self.close()
            return None
        if answer == "skip":
            self.summary.skipped += 1
        else:
            label = 1 if answer == 1 else 0
            self._log.append(self._row(query, label))
            self.next_index += 1
            self.summary.answered += 1
            self.sampler.observe(query, label, self.features)
        self._advance()
        return self.current

    def _row(self, query: Query, label: int) -> Preference:
        return Preference(query.image_path, self.data.object_id(query.image_path),
                          query.row_i, query.col_i, query.row_j, query.col_j, label,
                          self.rater_id, self.next_index, _rounded(query.pair_uncertainty),
                          _rounded(query.pool_mean_uncertainty), query.image_path_j,
                          self.data.object_id(query.image_path_j) if query.image_path_j
                          else "")

    def close(self) -> None:
        self.current = None
        self._log.close()


def run(session: Session, ask: Callable[[Query], int | str]) -> Summary:
    """Drive a session with an answering function (the simulated rater) until it ends."""
    while session.current is not None:
        session.submit(ask(session.current))
    return session.summary


def _rounded(value: float) -> float:
    return value if math.isnan(value) else round(value, 6)


@dataclass
class CollectOptions:
    """How a session samples: the CLI's collect options."""

    sampler: str = "active"
    split: str = "train"
    pairs: int | None = None
    seed: int = 0
    pool_size: int = DEFAULT_POOL_SIZE
    weights: tuple[float, float, float] = DEFAULT_REGIME_WEIGHTS
    objectness_ratio: float = DEFAULT_OBJECTNESS_RATIO
    online_steps: int = DEFAULT_ONLINE_STEPS
    online_lr: float = DEFAULT_ONLINE_LR
    overlap_from: str | None = None
    overlap: int = DEFAULT_OVERLAP
    cross_share: float = DEFAULT_CROSS_SHARE

    def __post_init__(self) -> None:
        """Checked once, when made: a bad sampler setting is a one-line SamplingError
        before any feature is computed, not at the first query."""
        check_pool_size(self.pool_size)
        self.weights = check_weights(self.weights)
        check_ratio(self.objectness_ratio)
        check_online(self.online_steps, self.online_lr)
        check_cross_share(self.cross_share)

    def new_sampler(self, feature_dim: int, initial: Head | None = None,
                    seed: int | None = None) -> ActiveSampler | RandomSampler:
        """A fresh sampler of these options (``seed`` overrides :attr:`seed`), its online head
        starting from ``initial`` when given."""
        return build_sampler(self.sampler, feature_dim, self.seed if seed is None else seed,
                             self.pool_size, self.weights, self.objectness_ratio,
                             self.online_steps, self.online_lr,
                             initial.module if initial is not None else None,
                             self.cross_share)


def check_rater_id(rater_id: str, simulated: bool) -> str:
    """Simulated raters are ``sim_*``; humans may not use that prefix; no control characters
    (:func:`~.csvfiles.rater_problem`)."""
    if problem := rater_problem(rater_id):
        raise CollectError(problem)
    if simulated:
        return check_sim_rater_id(rater_id)
    if rater_id.startswith(SIM_PREFIX):
        raise CollectError(f"rater id {rater_id!r}: the prefix {SIM_PREFIX!r} is reserved for "
                           "simulated raters")
    return rater_id


def start_session(data: DataDir, cache: FeatureCache, rater_id: str, options: CollectOptions,
                  initial: Head | None = None, rater: SimulatedRater | None = None
                  ) -> Session:
    """A session on the split's images (only those ``rater`` has labels for, when
    simulating), with the options' sampler, optionally replaying another rater's pairs."""
    check_rater_id(rater_id, rater is not None)
    data.check_preprocessing(cache.settings.mode, cache.settings.input_size)
    images = split_images(data, options.split)
    if rater is not None:
        images = [image for image in images if image in rater.graspable]
        if not images:
            raise CollectError(f"the simulated rater has labels for no {options.split!r} "
                               "image")
    features = data_features(data, cache, images)
    if rater is not None:
        for image, f in features.items():
            if rater.graspable[image].shape != f.grid:
                raise CollectError(f"{image}: labels are on a {rater.graspable[image].shape} "
                                   f"grid, features on {f.grid}")
    dim = next(iter(features.values())).tokens.shape[-1]
    if initial is not None:
        initial.check_compatible(cache.settings.spec, dim)
    sampler: Sampler = options.new_sampler(dim, initial)
    max_queries = None
    if rater is not None and options.pairs:
        max_queries = options.pairs * MAX_QUERIES_PER_ANSWER
    # The session's log, opened before the overlap rater's rows are read: it cuts off a
    # row half-written by a crash, which would otherwise fail that read.
    log = CsvAppender(data.preferences_path, PREFERENCE_COLUMNS)
    try:
        if options.overlap_from:
            replay = [as_query(p) for p in data.preferences(raters={options.overlap_from})
                      if p.on(features)]
            if not replay:
                raise CollectError(f"rater {options.overlap_from!r} has no pairs on these "
                                   f"images in {data.preferences_path}")
            sampler = OverlapSampler(sampler, replay, options.overlap,
                                     options.pairs or options.overlap, options.seed)
    except BaseException:  # a session that cannot start leaves no open log behind
        log.close()
        raise
    return Session(data, features, sampler, rater_id, options.pairs, max_queries, log)
