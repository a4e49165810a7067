"""Image files: reading RGB frames with clear errors, writing PNGs atomically, panels."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..errors import AffordanceError
from .atomic import write_bytes


class ImageFileError(AffordanceError, ValueError):
    """A path that is missing or is not a readable image."""


def read_rgb(path: str | Path) -> np.ndarray:
    """HxWx3 uint8 RGB from an image file (any format OpenCV reads)."""
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(f"{path}: no such file")
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise ImageFileError(f"{path}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB (or single-channel) image as PNG via a temp file and rename."""
    path = Path(path)
    image = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise ImageFileError(f"{path}: PNG encoding failed")
    return write_bytes(path, encoded.tobytes())


def panel(images: Sequence[np.ndarray], titles: Sequence[str], height: int = 320) -> np.ndarray:
    """Side-by-side RGB images scaled to one height, each with a title bar."""
    tiles = []
    for image, title in zip(images, titles, strict=True):
        scale = height / image.shape[0]
        tile = cv2.resize(image, (max(1, round(image.shape[1] * scale)), height),
                          interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        bar = np.full((24, tile.shape[1], 3), 255, np.uint8)
        cv2.putText(bar, title, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
        tiles.append(np.vstack([bar, tile]))
    gap = np.full((height + 24, 4, 3), 255, np.uint8)
    out = [tiles[0]]
    for tile in tiles[1:]:
        out += [gap, tile]
    return np.hstack(out)
