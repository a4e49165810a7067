"""Offline training of the scoring head from pairwise preferences (paper 3.3, appendix B.2).

Bradley-Terry on frozen tokens: for a pair (z_i, z_j) with label 1 when i is preferred,
minimise softplus(-(g(z_i) - g(z_j))). Adam, lr 1e-3, 100 epochs over shuffled minibatches,
a seeded held-out fraction of the pairs for validation; the kept weights are those of the
epoch with the best validation accuracy, ties broken by the lower validation BT loss.
Everything works on arrays (:func:`train_head`), so benchmarks and the active sampler's
online update share :func:`bt_step` with offline training.
"""

from __future__ import annotations

import copy
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..core.backbone import Features
from ..core.head import KINDS, Head, HeadInfo, ScoringHead, bt_loss, kind_inputs
from ..core.head_inputs import INPUT_WIDTHS, TOKEN_INPUTS, input_dim, needs_depth, patch_inputs
from ..errors import AffordanceError, some
from .cache import FeatureCache, data_features
from .datadir import DataDir
from .depth import data_depth_features
from .metrics import finite_or_none, mean_bt_loss, pairwise_accuracy
from .records import Preference, pair_images


class TrainingError(AffordanceError, ValueError):
    """Training that cannot run: no pairs, bad settings."""


class SettingError(TrainingError):
    """A :class:`TrainConfig` value out of its range; ``name`` is the field, so a caller can
    name its own option for it."""

    def __init__(self, name: str, value: object, rule: str) -> None:
        super().__init__(f"{name} {value!r}: must be {rule}")
        self.name, self.value, self.rule = name, value, rule


def _integer(value: object, least: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= least


def _number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and \
        math.isfinite(value)


#: Each TrainConfig field's rule: (test, what the value must be).
_RULES: dict[str, tuple[Callable[[object], bool], str]] = {
    "kind": (lambda v: v in KINDS, f"one of {', '.join(KINDS)}"),
    "hidden": (lambda v: _integer(v, 1), "an integer >= 1"),
    "epochs": (lambda v: _integer(v, 1), "an integer >= 1"),
    # Adam moves each weight by up to about lr a step, so an lr above 1 is a slip, not a
    # setting; far above it, torch's float32 step overflows. The same for a weight decay
    # far above any penalty that leaves the preferences a say.
    "lr": (lambda v: _number(v) and 0 < v <= 1, "a number in (0, 1]"),
    "batch_size": (lambda v: _integer(v, 1), "an integer >= 1"),
    "val_fraction": (lambda v: _number(v) and 0 <= v < 1, "a number in [0, 1)"),
    "seed": (lambda v: _integer(v, 0), "an integer >= 0"),
    "weight_decay": (lambda v: _number(v) and 0 <= v <= 1000, "a number in [0, 1000]"),
}


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters; the defaults are the paper's (batch size is ours). A value
    out of range is a :class:`SettingError` at construction, before any work."""

    kind: str = "linear"
    hidden: int = 256
    epochs: int = 100
    lr: float = 1e-3
    batch_size: int = 32
    val_fraction: float = 0.1
    seed: int = 0
    weight_decay: float = 0.0   # Adam L2 penalty; 0 = the paper's plain Adam

    def __post_init__(self) -> None:
        for name, (valid, rule) in _RULES.items():
            if not valid(getattr(self, name)):
                raise SettingError(name, getattr(self, name), rule)


def pair_arrays(preferences: Sequence[Preference], features: Mapping[str, Features],
                inputs: Sequence[str] = TOKEN_INPUTS
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x_i, x_j, label) arrays, (N, W), (N, W), (N,), from preferences and their images'
    features (patch j's from its own image in a cross-image pair): each patch's head
    ``inputs`` (:func:`head_inputs.patch_inputs`; W = D for the token alone). An image
    without features is a TrainingError naming it."""
    if not preferences:
        dim = next(iter(features.values())).tokens.shape[-1] if features else 0
        width = input_dim(inputs, dim)
        return np.zeros((0, width), np.float32), np.zeros((0, width), np.float32), \
            np.zeros(0, int)
    missing = sorted(pair_images(preferences) - set(features))
    if missing:
        raise TrainingError(f"no features for {missing[0]} (and {len(missing) - 1} more)")
    grids = {image: patch_inputs(features[image], inputs)
             for image in pair_images(preferences)}
    zi = np.stack([grids[p.image_path][p.row_i, p.col_i] for p in preferences])
    zj = np.stack([grids[p.image_j][p.row_j, p.col_j] for p in preferences])
    return zi.astype(np.float32), zj.astype(np.float32), \
        np.array([p.label for p in preferences], dtype=int)


def bt_step(module: ScoringHead, optimizer: torch.optim.Optimizer, zi: torch.Tensor,
            zj: torch.Tensor, label: torch.Tensor) -> float:
    """One optimiser step on the Bradley-Terry loss of a batch of pairs; returns the loss."""
    module.train()
    optimizer.zero_grad()
    loss = bt_loss(module(zi), module(zj), label)
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def make_optimizer(module: ScoringHead, lr: float = TrainConfig.lr,
                   weight_decay: float = 0.0) -> torch.optim.Optimizer:
    return torch.optim.Adam(module.parameters(), lr=lr, weight_decay=weight_decay)


@torch.no_grad()
def _evaluate(module: ScoringHead, zi: torch.Tensor, zj: torch.Tensor,
              label: np.ndarray) -> tuple[float, float]:
    module.eval()
    si, sj = module(zi).numpy(), module(zj).numpy()
    return pairwise_accuracy(si, sj, label), mean_bt_loss(si, sj, label)


def _validation_size(n: int, fraction: float) -> int:
    """Pairs of ``n`` held out: ``fraction`` of them, at least one left to train on."""
    return min(n - 1, round(n * fraction)) if fraction > 0 else 0


def pairs_to_hold_out(fraction: float) -> int | None:
    """The fewest pairs of which ``fraction`` (val_fraction) holds one out, so training picks
    its best epoch and reports a val accuracy; None for 0, which holds none out."""
    if fraction <= 0:
        return None
    n = 2
    while _validation_size(n, fraction) < 1:
        n += 1
    return n


def _validation_split(n: int, fraction: float, rng: np.random.Generator
                      ) -> tuple[np.ndarray, np.ndarray]:
    order = rng.permutation(n)
    n_val = _validation_size(n, fraction)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def train_head(zi: np.ndarray, zj: np.ndarray, label: np.ndarray,
               config: TrainConfig | None = None, info: HeadInfo | None = None,
               progress: bool = False) -> tuple[Head, dict]:
    """Train a fresh head on pair arrays; returns the head (best epoch) and a summary.

    The arrays hold each patch's inputs of the config's kind (:func:`pair_arrays` with
    ``kind_inputs(config.kind)``). ``info`` supplies backbone, mode, input size and grid
    for the head's metadata; kind, inputs, hidden, the token dim (read off the arrays) and
    the training summary are filled in here. Deterministic for a
    given seed on the CPU whatever the core count: it runs on one thread (the matrices are
    small, so that is also the fastest: 6 s against 36 s on two busy cores for 900 pairs).
    The global torch RNG and thread count are left as they were.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _train(zi, zj, label, config or TrainConfig(), info, progress)
    finally:
        torch.set_num_threads(threads)


def _train(zi: np.ndarray, zj: np.ndarray, label: np.ndarray, config: TrainConfig,
           info: HeadInfo | None, progress: bool) -> tuple[Head, dict]:
    zi, zj = np.asarray(zi, np.float32), np.asarray(zj, np.float32)
    label = np.asarray(label).astype(int).ravel()
    if zi.ndim != 2 or zi.shape != zj.shape or zi.shape[0] != label.size:
        raise TrainingError(f"pair arrays do not match: {zi.shape}, {zj.shape}, {label.shape}")
    if label.size == 0:
        raise TrainingError("no preference pairs to train on")
    if not set(np.unique(label)) <= {0, 1}:
        raise TrainingError("labels must be 0 or 1")
    bad = int(np.count_nonzero(~np.isfinite(zi)) + np.count_nonzero(~np.isfinite(zj)))
    if bad:   # the head would learn NaN weights, which no head file may hold
        raise TrainingError(f"pair features hold {bad} NaN or infinite value(s)")
    rng = np.random.default_rng(config.seed)
    train_idx, val_idx = _validation_split(label.size, config.val_fraction, rng)
    ti, tj = torch.from_numpy(zi), torch.from_numpy(zj)
    ty = torch.from_numpy(label)
    inputs = kind_inputs(config.kind)
    feature_dim = _token_dim(inputs, zi.shape[1])
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        module = ScoringHead(feature_dim, config.kind, config.hidden)
    optimizer = make_optimizer(module, config.lr, config.weight_decay)
    best: tuple[float, float] | None = None
    best_state, best_epoch, best_val = None, 0, (math.nan, math.nan)
    train_loss = math.nan
    for epoch in tqdm(range(1, config.epochs + 1), desc="train", unit="epoch",
                      file=sys.stderr, disable=not progress):
        order = train_idx[rng.permutation(train_idx.size)]
        losses = []
        for first in range(0, order.size, config.batch_size):
            batch = torch.from_numpy(order[first:first + config.batch_size])
            losses.append(bt_step(module, optimizer, ti[batch], tj[batch], ty[batch]))
        train_loss = float(np.mean(losses))
        if val_idx.size:
            val = _evaluate(module, ti[val_idx], tj[val_idx], label[val_idx])
            rank = (val[0], -val[1])
            if best is None or rank > best:
                best, best_state, best_epoch, best_val = rank, copy.deepcopy(
                    module.state_dict()), epoch, val
    if best_state is not None:
        module.load_state_dict(best_state)
    else:
        best_epoch = config.epochs
    module.eval()
    train_acc, train_bt = _evaluate(module, ti[train_idx], tj[train_idx], label[train_idx])
    summary = {
        "n_pairs": int(label.size), "n_train": int(train_idx.size), "n_val": int(val_idx.size),
        "epochs": config.epochs, "best_epoch": best_epoch,
        "val_accuracy": finite_or_none(best_val[0]), "val_loss": finite_or_none(best_val[1]),
        "train_accuracy": finite_or_none(train_acc), "train_loss": finite_or_none(train_bt),
        "last_epoch_loss": finite_or_none(train_loss),
        **{k: v for k, v in asdict(config).items() if k not in ("kind", "hidden")},
    }
    base = info or HeadInfo(backbone="", feature_dim=feature_dim)
    head_info = replace(base, feature_dim=int(feature_dim), kind=config.kind,
                        hidden=module.hidden, inputs=module.inputs,
                        training={**base.training, **summary})
    return Head(module, head_info), summary


def _token_dim(inputs: Sequence[str], width: int) -> int:
    """The token dim D whose ``inputs`` give ``width`` values a patch."""
    per_token = sum(INPUT_WIDTHS[n][0] for n in inputs)
    fixed = sum(INPUT_WIDTHS[n][1] for n in inputs)
    if per_token == 0 or (width - fixed) % per_token or width <= fixed:
        raise TrainingError(f"pair arrays of {width} values a patch fit no token dim of "
                            f"inputs {', '.join(inputs)}")
    return (width - fixed) // per_token


def train_data_dir(data: DataDir, cache: FeatureCache, config: TrainConfig | None = None,
                   raters: set[str] | None = None, preferences_path: str | Path | None = None,
                   progress: bool = True, include_eval: bool = False,
                   task: str | None = None,
                   warn: Callable[[str], object] | None = None) -> tuple[Head, dict]:
    """Train the head of ``task`` (:meth:`DataDir.resolve_task`) on a data directory's
    preferences (features through the cache).

    Pairs on objects of the eval split (per object_split.csv) are left out unless
    ``include_eval``: a head trained on them makes the eval metrics no longer held out. The
    summary counts them (``eval_pairs_left_out``, ``eval_objects_left_out``). The head's
    metadata names the backbone settings with the dtype as run, the grid, the raters, and
    each object trained on with its split, so evaluation can tell what was held out. A
    depth kind reads each image's depth from the data directory (:mod:`.depth`; ``warn``
    names the images without).
    """
    task = data.resolve_task(task)
    source = preferences_path or data.preferences_path
    who = f" of rater(s) {', '.join(sorted(raters))}" if raters else ""
    prefs = data.preferences(raters, path=preferences_path)
    if not prefs:
        raise TrainingError(f"{source}: no preferences{who}")
    splits = data.splits() if data.split_path.is_file() else {}
    def on_eval(p: Preference) -> bool:
        return "eval" in (splits.get(p.object_id), splits.get(p.object_j))

    left_out = [] if include_eval else [p for p in prefs if on_eval(p)]
    if left_out:
        prefs = [p for p in prefs if not on_eval(p)]
    left_objects = sorted({o for p in left_out for o in (p.object_id, p.object_j)
                           if splits.get(o) == "eval"})
    if not prefs:
        raise TrainingError(f"{source}: all {len(left_out)} preferences{who} are on eval "
                            f"objects ({some(left_objects)}); training on them leaves no "
                            "held-out split (--include-eval-objects does it anyway)")
    features = data_features(data, cache, pair_images(prefs), progress=progress)
    inputs = kind_inputs((config or TrainConfig()).kind)
    if needs_depth(inputs):
        features = data_depth_features(data, features, warn)
    zi, zj, label = pair_arrays(prefs, features, inputs)
    settings = cache.settings
    # "auto" resolves per machine, so the head records what it became here (which loads
    # the backbone when every feature came from the cache).
    auto = "auto" in (settings.dtype, settings.engine)
    dtype = cache.backbone.dtype_name if auto else settings.dtype
    engine = cache.backbone.engine_name if auto else settings.engine
    objects = sorted({p.object_id for p in prefs} | {p.object_j for p in prefs})
    dim = next(iter(features.values())).tokens.shape[-1]
    info = HeadInfo(backbone=settings.spec, feature_dim=dim, mode=settings.mode,
                    input_size=settings.input_size, grid=data.grid, task=task,
                    training={"dtype": dtype, "engine": engine,
                              "raters": sorted({p.rater_id for p in prefs}),
                              "preferences": str(source),
                              "objects": {o: splits.get(o) for o in objects},
                              "eval_pairs_left_out": len(left_out),
                              "eval_objects_left_out": left_objects})
    head, _ = train_head(zi, zj, label, config, info, progress)
    return head, head.info.training
