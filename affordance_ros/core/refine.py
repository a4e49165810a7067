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

from .geometry import FrameGeometry

#: Default radius (patch cells) and regulariser: of the radii 0 to 2 cells, half a cell gave
#: the most top-1 picks inside the graspable region on the UMD-i dev images
#: (``bench/pixel_picks.py``); two cells spread the map over neighbouring parts again.
RADIUS_CELLS = 0.5
EPS = 1e-3
#: The shrunk copy's box radius aimed for: small enough to be cheap, large enough that the
#: shrink does not blur the coefficients beyond the window they are fitted on.
_SHRUNK_RADIUS = 4


def guided_filter(heat: np.ndarray, rgb: np.ndarray, radius_px: float,
                  eps: float) -> np.ndarray:
    """``heat`` (H, W) filtered with the grey levels of ``rgb`` (H, W, 3 uint8) as guide, box
    radius ``radius_px`` original pixels, regulariser ``eps`` (grey levels in [0, 1]: edges
    with a standard deviation well above sqrt(eps) are kept); float32 clipped to [0, 1]."""
    if rgb.shape[:2] != heat.shape:
        raise ValueError(f"frame is {rgb.shape[:2]}, heatmap is {heat.shape}")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"guide must be an RGB uint8 frame, got {rgb.dtype} {rgb.shape}")
    if radius_px < 1:
        raise ValueError(f"guided filter radius must be at least 1 pixel, got {radius_px:g}")
    if eps <= 0:
        raise ValueError(f"guided filter eps must be positive, got {eps:g}")
    height, width = heat.shape
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    shrink = max(1, int(radius_px // _SHRUNK_RADIUS))
    small = (max(1, round(width / shrink)), max(1, round(height / shrink)))
    i_small = cv2.resize(grey, small, interpolation=cv2.INTER_LINEAR).astype(np.float32)
    p_small = cv2.resize(np.asarray(heat, np.float32), small, interpolation=cv2.INTER_LINEAR)
    box = (2 * max(1, round(radius_px / shrink)) + 1,) * 2

    def mean(x: np.ndarray) -> np.ndarray:
        return cv2.blur(x, box, borderType=cv2.BORDER_REFLECT)

    mean_i, mean_p = mean(i_small), mean(p_small)
    var_i = mean(i_small * i_small) - mean_i * mean_i
    # The guide stays in grey levels 0..255 (no full-frame rescale), so eps scales by 255^2.
    a = (mean(i_small * p_small) - mean_i * mean_p) / (var_i + np.float32(eps * 255.0 ** 2))
    b = mean_p - a * mean_i
    a_full = cv2.resize(mean(a), (width, height), interpolation=cv2.INTER_LINEAR)
    out = cv2.resize(mean(b), (width, height), interpolation=cv2.INTER_LINEAR)
    cv2.accumulateProduct(a_full, grey.astype(np.float32), out)  # out += a * guide
    return np.clip(out, 0.0, 1.0, out=out)


def refine(heat: np.ndarray, rgb: np.ndarray, geo: FrameGeometry,
           radius_cells: float = RADIUS_CELLS, eps: float = EPS) -> np.ndarray:
    """The heatmap made to stop at the frame's edges: a guided filter whose radius is
    ``radius_cells`` patch cells of this frame (so one setting means the same at any frame
    size); ``radius_cells`` 0 returns ``heat`` itself, unrefined."""
    if radius_cells < 0:
        raise ValueError(f"refinement radius must be >= 0 cells, got {radius_cells:g}")
    if radius_cells == 0:
        return heat
    return guided_filter(heat, rgb, max(1.0, radius_cells * geo.cell_size), eps)
