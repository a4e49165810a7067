"""Tests for affordance_ros.learn.simulated_rater: the answers from graspable grids, the flip
rate, the grids from painted labels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from affordance_ros.learn.records import PatchLabel
from affordance_ros.learn.sampling import Query
from affordance_ros.learn.simulated_rater import RaterError, SimulatedRater, graspable_grids


def test_rater_skips_ties_and_unlabelled_patches():
    grid = np.array([[1.0, 0.0, np.nan], [0.5, 1.0, 0.0]])
    rater = SimulatedRater({"images/a_01_view0.png": grid})

    def ask(i, j, image="images/a_01_view0.png"):
        return rater.answer(Query(image, *i, *j, math.nan, math.nan))

    assert ask((0, 0), (0, 1)) == 1
    assert ask((0, 1), (0, 0)) == 2
    assert ask((1, 0), (0, 0)) == 2          # more graspable area wins (fractional grid)
    assert ask((0, 0), (1, 1)) == "skip"     # tie
    assert ask((0, 1), (1, 2)) == "skip"     # tie at zero
    assert ask((0, 2), (0, 0)) == "skip"     # unlabelled
    assert ask((0, 0), (0, 1), "images/b_01_view0.png") == "skip"
    assert (rater.answered, rater.skipped) == (3, 4)


def test_rater_flip_rate_matches_p():
    grid = np.array([[1.0, 0.0]])
    rater = SimulatedRater({"images/a_01_view0.png": grid}, flip=0.2, seed=4)
    query = Query("images/a_01_view0.png", 0, 0, 0, 1, math.nan, math.nan)
    answers = np.array([rater.answer(query) for _ in range(5000)])
    assert set(answers.tolist()) == {1, 2}
    assert np.mean(answers == 2) == pytest.approx(0.2, abs=0.02)
    assert rater.flipped == int(np.sum(answers == 2))


@pytest.mark.parametrize("flip", [-0.1, 1.5, math.nan])
def test_rater_flip_must_be_a_probability(flip):
    with pytest.raises(RaterError, match="flip probability"):
        SimulatedRater({"images/a_01_view0.png": np.ones((2, 2))}, flip=flip)


def test_graspable_grids_are_the_share_of_painters():
    labels = [PatchLabel("images/a_01_view0.png", "a_01", "train", 0, 0, 1, "x"),
              PatchLabel("images/a_01_view0.png", "a_01", "train", 0, 0, 0, "y"),
              PatchLabel("images/a_01_view0.png", "a_01", "train", 0, 1, 1, "x")]
    grid = graspable_grids(labels, (1, 3))["images/a_01_view0.png"]
    assert grid[0, :2].tolist() == [0.5, 1.0] and math.isnan(grid[0, 2])


def test_rater_answers_a_cross_image_pair_from_both_grids():
    knife, mug = "images/knife_01_view0.png", "images/mug_01_view0.png"
    rater = SimulatedRater({knife: np.array([[1.0, 0.0]]), mug: np.array([[0.0, np.nan]])})

    def ask(i, j, image_j):
        return rater.answer(Query(knife, *i, *j, math.nan, math.nan, "", image_j))

    assert ask((0, 0), (0, 0), mug) == 1          # the knife's patch over the mug's
    assert ask((0, 1), (0, 0), mug) == "skip"     # 0 against 0: a tie
    assert ask((0, 0), (0, 1), mug) == "skip"     # the mug's patch is unlabelled
    assert ask((0, 0), (0, 0), "images/cup_01_view0.png") == "skip"   # no grid for j
    assert ask((0, 1), (0, 0), "") == 2           # within the knife image, as before
