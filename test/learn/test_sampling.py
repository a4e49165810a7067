"""Active pair selection: objectness mask, regimes, uncertainty, online head, samplers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from affordance_ros.core.backbone import Features
from affordance_ros.core.geometry import plan_geometry
from affordance_ros.learn import sampling
from affordance_ros.learn.sampling import (
    ActiveSampler,
    OnlineHead,
    OverlapSampler,
    Query,
    RandomSampler,
    SamplingError,
    draw_pool,
    objectness_mask,
    pair_probability,
    pair_uncertainty,
    regime_patches,
    regime_probabilities,
)

DIM = 8


def synthetic_features(rng: np.random.Generator, rows: int = 8, cols: int = 8,
                       objectness: np.ndarray | None = None) -> Features:
    """Random tokens on a rows x cols grid; objectness high on a central block by default."""
    tokens = rng.normal(size=(rows, cols, DIM)).astype(np.float32)
    if objectness is None:
        objectness = np.full((rows, cols), 0.01, np.float32)
        objectness[2:5, 2:6] = 0.1
    geo = plan_geometry(rows * 14, cols * 14, "full", rows * 14)
    return Features(tokens, objectness, np.linalg.norm(tokens, axis=-1), geo)


def first_coordinate_head(scale: float = 1.0) -> OnlineHead:
    """An online head whose score is ``scale`` x the token's first coordinate."""
    head = OnlineHead(DIM, seed=0)
    with torch.no_grad():
        head.module.net.weight.zero_()
        head.module.net.weight[0, 0] = scale
        head.module.net.bias.zero_()
    return head


def test_objectness_mask_is_attention_above_mean():
    att = np.array([[0.0, 0.1, 0.2], [0.3, 0.4, 1.0]])   # mean 1/3
    assert objectness_mask(att).tolist() == [[False, False, False], [False, True, True]]
    assert objectness_mask(att, ratio=0.5).sum() == 4      # above 1/6
    assert objectness_mask(att, ratio=2.0).sum() == 2      # only 1.0 is above 2/3: top-2 kept


def test_objectness_mask_keeps_two_patches_when_flat():
    mask = objectness_mask(np.full((4, 4), 0.25))
    assert mask.sum() == sampling.MIN_MASK_PATCHES


@pytest.mark.parametrize("ratio", [0.0, -1.0, math.nan])
def test_objectness_ratio_must_be_positive(ratio):
    with pytest.raises(SamplingError, match="objectness ratio"):
        objectness_mask(np.ones((2, 2)), ratio)


def test_uncertainty_hand_values():
    assert pair_probability(0.0, 0.0) == pytest.approx(0.5)
    assert pair_uncertainty(0.0, 0.0) == pytest.approx(1.0)
    assert pair_probability(math.log(3), 0.0) == pytest.approx(0.75)
    assert pair_uncertainty(math.log(3), 0.0) == pytest.approx(0.5)
    assert pair_uncertainty(0.0, math.log(3)) == pytest.approx(0.5)
    assert pair_uncertainty(2.0, 1.0) == pytest.approx(1 - 2 * abs(1 / (1 + math.exp(-1)) - .5))
    assert pair_uncertainty(40.0, 0.0) == pytest.approx(0.0, abs=1e-12)


def test_regime_patches_partition_by_score():
    scores = np.arange(12, dtype=float).reshape(3, 4)        # flat index = score
    mask = np.zeros((3, 4), bool)
    mask.flat[[1, 3, 5, 7, 9, 11]] = True                   # six object patches
    sets = regime_patches(scores, mask, high_fraction=1 / 3)
    assert sets["high"].tolist() == [9, 11]                  # top third of object patches
    assert sets["mid"].tolist() == [1, 3, 5, 7]
    assert sets["background"].tolist() == [0, 2, 4, 6, 8, 10]


def test_each_regime_satisfies_its_definition(rng):
    scores = rng.normal(size=(8, 8))
    mask = np.zeros((8, 8), bool)
    mask[2:6, 2:6] = True
    sets = regime_patches(scores, mask)
    high = set(sets["high"].tolist())
    partner = {0: high, 1: set(sets["mid"].tolist()), 2: set(sets["background"].tolist())}
    for regime in range(3):
        pairs = draw_pool(sets, regime, 300, rng)
        assert pairs.shape == (300, 2)
        for i, j in pairs.tolist():
            assert i in high and j in partner[regime] and i != j
        assert len(set(pairs[:, 1].tolist())) == len(partner[regime])   # all partners drawn


def test_regime_weights_set_the_mix_of_shown_pairs(rng):
    objectness = np.zeros((8, 8), np.float32)
    objectness[:4] = 1                                          # 32 object patches
    features = {f"images/a_0{k}_view0.png": synthetic_features(rng, objectness=objectness)
                for k in range(5)}
    sampler = ActiveSampler(first_coordinate_head(), pool_size=50, weights=(0.2, 0.2, 0.6))
    regimes = [sampler.next_pair(features).regime for _ in range(500)]
    shares = [regimes.count(r) / 500 for r in sampling.REGIMES]
    assert shares == pytest.approx([0.2, 0.2, 0.6], abs=0.05)
    only_hb = ActiveSampler(first_coordinate_head(), pool_size=20, weights=(0, 0, 1))
    assert {only_hb.next_pair(features).regime for _ in range(50)} == {"hb"}


def test_missing_regime_gives_its_weight_away(rng):
    scores = rng.normal(size=(4, 4))
    everything = regime_patches(scores, np.ones((4, 4), bool))     # no background
    assert regime_probabilities(everything, (0.2, 0.2, 0.6)) == pytest.approx([0.5, 0.5, 0])
    assert regime_probabilities(everything, (0, 0, 1)) == pytest.approx([0.5, 0.5, 0])
    two = np.zeros((4, 4), bool)
    two.flat[[0, 1]] = True                                           # one high, one mid
    assert regime_probabilities(regime_patches(scores, two), (1, 1, 1)) == \
        pytest.approx([0, 0.5, 0.5])


@pytest.mark.parametrize("weights", [(1, 1), (-1, 1, 1), (0, 0, 0), (1, math.inf, 1)])
def test_bad_regime_weights(weights):
    sets = regime_patches(np.zeros((2, 2)), np.ones((2, 2), bool))
    with pytest.raises(SamplingError, match="regime weights"):
        regime_probabilities(sets, weights)
    with pytest.raises(SamplingError, match="regime weights"):
        ActiveSampler(first_coordinate_head(), weights=weights)


def test_active_sampler_shows_most_uncertain_pool_pair(rng, monkeypatch):
    features = {"images/a_01_view0.png": synthetic_features(rng)}
    pools = []

    def recording_draw_pool(*args, **kwargs):
        pool = draw_pool(*args, **kwargs)
        pools.append(pool)
        return pool

    monkeypatch.setattr(sampling, "draw_pool", recording_draw_pool)
    sampler = ActiveSampler(first_coordinate_head(), pool_size=50, seed=3)
    query = sampler.next_pair(features)
    pairs = pools[0]
    flat = features["images/a_01_view0.png"].tokens[..., 0].ravel()
    u = pair_uncertainty(flat[pairs[:, 0]], flat[pairs[:, 1]])
    assert query.pair_uncertainty == pytest.approx(u.max(), rel=1e-5)
    assert query.pool_mean_uncertainty == pytest.approx(u.mean(), rel=1e-5)
    best = pairs[np.argmax(u)]
    shown = {query.row_i * 8 + query.col_i, query.row_j * 8 + query.col_j}
    assert shown == set(best.tolist())
    assert query.regime in sampling.REGIMES


def test_active_sampler_never_repeats_a_pair_and_shuffles_sides(rng):
    features = {"images/a_01_view0.png": synthetic_features(rng),
                "images/b_01_view0.png": synthetic_features(rng)}
    sampler = ActiveSampler(first_coordinate_head(), pool_size=300, seed=0)
    queries = [sampler.next_pair(features) for _ in range(60)]
    assert len({q.unordered_pair for q in queries}) == 60      # 6 hh pairs per image: used up
    assert {q.regime for q in queries} == set(sampling.REGIMES)
    assert {q.image_path for q in queries} == set(features)
    scores = {k: f.tokens[..., 0] for k, f in features.items()}
    i_higher = [scores[q.image_path][q.row_i, q.col_i] > scores[q.image_path][q.row_j, q.col_j]
                for q in queries]
    assert 10 < sum(i_higher) < 50                           # the high patch is not always "1"


def test_samplers_are_deterministic(rng):
    features = {"images/a_01_view0.png": synthetic_features(rng)}

    def run(kind, seed):
        sampler = sampling.build_sampler(kind, DIM, seed=seed)
        out = []
        for _ in range(8):
            query = sampler.next_pair(features)
            sampler.observe(query, 1, features)
            out.append(query)
        return out

    for kind in sampling.SAMPLERS:
        assert run(kind, 5) == run(kind, 5)
        assert run(kind, 5) != run(kind, 6)


def test_online_head_moves_towards_answers(rng):
    truth = rng.normal(size=DIM)
    z = rng.normal(size=(300, 2, DIM)).astype(np.float32)
    labels = (z[:, 0] @ truth > z[:, 1] @ truth).astype(int)
    head = OnlineHead(DIM, steps=5, lr=1e-2, seed=0)

    def accuracy():
        margin = head.score(z[:, 0]) - head.score(z[:, 1])
        return float(np.mean((margin > 0) == labels))

    before = accuracy()
    losses = [head.add(z[k, 0], z[k, 1], labels[k]) for k in range(len(z))]
    assert len(head) == len(z)
    assert accuracy() > 0.9 > before
    assert losses[-1] < math.log(2)


def test_online_head_update_raises_the_preferred_patch(rng):
    head = OnlineHead(DIM, seed=1)
    z_i, z_j = rng.normal(size=(2, DIM)).astype(np.float32)
    gap = float(head.score(z_i[None])[0] - head.score(z_j[None])[0])
    head.add(z_i, z_j, 1)
    assert float(head.score(z_i[None])[0] - head.score(z_j[None])[0]) > gap


def test_active_sampler_observe_trains_its_head(rng):
    features = {"images/a_01_view0.png": synthetic_features(rng)}
    head = OnlineHead(DIM, seed=0)
    sampler = ActiveSampler(head, pool_size=20, seed=0)
    query = sampler.next_pair(features)
    sampler.observe(query, 0, features)
    assert len(head) == 1


def test_random_sampler_covers_the_whole_image(rng):
    features = {"images/a_01_view0.png": synthetic_features(rng)}
    sampler = RandomSampler(seed=0)
    queries = [sampler.next_pair(features) for _ in range(1000)]
    seen = np.zeros((8, 8), int)
    for q in queries:
        assert (q.row_i, q.col_i) != (q.row_j, q.col_j)
        assert math.isnan(q.pair_uncertainty) and q.regime == "random"
        seen[q.row_i, q.col_i] += 1
        seen[q.row_j, q.col_j] += 1
    assert (seen > 0).all()                                   # background included
    assert len({q.unordered_pair for q in queries}) == 1000   # 2016 pairs: none repeated


def test_overlap_sampler_replays_count_pairs_spread_evenly(rng):
    image = "images/a_01_view0.png"
    features = {image: synthetic_features(rng)}
    replay = [Query(image, 0, k, 7, k, math.nan, math.nan) for k in range(8)]
    sampler = OverlapSampler(RandomSampler(seed=1), replay, count=5, total=20, seed=0)
    queries = [sampler.next_pair(features) for _ in range(20)]
    positions = [n for n, q in enumerate(queries) if q.regime == "replay"]
    assert len(positions) == 5
    assert np.diff(positions).tolist() == [4, 4, 4, 4]
    assert {q.unordered_pair for q in queries if q.regime == "replay"} <= \
        {q.unordered_pair for q in replay}


def test_overlap_replay_gets_the_active_heads_uncertainty(rng):
    image = "images/a_01_view0.png"
    features = {image: synthetic_features(rng)}
    replay = [Query(image, 0, 0, 7, 7, math.nan, math.nan)]
    base = ActiveSampler(first_coordinate_head(), pool_size=10, seed=0)
    query = OverlapSampler(base, replay, count=1, total=1).next_pair(features)
    tokens = features[image].tokens
    assert query.regime == "replay"
    assert query.pair_uncertainty == pytest.approx(
        float(pair_uncertainty(tokens[0, 0, 0], tokens[7, 7, 0])), rel=1e-5)
    assert query.unordered_pair in base.shown


def test_sampler_settings_are_checked():
    with pytest.raises(SamplingError, match="sampler"):
        sampling.build_sampler("greedy", DIM)
    with pytest.raises(SamplingError, match="pool size"):
        sampling.build_sampler("active", DIM, pool_size=0)
    with pytest.raises(SamplingError, match="no images"):
        RandomSampler().next_pair({})


# -- cross-image pairs -----------------------------------------------------------------------
def three_images(rng: np.random.Generator) -> dict[str, Features]:
    """Three images whose object is a 6x6 block: 12 high patches each."""
    objectness = np.full((8, 8), 0.01, np.float32)
    objectness[1:7, 1:7] = 0.1
    return {f"images/{name}_01_view0.png": synthetic_features(rng, objectness=objectness)
            for name in ("a", "b", "c")}


@pytest.mark.parametrize("kind", sampling.SAMPLERS)
def test_samplers_draw_the_cross_image_share_and_never_repeat_a_pair(rng, kind):
    features = three_images(rng)
    sampler = sampling.build_sampler(kind, DIM, seed=0, cross_share=0.3)
    queries = [sampler.next_pair(features) for _ in range(400)]
    crossing = [q for q in queries if q.image_j != q.image_path]
    assert 0.25 < len(crossing) / len(queries) < 0.35
    assert len({q.unordered_pair for q in queries}) == len(queries)
    assert {q.image_path for q in crossing} == {q.image_j for q in crossing} == set(features)
    assert all(q.image_path_j == "" for q in queries if q not in crossing)
    if kind == "active":
        assert {q.regime for q in crossing} == {sampling.CROSS_REGIME}


#: The random sampler's first 12 pairs on three_images, seed 3, printed by the code before
#: cross-image pairs (e4cef45): pure numpy draws, so the same on any machine.
RANDOM_PAIRS_BEFORE_CROSS = [
    ("a", 1, 7, 1, 3), ("b", 6, 2, 6, 7), ("c", 0, 6, 0, 2), ("c", 2, 0, 1, 2),
    ("a", 0, 2, 5, 6), ("b", 3, 4, 3, 1), ("a", 3, 3, 5, 2), ("c", 1, 2, 5, 7),
    ("b", 6, 2, 7, 4), ("a", 5, 0, 5, 4), ("c", 7, 4, 2, 2), ("b", 0, 4, 7, 6)]


def test_no_cross_share_leaves_the_pairs_as_they_were(rng):
    features = three_images(rng)
    sampler = sampling.build_sampler("random", DIM, seed=3, cross_share=0.0)
    assert [(q.image_path[7], q.row_i, q.col_i, q.row_j, q.col_j)
            for q in (sampler.next_pair(features) for _ in range(12))] == \
        RANDOM_PAIRS_BEFORE_CROSS
    # Both samplers draw the partner image in one place; without a share it leaves the
    # generator as it was, so the active sampler's stream is untouched too.
    for kind in sampling.SAMPLERS:
        sampler = sampling.build_sampler(kind, DIM, seed=3)
        state = sampler.rng.bit_generator.state
        assert sampler._partner(next(iter(features)), features) is None
        assert sampler.rng.bit_generator.state == state


def test_active_cross_pair_is_the_most_uncertain_of_two_images_high_patches(rng):
    features = three_images(rng)
    sampler = ActiveSampler(first_coordinate_head(), pool_size=50, seed=0, cross_share=1.0)
    query = sampler.next_pair(features)
    assert query.regime == sampling.CROSS_REGIME and query.image_j != query.image_path
    scores = {k: f.tokens[..., 0] for k, f in features.items()}
    s_i = scores[query.image_path][query.row_i, query.col_i]
    s_j = scores[query.image_j][query.row_j, query.col_j]
    assert query.pair_uncertainty == pytest.approx(float(pair_uncertainty(s_i, s_j)), rel=1e-5)
    for image, (row, col) in ((query.image_path, (query.row_i, query.col_i)),
                              (query.image_j, (query.row_j, query.col_j))):
        mask = objectness_mask(features[image].objectness)
        assert row * 8 + col in regime_patches(scores[image], mask)["high"]


def test_active_sampler_learns_from_a_cross_pair_with_both_images_tokens(rng):
    features = three_images(rng)
    sampler = ActiveSampler(OnlineHead(DIM, seed=0), pool_size=20, seed=0, cross_share=1.0)
    query = sampler.next_pair(features)
    before = sampler.head.score(np.stack(query.tokens(features)))
    sampler.observe(query, 1, features)
    after = sampler.head.score(np.stack(query.tokens(features)))
    assert after[0] - after[1] > before[0] - before[1]
    assert query.tokens(features)[1] is not None and np.array_equal(
        query.tokens(features)[1], features[query.image_j].tokens[query.row_j, query.col_j])


def test_overlap_replays_a_cross_image_pair_on_both_images(rng):
    features = three_images(rng)
    a, b, _ = sorted(features)
    replay = [Query(a, 0, 0, 7, 7, math.nan, math.nan, "", b)]
    base = ActiveSampler(first_coordinate_head(), pool_size=10, seed=0)
    query = OverlapSampler(base, replay, count=1, total=1).next_pair(features)
    assert (query.regime, query.image_path, query.image_j) == ("replay", a, b)
    assert query.pair_uncertainty == pytest.approx(float(pair_uncertainty(
        features[a].tokens[0, 0, 0], features[b].tokens[7, 7, 0])), rel=1e-5)
    assert base.replayed(replay[0], features) is None           # shown now
    assert base.replayed(Query(a, 0, 0, 7, 7, math.nan, math.nan, "", "images/z_01_view0.png"),
                         {a: features[a]}) is None              # patch j's image not here


def test_cross_share_is_checked():
    for bad in (-0.1, 1.5, math.nan):
        with pytest.raises(SamplingError, match="cross-image share"):
            sampling.build_sampler("random", DIM, cross_share=bad)


def test_a_context_head_cannot_start_the_online_head():
    from affordance_ros.core.head import ScoringHead
    from affordance_ros.learn.sampling import SamplingError, build_sampler

    with pytest.raises(SamplingError, match=r"a context head .* cannot start it"):
        build_sampler("active", 32, initial=ScoringHead(32, "context"))
    assert build_sampler("active", 32, initial=ScoringHead(32, "mlp", 4)).head.module.kind \
        == "mlp"
