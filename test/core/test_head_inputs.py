"""Tests for affordance_ros.core.head_inputs: what a context head sees of each patch."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from affordance_ros.core.backbone import Features
from affordance_ros.core.geometry import plan_geometry
from affordance_ros.core.head_inputs import (
    CONTEXT_INPUTS,
    InputError,
    box_mean,
    check_inputs,
    input_dim,
    object_token,
    patch_inputs,
)


def features_of(tokens: np.ndarray, objectness: np.ndarray) -> Features:
    rows, cols = objectness.shape
    return Features(tokens.astype(np.float32), objectness.astype(np.float32),
                    np.linalg.norm(tokens, axis=-1).astype(np.float32),
                    plan_geometry(rows * 14, cols * 14, "full", rows * 14))


def test_box_mean_is_the_mean_of_the_cells_inside_the_grid(rng):
    grid = rng.normal(size=(5, 6, 3))
    for radius in (1, 2):
        got = box_mean(grid, radius)
        for r in range(5):
            for c in range(6):
                window = grid[max(r - radius, 0):r + radius + 1,
                              max(c - radius, 0):c + radius + 1]
                np.testing.assert_allclose(got[r, c], window.reshape(-1, 3).mean(0),
                                           rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(box_mean(grid[..., 0], 1), box_mean(grid, 1)[..., 0])


def reference_box_mean(grid: np.ndarray, radius: int) -> np.ndarray:
    """Each cell's window summed plainly in float32, down each of its columns and then
    those column sums left to right (box_mean's order, the grid's edge as zeros), over the
    count of its cells inside the grid."""
    values = np.asarray(grid, np.float32)
    rows, cols = values.shape[:2]
    side = 2 * radius + 1
    padded = np.zeros((rows + 2 * radius, cols + 2 * radius, *values.shape[2:]), np.float32)
    padded[radius:radius + rows, radius:radius + cols] = values
    out = np.empty_like(values)
    for r in range(rows):
        for c in range(cols):
            columns = [functools.reduce(np.add, padded[r:r + side, c + dc])
                       for dc in range(side)]
            inside = ((min(r + radius, rows - 1) - max(r - radius, 0) + 1)
                      * (min(c + radius, cols - 1) - max(c - radius, 0) + 1))
            out[r, c] = functools.reduce(np.add, columns) / np.float32(inside)
    return out


def test_box_mean_sums_in_a_fixed_order_to_the_bit(rng):
    for shape in ((16, 16, 384), (16, 16, 1), (5, 7, 3), (1, 1, 2), (2, 9, 1)):
        grid = rng.normal(size=shape).astype(np.float32)
        for radius in (1, 2):
            expected = reference_box_mean(grid, radius)
            assert box_mean(grid, radius).tobytes() == expected.tobytes(), (shape, radius)
            assert box_mean(grid[..., 0], radius).tobytes() == expected[..., 0].tobytes()


def test_object_token_weights_by_objectness():
    tokens = np.zeros((2, 2, 2))
    tokens[0, 0] = (4, 0)
    tokens[1, 1] = (0, 8)
    objectness = np.array([[3.0, 0.0], [0.0, 1.0]])
    np.testing.assert_allclose(object_token(tokens, objectness), [3.0, 2.0])
    np.testing.assert_allclose(object_token(tokens, np.zeros((2, 2))), [1.0, 2.0])


def test_patch_inputs_widths_order_and_token_alone(rng):
    tokens = rng.normal(size=(4, 5, 8))
    objectness = rng.random((4, 5))
    feats = features_of(tokens, objectness)
    assert patch_inputs(feats, ("token",)) is feats.tokens
    grid = patch_inputs(feats, CONTEXT_INPUTS)
    assert grid.shape == (4, 5, input_dim(CONTEXT_INPUTS, 8)) == (4, 5, 4 * 8 + 5)
    assert grid.dtype == np.float32 and np.isfinite(grid).all()
    np.testing.assert_array_equal(grid[..., :8], feats.tokens)
    np.testing.assert_allclose(grid[..., 8:16], box_mean(feats.tokens, 1), rtol=1e-6)
    obj = object_token(feats.tokens, feats.objectness)
    np.testing.assert_allclose(grid[..., 24:32], feats.tokens * obj, rtol=1e-6)
    shape = grid[..., 32:]
    assert shape[..., 0].max() == pytest.approx(1.0)      # objectness over its largest
    assert np.all(np.abs(shape[..., 4]) <= 1 + 1e-6)      # a cosine
    swapped = patch_inputs(feats, ("mean5", "token"))
    np.testing.assert_array_equal(swapped[..., 8:], feats.tokens)


def test_patch_inputs_on_a_frame_without_objectness(rng):
    feats = features_of(rng.normal(size=(3, 3, 4)), np.zeros((3, 3)))
    assert np.isfinite(patch_inputs(feats, CONTEXT_INPUTS)).all()


@pytest.mark.parametrize("inputs", ((), ("token", "token"), ("token", "normals")))
def test_bad_inputs_are_refused(inputs):
    with pytest.raises(InputError, match="head inputs"):
        check_inputs(inputs)


def test_depth_inputs_come_from_the_features_depth(rng):
    from dataclasses import replace

    from affordance_ros.core.head_inputs import DEPTH_INPUTS, needs_depth, projected_inputs

    feats = features_of(rng.normal(size=(3, 4, 5)), rng.random((3, 4)))
    assert needs_depth(DEPTH_INPUTS) and not needs_depth(CONTEXT_INPUTS)
    assert input_dim(DEPTH_INPUTS, 5) == 5 + 6
    with pytest.raises(InputError, match="needs the frame's depth inputs"):
        patch_inputs(feats, DEPTH_INPUTS)
    deep = replace(feats, depth=rng.normal(size=(3, 4, 6)).astype(np.float32))
    built = patch_inputs(deep, DEPTH_INPUTS)
    np.testing.assert_array_equal(built[..., 5:], deep.depth)
    weight = rng.normal(size=(2, 11)).astype(np.float32)
    np.testing.assert_allclose(projected_inputs(deep, DEPTH_INPUTS, weight), built @ weight.T,
                               rtol=1e-5, atol=1e-5)
