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


def _shrink(radius_px: float) -> int:
    """The factor the coefficients' copy is shrunk by."""
    return max(1, int(radius_px // _SHRUNK_RADIUS))


def _shrunk_size(radius_px: float, height: int, width: int) -> tuple[int, int]:
    """(width, height) of the copy the coefficients are fitted on."""
    shrink = _shrink(radius_px)
    return max(1, round(width / shrink)), max(1, round(height / shrink))


def guided_filter(heat: np.ndarray, rgb: np.ndarray, radius_px: float,
                  eps: float) -> np.ndarray:
    """``heat`` (H, W) filtered with the grey levels of ``rgb`` (H, W, 3 uint8) as guide, box
    radius ``radius_px`` original pixels, regulariser ``eps`` (grey levels in [0, 1]: edges
    with a standard deviation well above sqrt(eps) are kept); float32 clipped to [0, 1]."""
    _check_guide(rgb, heat.shape, radius_px, eps)
    small = _shrunk_size(radius_px, *heat.shape)
    shrunk = cv2.resize(np.asarray(heat, np.float32), small, interpolation=cv2.INTER_LINEAR)
    return _filter(shrunk, rgb, radius_px, eps)


def refined_heatmap(grid_scores: np.ndarray, rgb: np.ndarray, geo: FrameGeometry,
                    radius_cells: float, eps: float = EPS) -> np.ndarray:
    """The frame's heatmap (:func:`heatmap.heatmap` of the grid) made to stop at the frame's
    edges: :func:`guided_filter` with a radius of ``radius_cells`` patch cells of this frame
    (one setting means the same at any frame size), its shrunk copy drawn from the grid
    directly, so the unrefined full-size map is never made. ``radius_cells`` 0: the
    unrefined heatmap."""
    if radius_cells < 0:
        raise ValueError(f"refinement radius must be >= 0 cells, got {radius_cells:g}")
    if radius_cells == 0:
        return hm.heatmap(grid_scores, geo)
    radius_px = max(1.0, radius_cells * geo.cell_size)
    _check_guide(rgb, (geo.height, geo.width), radius_px, eps)
    small = _shrunk_size(radius_px, geo.height, geo.width)
    return _filter(hm.upsample(hm.normalise(grid_scores), geo, small), rgb, radius_px, eps)


def _filter(shrunk: np.ndarray, rgb: np.ndarray, radius_px: float, eps: float) -> np.ndarray:
    """The guided filter of the map whose shrunk copy is ``shrunk`` (the coefficients are
    fitted at that size and applied to the full-size grey frame)."""
    height, width = rgb.shape[:2]
    small = (shrunk.shape[1], shrunk.shape[0])
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    i_small = cv2.resize(grey, small, interpolation=cv2.INTER_LINEAR).astype(np.float32)
    box = (2 * max(1, round(radius_px / _shrink(radius_px))) + 1,) * 2

    def mean(x: np.ndarray) -> np.ndarray:
        return cv2.blur(x, box, borderType=cv2.BORDER_REFLECT)

    mean_i, mean_p = mean(i_small), mean(shrunk)
    var_i = mean(i_small * i_small) - mean_i * mean_i
    # The guide stays in grey levels 0..255 (no full-frame rescale), so eps scales by 255^2.
    a = (mean(i_small * shrunk) - mean_i * mean_p) / (var_i + np.float32(eps * 255.0 ** 2))
    b = mean_p - a * mean_i
    # out = a * guide + b at full size, in two passes over it and no float copy of the guide
    out = cv2.resize(mean(a), (width, height), interpolation=cv2.INTER_LINEAR)
    np.multiply(out, grey, out=out)
    out += cv2.resize(mean(b), (width, height), interpolation=cv2.INTER_LINEAR)
    return np.clip(out, 0.0, 1.0, out=out)
