"""A data directory's depth, for depth heads: ``depth/<image stem>.png`` beside each image
(16-bit millimetres, 0 = none), as ``import-umd``, ``import-bag`` and ``import-images``
write it, read into the patch geometry of :mod:`..core.depth_inputs`.

Training, the cross-validation and ``evaluate`` of a depth head read it here. An image
whose depth is missing or unusable (no file, a file that is not 16-bit millimetres, too
little depth in the node's ``depth_min``..``depth_max`` range, no support plane) enters
with :func:`no_depth` inputs, whose ``valid`` share is 0 everywhere: explicitly no depth,
named in one warning, so a data directory with one such frame still trains and every image
stays in the comparison with the RGB kinds. (The node refuses such a frame instead: a
planner should not act on it.)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from ..config import configured
from ..core.backbone import Features
from ..core.depth_inputs import DEPTH_WIDTH, DepthInputError, with_depth
from ..core.encodings import millimetres_to_metres
from ..core.geometry import depth_in_range
from ..errors import AffordanceError, some
from .datadir import DataDir

DEPTH_DIR = "depth"


class DepthFileError(AffordanceError, ValueError):
    """A depth file that cannot be read as 16-bit millimetres."""


def depth_file(data: DataDir, image_path: str) -> Path:
    """Where the data directory keeps the depth of ``image_path`` (it may not exist)."""
    return data.root / DEPTH_DIR / f"{Path(image_path).stem}.png"


def read_depth_m(path: str | Path) -> np.ndarray:
    """A 16-bit millimetre depth PNG as (H, W) float32 metres, 0 where there is none (as
    the node converts 16UC1); a DepthFileError naming the file when it is not one."""
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise DepthFileError(f"{path}: not a readable image")
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise DepthFileError(f"{path}: depth must be one 16-bit channel of millimetres, got "
                             f"{depth.dtype} x {1 if depth.ndim == 2 else depth.shape[2]}")
    return millimetres_to_metres(depth)


def no_depth(features: Features) -> Features:
    """``features`` with the depth inputs of a frame without depth: every patch ``valid``
    0 and nothing else (see the module text)."""
    rows, cols = features.grid
    return replace(features, depth=np.zeros((rows, cols, DEPTH_WIDTH), np.float32))


def data_depth_features(data: DataDir, features: Mapping[str, Features],
                        warn: Callable[[str], object] | None = None
                        ) -> dict[str, Features]:
    """Each image's features carrying its depth inputs from the data directory, those
    without usable depth as :func:`no_depth` (one warning names them and why). Depths
    outside the configured range count as none, as the node's pipeline reads a frame's, so
    a head is trained on the inputs it will be scored on."""
    out, missing = {}, []
    low, high = float(configured("depth_min")), float(configured("depth_max"))
    for image, found in features.items():
        path = depth_file(data, image)
        try:
            if not path.is_file():
                raise DepthInputError("no depth file")
            out[image] = with_depth(found, depth_in_range(read_depth_m(path), low, high))
        except (DepthInputError, DepthFileError) as exc:
            out[image] = no_depth(found)
            missing.append(f"{image} ({exc})")
    if missing and warn is not None:
        warn(f"{len(missing)} of {len(features)} images have no usable depth in "
             f"{data.root / DEPTH_DIR}, so their patches enter a depth head as no depth "
             f"(valid 0): {some(missing)}")
    return out
