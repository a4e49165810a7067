"""Tests for affordance_ros.learn.overlap: the counts, the per-rater seeds, the pairs answered
so far and the sampler that shows other raters' pairs first (over HTTP: test/gui/test_web.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from affordance_ros.core.backbone import Features
from affordance_ros.core.geometry import plan_geometry
from affordance_ros.learn.collect import CollectError
from affordance_ros.learn.overlap import AnsweredPairs, OverlapFirst, check_counts, rater_seed
from affordance_ros.learn.records import Preference
from affordance_ros.learn.sampling import Query, RandomSampler

IMAGE = "images/mug_01_view0.jpg"


def features(rows: int = 4, cols: int = 4) -> dict[str, Features]:
    tokens = np.random.default_rng(0).normal(size=(rows, cols, 8)).astype(np.float32)
    geo = plan_geometry(rows * 14, cols * 14, "full", rows * 14)
    return {IMAGE: Features(tokens, np.full((rows, cols), 0.1, np.float32),
                            np.linalg.norm(tokens, axis=-1), geo)}


def query(row_i: int, col_i: int, row_j: int, col_j: int) -> Query:
    return Query(IMAGE, row_i, col_i, row_j, col_j, math.nan, math.nan)


@pytest.mark.parametrize(("target", "overlap", "message"), [
    (0, 0, "--target must be at least 1, got 0"),
    (None, -1, "--overlap must be at least 0, got -1"),
])
def test_bad_counts_are_refused(target, overlap, message):
    with pytest.raises(CollectError, match=message):
        check_counts(target, overlap)
    check_counts(None, 0)
    check_counts(1, 3)


def test_each_rater_has_its_own_seed_and_keeps_it():
    assert rater_seed(0, "alice") != rater_seed(0, "bob")
    assert rater_seed(0, "alice") != rater_seed(1, "alice")
    assert rater_seed(0, "alice") == rater_seed(0, "alice")


def test_shared_counts_the_answers_to_pairs_another_rater_answered_first():
    row = Preference(IMAGE, "mug_01", 0, 0, 1, 1, 1, "bob", 0, math.nan, math.nan)
    pairs = AnsweredPairs([row])                    # the CSV's rows come first
    pairs.add("alice", query(1, 1, 0, 0))           # bob's pair, shown the other way round
    pairs.add("alice", query(2, 2, 3, 3))
    pairs.add("bob", query(2, 2, 3, 3))             # answered after alice: bob's share
    assert (pairs.shared("alice"), pairs.shared("bob"), pairs.shared("carol")) == (1, 1, 0)


def test_overlap_first_shows_other_raters_pairs_then_the_base_samplers():
    feats = features()
    pairs = AnsweredPairs([])
    pairs.add("alice", query(3, 3, 3, 2))           # the rater's own: passed over
    pairs.add("bob", query(0, 0, 1, 1))
    pairs.add("bob", query(2, 2, 0, 1))
    sampler = OverlapFirst(RandomSampler(seed=0), pairs, "alice", count=1)
    first = sampler.next_pair(feats)
    assert (first.unordered_pair, first.regime) == (query(0, 0, 1, 1).unordered_pair, "replay")
    sampler.observe(first, 1, feats)
    assert sampler.remaining == 0
    assert sampler.next_pair(feats).regime == "random"   # the count is met: the base's pairs


def test_a_replay_counts_only_once_answered_and_waits_for_new_pairs():
    feats = features()
    pairs = AnsweredPairs([])
    sampler = OverlapFirst(RandomSampler(seed=0), pairs, "alice", count=1)
    own = sampler.next_pair(feats)                  # no other rater's pair yet
    assert own.regime == "random"
    sampler.observe(own, 1, feats)
    assert sampler.remaining == 1
    pairs.add("bob", query(0, 0, 1, 1))             # answered while alice was on her own
    replay = sampler.next_pair(feats)
    assert replay.regime == "replay" and sampler.remaining == 1
    sampler.observe(replay, 0, feats)
    assert sampler.remaining == 0
