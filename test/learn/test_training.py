"""Tests for affordance_ros.learn.training: BT training recovers a known scorer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from affordance_ros.core.backbone import Features
from affordance_ros.core.geometry import plan_geometry
from affordance_ros.core.head import HeadInfo
from affordance_ros.learn.metrics import pairwise_accuracy
from affordance_ros.learn.records import Preference
from affordance_ros.learn.training import (
    TrainConfig,
    TrainingError,
    bt_step,
    make_optimizer,
    pair_arrays,
    train_head,
)


def synthetic_pairs(rng, n=1500, dim=24, flip=0.0):
    w_true = rng.normal(size=dim)
    zi, zj = rng.normal(size=(n, dim)), rng.normal(size=(n, dim))
    label = (zi @ w_true > zj @ w_true).astype(int)
    flips = rng.random(n) < flip
    label[flips] = 1 - label[flips]
    return zi.astype(np.float32), zj.astype(np.float32), label, w_true


def cosine(a, b):
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def test_recovers_a_known_linear_scorer(rng):
    zi, zj, label, w_true = synthetic_pairs(rng, flip=0.1)
    info = HeadInfo(backbone="tiny", feature_dim=0, mode="crop", input_size=448, grid=(32, 32))
    head, summary = train_head(zi, zj, label, TrainConfig(epochs=60), info=info)
    w = head.module.net.weight.detach().numpy().ravel()
    assert cosine(w, w_true) > 0.95
    fresh = np.random.default_rng(1)
    ti, tj = fresh.normal(size=(500, 24)), fresh.normal(size=(500, 24))
    truth = (ti @ w_true > tj @ w_true).astype(int)
    assert pairwise_accuracy(head.score(ti), head.score(tj), truth) > 0.95
    assert summary["n_pairs"] == 1500 and summary["n_val"] == 150 and summary["n_train"] == 1350
    assert 1 <= summary["best_epoch"] <= 60 and summary["val_accuracy"] > 0.8
    assert head.info.backbone == "tiny" and head.info.grid == (32, 32)
    assert head.info.feature_dim == 24 and head.info.kind == "linear"
    assert head.info.training["best_epoch"] == summary["best_epoch"]


def test_training_is_deterministic_and_leaves_global_rng(rng):
    zi, zj, label, _ = synthetic_pairs(rng, n=300, flip=0.2)
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    config = TrainConfig(kind="mlp", hidden=16, epochs=8, seed=3)
    first, s1 = train_head(zi, zj, label, config)
    second, s2 = train_head(zi, zj, label, config)
    assert torch.rand(1) == before
    threads = torch.get_num_threads()
    other = 3 if threads != 3 else 2   # the result must not depend on the thread count
    torch.set_num_threads(other)
    try:
        other_threads, _ = train_head(zi, zj, label, config)
        assert torch.get_num_threads() == other
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(other_threads.module.net[0].weight, first.module.net[0].weight)
    assert s1 == s2
    for a, b in zip(first.module.state_dict().values(), second.module.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    third, _ = train_head(zi, zj, label, TrainConfig(kind="mlp", hidden=16, epochs=8, seed=4))
    assert not torch.equal(third.module.net[0].weight, first.module.net[0].weight)


def test_best_epoch_is_chosen_on_validation(rng):
    zi, zj, label, _ = synthetic_pairs(rng, n=200, flip=0.45)   # mostly noise: overfits
    head, summary = train_head(zi, zj, label, TrainConfig(epochs=30, val_fraction=0.3))
    stopped, again = train_head(zi, zj, label, TrainConfig(epochs=summary["best_epoch"],
                                                           val_fraction=0.3))
    # the kept weights are those after best_epoch epochs: stopping there gives the same head
    assert again["best_epoch"] == summary["best_epoch"]
    assert again["val_accuracy"] == summary["val_accuracy"]
    assert torch.equal(stopped.module.net.weight, head.module.net.weight)
    _, no_val = train_head(zi, zj, label, TrainConfig(epochs=3, val_fraction=0.0))
    assert no_val["n_val"] == 0 and no_val["best_epoch"] == 3 and no_val["val_accuracy"] is None


def test_bt_step_lowers_the_loss(rng):
    zi, zj, label, _ = synthetic_pairs(rng, n=64)
    head, _ = train_head(zi, zj, label, TrainConfig(epochs=1, val_fraction=0))
    optimizer = make_optimizer(head.module, lr=1e-2)
    args = (torch.from_numpy(zi), torch.from_numpy(zj), torch.from_numpy(label))
    losses = [bt_step(head.module, optimizer, *args) for _ in range(20)]
    assert losses[-1] < losses[0]


def test_pair_arrays_and_errors(rng):
    geo = plan_geometry(32, 32, "full", 56)
    tokens = rng.normal(size=(4, 4, 3)).astype(np.float32)
    feats = {"images/a_1_view0.jpg": Features(tokens, np.zeros((4, 4)), np.zeros((4, 4)), geo)}
    prefs = [Preference("images/a_1_view0.jpg", "a_1", 0, 1, 2, 3, 0, "r", 0, 0.5, 0.5)]
    zi, zj, y = pair_arrays(prefs, feats)
    np.testing.assert_array_equal(zi[0], tokens[0, 1])
    np.testing.assert_array_equal(zj[0], tokens[2, 3])
    assert y.tolist() == [0]
    with pytest.raises(TrainingError, match=r"no features for images/b_2_view0\.jpg"):
        pair_arrays([Preference("images/b_2_view0.jpg", "b_2", 0, 0, 1, 1, 1, "r", 0, 0, 0)],
                    feats)
    with pytest.raises(TrainingError, match="no preference pairs"):
        train_head(*pair_arrays([], feats))
    with pytest.raises(TrainingError, match="labels must be 0 or 1"):
        train_head(zi, zj, np.array([2]))


def test_weight_decay_shrinks_the_weights(rng):
    zi, zj, label, _ = synthetic_pairs(rng, n=400, flip=0.1)
    plain, _ = train_head(zi, zj, label, TrainConfig(epochs=20))
    decayed, summary = train_head(zi, zj, label, TrainConfig(epochs=20, weight_decay=1.0))
    assert decayed.module.net.weight.norm() < 0.5 * plain.module.net.weight.norm()
    assert summary["weight_decay"] == 1.0 and decayed.info.training["weight_decay"] == 1.0


@pytest.mark.parametrize(("option", "value", "rule"), (
    ("--lr", "-1", "--lr -1.0: must be a number in (0, 1]"),
    ("--lr", "nan", "--lr nan: must be a number in (0, 1]"),
    ("--lr", "1e39", "--lr 1e+39: must be a number in (0, 1]"),
    ("--weight-decay", "-5", "--weight-decay -5.0: must be a number in [0, 1000]"),
    ("--weight-decay", "1e39", "--weight-decay 1e+39: must be a number in [0, 1000]"),
    ("--epochs", "0", "--epochs 0: must be an integer >= 1"),
    ("--batch-size", "0", "--batch-size 0: must be an integer >= 1"),
    ("--val-fraction", "1", "--val-fraction 1.0: must be a number in [0, 1)"),
    ("--hidden", "0", "--hidden 0: must be an integer >= 1"),
    ("--seed", "-1", "--seed -1: must be an integer >= 0"),
))
def test_train_options_out_of_range_are_one_line_naming_the_option(tmp_path, capsys, option,
                                                                     value, rule):
    from affordance_ros.cli import main

    assert main(["train", str(tmp_path), option, value]) == 2
    assert capsys.readouterr().err == f"affordance train: error: {rule}\n"


def test_train_config_names_the_bad_field():
    from affordance_ros.learn.training import SettingError

    with pytest.raises(SettingError, match=r"^lr -0.1: must be a number in \(0, 1\]$") as info:
        TrainConfig(lr=-0.1)
    assert info.value.name == "lr" and info.value.value == -0.1
    with pytest.raises(SettingError, match="kind 'conv'"):
        TrainConfig(kind="conv")


def test_non_finite_features_are_an_error_not_a_nan_head(rng):
    zi, zj, label, _ = synthetic_pairs(rng, n=50)
    zi[3, 2], zj[7, 0] = np.nan, np.inf
    with pytest.raises(TrainingError, match=r"pair features hold 2 NaN or infinite value"):
        train_head(zi, zj, label, TrainConfig(epochs=2))


def test_cross_image_pairs_rank_a_positive_images_patch_above_a_negative_images(rng):
    """Tokens (is a mug, looks like a blade, noise): the mug's rim looks more like a blade
    than the knife's blade does, and pairs within the knife image cannot say that a mug
    scores low; cross-image pairs (knife blade over every mug patch) can."""
    geo = plan_geometry(56, 56, "full", 56)
    knife, mug = "images/knife_01_view0.jpg", "images/mug_01_view0.jpg"
    tokens = {image: np.concatenate([np.full((4, 4, 1), float(image == mug)),
                                     np.zeros((4, 4, 1)),
                                     rng.normal(scale=0.01, size=(4, 4, 1))], axis=-1)
              for image in (knife, mug)}
    tokens[knife][0, :, 1] = 1.0   # the blade
    tokens[mug][0, :, 1] = 2.0     # the rim
    feats = {image: Features(t.astype(np.float32), np.zeros((4, 4)), np.zeros((4, 4)), geo)
             for image, t in tokens.items()}
    cells = [(r, c) for r in range(4) for c in range(4)]
    within = [Preference(knife, "knife_01", 0, c, r, c2, 1, "sim_a", 0, 0.5, 0.5)
              for c in range(4) for r, c2 in cells if r > 0]
    crossing = [Preference(knife, "knife_01", 0, c, r, c2, 1, "sim_a", 0, 0.5, 0.5, mug,
                           "mug_01") for c in range(4) for r, c2 in cells]
    config = TrainConfig(epochs=60, val_fraction=0.0, lr=1e-2)

    def blade_and_mug(prefs):
        head, _ = train_head(*pair_arrays(prefs, feats), config)
        scores = {image: head.module.score(f.tokens) for image, f in feats.items()}
        return scores[knife][0].min(), scores[mug].max()

    blade, mug_top = blade_and_mug(within)
    assert mug_top > blade                        # within one image: the rim wins
    blade, mug_top = blade_and_mug(within + crossing)
    assert blade > mug_top


def test_a_context_head_learns_what_the_neighbourhood_says_and_a_token_head_cannot():
    """The true score of a patch is w . (its 3x3 neighbourhood's mean token): the same
    pairs and loss train a context head well past a token-only one, on held-out images."""
    from affordance_ros.core.head import kind_inputs
    from affordance_ros.core.head_inputs import box_mean

    rng = np.random.default_rng(4)
    w = rng.normal(size=8)

    def image(k):
        tokens = rng.normal(size=(8, 8, 8)).astype(np.float32)
        return f"images/mug_{k:02d}_view0.jpg", Features(
            tokens, rng.random((8, 8)).astype(np.float32), np.ones((8, 8), np.float32),
            plan_geometry(112, 112, "full", 112))

    def pairs(features, n):
        out = []
        for q in range(n):
            name = list(features)[q % len(features)]
            truth = box_mean(features[name].tokens, 1) @ w
            (ri, ci), (rj, cj) = rng.integers(0, 8, (2, 2))
            out.append(Preference(name, name[7:13], int(ri), int(ci), int(rj), int(cj),
                                  int(truth[ri, ci] > truth[rj, cj]), "sim_a", q, 0.0, 0.0))
        return out

    train = dict(image(k) for k in range(20))
    held = dict(image(k) for k in range(20, 30))
    train_pairs, held_pairs = pairs(train, 1500), pairs(held, 600)
    accuracy = {}
    for kind in ("linear", "context"):
        head, _ = train_head(*pair_arrays(train_pairs, train, kind_inputs(kind)),
                             TrainConfig(kind=kind, epochs=40))
        xi, xj, label = pair_arrays(held_pairs, held, head.info.inputs)
        accuracy[kind] = pairwise_accuracy(head.score(xi), head.score(xj), label)
        assert head.info.inputs == kind_inputs(kind) and head.info.feature_dim == 8
    assert accuracy["context"] > 0.85 and accuracy["linear"] < accuracy["context"] - 0.15, \
        accuracy
