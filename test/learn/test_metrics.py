"""Tests for affordance_ros.learn.metrics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from affordance_ros.learn.metrics import (
    auroc,
    average_ranks,
    cohen_kappa,
    mean_bt_loss,
    pairwise_accuracy,
    pixel_pick_metrics,
    raw_agreement,
    score_gap,
    top1_within,
    top_k_precision,
    within_tolerance_px,
)


def test_pairwise_accuracy_counts_ties_half():
    # correct, wrong, tie
    assert pairwise_accuracy([3, 1, 2], [1, 2, 2], [1, 1, 0]) == pytest.approx(0.5)
    assert pairwise_accuracy([0, 5], [1, 4], [0, 1]) == 1.0
    assert math.isnan(pairwise_accuracy([], [], []))
    with pytest.raises(ValueError, match="differ in length"):
        pairwise_accuracy([1], [1, 2], [1])


def test_mean_bt_loss_by_hand():
    # gaps +2 (label 1) and -1 (label 0): softplus(-2) and softplus(-1)
    expected = (math.log1p(math.exp(-2)) + math.log1p(math.exp(-1))) / 2
    assert mean_bt_loss([3.0, 0.0], [1.0, 1.0], [1, 0]) == pytest.approx(expected)
    assert mean_bt_loss([0.0], [0.0], [1]) == pytest.approx(math.log(2))


def test_score_gap_ignores_unlabelled():
    scores = np.array([[0.9, 0.1], [0.5, 100.0]])
    labels = np.array([[1, 0], [1, -1]])
    assert score_gap(scores, labels) == pytest.approx(0.7 - 0.1)
    assert math.isnan(score_gap(scores, np.array([[1, 1], [1, -1]])))


def test_top_k_precision_over_labelled_patches():
    scores = np.array([5, 4, 3, 2, 1])
    labels = np.array([1, 0, 1, -1, 1])
    assert top_k_precision(scores, labels, 1) == 1.0
    assert top_k_precision(scores, labels, 2) == 0.5
    assert top_k_precision(scores, labels, 3) == pytest.approx(2 / 3)
    assert top_k_precision(scores, labels, 10) == pytest.approx(3 / 4)
    assert math.isnan(top_k_precision(scores, np.zeros(5, int), 5))


def test_auroc_known_values_and_ties():
    assert auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert auroc([1, 1, 2], [0, 1, 1]) == pytest.approx(0.75)   # one tie = half a win
    assert auroc([3, 2, 1], [1, 1, 0]) == 1.0
    assert auroc([1, 2, 3], [1, 1, 0]) == 0.0
    assert auroc([7, 7, 7, 7], [1, 0, 1, 0]) == 0.5
    assert math.isnan(auroc([1, 2], [1, 1]))
    np.testing.assert_array_equal(average_ranks([10, 20, 20, 30]), [1, 2.5, 2.5, 4])


def test_cohen_kappa_classic_table():
    # 2x2 table: 20 yes/yes, 5 yes/no, 10 no/yes, 15 no/no -> p_o 0.7, p_e 0.5, kappa 0.4
    a = [1] * 20 + [1] * 5 + [0] * 10 + [0] * 15
    b = [1] * 20 + [0] * 5 + [1] * 10 + [0] * 15
    assert raw_agreement(a, b) == pytest.approx(0.7)
    assert cohen_kappa(a, b) == pytest.approx(0.4)
    assert cohen_kappa([1, 0, 1], [1, 0, 1]) == pytest.approx(1.0)
    assert cohen_kappa([1, 0], [0, 1]) == pytest.approx(-1.0)
    assert math.isnan(cohen_kappa([1, 1], [1, 1]))
    assert math.isnan(cohen_kappa([], []))


def test_top1_within_counts_a_near_miss_within_the_tolerance():
    region = np.zeros((100, 100), bool)
    region[40:60, 50] = True                      # a handle one pixel wide
    assert within_tolerance_px(region.shape) == 3.0   # 1% of 141 px is less than 3 px
    assert within_tolerance_px((600, 800)) == pytest.approx(10.0)
    assert top1_within([(50, 45)], region) == 1.0    # on it
    assert top1_within([(53, 45)], region) == 1.0    # 3 px beside it
    assert top1_within([(54, 45), (50, 45)], region) == 0.0   # 4 px: only the top-1 counts
    assert top1_within([(52, 61)], region) == 1.0    # sqrt(8) from the end (50, 59)
    assert top1_within([(52, 62)], region) == 0.0    # sqrt(13)
    assert math.isnan(top1_within([], region))
    assert math.isnan(top1_within([(1, 1)], np.zeros((5, 5), bool)))
    metrics = pixel_pick_metrics(np.zeros((100, 100)), [(53, 45)], 0.0, region)
    assert metrics["top1_within"] == 1.0 and metrics["top1_hit"] == 0.0
