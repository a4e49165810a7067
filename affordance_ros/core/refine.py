"""Edge-aware refinement of an upsampled heatmap, guided by the frame.

The heatmap is a bilinear upsample of a patch grid, so it is smooth across object edges: a
handle's score spills onto the table beside it. A guided filter (He, Sun and Tang, "Guided
Image Filtering", ECCV 2010) fits the heatmap, in every window, as a linear function of the
frame's grey levels, so where the frame has an edge the map can step with it and where the
frame is flat the map stays smooth. This is the fast variant (He and Sun 2015): the
coefficients are computed on a copy shrunk by a factor ``s`` (the heatmap carries nothing
finer than a patch, and the coefficients are smooth by construction) and applied to the
full-resolution grey frame, so edges stay sharp. OpenCV box filters only (there is no
``ximgproc`` in opencv-python-headless).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import heatmap as hm
from .geometry import FrameGeometry

#: Regulariser: of 1e-3 and 1e-2, neither did better at any radius on the UMD-i dev images
#: (``bench/pixel_picks.py``), and 1e-3 keeps fainter edges. The radius is the node
#: parameter ``refine_radius``.
EPS = 1e-3
#: The shrunk copy's box radius aimed for: small enough to be cheap, large enough that the
#: shrink does not blur the coefficients beyond the window they are fitted on.
_SHRUNK_RADIUS = 4


def _check_guide(rgb: np.ndarray, shape: tuple[int, int], radius_px: float,
                 eps: float) -> None:
    if rgb.shape[:2] != shape:
        raise ValueError(f"frame is {rgb.shape[:2]}, heatmap is {shape}")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"guide must be an RGB uint8 frame, got {rgb.dtype} {rgb.shape}")
    if radius_px < 1:
        raise ValueError(f"guided filter radius must be at least 1 pixel, got {radius_px:g}")
    if eps <= 0:
        raise ValueError(f"guided filter eps must be positive, got {eps:g}")


def _radius_px(radius_cells: float, geo: FrameGeometry) -> float:
    """The box radius in pixels of this frame for a radius in patch cells (at least 1)."""
    return max(1.0, radius_cells * geo.cell_size)


def _shrink(radius_px: float) -> int:
    """The factor the coefficients' copy is shrunk by."""
    return max(1, int(radius_px // _SHRUNK_RADIUS))


def _shrunk_size(radius_px: float, height: int, width: int) -> tuple[int, int]:
    """(width, height) of the copy the coefficients are fitted on."""
    shrink = _shrink(radius_px)
    return max(1, round(width / shrink)), max(1, round(height / shrink))


@dataclass(frozen=True)
class Guide:
    """The part of the filter that depends only on the frame and the radius: the grey frame
    and, at the shrunk size, its local means and regularised variance. Every map refined on
    one frame (each task's of a head file) can share one."""

    grey: np.ndarray      # (H, W) uint8
    small: np.ndarray     # the grey frame at the shrunk size, float32
    mean_i: np.ndarray
    denominator: np.ndarray   # local variance + eps (in grey levels squared)
    box: tuple[int, int]

    def fits(self, shape: tuple[int, int], radius_px: float) -> bool:
        """Whether this guide was made for a (H, W) frame and this radius."""
        small = _shrunk_size(radius_px, *shape)
        return (self.grey.shape == shape and self.small.shape == (small[1], small[0])
                and self.box == _box(radius_px))


def frame_guide(rgb: np.ndarray, geo: FrameGeometry, radius_cells: float,
                eps: float = EPS) -> Guide | None:
    """The guide :func:`refined_heatmap` fits every map of this frame on (None for radius
    0: nothing to refine)."""
    if radius_cells == 0:
        return None
    radius_px = _radius_px(radius_cells, geo)
    _check_guide(rgb, (geo.height, geo.width), radius_px, eps)
    return _guide(rgb, radius_px, _shrunk_size(radius_px, geo.height, geo.width), eps)


def _guide(rgb: np.ndarray, radius_px: float, small: tuple[int, int], eps: float) -> Guide:
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    i_small = cv2.resize(grey, small, interpolation=cv2.INTER_LINEAR).astype(np.float32)
    box = _box(radius_px)
    mean_i = _mean(i_small, box)
    var_i = _mean(i_small * i_small, box) - mean_i * mean_i
    # The guide stays in grey levels 0..255 (no full-frame rescale), so eps scales by 255^2.
    return Guide(grey, i_small, mean_i, var_i + np.float32(eps * 255.0 ** 2), box)


def _box(radius_px: float) -> tuple[int, int]:
    """The box filter's size on the shrunk copy."""
    return (2 * max(1, round(radius_px / _shrink(radius_px))) + 1,) * 2


def _mean(x: np.ndarray, box: tuple[int, int]) -> np.ndarray:
    return cv2.blur(x, box, borderType=cv2.BORDER_REFLECT)


def guided_filter(heat: np.ndarray, rgb: np.ndarray, radius_px: float,
                  eps: float) -> np.ndarray:
    """``heat`` (H, W) filtered with the grey levels of ``rgb`` (H, W, 3 uint8) as guide, box
    radius ``radius_px`` original pixels, regulariser ``eps`` (grey levels in [0, 1]: edges
    with a standard deviation well above sqrt(eps) are kept); float32 clipped to [0, 1]."""
    _check_guide(rgb, heat.shape, radius_px, eps)
    small = _shrunk_size(radius_px, *heat.shape)
    shrunk = cv2.resize(np.asarray(heat, np.float32), small, interpolation=cv2.INTER_LINEAR)
    return _filter(shrunk, _guide(rgb, radius_px, small, eps))


def refined_heatmap(grid_scores: np.ndarray, rgb: np.ndarray, geo: FrameGeometry,
                    radius_cells: float, eps: float = EPS,
                    guide: Guide | None = None) -> np.ndarray:
    """The frame's heatmap (:func:`heatmap.heatmap` of the grid) made to stop at the frame's
    edges: :func:`guided_filter` with a radius of ``radius_cells`` patch cells of this frame
    (one setting means the same at any frame size), its shrunk copy drawn from the grid
    directly, so the unrefined full-size map is never made. ``radius_cells`` 0: the
    unrefined heatmap. ``guide``: this frame's :func:`frame_guide` for these settings, made
    once for all the maps of a frame (made here when None)."""
    if radius_cells < 0:
        raise ValueError(f"refinement radius must be >= 0 cells, got {radius_cells:g}")
    if radius_cells == 0:
        return hm.heatmap(grid_scores, geo)
    radius_px = _radius_px(radius_cells, geo)
    small = _shrunk_size(radius_px, geo.height, geo.width)
    if guide is None:
        guide = frame_guide(rgb, geo, radius_cells, eps)
    elif not guide.fits((geo.height, geo.width), radius_px):
        raise ValueError(f"the guide is for a {guide.grey.shape} frame and a box of "
                         f"{guide.box[0]} px on {guide.small.shape}, not "
                         f"{(geo.height, geo.width)} at {radius_cells:g} cells")
    return _filter(hm.upsample(hm.normalise(grid_scores), geo, small), guide)


def _filter(shrunk: np.ndarray, guide: Guide) -> np.ndarray:
    """The guided filter of the map whose shrunk copy is ``shrunk`` (the coefficients are
    fitted at that size and applied to the full-size grey frame)."""
    height, width = guide.grey.shape
    mean_p = _mean(shrunk, guide.box)
    a = (_mean(guide.small * shrunk, guide.box) - guide.mean_i * mean_p) / guide.denominator
    b = mean_p - a * guide.mean_i
    # out = a * guide + b at full size, in two passes over it and no float copy of the guide
    out = cv2.resize(_mean(a, guide.box), (width, height), interpolation=cv2.INTER_LINEAR)
    np.multiply(out, guide.grey, out=out)
    out += cv2.resize(_mean(b, guide.box), (width, height), interpolation=cv2.INTER_LINEAR)
    return np.clip(out, 0.0, 1.0, out=out)
