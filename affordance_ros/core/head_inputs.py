"""What a head sees of each patch: its token alone, or the token with its neighbourhood and
its object.

The paper's head scores one patch's final-layer token; a linear function of it cannot tell
"the thin part attached to the body" from "the body" when the two tokens look alike. The
other inputs give the head that context, per patch of the (rows, cols) grid, all computed
from one frame's :class:`~.backbone.Features` (no labels):

- ``token``: the patch token z (D values);
- ``mean3`` / ``mean5``: the mean token of the 3x3 / 5x5 patches around it (the grid's
  edge: the mean of the patches inside it), D values each;
- ``object_product``: z times the object's mean token o elementwise (o: the tokens
  averaged with the objectness as weights), D values: one object's own weighting of the
  token's dimensions, which a linear head can use where a constant o term could not
  (it would shift every patch of the image alike);
- ``shape``: 5 scalars, the patch's objectness (over the image's largest), its 3x3 and 5x5
  means, its distance from the objectness-weighted centre over the object's RMS radius,
  and the cosine of z to o;
- ``depth``: the patch's geometry from the frame's depth, :data:`.depth_inputs.DEPTH_WIDTH`
  scalars (:mod:`.depth_inputs`), carried by ``Features.depth``: the one input that needs
  more than the colour frame (:func:`needs_depth`).

Training needs the inputs themselves (:func:`patch_inputs`); scoring a frame needs only
their product with the head's first layer (:func:`projected_inputs`), which projects the
tokens first (a box mean commutes with a linear map), so it never builds the
(rows, cols, 4 D + 5) array: the frame cost is ``bench/head_cost.py``'s.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from ..errors import AffordanceError
from .backbone import Features
from .depth_inputs import DEPTH_WIDTH

TOKEN_INPUTS = ("token",)
#: Each input's width: a multiple of the token dim D (``per_token``) plus fixed scalars.
INPUT_WIDTHS = {"token": (1, 0), "mean3": (1, 0), "mean5": (1, 0),
                "object_product": (1, 0), "shape": (0, 5), "depth": (0, DEPTH_WIDTH)}
CONTEXT_INPUTS = ("token", "mean3", "mean5", "object_product", "shape")
NEIGHBOUR_INPUTS = ("token", "mean3", "mean5")
DEPTH_INPUTS = ("token", "depth")
NEIGHBOUR_DEPTH_INPUTS = (*NEIGHBOUR_INPUTS, "depth")
#: The inputs that come from the depth image, not the colour frame.
FROM_DEPTH = frozenset({"depth"})


class InputError(AffordanceError, ValueError):
    """Head inputs no head can have (an unknown name, a repeat, none)."""


def check_inputs(inputs: Sequence[str]) -> tuple[str, ...]:
    """``inputs`` as a tuple if every name is known and none repeats, else an InputError."""
    inputs = tuple(inputs)
    unknown = [name for name in inputs if name not in INPUT_WIDTHS]
    if not inputs or unknown or len(set(inputs)) != len(inputs):
        raise InputError(f"head inputs {list(inputs)!r}: must be distinct names of "
                         f"{', '.join(INPUT_WIDTHS)}")
    return inputs


def needs_depth(inputs: Sequence[str]) -> bool:
    """Whether a head of these inputs can only score a frame with depth."""
    return bool(FROM_DEPTH & set(inputs))


def frame_depth(features: Features) -> np.ndarray:
    """The frame's depth inputs (``Features.depth``); an InputError when it has none, as
    a frame without depth given to a depth head would otherwise score on nothing."""
    if features.depth is None:
        raise InputError("a depth head needs the frame's depth inputs, and these features "
                         "have none")
    return features.depth


def input_dim(inputs: Sequence[str], feature_dim: int) -> int:
    """Values per patch that ``inputs`` give for D = ``feature_dim`` tokens."""
    return sum(INPUT_WIDTHS[name][0] * feature_dim + INPUT_WIDTHS[name][1]
               for name in inputs)


def box_mean(grid: np.ndarray, radius: int) -> np.ndarray:
    """The mean of each cell's (2 radius + 1)^2 neighbourhood of a (rows, cols[, D]) grid,
    over the cells inside the grid: shifted sums along each axis in turn, in float32
    (an integral image's cumulative sums, or banded matrix products that wake BLAS
    threads, cost ten times more on a 16x16x384 grid on busy cores), over the count of
    those cells, the same for every grid of a shape (so computed once per shape)."""
    values = np.asarray(grid, np.float32)
    values3 = values if values.ndim == 3 else values[..., None]
    rows, cols = values3.shape[:2]
    mean = _window_sums(values3, radius) / _window_counts(rows, cols, radius)
    return mean if values.ndim == 3 else mean[..., 0]


def _window_sums(values: np.ndarray, radius: int) -> np.ndarray:
    """Each cell's (2 radius + 1)^2 window sum of a (rows, cols, D) float32 grid, zero
    beyond its edge (a zeroed buffer, not ``np.pad``, whose set-up costs more than the
    sums on a scoring frame's 16x16 grid of projected values)."""
    rows, cols, depth = values.shape
    padded = np.zeros((rows + 2 * radius, cols + 2 * radius, depth), np.float32)
    padded[radius:radius + rows, radius:radius + cols] = values
    down = padded[:rows].copy()
    for shift in range(1, 2 * radius + 1):
        down += padded[shift:shift + rows]
    out = down[:, :cols].copy()
    for shift in range(1, 2 * radius + 1):
        out += down[:, shift:shift + cols]
    return out


@functools.lru_cache(maxsize=16)
def _window_counts(rows: int, cols: int, radius: int) -> np.ndarray:
    """The (rows, cols, 1) count of each window's cells inside the grid; shared, so frozen."""
    counts = _window_sums(np.ones((rows, cols, 1), np.float32), radius)
    counts.flags.writeable = False
    return counts


def object_token(tokens: np.ndarray, objectness: np.ndarray) -> np.ndarray:
    """The object's mean token: the tokens averaged with the (non-negative) objectness as
    weights; the plain mean on a frame whose objectness is all zero."""
    weights = np.clip(objectness, 0, None).astype(np.float64)
    total = weights.sum()
    if not total > 0:
        return tokens.reshape(-1, tokens.shape[-1]).mean(0).astype(np.float32)
    return (np.tensordot(weights, tokens, axes=([0, 1], [0, 1])) / total).astype(np.float32)


def _shape(tokens: np.ndarray, objectness: np.ndarray, obj: np.ndarray,
           norms: np.ndarray) -> np.ndarray:
    rows, cols = objectness.shape
    weights = np.clip(objectness, 0, None).astype(np.float64)
    top = weights.max()
    level = weights / top if top > 0 else np.zeros_like(weights)
    total = weights.sum()
    rr, cc = np.mgrid[0:rows, 0:cols].astype(np.float64)
    if total > 0:
        centre_r, centre_c = (weights * rr).sum() / total, (weights * cc).sum() / total
    else:
        centre_r, centre_c = (rows - 1) / 2, (cols - 1) / 2
    distance = np.hypot(rr - centre_r, cc - centre_c)
    spread = np.sqrt((weights * distance ** 2).sum() / total) if total > 0 else 1.0
    lengths = norms * max(float(np.linalg.norm(obj)), 1e-12)
    cosine = (tokens @ obj) / np.maximum(lengths, 1e-12)
    return np.stack([level, box_mean(level, 1), box_mean(level, 2),
                     distance / max(spread, 1e-6), cosine], axis=-1).astype(np.float32)


def patch_inputs(features: Features, inputs: Sequence[str]) -> np.ndarray:
    """The (rows, cols, :func:`input_dim`) float32 inputs of every patch, in ``inputs``
    order; the tokens themselves (no copy) for ``("token",)``."""
    tokens = np.asarray(features.tokens, np.float32)
    if tuple(inputs) == TOKEN_INPUTS:
        return tokens
    objectness = np.asarray(features.objectness, np.float32)
    obj = object_token(tokens, objectness) if {"object_product", "shape"} & set(inputs) \
        else None
    parts = {"token": lambda: tokens, "mean3": lambda: box_mean(tokens, 1),
             "mean5": lambda: box_mean(tokens, 2),
             "object_product": lambda: tokens * obj,
             "shape": lambda: _shape(tokens, objectness, obj, features.norms),
             "depth": lambda: frame_depth(features)}
    return np.concatenate([parts[name]() for name in check_inputs(inputs)], axis=-1)


#: How each token-wide input follows from the tokens' projection (box means commute).
_FROM_PROJECTION = {"token": lambda p: p, "mean3": lambda p: box_mean(p, 1),
                    "mean5": lambda p: box_mean(p, 2), "object_product": lambda p: p}


def projected_inputs(features: Features, inputs: Sequence[str],
                     weight: np.ndarray) -> np.ndarray:
    """``patch_inputs(features, inputs) @ weight.T`` for an (out, input_dim) ``weight``, as
    (rows, cols, out) float32, without building the inputs: one product of the tokens with
    every token-wide part's weights (the object product's scaled by the object token),
    then each part's box mean of its own projection, plus the shape and depth scalars'
    products."""
    tokens = np.asarray(features.tokens, np.float32)
    rows, cols, dim = tokens.shape
    inputs = check_inputs(inputs)
    need_object = {"object_product", "shape"} & set(inputs)
    objectness = np.asarray(features.objectness, np.float32)
    obj = object_token(tokens, objectness) if need_object else None
    blocks, parts, offset = [], [], 0
    for name in inputs:
        width = input_dim((name,), dim)
        block = weight[:, offset:offset + width]
        offset += width
        if name in ("shape", "depth"):
            parts.append((name, block))
            continue
        blocks.append(block * obj if name == "object_product" else block)
        parts.append((name, None))
    out = weight.shape[0]
    projected = tokens.reshape(-1, dim) @ np.concatenate(blocks, 0).T
    projected = projected.reshape(rows, cols, len(blocks), out)
    total = np.zeros((rows, cols, out), np.float32)
    index = 0
    for name, block in parts:
        if name == "shape":
            total += _shape(tokens, objectness, obj, features.norms) @ block.T
        elif name == "depth":
            total += frame_depth(features) @ block.T
        else:
            total += _FROM_PROJECTION[name](projected[:, :, index])
            index += 1
    return total
