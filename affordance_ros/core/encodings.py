"""ROS image messages <-> numpy arrays, without importing ROS.

Everything here works on duck-typed messages: anything with the sensor_msgs/Image fields
(``height, width, encoding, is_bigendian, step, data``) or CompressedImage fields
(``format, data``). That covers rclpy messages (``data`` is ``array.array('B')``), rosbags
messages (``data`` is a numpy uint8 array) and plain test doubles alike, so the decoding
logic can be tested and reused offline. Input comes from the network and is untrusted: every
failure is an :class:`EncodingError` with a one-line message, never a crash.
"""

from __future__ import annotations

import array
import re
from dataclasses import asdict, dataclass
from typing import Any, TypeVar

import cv2
import numpy as np

from ..errors import AffordanceError

__all__ = [
    "COLOUR_ENCODINGS",
    "DEPTH_ENCODINGS",
    "EncodingError",
    "ImageFields",
    "check_pixels",
    "compressed_to_rgb",
    "declared_size",
    "depth_to_metres",
    "image_to_rgb",
    "millimetres_to_metres",
    "rgb_to_fields",
    "scalar_to_fields",
]

_Msg = TypeVar("_Msg")


class EncodingError(AffordanceError, ValueError):
    """A message that cannot be decoded; str() is one line saying what and why."""



# encoding -> (numpy dtype without byte order, channels): the wire layout of one pixel.
_COLOUR_LAYOUT: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "mono16": ("u2", 1),
    "yuv422": ("u1", 2),
    "yuv422_yuy2": ("u1", 2),
    "bayer_rggb8": ("u1", 1),
    "bayer_bggr8": ("u1", 1),
    "bayer_gbrg8": ("u1", 1),
    "bayer_grbg8": ("u1", 1),
}
_DEPTH_LAYOUT: dict[str, tuple[str, int]] = {
    "16UC1": ("u2", 1),  # millimetres
    "32FC1": ("f4", 1),  # metres
}

COLOUR_ENCODINGS: tuple[str, ...] = tuple(_COLOUR_LAYOUT)
DEPTH_ENCODINGS: tuple[str, ...] = tuple(_DEPTH_LAYOUT)
#: One byte per pixel: the encodings of a label mask (neither colour nor depth).
MASK_ENCODINGS: tuple[str, ...] = ("mono8", "8UC1")

# OpenCV names Bayer patterns by the 2x2 block starting at (1, 1), ROS by the one at (0, 0),
# so each ROS pattern maps to the "diagonally opposite" cv2 name (verified by the tests).
_BAYER_CODES: dict[str, int] = {
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}
_YUV_CODES: dict[str, int] = {
    "yuv422": cv2.COLOR_YUV2RGB_UYVY,  # ROS yuv422 is UYVY byte order
    "yuv422_yuy2": cv2.COLOR_YUV2RGB_YUY2,
}
# Generic OpenCV-type single-channel encodings (16UC1, 32FC1, 8UC1, 64FC1, ...) hold depth
# or other scalar data, never colour.
_GENERIC_SCALAR = re.compile(r"^(8|16|32|64)[USF]C1$")

# HxW array dtype -> (encoding, little-endian wire dtype) for scalar_to_fields.
_SCALAR_WIRE: dict[np.dtype, tuple[str, str]] = {
    np.dtype(np.float32): ("32FC1", "<f4"),
    np.dtype(np.uint8): ("mono8", "u1"),
    np.dtype(np.uint16): ("16UC1", "<u2"),
}

_COMPRESSED_CODECS: frozenset[str] = frozenset({"jpeg", "jpg", "png"})
# Compressed payloads whose pixels are already RGB after imdecode (imdecode assumes BGR).
_RGB_ORDERED: frozenset[str] = frozenset({"rgb8", "rgba8", "rgb16", "rgba16"})
# Keep the pixels as sent: rotating by EXIF orientation would break camera calibration.
_IMDECODE_FLAGS: int = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI = b"\xff\xd8\xff"  # start of image, then the first marker's FF
# Signatures named in the error when the data is not the declared codec.
_SIGNATURES: tuple[tuple[bytes, str], ...] = (
    (_PNG_MAGIC, "PNG"),
    (_JPEG_SOI, "JPEG"),
    (b"RIFF", "RIFF (WebP)"),
    (b"BM", "BMP"),
    (b"GIF8", "GIF"),
    (b"II*\x00", "TIFF"),
    (b"MM\x00*", "TIFF"),
)
# JPEG start-of-frame markers (C0-CF except DHT C4, JPG C8, DAC CC) carry the frame size.
_JPEG_SOF: frozenset[int] = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


@dataclass(frozen=True)
class ImageFields:
    """The sensor_msgs/Image fields of an encoded image, independent of the message class."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: bytes

    def fill(self, msg: _Msg) -> _Msg:
        """Set the fields on an rclpy, rosbags or plain message (header untouched); returns it.

        ``data`` is converted to the container the message already holds, because rclpy
        validates a bytes value element by element in Python (slow) but takes an
        ``array.array('B')`` as is, and rosbags serialises only numpy arrays.
        """
        current = getattr(msg, "data", None)
        data: Any
        if isinstance(current, array.array):
            data = array.array("B", self.data)
        elif isinstance(current, np.ndarray):
            data = np.frombuffer(self.data, dtype=np.uint8).copy()
        else:
            data = self.data
        msg.height = self.height  # type: ignore[attr-defined]
        msg.width = self.width  # type: ignore[attr-defined]
        msg.encoding = self.encoding  # type: ignore[attr-defined]
        msg.is_bigendian = self.is_bigendian  # type: ignore[attr-defined]
        msg.step = self.step  # type: ignore[attr-defined]
        msg.data = data  # type: ignore[attr-defined]
        return msg

    def as_dict(self) -> dict[str, Any]:
        """Keyword arguments for a rosbags ``Image(header=..., **fields.as_dict())``.

        ``data`` is a read-only, zero-copy uint8 numpy view of the bytes, as rosbags expects.
        """
        fields = asdict(self)
        fields["data"] = np.frombuffer(self.data, dtype=np.uint8)
        return fields


def image_to_rgb(msg: object, max_pixels: int | None = None) -> np.ndarray:
    """HxWx3 uint8 RGB from a sensor_msgs/Image-like object."""
    encoding = _encoding(msg, "encoding")
    if encoding in _DEPTH_LAYOUT or _GENERIC_SCALAR.match(encoding):
        raise EncodingError(
            f"depth encoding {encoding!r} on a colour input; use depth_to_metres or one of "
            f"{', '.join(COLOUR_ENCODINGS)}"
        )
    if encoding not in _COLOUR_LAYOUT:
        raise EncodingError(
            f"unknown encoding {_short(encoding)}; supported: {', '.join(COLOUR_ENCODINGS)}"
        )
    pixels, buf = _pixels(msg, encoding, _COLOUR_LAYOUT[encoding], max_pixels)
    height, width = pixels.shape[:2]

    if encoding == "rgb8":
        rgb = pixels
    elif encoding == "bgr8":
        rgb = pixels[..., ::-1]
    elif encoding == "rgba8":
        rgb = pixels[..., :3]
    elif encoding == "bgra8":
        rgb = pixels[..., 2::-1]
    elif encoding == "mono8":
        rgb = np.repeat(pixels, 3, axis=2)
    elif encoding == "mono16":
        rgb = np.repeat((pixels >> 8).astype(np.uint8), 3, axis=2)
    elif encoding in _YUV_CODES:
        if width % 2:
            raise EncodingError(
                f"{encoding} needs an even width (2 pixels share chroma), got {width}x{height}"
            )
        rgb = _cvt(np.ascontiguousarray(pixels), _YUV_CODES[encoding], encoding)
    else:
        rgb = _cvt(np.ascontiguousarray(pixels[..., 0]), _BAYER_CODES[encoding], encoding)
    return _owned(rgb, buf)


def compressed_to_rgb(msg: object, max_pixels: int | None = None) -> np.ndarray:
    """HxWx3 uint8 RGB from a CompressedImage-like object (jpeg/png via cv2.imdecode)."""
    fmt = _encoding(msg, "format")
    codec, rgb_ordered = _compressed_format(fmt)
    buf = _as_uint8(_attr(msg, "data"), fmt)
    if buf.size == 0:
        raise EncodingError(f"compressed {codec} ({_short(fmt)}) has no data")
    what = f"compressed {codec} ({_short(fmt)}, {buf.size} bytes)"
    # Read the size from the declared codec's header before decoding, so a tiny file cannot
    # allocate a huge frame (imdecode would decode any format, whatever ``format`` says).
    height, width = _compressed_size(buf, codec, what)
    if max_pixels is not None:
        check_pixels(height, width, max_pixels, f"compressed {codec}")
    try:
        bgr = cv2.imdecode(buf, _IMDECODE_FLAGS)
    except cv2.error as exc:
        raise EncodingError(f"{what} could not be decoded: {exc}") from exc
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.size == 0:
        raise EncodingError(f"{what} could not be decoded")
    if bgr.shape[:2] != (height, width):  # the size checked above must be what was decoded
        raise EncodingError(
            f"{what} decoded to {bgr.shape[1]}x{bgr.shape[0]}, its header says {width}x{height}"
        )
    if bgr.dtype != np.uint8:  # defensive: IMREAD_COLOR already reduces to 8 bit
        bgr = (bgr >> 8).astype(np.uint8) if bgr.dtype == np.uint16 else bgr.astype(np.uint8)
    rgb = bgr if rgb_ordered else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(rgb)


def depth_to_metres(msg: object, max_pixels: int | None = None) -> np.ndarray:
    """HxW float32 metres from 16UC1 (millimetres) or 32FC1 (metres).

    0, NaN, inf and negatives -> NaN, so callers have one "no depth" value to test for.
    """
    encoding = _encoding(msg, "encoding")
    if encoding in _COLOUR_LAYOUT:
        raise EncodingError(
            f"colour encoding {encoding!r} on a depth input; expected one of "
            f"{', '.join(DEPTH_ENCODINGS)}"
        )
    if encoding not in _DEPTH_LAYOUT:
        raise EncodingError(
            f"unsupported depth encoding {_short(encoding)}; expected one of "
            f"{', '.join(DEPTH_ENCODINGS)}"
        )
    pixels, _ = _pixels(msg, encoding, _DEPTH_LAYOUT[encoding], max_pixels)
    values = pixels[..., 0]
    if encoding == "16UC1":
        metres = millimetres_to_metres(values)
    else:
        metres = values.astype(np.float32)  # always a copy, in native byte order
    metres[~(np.isfinite(metres) & (metres > 0))] = np.nan
    return metres


def millimetres_to_metres(millimetres: np.ndarray) -> np.ndarray:
    """float32 metres of 16-bit millimetres (16UC1, the data directory's depth PNGs): the one
    conversion, so a head is trained on the very metres the node scores it on."""
    return millimetres.astype(np.float32) / np.float32(1000.0)


def mask_to_uint8(msg: object, max_pixels: int | None = None) -> np.ndarray:
    """HxW uint8 from a mono8 / 8UC1 label mask; any other encoding is an EncodingError
    (channel 0 of an rgb8 image, or the high byte of a mono16 one, is not the mask)."""
    encoding = _encoding(msg, "encoding")
    if encoding not in MASK_ENCODINGS:
        raise EncodingError(f"label mask encoding {encoding!r}: expected "
                            f"{' or '.join(MASK_ENCODINGS)}")
    pixels, _ = _pixels(msg, encoding, ("u1", 1), max_pixels)
    return pixels[..., 0]


def rgb_to_fields(rgb: np.ndarray, encoding: str = "rgb8") -> ImageFields:
    """Image fields (rgb8 or bgr8, packed rows) for an HxWx3 uint8 RGB array."""
    if encoding not in ("rgb8", "bgr8"):
        raise EncodingError(f"rgb_to_fields supports rgb8 and bgr8, not {_short(encoding)}")
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3:
        raise EncodingError(f"rgb_to_fields needs an HxWx3 uint8 array, got {_describe(rgb)}")
    height, width, channels = rgb.shape
    if channels != 3 or height == 0 or width == 0:
        raise EncodingError(f"rgb_to_fields needs an HxWx3 uint8 array, got {_describe(rgb)}")
    pixels = rgb[..., ::-1] if encoding == "bgr8" else rgb
    return ImageFields(
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=width * 3,
        data=np.ascontiguousarray(pixels).tobytes(),
    )


def scalar_to_fields(array: np.ndarray) -> ImageFields:
    """Image fields for an HxW array: float32 -> 32FC1, uint8 -> mono8, uint16 -> 16UC1."""
    if not isinstance(array, np.ndarray) or array.ndim != 2 or array.dtype not in _SCALAR_WIRE:
        raise EncodingError(
            f"scalar_to_fields needs an HxW float32, uint8 or uint16 array, got {_describe(array)}"
        )
    height, width = array.shape
    if height == 0 or width == 0:
        raise EncodingError(f"scalar_to_fields got an empty {height}x{width} array")
    encoding, dtype = _SCALAR_WIRE[array.dtype]
    packed = np.ascontiguousarray(array, dtype=np.dtype(dtype))
    return ImageFields(
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=width * packed.itemsize,
        data=packed.tobytes(),
    )


def _pixels(
    msg: object, encoding: str, layout: tuple[str, int], max_pixels: int | None
) -> tuple[np.ndarray, np.ndarray]:
    """Validate the raw fields and view data as HxWxC pixels; also return the flat buffer.

    Rows are sliced out of ``step``-strided data; a copy is made only when rows are padded.
    """
    height = _uint_attr(msg, "height", encoding)
    width = _uint_attr(msg, "width", encoding)
    step = _uint_attr(msg, "step", encoding)
    kind, channels = layout
    itemsize = np.dtype(kind).itemsize
    if itemsize > 1:
        bigendian = _uint_attr(msg, "is_bigendian", encoding)
        dtype = np.dtype((">" if bigendian else "<") + kind)
    else:
        dtype = np.dtype(kind)
    if height == 0 or width == 0:
        raise EncodingError(f"{encoding} image is empty: {width}x{height}")
    if max_pixels is not None:
        check_pixels(height, width, max_pixels, encoding)
    row_bytes = width * itemsize * channels
    if step < row_bytes:
        raise EncodingError(
            f"{encoding} {width}x{height}: step {step} < width*{itemsize * channels} = {row_bytes}"
        )
    buf = _as_uint8(_attr(msg, "data"), encoding)
    if buf.size < step * height:
        raise EncodingError(
            f"{encoding} {width}x{height}: data has {buf.size} bytes, "
            f"need step*height = {step}*{height} = {step * height}"
        )
    rows = buf[: step * height].reshape(height, step)
    if step != row_bytes:
        rows = np.ascontiguousarray(rows[:, :row_bytes])
    return rows.view(dtype).reshape(height, width, channels), buf


def _as_uint8(data: object, what: str) -> np.ndarray:
    """Flat uint8 view (zero-copy where the container allows) of any supported data type."""
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            raise EncodingError(f"{what}: data is a numpy {data.dtype} array, expected uint8")
        return data.reshape(-1)
    if isinstance(data, array.array) and data.typecode not in ("B", "b"):
        raise EncodingError(f"{what}: data is array.array({data.typecode!r}), expected 'B'")
    if isinstance(data, (bytes, bytearray, memoryview, array.array)):
        try:
            return np.frombuffer(data, dtype=np.uint8)
        except (BufferError, TypeError, ValueError) as exc:
            raise EncodingError(f"{what}: data buffer is unusable: {exc}") from exc
    if isinstance(data, (list, tuple)):
        if not data:
            return np.zeros(0, dtype=np.uint8)
        values = np.asarray(data)
        if values.dtype.kind not in "iu" or values.ndim != 1:
            raise EncodingError(f"{what}: data list must hold ints, got {values.dtype} values")
        if values.min() < 0 or values.max() > 255:
            raise EncodingError(f"{what}: data list has values outside 0..255")
        return values.astype(np.uint8)
    raise EncodingError(f"{what}: data of type {type(data).__name__} is not a byte sequence")


def _owned(rgb: np.ndarray, buf: np.ndarray) -> np.ndarray:
    """C-contiguous array that does not alias the message buffer (copying only if it would)."""
    rgb = np.ascontiguousarray(rgb)
    return rgb.copy() if np.may_share_memory(rgb, buf) else rgb


def _cvt(pixels: np.ndarray, code: int, encoding: str) -> np.ndarray:
    try:
        return cv2.cvtColor(pixels, code)
    except cv2.error as exc:
        height, width = pixels.shape[:2]
        raise EncodingError(f"{encoding} {width}x{height} could not be converted: {exc}") from exc


def _compressed_format(fmt: str) -> tuple[str, bool]:
    """(codec, pixels already RGB) from "jpeg", "png" or "rgb8; jpeg compressed bgr8"."""
    text = fmt.strip().lower()
    if "compresseddepth" in text:
        raise EncodingError(f"compressedDepth format {_short(fmt)} is depth, not colour")
    original, _, tail = text.rpartition(";")
    if original.strip() in (e.lower() for e in DEPTH_ENCODINGS):
        raise EncodingError(f"depth encoding {_short(original.strip())} on a colour input")
    words = tail.split()
    codec = next((word for word in words if word in _COMPRESSED_CODECS), None)
    if codec is None:
        raise EncodingError(f"unsupported compressed format {_short(fmt)}; expected jpeg or png")
    after = words[words.index("compressed") + 1 :] if "compressed" in words else []
    return codec, bool(after) and after[0] in _RGB_ORDERED


def _compressed_size(buf: np.ndarray, codec: str, what: str) -> tuple[int, int]:
    """(height, width) from the header of the declared codec, without decoding.

    The data must start with that codec's signature: imdecode picks its decoder from the
    bytes, so a WebP or BMP declared as jpeg/png would otherwise skip this size check.
    """
    raw = memoryview(np.ascontiguousarray(buf))
    if codec == "png":
        if raw[:8] != _PNG_MAGIC:
            raise EncodingError(f"{what}: data is {_sniff(raw)}, not PNG (no PNG signature)")
        if len(raw) < 24 or raw[12:16] != b"IHDR":
            raise EncodingError(f"{what}: no IHDR chunk to read the image size from")
        size = int.from_bytes(raw[20:24], "big"), int.from_bytes(raw[16:20], "big")
    else:
        if raw[:3] != _JPEG_SOI:
            raise EncodingError(f"{what}: data is {_sniff(raw)}, not JPEG (no FFD8FF start)")
        size = _jpeg_size(raw)
        if size is None:
            raise EncodingError(f"{what}: no JPEG frame header (SOF) to read the image size from")
    if size[0] == 0 or size[1] == 0:
        raise EncodingError(f"{what}: header declares an empty {size[1]}x{size[0]} image")
    return size


def declared_size(data: np.ndarray, what: str) -> tuple[int, int] | None:
    """(height, width) that PNG or JPEG bytes declare in their header, read without decoding
    (the compressed-frame check, for image files); None for any other format."""
    raw = memoryview(np.ascontiguousarray(data))
    codec = "png" if raw[:8] == _PNG_MAGIC else "jpeg" if raw[:3] == _JPEG_SOI else None
    return None if codec is None else _compressed_size(data, codec, what)


def _jpeg_size(raw: memoryview) -> tuple[int, int] | None:
    """(height, width) from the first JPEG start-of-frame marker, None if there is none."""
    i = 2
    while i + 9 <= len(raw):
        if raw[i] != 0xFF:
            return None
        marker = raw[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
        elif marker in _JPEG_SOF:
            return (
                int.from_bytes(raw[i + 5 : i + 7], "big"),
                int.from_bytes(raw[i + 7 : i + 9], "big"),
            )
        elif marker == 0xDA:  # start of scan: entropy-coded data follows, no SOF seen
            return None
        elif marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
        else:
            i += 2 + int.from_bytes(raw[i + 2 : i + 4], "big")
    return None


def _sniff(raw: memoryview) -> str:
    """What the data looks like, for the error message: a format name or its first bytes."""
    head = bytes(raw[:8])
    name = next((name for magic, name in _SIGNATURES if head.startswith(magic)), None)
    return name or f"unknown (starts {head[:4].hex(' ')})"


def check_pixels(height: int, width: int, max_pixels: int, what: str) -> None:
    """Refuse a frame of more than ``max_pixels`` pixels, naming ``what`` and its size."""
    if height * width > max_pixels:
        raise EncodingError(
            f"{what} {width}x{height} = {height * width} pixels exceeds max_pixels={max_pixels}"
        )


def _attr(msg: object, name: str) -> Any:
    try:
        return getattr(msg, name)
    except AttributeError:
        raise EncodingError(f"{type(msg).__name__} has no {name!r} field") from None


def _encoding(msg: object, name: str) -> str:
    value = _attr(msg, name)
    if not isinstance(value, str):
        raise EncodingError(f"{name} must be a string, got {type(value).__name__}")
    return value


def _uint_attr(msg: object, name: str, encoding: str) -> int:
    value = _attr(msg, name)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise EncodingError(f"{encoding}: {name}={_short(value)} is not a non-negative integer")
    return int(value)


def _short(value: object, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _describe(value: object) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} array of shape {value.shape}"
    return type(value).__name__
