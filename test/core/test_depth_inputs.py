"""Tests for affordance_ros.core.depth_inputs: per-patch geometry from depth, without K."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from affordance_ros.core import depth_inputs
from affordance_ros.core.depth_inputs import (
    DEPTH_NAMES,
    DEPTH_WIDTH,
    DepthInputError,
    inverse_depth_plane,
    patch_depth,
)
from affordance_ros.core.geometry import plan_geometry

FX, FY, CX, CY = 520.0, 515.0, 330.0, 235.0
HEIGHT, WIDTH = 448, 448 + 224   # a 16 x 24 grid in full mode at 448 px
BOX = (slice(147, 287), slice(262, 430))   # rows, cols of the top face: edges mid-patch
BOX_HEIGHT = 0.05


def tilted_scene(box_height: float = BOX_HEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """(depth, plane depth) in metres of a table tilted 25 degrees about x and 10 about y,
    0.9 m from the camera along the optical axis, with a box whose top face (parallel to
    the table, ``box_height`` above it) covers :data:`BOX`."""
    vv, uu = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    rays = np.stack([(uu - CX) / FX, (vv - CY) / FY, np.ones_like(uu)], axis=-1)
    ax, ay = np.radians(25), np.radians(10)
    normal = np.array([np.sin(ay), -np.sin(ax) * np.cos(ay), -np.cos(ax) * np.cos(ay)])
    offset = normal @ np.array([0.0, 0.0, 0.9])   # the plane: normal . X = offset
    along = rays @ normal
    plane = offset / along
    depth = plane.copy()
    # the top face: normal . X = offset + box_height (the normal points away from the
    # camera, offset < 0: a point between the table and the camera has a larger normal . X)
    depth[BOX] = (offset + box_height) / along[BOX]
    return depth.astype(np.float32), plane


def geometry():
    return plan_geometry(HEIGHT, WIDTH, "full", 448)


def column(inputs: np.ndarray, name: str) -> np.ndarray:
    return inputs[..., DEPTH_NAMES.index(name)]


def box_patches(geo) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the patches wholly on the box's top and wholly on the table."""
    rows, cols = geo.grid
    vv, uu = np.mgrid[0:HEIGHT, 0:WIDTH]
    row, col, _ = geo.pixel_to_patch(uu.ravel(), vv.ravel())
    cell = row * cols + col
    box = np.zeros((HEIGHT, WIDTH), bool)
    box[BOX] = True
    on = np.bincount(cell, box.ravel(), rows * cols).reshape(rows, cols)
    every = np.bincount(cell, minlength=rows * cols).reshape(rows, cols)
    return on == every, on == 0


def test_the_support_plane_is_found_exactly_under_any_camera():
    depth, plane_depth = tilted_scene()
    vv, uu = np.mgrid[0:HEIGHT:7, 0:WIDTH:7]
    z = depth[vv, uu].astype(np.float64)
    a, b, c = inverse_depth_plane(uu.ravel(), vv.ravel(), z.ravel())
    fitted = 1.0 / (a * uu + b * vv + c)
    np.testing.assert_allclose(fitted, plane_depth[vv, uu], atol=2e-4)


def test_heights_over_a_tilted_table_are_the_box_height_along_the_ray():
    depth, plane_depth = tilted_scene()
    geo = geometry()
    inputs = patch_depth(depth, geo)
    assert inputs.shape == (*geo.grid, DEPTH_WIDTH) and inputs.dtype == np.float32
    on_box, on_table = box_patches(geo)
    assert on_box.sum() >= 40 and on_table.sum() >= 200
    expected_cm = 100 * (plane_depth[BOX] - depth[BOX])   # depth difference, metres -> cm
    assert 4.0 < expected_cm.min() <= expected_cm.max() < 7.0
    height = column(inputs, "height_cm")
    assert height[on_box].min() >= expected_cm.min() - 0.05
    assert height[on_box].max() <= expected_cm.max() + 0.05
    np.testing.assert_allclose(height[on_table], 0, atol=0.05)
    np.testing.assert_allclose(column(inputs, "valid"), 1)
    share = column(inputs, "height_share")
    assert share[on_box].min() > 0.85 and abs(share[on_table]).max() < 0.02  # 5.2-6.4 cm
    relief = column(inputs, "relief_cm")
    assert relief[on_box].max() < 0.1 and relief[on_table].max() < 0.05
    assert relief.max() > 1.0   # the patches across the box's edge
    prominence = column(inputs, "prominence_cm")
    assert prominence[on_box].min() >= -0.05   # the box stands out of its neighbourhood
    rows, cols = np.nonzero(on_box)
    centre = (rows.min() + rows.max()) // 2, (cols.min() + cols.max()) // 2
    np.testing.assert_allclose(column(inputs, "curvature_cm")[centre], 0, atol=0.05)


def test_missing_depth_is_the_valid_share_never_a_zero_height():
    depth, _ = tilted_scene()
    depth[0:70, 0:147] = 0           # 5 x 7 patches (14 x 21 pixels each) without depth
    depth[0:14, 147:157] = np.nan    # about half of one patch
    inputs = patch_depth(depth, geometry())
    valid = column(inputs, "valid")
    np.testing.assert_allclose(valid[0:5, 0:7], 0)
    assert 0.3 < valid[0, 7] < 0.7 and valid[6:, :].min() == 1
    for name in DEPTH_NAMES[1:]:
        np.testing.assert_allclose(column(inputs, name)[0:5, 0:7], 0)
    np.testing.assert_allclose(column(inputs, "height_cm")[0, 7], 0, atol=0.05)
    assert np.isfinite(inputs).all()


@pytest.mark.parametrize("change, reason", [
    (lambda d: None, "no depth"),
    (lambda d: np.zeros_like(d), "covers 0%"),
    (lambda d: np.where(np.arange(d.shape[1]) < d.shape[1] * 0.8, np.nan, d), "covers 2"),
    (lambda d: d[:-1], "depth is 672x447"),
    (lambda d: np.random.default_rng(0).uniform(0.5, 2.0, d.shape), "no support plane"),
])
def test_a_frame_without_usable_depth_is_an_error_naming_why(change, reason):
    depth, _ = tilted_scene()
    with pytest.raises(DepthInputError, match=reason):
        patch_depth(change(depth), geometry())


def reference_plane(u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray | None:
    """The RANSAC of :func:`inverse_depth_plane` written plainly (a fresh generator, the
    hypotheses scored in one expression, every inlier test spelled out): the fast one must
    give the same plane to the bit."""
    step = max(1, -(-len(z) // depth_inputs._PLANE_POINTS))
    u, v, z = (np.asarray(x, np.float64)[::step] for x in (u, v, z))
    design = np.stack([u, v, np.ones_like(u)], axis=1)
    chosen = np.random.default_rng(0).integers(0, len(z), (depth_inputs._HYPOTHESES, 3))
    usable = np.abs(np.linalg.det(design[chosen])) > 1e-9
    planes = np.linalg.solve(design[chosen][usable], (1.0 / z)[chosen[usable]][..., None])[..., 0]
    scored = max(1, -(-len(z) // depth_inputs._SCORED_POINTS))

    def on(plane, u, v, z):
        with np.errstate(divide="ignore", invalid="ignore"):
            predicted = u * plane[0] + v * plane[1] + plane[2]
            return (predicted > 0) & (np.abs(1.0 / predicted - z) < 0.006)

    hits = [on(plane, u[::scored], v[::scored], z[::scored]).sum() for plane in planes]
    keep = on(planes[int(np.argmax(hits))], u, v, z)
    for _ in range(2):
        plane = np.linalg.lstsq(design[keep], 1.0 / z[keep], rcond=None)[0]
        keep = on(plane, u, v, z)
    return plane if keep.mean() >= 0.2 else None


def reference_patch_depth(depth_m: np.ndarray, geo) -> np.ndarray:
    """:func:`patch_depth` written plainly (every sampled pixel gathered by index, numpy's
    percentile, masked means), for a frame with depth and a plane."""
    rows, cols = geo.grid
    stride = max(1, int(geo.cell_size // 4))
    vv, uu = np.mgrid[stride // 2:geo.height:stride, stride // 2:geo.width:stride]
    row, col, inside = geo.pixel_to_patch(uu.ravel(), vv.ravel())
    uu, vv, cell = uu.ravel()[inside], vv.ravel()[inside], (row * cols + col)[inside]
    total = np.bincount(cell, minlength=rows * cols)
    z = depth_m[vv, uu].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    uu, vv, cell, z = uu[valid], vv[valid], cell[valid], z[valid]
    a, b, c = reference_plane(uu, vv, z)
    height = np.clip(1.0 / (a * uu + b * vv + c) - z, -0.02, 0.3)
    count = np.bincount(cell, minlength=rows * cols).astype(np.float64)
    seen = count > 0
    mean = np.where(seen, np.bincount(cell, height, rows * cols) / np.maximum(count, 1), 0)
    squares = np.where(seen, np.bincount(cell, height ** 2, rows * cols)
                       / np.maximum(count, 1), 0)
    spread = np.sqrt(np.clip(squares - mean ** 2, 0, None)).reshape(rows, cols)
    top = max(float(np.percentile(height, 98)), 0.01)
    mean = mean.reshape(rows, cols)
    weight = seen.reshape(rows, cols).astype(np.float32)

    def relative(side: int) -> np.ndarray:
        sums = cv2.boxFilter(np.dstack([weight, mean * weight]).astype(np.float32), -1,
                             (side, side), normalize=False, borderType=cv2.BORDER_CONSTANT)
        around = np.where(sums[..., 0] > 0, sums[..., 1] / np.maximum(sums[..., 0], 1e-12), 0)
        return 100.0 * weight * (mean - around)

    have = np.where(total > 0, count / np.maximum(total, 1), 0).reshape(rows, cols)
    return np.stack([have, 100.0 * mean, mean / top, 100.0 * spread, relative(5),
                     relative(3)], axis=-1).astype(np.float32)


def scenes_for_the_reference():
    """Frames whose depth inputs the plain reference must match bit for bit: the tilted
    table, with sensor noise, with holes and NaN / inf, as float64 and Fortran-ordered."""
    depth, _ = tilted_scene()
    rng = np.random.default_rng(5)
    noisy = depth + rng.normal(0, 0.003, depth.shape).astype(np.float32)
    holes = noisy.copy()
    holes[rng.random(depth.shape) < 0.3] = 0
    holes[rng.random(depth.shape) < 0.05] = np.nan
    holes[rng.random(depth.shape) < 0.01] = np.inf
    return {"clean": depth, "noisy": noisy, "holes": holes,
            "float64": noisy.astype(np.float64), "fortran": np.asfortranarray(holes)}


@pytest.mark.parametrize("mode, size", [("full", 448), ("full", 224), ("crop", 224)])
def test_the_depth_inputs_equal_a_plain_reference_bit_for_bit(mode, size):
    geo = plan_geometry(HEIGHT, WIDTH, mode, size)
    for name, depth in scenes_for_the_reference().items():
        got = patch_depth(depth, geo)
        assert got.tobytes() == reference_patch_depth(depth, geo).tobytes(), name


def test_the_percentile_is_numpys_to_the_bit(rng):
    for n in (1, 2, 3, 50, 51, 99, 4787, 10_001):
        values = rng.normal(size=n) * rng.choice([1e-3, 1.0, 1e3], n)
        for q in (0, 1, 50, 98, 99.9, 100):
            assert depth_inputs._percentile(values.copy(), q) == np.percentile(values, q), (n, q)
