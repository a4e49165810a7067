"""Image files: reading RGB frames with clear errors, writing PNGs atomically, panels."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..errors import AffordanceError
from .atomic import write_bytes
from .encodings import EncodingError, check_pixels, declared_size


class ImageFileError(AffordanceError, ValueError):
    """A path that is missing or is not a readable image."""


def read_rgb(path: str | Path, max_pixels: int | None = None) -> np.ndarray:
    """HxWx3 uint8 RGB from an image file (any format OpenCV reads).

    With ``max_pixels``, a bigger image is refused: a PNG or JPEG from its header, before
    decoding (a tiny file can declare a frame too big to allocate), another format once decoded.
    """
    path = Path(path)
    if path.is_dir():
        raise ImageFileError(f"{path}: is a directory, not an image file")
    if not path.is_file():
        raise ImageFileError(f"{path}: no such file")
    return decode_rgb(np.fromfile(str(path), dtype=np.uint8), path, max_pixels)


def decode_rgb(data: bytes | np.ndarray, what: str | Path,
               max_pixels: int | None = None) -> np.ndarray:
    """HxWx3 uint8 RGB from the bytes of an image file, as :func:`read_rgb` reads the file
    (EXIF orientation applied); ``what`` names it in the error, ``max_pixels`` as there."""
    buf = np.frombuffer(data, np.uint8) if isinstance(data, bytes) else data
    try:
        if max_pixels is not None and (size := declared_size(buf, str(what))):
            check_pixels(*size, max_pixels, f"{what}:")
        image = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if image is not None and max_pixels is not None:  # also formats with no header reader
            check_pixels(*image.shape[:2], max_pixels, f"{what}:")
    except EncodingError as exc:
        raise ImageFileError(str(exc)) from None
    except cv2.error as exc:  # OpenCV's own limits, e.g. its CV_IO_MAX_IMAGE_PIXELS
        reason = " ".join(str(exc).split())
        raise ImageFileError(f"{what}: not a readable image ({reason})") from None
    if image is None:
        raise ImageFileError(f"{what}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def encode_png(rgb: np.ndarray, what: str | Path = "image") -> bytes:
    """PNG bytes of an RGB (or single-channel, 8 or 16 bit) image."""
    image = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise ImageFileError(f"{what}: PNG encoding failed")
    return encoded.tobytes()


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB (or single-channel) image as PNG via a temp file and rename."""
    return write_bytes(path, encode_png(rgb, path))


def write_npy(path: str | Path, array: np.ndarray) -> Path:
    """Write an array as a ``.npy`` file via a temp file and rename."""
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return write_bytes(path, buffer.getvalue())


#: A panel's tile is at most this many times as wide as the panel is high: a 5000x4 frame
#: scaled to the height would be 400 000 pixels wide, more than PNG encoders take.
MAX_TILE_ASPECT = 4


def panel(images: Sequence[np.ndarray], titles: Sequence[str], height: int = 320) -> np.ndarray:
    """Side-by-side RGB images scaled to one height (one wider than MAX_TILE_ASPECT times
    it: to that width, centred on white), each with a title bar."""
    tiles = []
    for image, title in zip(images, titles, strict=True):
        scale = min(height / image.shape[0], MAX_TILE_ASPECT * height / image.shape[1])
        tile = cv2.resize(image, (max(1, round(image.shape[1] * scale)),
                                  max(1, min(height, round(image.shape[0] * scale)))),
                          interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        above = (height - tile.shape[0]) // 2
        tile = cv2.copyMakeBorder(tile, above, height - tile.shape[0] - above, 0, 0,
                                  cv2.BORDER_CONSTANT, value=(255, 255, 255))
        bar = np.full((24, tile.shape[1], 3), 255, np.uint8)
        cv2.putText(bar, title, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
        tiles.append(np.vstack([bar, tile]))
    gap = np.full((height + 24, 4, 3), 255, np.uint8)
    out = [tiles[0]]
    for tile in tiles[1:]:
        out += [gap, tile]
    return np.hstack(out)
