"""Edge-aware refinement: the guided filter's formula, that it makes the heatmap stop at
the frame's edges, and its arguments."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from affordance_ros.core import heatmap as hm
from affordance_ros.core.geometry import plan_geometry
from affordance_ros.core.images import read_rgb
from affordance_ros.core.refine import (
    EPS,
    _shrink,
    frame_guide,
    guided_filter,
    refined_heatmap,
)


def _step_frame(height: int = 120, width: int = 160, edge: int = 70) -> np.ndarray:
    rgb = np.full((height, width, 3), 40, np.uint8)
    rgb[:, edge:] = 200
    return rgb


def _reference(heat: np.ndarray, rgb: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """He et al.'s algorithm 1 at full resolution, grey guide in [0, 1]."""
    guide = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0
    p = heat.astype(np.float64)

    def mean(x: np.ndarray) -> np.ndarray:
        return cv2.blur(x, (2 * radius + 1,) * 2, borderType=cv2.BORDER_REFLECT)

    var = mean(guide * guide) - mean(guide) ** 2
    a = (mean(guide * p) - mean(guide) * mean(p)) / (var + eps)
    b = mean(p) - a * mean(guide)
    return np.clip(mean(a) * guide + mean(b), 0, 1)


def test_small_radius_is_he_et_al_at_full_resolution():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    heat = cv2.GaussianBlur(rng.random((60, 80)).astype(np.float32), (0, 0), 4)
    for eps in (1e-3, 1e-2):
        ours = guided_filter(heat, rgb, 3, eps)
        assert ours.dtype == np.float32 and ours.shape == heat.shape
        np.testing.assert_allclose(ours, _reference(heat, rgb, 3, eps), atol=2e-4)


def test_the_refined_map_stops_at_the_frame_edges():
    rgb = np.full((120, 160, 3), 40, np.uint8)
    rgb[:, 70:90] = 200                       # a bright handle on a dark table
    handle = np.zeros((120, 160), np.float32)
    handle[:, 70:90] = 1.0
    blurred = cv2.GaussianBlur(handle, (0, 0), 10)   # spills as an upsampled grid does
    blurred /= blurred.max()
    refined = guided_filter(blurred, rgb, 10, 1e-3)
    assert np.flatnonzero(refined[60] >= 0.5).tolist() == list(range(70, 90))
    assert np.flatnonzero(blurred[60] >= 0.5).tolist() != list(range(70, 90))
    # a step across each edge, where the blur only slopes
    assert refined[60, 71] - refined[60, 68] > 0.3 > blurred[60, 71] - blurred[60, 68]
    assert refined[60, 88] - refined[60, 91] > 0.3 > blurred[60, 88] - blurred[60, 91]


def test_constant_heat_stays_constant_and_values_stay_in_range():
    rgb = np.random.default_rng(1).integers(0, 256, (90, 120, 3), dtype=np.uint8)
    flat = np.full((90, 120), 0.25, np.float32)
    np.testing.assert_allclose(guided_filter(flat, rgb, 20, 1e-3), 0.25, atol=1e-5)
    spiky = (np.random.default_rng(2).random((90, 120)) > 0.5).astype(np.float32)
    out = guided_filter(spiky, rgb, 20, 1e-4)
    assert out.min() >= 0.0 and out.max() <= 1.0 and np.isfinite(out).all()


@pytest.mark.parametrize(("height", "width"), [(120, 160), (480, 640), (97, 203)])
def test_the_grid_refined_is_the_heatmap_refined(height, width):
    """refined_heatmap draws the filter's shrunk copy from the grid, never making the
    full-size unrefined map: the same as guided_filter on heatmap.heatmap, radius in cells,
    and 0 cells the unrefined heatmap itself."""
    geo = plan_geometry(height, width, "full", 224)
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    rgb[:, width // 3:] //= 3                     # an edge for the map to step at
    scores = rng.normal(size=geo.grid)
    heat = hm.heatmap(scores, geo)
    np.testing.assert_array_equal(refined_heatmap(scores, rgb, geo, 0.0), heat)
    for cells in (0.5, 1.0, 2.0):
        ours = refined_heatmap(scores, rgb, geo, cells, 1e-3)
        assert ours.dtype == np.float32 and ours.shape == (height, width)
        expected = guided_filter(heat, rgb, max(1.0, cells * geo.cell_size), 1e-3)
        assert np.abs(ours - expected).max() < 6e-3   # warps interpolate in 1/32 cells
        assert np.abs(ours - expected).mean() < 1e-3
    assert geo.cell_size == pytest.approx(np.sqrt(width / 16 * height / 16))


def test_maps_of_one_frame_share_its_guide_and_come_out_the_same():
    """Each task's map refined on the frame's one guide (what the node does for a head
    file's tasks) is exactly the map refined on its own; a guide of another frame size or
    radius is refused, and radius 0 needs none."""
    geo = plan_geometry(120, 160, "full", 224)
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    rgb[:, 50:] //= 3
    guide = frame_guide(rgb, geo, 0.5)
    for seed in range(3):
        scores = np.random.default_rng(seed).normal(size=geo.grid)
        np.testing.assert_array_equal(refined_heatmap(scores, rgb, geo, 0.5, guide=guide),
                                      refined_heatmap(scores, rgb, geo, 0.5))
    for cells in (0.7, 2.0):   # the same shrunk size with a wider box, and a smaller copy
        with pytest.raises(ValueError, match="the guide is for a"):
            refined_heatmap(scores, rgb, geo, cells, guide=guide)
    other = plan_geometry(60, 80, "full", 224)
    with pytest.raises(ValueError, match="the guide is for a"):
        refined_heatmap(scores, rgb[:60, :80], other, 0.5, guide=guide)
    assert frame_guide(rgb, geo, 0.0) is None


@pytest.mark.parametrize("call, message", [
    (lambda h, f: guided_filter(h, f[:10], 5, 1e-3), "frame is"),
    (lambda h, f: guided_filter(h, f, 0.5, 1e-3), "radius"),
    (lambda h, f: guided_filter(h, f, 5, 0.0), "eps"),
    (lambda h, f: guided_filter(h, f[..., 0], 5, 1e-3), "RGB"),
    (lambda h, f: refined_heatmap(np.zeros((16, 16)), f, plan_geometry(120, 160, "full", 224),
                                  -1.0), "radius"),
    (lambda h, f: refined_heatmap(np.zeros((16, 16)), f[:60], plan_geometry(120, 160, "full",
                                                                             224), 1.0),
     "frame is"),
])
def test_bad_arguments_say_what_is_wrong(call, message):
    with pytest.raises(ValueError, match=message):
        call(np.zeros((120, 160), np.float32), _step_frame())


def _fast_and_exact(rgb: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """refined_heatmap at the default half-cell radius and He et al.'s filter of the same
    heatmap fitted at full resolution, on ``rgb`` with random grid scores."""
    geo = plan_geometry(rgb.shape[0], rgb.shape[1], "full", 224)
    scores = np.random.default_rng(seed).normal(size=geo.grid)
    radius = max(1.0, 0.5 * geo.cell_size)
    assert _shrink(radius) > 1                    # the fast path: fitted on a shrunk copy
    exact = _reference(hm.heatmap(scores, geo), rgb, round(radius), EPS)
    return refined_heatmap(scores, rgb, geo, 0.5), exact


def _assert_close_to_exact(fast: np.ndarray, exact: np.ndarray) -> None:
    assert np.abs(fast - exact).max() < 0.05 and np.abs(fast - exact).mean() < 0.005


@pytest.mark.parametrize("name", ("hammer_04", "ladle_03", "trowel_01"))
def test_the_fast_filter_is_the_full_resolution_one_on_real_frames(umd_dir, name):
    """Fitting the coefficients on the shrunk copy (He and Sun's fast filter) gives the map
    that fitting them at full resolution gives, on UMD-i frames large enough to shrink."""
    rgb = read_rgb(sorted(umd_dir.glob(f"{name}/*_rgb.jpg"))[0])
    _assert_close_to_exact(*_fast_and_exact(rgb, 0))


def test_the_fast_filter_is_the_full_resolution_one_on_a_camera_sized_frame():
    """The same on a 640x480 frame: a bright box on a dark table, with sensor noise."""
    rgb = np.full((480, 640, 3), 60.0)
    rgb[120:360, 200:440] = 190.0
    noise = np.random.default_rng(1).normal(0.0, 6.0, rgb.shape)
    rgb = np.clip(cv2.GaussianBlur(rgb, (0, 0), 2) + noise, 0, 255).astype(np.uint8)
    _assert_close_to_exact(*_fast_and_exact(rgb, 2))
