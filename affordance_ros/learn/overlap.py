"""Many raters on one data directory: the pairs answered so far, and the overlap policy
that shows a rater pairs other raters answered first (for inter-rater agreement).

``affordance serve`` (``gui/web_sessions.py``) gives each rater a :class:`~.collect.Session`
whose sampler is seeded by :func:`rater_seed` and, with ``--overlap``, wrapped in an
:class:`OverlapFirst` over the one :class:`AnsweredPairs` every session shares.
"""

from __future__ import annotations

import threading
import zlib
from collections.abc import Iterable, Mapping

from ..core.backbone import Features
from .collect import CollectError, as_query
from .records import Pair, Preference
from .sampling import ActiveSampler, Query, RandomSampler


def check_counts(target: int | None, overlap: int) -> None:
    if target is not None and target < 1:
        raise CollectError(f"--target must be at least 1, got {target}")
    if overlap < 0:
        raise CollectError(f"--overlap must be at least 0, got {overlap}")


def rater_seed(seed: int, name: str) -> int:
    """Each rater's sampler seed: raters with the same --seed still see different pairs,
    and a rater sees the same ones after a restart."""
    return zlib.crc32(f"{seed}:{name}".encode())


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
