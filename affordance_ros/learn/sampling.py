"""Which pair of patches a rater sees next (paper 3.4): active selection and its baseline.

The active sampler restricts candidates to object patches (CLS->patch attention above a
threshold, :func:`objectness_mask`), picks one of three regimes over the current score of
the online head (high vs high, high vs mid, high vs background) by the regime weights,
draws a pool of that regime's pairs and shows the pair whose outcome the head is least
sure of: ``p_ij = sigmoid(g(z_i) - g(z_j))``,
``u_ij = 1 - 2|p_ij - 0.5|``. After each answer :class:`OnlineHead` takes a few
Bradley-Terry steps on every answer so far. :class:`RandomSampler` draws uniform pairs over
the whole image, the learning-curve baseline; :class:`OverlapSampler` mixes in pairs another
rater answered, for inter-rater agreement. All draws come from seeded generators: the same
inputs give the same queries.

Both samplers visit images in the same seeded shuffled cycle (every image gets its share of
queries), so a learning curve compares pair selection only. A ``cross_share`` of the queries
are cross-image pairs: patch i on the cycle's image, patch j on another image drawn
uniformly (objects without the affordance included), so the head learns to rank one
object's patches against another's, which pairs within one image never ask (a cut head
scoring a mug's rim as high as a knife's blade). The active sampler draws them between the
two images' high patches, the patches each image's scores would put on top, and keeps the
most uncertain by the same formula.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from ..errors import AffordanceError
from .records import Pair, PatchPair, unordered_pair

if TYPE_CHECKING:   # torch loads only with an online head: `affordance --help` stays fast
    from ..core.backbone import Features
    from ..core.head import ScoringHead

REGIMES = ("hh", "hm", "hb")
#: The regime label of an active cross-image pair (high patches of two images).
CROSS_REGIME = "cross"
SAMPLERS = ("active", "random")
#: Chances of high-vs-high, high-vs-mid, high-vs-background per query. Background carries
#: most: pairs only among object patches leave the background unranked (held-out AUROC about
#: 0.65 against 0.88 for whole-image pairs, issue 3); hh/hm pairs refine the ranking on the
#: object. Chosen on a UMD-i learning curve (see ActiveSampler) over (0.25, 0.25, 0.5) and
#: (0.5, 0.25, 0.25); the lead tunes it on the full curve.
DEFAULT_REGIME_WEIGHTS = (0.2, 0.2, 0.6)
DEFAULT_POOL_SIZE = 300
DEFAULT_OBJECTNESS_RATIO = 1.0
DEFAULT_HIGH_FRACTION = 1 / 3
DEFAULT_ONLINE_STEPS = 5
DEFAULT_ONLINE_LR = 1e-3
MIN_MASK_PATCHES = 2
#: The share of queries that are cross-image pairs (``collect --cross-image``). 0 by
#: default, as in the paper: cross-image pairs raise a task head's pooled AUROC where some
#: objects lack the affordance (``bench/task_heads.py``), but the pairs they take from within
#: each image lowered the graspable head's per-image pixel metrics on UMD-i
#: (docs/workflow.md, task heads).
DEFAULT_CROSS_SHARE = 0.0
#: Rows and columns of a grid stay below this (cell codes of :func:`_cell_pair_codes`).
CELL_CODE = 4096


class SamplingError(AffordanceError, ValueError):
    """Sampler settings or inputs that cannot produce a pair."""


@dataclass(frozen=True)
class Query(PatchPair):
    """One pair to show: patch i (red, "1") of ``image_path`` and patch j (blue, "2") of
    ``image_path_j``, empty for the same image (a ``image_path_j`` equal to ``image_path``
    becomes empty).

    The uncertainties are NaN where the sampler has no score (random pairs, replays)."""

    image_path: str
    row_i: int
    col_i: int
    row_j: int
    col_j: int
    pair_uncertainty: float
    pool_mean_uncertainty: float
    regime: str = ""
    image_path_j: str = ""

    def __post_init__(self) -> None:
        self._same_image_is_empty()


# -- formulas --------------------------------------------------------------------------------
def objectness_mask(objectness: np.ndarray, ratio: float = DEFAULT_OBJECTNESS_RATIO
                    ) -> np.ndarray:
    """Object patches: CLS->patch attention above ``ratio`` x the image's mean attention.

    The mean is the attention every patch would get if the class token looked nowhere in
    particular, so "above the mean" needs no per-backbone or per-image tuning; on the UMD-i
    dev images it matched the object masks better than the median, the quartiles or half the
    mean did.
    At least ``MIN_MASK_PATCHES`` patches (the most attended) are always kept.
    """
    check_ratio(ratio)
    mask = objectness > ratio * float(objectness.mean())
    if mask.sum() < MIN_MASK_PATCHES:
        top = np.argsort(objectness, axis=None, kind="stable")[-MIN_MASK_PATCHES:]
        mask = mask.copy()
        mask.flat[top] = True
    return mask


def check_ratio(ratio: float) -> float:
    if not (math.isfinite(ratio) and ratio > 0):
        raise SamplingError(f"objectness ratio must be a positive number, got {ratio}")
    return float(ratio)


def check_pool_size(pool_size: int) -> int:
    if pool_size < 1:
        raise SamplingError(f"pool size must be at least 1, got {pool_size}")
    return int(pool_size)


def check_online(steps: int, lr: float) -> None:
    """The online head's settings: at least one step per answer, a positive rate."""
    if steps < 1 or not (math.isfinite(lr) and lr > 0):
        raise SamplingError(f"online head needs steps >= 1 and lr > 0, got {steps}, {lr}")


def check_high_fraction(high_fraction: float) -> float:
    if not 0 < high_fraction <= 1:
        raise SamplingError(f"high fraction must be in (0, 1], got {high_fraction}")
    return float(high_fraction)


def pair_probability(score_i: np.ndarray, score_j: np.ndarray) -> np.ndarray:
    """Bradley-Terry probability that patch i is judged more graspable than patch j."""
    return 1.0 / (1.0 + np.exp(-(np.asarray(score_i, float) - np.asarray(score_j, float))))


def pair_uncertainty(score_i: np.ndarray, score_j: np.ndarray) -> np.ndarray:
    """``1 - 2|p_ij - 0.5|``: 1 for a coin flip, 0 for a certain outcome."""
    return 1.0 - 2.0 * np.abs(pair_probability(score_i, score_j) - 0.5)


def regime_patches(scores: np.ndarray, mask: np.ndarray,
                   high_fraction: float = DEFAULT_HIGH_FRACTION
                   ) -> dict[str, np.ndarray]:
    """Flat patch indices of ``high`` (the top ``high_fraction`` of object patches by score,
    at least one), ``mid`` (the other object patches) and ``background`` (outside the mask)."""
    check_high_fraction(high_fraction)
    flat_scores = scores.ravel()
    objects = np.flatnonzero(mask.ravel())
    ranked = objects[np.argsort(-flat_scores[objects], kind="stable")]
    n_high = max(1, math.ceil(high_fraction * ranked.size))
    return {"high": np.sort(ranked[:n_high]), "mid": np.sort(ranked[n_high:]),
            "background": np.flatnonzero(~mask.ravel())}


def check_cross_share(share: float) -> float:
    if not (math.isfinite(share) and 0 <= share <= 1):
        raise SamplingError(f"cross-image share must be in [0, 1], got {share}")
    return float(share)


def check_weights(weights: Sequence[float]) -> tuple[float, float, float]:
    """Regime weights (hh, hm, hb): three non-negative numbers, not all zero."""
    values = tuple(float(w) for w in weights)
    if len(values) != len(REGIMES) or any(not math.isfinite(w) or w < 0 for w in values) \
            or sum(values) <= 0:
        raise SamplingError(f"regime weights must be 3 non-negative numbers (hh,hm,hb) with a "
                            f"positive sum, got {list(weights)}")
    return values  # type: ignore[return-value]


def regime_probabilities(sets: Mapping[str, np.ndarray], weights: Sequence[float]
                         ) -> np.ndarray:
    """The chance of each regime (hh, hm, hb) for one image: the weights, normalised over the
    regimes the image allows (hh needs two high patches, hm a mid one, hb background); a
    regime the image lacks gives its weight to the others."""
    usable = np.array([sets["high"].size >= 2, sets["mid"].size > 0,
                       sets["background"].size > 0])
    chances = np.asarray(check_weights(weights)) * usable
    if chances.sum() <= 0:
        chances = usable.astype(float)
    return chances / chances.sum()


def draw_pool(sets: Mapping[str, np.ndarray], regime: int, size: int,
              rng: np.random.Generator) -> np.ndarray:
    """``size`` candidate pairs of one regime (index into REGIMES) as flat patch indices,
    shape (size, 2): patch i from ``high``, patch j another high patch (hh), a mid one (hm)
    or a background one (hb)."""
    check_pool_size(size)
    high = sets["high"]
    pick_i = rng.integers(0, high.size, size)
    if REGIMES[regime] == "hh":
        j = high[(pick_i + rng.integers(1, high.size, size)) % high.size]
    else:
        j = rng.choice(sets["mid" if REGIMES[regime] == "hm" else "background"], size)
    return np.stack([high[pick_i], j], axis=1)


# -- the online head -------------------------------------------------------------------------
class OnlineHead:
    """A scoring head trained while answers arrive: after each one, ``steps`` Adam steps of
    the Bradley-Terry loss on every answer so far. Only guides sampling; offline training
    starts from scratch (paper 3.3)."""

    def __init__(self, feature_dim: int, kind: str = "linear", hidden: int = 0,
                 lr: float = DEFAULT_ONLINE_LR, steps: int = DEFAULT_ONLINE_STEPS,
                 seed: int = 0, initial: ScoringHead | None = None) -> None:
        import torch

        from ..core.head import ScoringHead
        from .training import make_optimizer

        check_online(steps, lr)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.module = ScoringHead(feature_dim, kind, hidden)
        if initial is not None:
            self.module.load_state_dict(initial.state_dict())
        self.feature_dim = feature_dim
        self.steps = steps
        self.optimizer = make_optimizer(self.module, lr)
        self._z_i: list[np.ndarray] = []
        self._z_j: list[np.ndarray] = []
        self._labels: list[int] = []

    def __len__(self) -> int:
        return len(self._labels)

    def score(self, tokens: np.ndarray) -> np.ndarray:
        with _one_thread():
            return self.module.score(tokens)

    def add(self, z_i: np.ndarray, z_j: np.ndarray, label: int) -> float:
        """Record one answer (label 1 = i preferred) and train; returns the last BT loss."""
        import torch

        from .training import bt_step

        self._z_i.append(np.asarray(z_i, np.float32))
        self._z_j.append(np.asarray(z_j, np.float32))
        self._labels.append(int(label))
        z_i_all = torch.from_numpy(np.stack(self._z_i))
        z_j_all = torch.from_numpy(np.stack(self._z_j))
        labels = torch.tensor(self._labels)
        with _one_thread():
            for _ in range(self.steps):
                loss = bt_step(self.module, self.optimizer, z_i_all, z_j_all, labels)
        self.module.eval()
        return loss


@contextmanager
def _one_thread() -> Iterator[None]:
    """Run torch on one thread: the online head's matrices are tiny, and on busy cores
    thread hand-offs cost more than the arithmetic. The caller's thread count is restored."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


# -- samplers --------------------------------------------------------------------------------
class _Sampler:
    """Shared state: the seeded generator, the image cycle, the pairs already shown and the
    share of cross-image queries."""

    def __init__(self, seed: int, cross_share: float = 0.0) -> None:
        self.rng = np.random.default_rng(seed)
        self.cross_share = check_cross_share(cross_share)
        self.shown: set[Pair] = set()
        # The pairs within one image of ``shown``, as :func:`_cell_pair_codes` per image, so
        # a pool of pairs is checked in one vectorised test.
        self._shown_within: dict[str, set[int]] = {}
        self._cycle: list[str] = []

    def _partner(self, image: str, features_by_image: Mapping[str, Features]) -> str | None:
        """Patch j's image for a cross-image query (another image, uniformly), drawn with
        chance :attr:`cross_share`; None: a pair within ``image``. Without a cross share
        the generator is left untouched, so the pairs are those of a sampler without it."""
        if not self.cross_share or len(features_by_image) < 2 or \
                self.rng.random() >= self.cross_share:
            return None
        others = sorted(set(features_by_image) - {image})
        return str(others[self.rng.integers(len(others))])

    def _next_image(self, features_by_image: Mapping[str, Features]) -> str:
        if not features_by_image:
            raise SamplingError("no images to sample pairs from")
        if not self._cycle:
            self._cycle = [str(p) for p in self.rng.permutation(sorted(features_by_image))]
        image = self._cycle.pop()
        return image if image in features_by_image else self._next_image(features_by_image)

    def mark_shown(self, query: Query) -> None:
        self.shown.add(query.unordered_pair)
        if not query.image_path_j:
            code = _cell_pair_codes(np.array([[query.row_i, query.col_i]]),
                                    np.array([[query.row_j, query.col_j]]))
            self._shown_within.setdefault(query.image_path, set()).add(int(code[0]))

    def fresh_within(self, image: str, pairs: np.ndarray, cols: int) -> np.ndarray:
        """Per pair (a, b) of flat cell indices of ``image``: not shown yet."""
        shown = self._shown_within.get(image)
        if not shown:
            return np.ones(len(pairs), bool)
        codes = _cell_pair_codes(np.stack(np.divmod(pairs[:, 0], cols), -1),
                                 np.stack(np.divmod(pairs[:, 1], cols), -1))
        return ~np.isin(codes, np.fromiter(shown, np.int64, len(shown)))

    def observe(self, query: Query, label: int, features_by_image: Mapping[str, Features]
                ) -> None:
        """An answer to ``query`` (label 1 = patch i preferred); the base learns nothing."""
        self.mark_shown(query)

    def score_pair(self, query: Query, features_by_image: Mapping[str, Features]) -> float:
        """The uncertainty of a pair under the sampler's current scores (NaN: none)."""
        return math.nan

    def replayed(self, query: Query, features_by_image: Mapping[str, Features]
                 ) -> Query | None:
        """A pair another rater answered, as this sampler shows it (scored by its current
        head, marked shown); None when one of its images is not sampled here or the pair
        was shown already."""
        if not query.on(features_by_image) or query.unordered_pair in self.shown:
            return None
        replay = replace(query, pair_uncertainty=self.score_pair(query, features_by_image),
                         pool_mean_uncertainty=math.nan, regime="replay")
        self.mark_shown(replay)
        return replay


class RandomSampler(_Sampler):
    """Uniform random pairs of distinct patches over the whole image (the baseline); a
    cross-image pair takes one patch of each image, uniformly."""

    def __init__(self, seed: int = 0, attempts: int = 100, cross_share: float = 0.0) -> None:
        super().__init__(seed, cross_share)
        self.attempts = attempts

    def next_pair(self, features_by_image: Mapping[str, Features]) -> Query:
        image = self._next_image(features_by_image)
        rows, cols = features_by_image[image].grid
        n = rows * cols
        if n < 2:
            raise SamplingError(f"{image}: a {rows}x{cols} grid has no pair of patches")
        partner = self._partner(image, features_by_image)
        cols_j = cols if partner is None else features_by_image[partner].grid[1]
        n_j = n if partner is None else cols_j * features_by_image[partner].grid[0]
        for _ in range(self.attempts):
            if partner is None:
                i, j = self.rng.choice(n, 2, replace=False)
            else:
                i, j = self.rng.integers(n), self.rng.integers(n_j)
            query = Query(image, int(i // cols), int(i % cols), int(j // cols_j),
                          int(j % cols_j), math.nan, math.nan, "random", partner or "")
            if query.unordered_pair not in self.shown:
                break
        self.mark_shown(query)
        return query


class ActiveSampler(_Sampler):
    """The paper's sampler: per query a regime drawn by the weights, then the most uncertain
    of a pool of that regime's pairs.

    Drawing the regime first makes the weights the mix of pairs SHOWN. Pooling all regimes
    and taking the most uncertain lets high-vs-high pairs (close scores by construction) win
    most queries whatever the weights, and on UMD-i it learned no faster than regime-first
    sampling; ``bench/tune_head.py regimes`` compares the mixes, pool sizes and online
    settings (docs/benchmarks.md), and none beat the defaults.
    """

    def __init__(self, head: OnlineHead, pool_size: int = DEFAULT_POOL_SIZE,
                 weights: Sequence[float] = DEFAULT_REGIME_WEIGHTS,
                 objectness_ratio: float = DEFAULT_OBJECTNESS_RATIO,
                 high_fraction: float = DEFAULT_HIGH_FRACTION, seed: int = 0,
                 cross_share: float = 0.0) -> None:
        super().__init__(seed, cross_share)
        self.head = head
        self.pool_size = check_pool_size(pool_size)
        self.weights = check_weights(weights)
        self.objectness_ratio = check_ratio(objectness_ratio)
        self.high_fraction = check_high_fraction(high_fraction)

    def next_pair(self, features_by_image: Mapping[str, Features]) -> Query:
        """The most uncertain pool pair not shown before, its patches in random order on
        screen. A regime whose pool holds only pairs already shown (a small object has few
        high-vs-high pairs) hands over to the next possible regime; if all do, the most
        uncertain pair of the drawn regime is shown again. A cross-image query whose pool
        holds only pairs already shown becomes a query within the image."""
        image = self._next_image(features_by_image)
        partner = self._partner(image, features_by_image)
        if partner is not None:
            query = self._cross_pair(image, partner, features_by_image)
            if query is not None:
                self.mark_shown(query)
                return query
        features = features_by_image[image]
        cols = features.grid[1]
        scores, sets = self._regime_sets(features)
        flat = scores.ravel()
        chances = regime_probabilities(sets, self.weights)
        drawn = int(self.rng.choice(len(REGIMES), p=chances))
        order = [drawn] + [r for r in np.argsort(-chances, kind="stable") if r != drawn]
        pools = []
        for regime in [r for r in order if chances[r] > 0]:
            pairs = draw_pool(sets, regime, self.pool_size, self.rng)
            fresh = self.fresh_within(image, pairs, cols)
            pools.append((regime, pairs, fresh))
            if fresh.any():
                break
        regime, pairs, fresh = pools[-1] if pools[-1][2].any() else pools[0]
        uncertainty = pair_uncertainty(flat[pairs[:, 0]], flat[pairs[:, 1]])
        candidates = np.flatnonzero(fresh) if fresh.any() else np.arange(len(pairs))
        best = candidates[np.argmax(uncertainty[candidates])]
        i, j = pairs[best]
        if self.rng.random() < 0.5:
            i, j = j, i
        query = Query(image, int(i // cols), int(i % cols), int(j // cols), int(j % cols),
                      float(uncertainty[best]), float(uncertainty.mean()), REGIMES[regime])
        self.mark_shown(query)
        return query

    def _regime_sets(self, features: Features) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """An image's current scores and its high / mid / background patches."""
        scores = self.head.score(features.tokens)
        mask = objectness_mask(features.objectness, self.objectness_ratio)
        return scores, regime_patches(scores, mask, self.high_fraction)

    def _cross_pair(self, image: str, partner: str,
                    features_by_image: Mapping[str, Features]) -> Query | None:
        """The most uncertain of a pool of (high patch of ``image``, high patch of
        ``partner``) pairs not shown before, in random order on screen; None when the pool
        holds none."""
        scores_a, sets_a = self._regime_sets(features_by_image[image])
        scores_b, sets_b = self._regime_sets(features_by_image[partner])
        cols_a, cols_b = features_by_image[image].grid[1], features_by_image[partner].grid[1]
        pairs = np.stack([self.rng.choice(sets_a["high"], self.pool_size),
                          self.rng.choice(sets_b["high"], self.pool_size)], axis=1)
        fresh = np.array([unordered_pair(image, divmod(int(a), cols_a), partner,
                                         divmod(int(b), cols_b)) not in self.shown
                          for a, b in pairs])
        if not fresh.any():
            return None
        uncertainty = pair_uncertainty(scores_a.ravel()[pairs[:, 0]],
                                       scores_b.ravel()[pairs[:, 1]])
        candidates = np.flatnonzero(fresh)
        best = candidates[np.argmax(uncertainty[candidates])]
        ends = [(image, *divmod(int(pairs[best, 0]), cols_a)),
                (partner, *divmod(int(pairs[best, 1]), cols_b))]
        if self.rng.random() < 0.5:
            ends.reverse()
        (image_i, row_i, col_i), (image_j, row_j, col_j) = ends
        return Query(image_i, row_i, col_i, row_j, col_j, float(uncertainty[best]),
                     float(uncertainty.mean()), CROSS_REGIME, image_j)

    def observe(self, query: Query, label: int, features_by_image: Mapping[str, Features]
                ) -> None:
        super().observe(query, label, features_by_image)
        self.head.add(*query.tokens(features_by_image), label)

    def score_pair(self, query: Query, features_by_image: Mapping[str, Features]) -> float:
        s_i, s_j = self.head.score(np.stack(query.tokens(features_by_image)))
        return float(pair_uncertainty(s_i, s_j))


class OverlapSampler:
    """Another sampler with ``count`` of ``replay`` (pairs another rater answered) spread
    evenly over the first ``total`` queries, so two raters share about ``count`` pairs."""

    def __init__(self, base: _Sampler, replay: Sequence[Query], count: int, total: int,
                 seed: int = 0) -> None:
        if count < 0 or total < 1:
            raise SamplingError(f"overlap needs count >= 0 and total >= 1, got {count}, {total}")
        self.base = base
        order = np.random.default_rng(seed).permutation(len(replay))
        self.replay = [replay[k] for k in order[:count]]
        self.count = min(count, total)
        self.total = total
        self.issued = 0

    def next_pair(self, features_by_image: Mapping[str, Features]) -> Query:
        q = self.issued
        self.issued += 1
        due = (q + 1) * self.count // self.total > q * self.count // self.total
        while due and self.replay:
            query = self.base.replayed(self.replay.pop(0), features_by_image)
            if query is not None:
                return query
        return self.base.next_pair(features_by_image)

    def observe(self, query: Query, label: int, features_by_image: Mapping[str, Features]
                ) -> None:
        self.base.observe(query, label, features_by_image)


Sampler = RandomSampler | ActiveSampler | OverlapSampler


def _cell_pair_codes(cell_i: np.ndarray, cell_j: np.ndarray) -> np.ndarray:
    """One int64 per pair of (row, col) cells of one image, the same whichever comes first
    (the cells sorted by (row, col), as :func:`.records.unordered_pair` sorts them)."""
    code_i = cell_i[:, 0].astype(np.int64) * CELL_CODE + cell_i[:, 1]
    code_j = cell_j[:, 0].astype(np.int64) * CELL_CODE + cell_j[:, 1]
    return np.minimum(code_i, code_j) * CELL_CODE ** 2 + np.maximum(code_i, code_j)


def build_sampler(kind: str, feature_dim: int, seed: int = 0,
                  pool_size: int = DEFAULT_POOL_SIZE,
                  weights: Sequence[float] = DEFAULT_REGIME_WEIGHTS,
                  objectness_ratio: float = DEFAULT_OBJECTNESS_RATIO,
                  online_steps: int = DEFAULT_ONLINE_STEPS, online_lr: float = DEFAULT_ONLINE_LR,
                  initial: ScoringHead | None = None, cross_share: float = 0.0
                  ) -> ActiveSampler | RandomSampler:
    """An ``active`` sampler (with a fresh linear online head, or one starting from
    ``initial``) or a ``random`` one, seeded, with ``cross_share`` of cross-image pairs."""
    if kind == "random":
        return RandomSampler(seed, cross_share=cross_share)
    if kind != "active":
        raise SamplingError(f"sampler must be one of {SAMPLERS}, got {kind!r}")
    if initial is not None and initial.input_dim != initial.feature_dim:
        raise SamplingError(f"the online head scores the token alone; a {initial.kind} head "
                            "(token and context inputs) cannot start it: give a linear or "
                            "mlp head")
    kind_, hidden = (initial.kind, initial.hidden) if initial is not None else ("linear", 0)
    head = OnlineHead(feature_dim, kind_, hidden, online_lr, online_steps, seed, initial)
    return ActiveSampler(head, pool_size, weights, objectness_ratio, seed=seed,
                         cross_share=cross_share)
