"""Tests for affordance_ros.core.encodings: no ROS needed except the two interop tests (skipped)."""

from __future__ import annotations

import array
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from affordance_ros.core.encodings import (
    COLOUR_ENCODINGS,
    DEPTH_ENCODINGS,
    EncodingError,
    ImageFields,
    compressed_to_rgb,
    depth_to_metres,
    image_to_rgb,
    rgb_to_fields,
    scalar_to_fields,
)

RED = (255, 0, 0)
BLUE = (0, 0, 255)
COLOUR = (200, 80, 40)


def make_msg(data, encoding, height, width, step=None, is_bigendian=0):
    """A sensor_msgs/Image stand-in; step defaults to len(data) // height."""
    if isinstance(data, np.ndarray):
        data = data.tobytes()
    if step is None:
        step = len(data) // height if height else 0
    return SimpleNamespace(
        height=height, width=width, encoding=encoding, is_bigendian=is_bigendian,
        step=step, data=data,
    )


def with_fields(msg, **fields):
    """msg with some fields replaced verbatim (make_msg would convert numpy data to bytes)."""
    for key, value in fields.items():
        setattr(msg, key, value)
    return msg


def sample_rgb(height=6, width=8, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def two_region_rgb(height=16, width=16):
    """Left half red, right half blue: flat regions whose interiors demosaic exactly."""
    rgb = np.zeros((height, width, 3), np.uint8)
    rgb[:, : width // 2] = RED
    rgb[:, width // 2 :] = BLUE
    return rgb


def mosaic(rgb, pattern):
    """Sample rgb through a ROS Bayer pattern ('rggb' = R at (0,0), G at (0,1), ...)."""
    channel = {"r": 0, "g": 1, "b": 2}
    out = np.zeros(rgb.shape[:2], np.uint8)
    for letter, (dy, dx) in zip(pattern, [(0, 0), (0, 1), (1, 0), (1, 1)], strict=True):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, channel[letter]]
    return out


def bt601_yuv(rgb):
    """Limited-range BT.601 Y, U, V of one RGB colour (what cv2's 4:2:2 decoders invert)."""
    r, g, b = rgb
    y = 16 + 0.257 * r + 0.504 * g + 0.098 * b
    u = 128 - 0.148 * r - 0.291 * g + 0.439 * b
    v = 128 + 0.439 * r - 0.368 * g - 0.071 * b
    return tuple(round(c) for c in (y, u, v))


def assert_rgb(out, height, width):
    assert isinstance(out, np.ndarray)
    assert out.shape == (height, width, 3)
    assert out.dtype == np.uint8
    assert out.flags.c_contiguous


# --------------------------------------------------------------------------- constants


def test_encoding_tables():
    assert set(COLOUR_ENCODINGS) == {
        "rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "yuv422", "yuv422_yuy2",
        "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8",
    }
    assert set(DEPTH_ENCODINGS) == {"16UC1", "32FC1"}
    assert "mono16" not in DEPTH_ENCODINGS
    assert issubclass(EncodingError, ValueError)


# --------------------------------------------------------------------------- colour decoding


def test_rgb8_and_bgr8_decode_identically():
    rgb = sample_rgb()
    from_rgb = image_to_rgb(make_msg(rgb, "rgb8", 6, 8))
    from_bgr = image_to_rgb(make_msg(rgb[..., ::-1], "bgr8", 6, 8))
    assert_rgb(from_rgb, 6, 8)
    np.testing.assert_array_equal(from_rgb, rgb)
    np.testing.assert_array_equal(from_bgr, rgb)


def test_alpha_encodings_drop_alpha():
    rgb = sample_rgb()
    alpha = np.full((6, 8, 1), 7, np.uint8)
    rgba = np.concatenate([rgb, alpha], axis=2)
    bgra = np.concatenate([rgb[..., ::-1], alpha], axis=2)
    np.testing.assert_array_equal(image_to_rgb(make_msg(rgba, "rgba8", 6, 8)), rgb)
    np.testing.assert_array_equal(image_to_rgb(make_msg(bgra, "bgra8", 6, 8)), rgb)


def test_mono8_replicates_grey():
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    out = image_to_rgb(make_msg(grey, "mono8", 3, 4))
    assert_rgb(out, 3, 4)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], grey)


@pytest.mark.parametrize("bigendian", [0, 1])
def test_mono16_scales_to_8_bit_in_either_byte_order(bigendian):
    values = np.array([[0x0000, 0x12FF, 0xFF00], [0x8001, 0x00FF, 0xFFFF]], np.uint16)
    wire = values.astype(">u2" if bigendian else "<u2")
    out = image_to_rgb(make_msg(wire, "mono16", 2, 3, is_bigendian=bigendian))
    expected = (values >> 8).astype(np.uint8)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], expected)


@pytest.mark.parametrize(
    ("encoding", "order"), [("yuv422", "UYVY"), ("yuv422_yuy2", "YUYV")]
)
def test_yuv422_flat_colour(encoding, order):
    y, u, v = bt601_yuv(COLOUR)
    macro = {"UYVY": [u, y, v, y], "YUYV": [y, u, y, v]}[order]
    height, width = 4, 6
    data = bytes(macro * (height * width // 2))
    out = image_to_rgb(make_msg(data, encoding, height, width))
    assert_rgb(out, height, width)
    assert np.abs(out.astype(int) - COLOUR).max() <= 3
    # The byte order matters: the other 4:2:2 encoding must not give the same colour.
    other = "yuv422_yuy2" if encoding == "yuv422" else "yuv422"
    wrong = image_to_rgb(make_msg(data, other, height, width))
    assert np.abs(wrong.astype(int) - COLOUR).max() > 20


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_patterns_decode_flat_regions(pattern):
    rgb = two_region_rgb()
    out = image_to_rgb(make_msg(mosaic(rgb, pattern), f"bayer_{pattern}8", 16, 16))
    assert_rgb(out, 16, 16)
    # Interiors (away from the image border and the red/blue seam) are exact.
    red_interior = out[2:-2, 2:6].reshape(-1, 3)
    blue_interior = out[2:-2, 10:-2].reshape(-1, 3)
    assert (np.abs(red_interior.astype(int) - RED) <= 1).all(), red_interior[0]
    assert (np.abs(blue_interior.astype(int) - BLUE) <= 1).all(), blue_interior[0]


def test_step_padding_is_sliced_off():
    rgb = sample_rgb(5, 7)
    padded = np.full((5, 7 * 3 + 5), 0xEE, np.uint8)
    padded[:, : 7 * 3] = rgb.reshape(5, -1)
    out = image_to_rgb(make_msg(padded, "rgb8", 5, 7, step=26))
    np.testing.assert_array_equal(out, rgb)


def test_mono16_odd_step_padding():
    values = np.arange(15, dtype=np.uint16).reshape(3, 5) * 4000
    rows = np.full((3, 5 * 2 + 3), 0xAB, np.uint8)
    rows[:, :10] = values.astype("<u2").view(np.uint8).reshape(3, 10)
    out = image_to_rgb(make_msg(rows, "mono16", 3, 5, step=13))
    np.testing.assert_array_equal(out[..., 1], (values >> 8).astype(np.uint8))


def test_extra_trailing_data_is_ignored():
    rgb = sample_rgb(2, 2)
    msg = make_msg(rgb.tobytes() + b"\x00" * 9, "rgb8", 2, 2, step=6)
    np.testing.assert_array_equal(image_to_rgb(msg), rgb)


@pytest.mark.parametrize(
    "wrap",
    [
        bytes,
        bytearray,
        lambda b: memoryview(bytes(b)),
        lambda b: array.array("B", b),
        list,
        lambda b: np.frombuffer(b, np.uint8).copy(),
    ],
    ids=["bytes", "bytearray", "memoryview", "array", "list", "numpy"],
)
def test_data_container_types(wrap):
    rgb = sample_rgb(3, 4)
    msg = make_msg(rgb, "rgb8", 3, 4)
    msg.data = wrap(msg.data)
    np.testing.assert_array_equal(image_to_rgb(msg), rgb)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8", "bayer_rggb8"])
def test_result_is_owned_not_a_view(encoding):
    channels = 1 if encoding in ("mono8", "bayer_rggb8") else 3
    buffer = bytearray(np.arange(4 * 4 * channels, dtype=np.uint8).tobytes())
    msg = make_msg(bytes(4 * 4 * channels), encoding, 4, 4)
    msg.data = buffer
    out = image_to_rgb(msg)
    before = out.copy()
    assert not np.shares_memory(out, np.frombuffer(buffer, np.uint8))
    buffer[:] = b"\xff" * len(buffer)
    np.testing.assert_array_equal(out, before)
    assert out.flags.c_contiguous and out.flags.writeable


def test_numpy_data_result_is_owned():
    data = sample_rgb(2, 3).reshape(-1).copy()
    out = image_to_rgb(with_fields(make_msg(b"", "rgb8", 2, 3, step=9), data=data))
    assert not np.shares_memory(out, data)


# --------------------------------------------------------------------------- depth


@pytest.mark.parametrize("bigendian", [0, 1])
def test_depth_16uc1_millimetres(bigendian):
    mm = np.array([[0, 1, 1500], [65535, 250, 0]], np.uint16)
    wire = mm.astype(">u2" if bigendian else "<u2")
    out = depth_to_metres(make_msg(wire, "16UC1", 2, 3, is_bigendian=bigendian))
    assert out.dtype == np.float32 and out.shape == (2, 3) and out.flags.c_contiguous
    np.testing.assert_allclose(out[0, 1:], [0.001, 1.5], rtol=1e-6)
    np.testing.assert_allclose(out[1, :2], [65.535, 0.25], rtol=1e-6)
    assert np.isnan(out[0, 0]) and np.isnan(out[1, 2])


@pytest.mark.parametrize("bigendian", [0, 1])
def test_depth_32fc1_metres_invalid_to_nan(bigendian):
    metres = np.array([[1.25, 0.0, -0.5], [np.nan, np.inf, -np.inf], [3.0, 1e-4, 7.5]], np.float32)
    wire = metres.astype(">f4" if bigendian else "<f4")
    out = depth_to_metres(make_msg(wire, "32FC1", 3, 3, is_bigendian=bigendian))
    assert out.dtype == np.float32 and out.dtype.isnative
    expected = np.array(
        [[1.25, np.nan, np.nan], [np.nan, np.nan, np.nan], [3.0, 1e-4, 7.5]], np.float32
    )
    np.testing.assert_array_equal(out, expected)


def test_depth_step_padding_big_endian():
    metres = np.arange(1, 7, dtype=np.float32).reshape(2, 3)
    rows = np.zeros((2, 3 * 4 + 3), np.uint8)
    rows[:, :12] = metres.astype(">f4").view(np.uint8).reshape(2, 12)
    out = depth_to_metres(make_msg(rows, "32FC1", 2, 3, step=15, is_bigendian=1))
    np.testing.assert_array_equal(out, metres)


def test_depth_result_is_owned():
    data = np.full(8, 2.0, np.float32).view(np.uint8)
    msg = SimpleNamespace(height=2, width=4, encoding="32FC1", is_bigendian=0, step=16,
                          data=data)
    out = depth_to_metres(msg)
    assert not np.shares_memory(out, data)


@pytest.mark.parametrize("encoding", ["mono16", "mono8", "rgb8"])
def test_depth_rejects_colour_encodings(encoding):
    msg = make_msg(bytes(48), encoding, 2, 2, step=24)
    with pytest.raises(EncodingError, match=f"colour encoding '{encoding}' on a depth input"):
        depth_to_metres(msg)


def test_depth_rejects_unknown_and_bad_sizes():
    with pytest.raises(EncodingError, match="unsupported depth encoding '64FC1'"):
        depth_to_metres(make_msg(bytes(32), "64FC1", 2, 2, step=16))
    with pytest.raises(EncodingError, match=r"step 4 < width\*2 = 6"):
        depth_to_metres(make_msg(bytes(8), "16UC1", 2, 3, step=4))
    with pytest.raises(EncodingError, match="data has 10 bytes"):
        depth_to_metres(make_msg(bytes(10), "32FC1", 1, 3, step=12))


# --------------------------------------------------------------------------- rejections


REJECTIONS = [
    (make_msg(bytes(12), "rgb16", 2, 2, step=6), "unknown encoding 'rgb16'"),
    (make_msg(bytes(12), "RGB8", 2, 2, step=6), "unknown encoding 'RGB8'"),
    (make_msg(bytes(8), "16UC1", 2, 2, step=4), "depth encoding '16UC1' on a colour input"),
    (make_msg(bytes(16), "32FC1", 2, 2, step=8), "depth encoding '32FC1' on a colour input"),
    (make_msg(bytes(4), "8UC1", 2, 2, step=2), "depth encoding '8UC1' on a colour input"),
    (make_msg(b"", "rgb8", 0, 4, step=12), r"empty: 4x0"),
    (make_msg(b"", "rgb8", 3, 0, step=0), r"empty: 0x3"),
    (make_msg(bytes(30), "rgb8", 3, 4, step=10), r"rgb8 4x3: step 10 < width\*3 = 12"),
    (make_msg(bytes(12), "mono16", 2, 4, step=6), r"mono16 4x2: step 6 < width\*2 = 8"),
    (make_msg(bytes(35), "rgb8", 3, 4, step=12), r"data has 35 bytes, need step\*height"),
    (make_msg(bytes(18), "yuv422", 3, 3, step=6), "even width"),
    (make_msg(bytes(18), "yuv422_yuy2", 3, 3, step=6), "even width"),
    (SimpleNamespace(height=2, width=2, encoding="rgb8", is_bigendian=0, step=6),
     "no 'data' field"),
    (make_msg(bytes(12), b"rgb8", 2, 2, step=6), "encoding must be a string"),
    (make_msg(bytes(12), "rgb8", -2, 2, step=6), "height=-2 is not a non-negative integer"),
    (make_msg(bytes(12), "rgb8", 2.0, 2, step=6), "height=2.0 is not a non-negative integer"),
    (with_fields(make_msg(bytes(12), "rgb8", 2, 2), step=None), "step=None is not"),
    (with_fields(make_msg(b"", "rgb8", 2, 2, step=6), data=np.zeros(6, np.uint16)),
     "numpy uint16 array"),
    (make_msg([0, 1, 256] * 4, "rgb8", 2, 2, step=6), "outside 0..255"),
    (make_msg(["a"] * 12, "rgb8", 2, 2, step=6), "must hold ints"),
    (make_msg(array.array("H", [0] * 6), "rgb8", 2, 2, step=6), r"array.array\('H'\)"),
    (make_msg(None, "rgb8", 2, 2, step=6), "NoneType is not a byte sequence"),
]


@pytest.mark.parametrize(("msg", "message"), REJECTIONS)
def test_rejections(msg, message):
    with pytest.raises(EncodingError, match=message) as info:
        image_to_rgb(msg)
    assert "\n" not in str(info.value)


def test_max_pixels():
    msg = make_msg(bytes(4 * 5 * 3), "rgb8", 4, 5)
    assert image_to_rgb(msg, max_pixels=20).shape == (4, 5, 3)
    with pytest.raises(EncodingError, match="5x4 = 20 pixels exceeds max_pixels=19"):
        image_to_rgb(msg, max_pixels=19)


def test_max_pixels_checked_before_data():
    # A header claiming a huge frame is rejected on size alone, whatever the data.
    msg = make_msg(b"", "rgb8", 100_000, 100_000, step=300_000)
    with pytest.raises(EncodingError, match="exceeds max_pixels"):
        image_to_rgb(msg, max_pixels=10_000)
    with pytest.raises(EncodingError, match="data has 0 bytes"):
        image_to_rgb(msg)


def test_error_message_is_one_line_even_from_cv2():
    err = EncodingError("first line\n  second line\tthird")
    assert str(err) == "first line second line third"


# --------------------------------------------------------------------------- compressed


def encode(rgb, ext):
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(rgb[..., ::-1]))
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("fmt", ["png", "bgr8; png compressed bgr8", "PNG", "rgb8; png"])
def test_compressed_png_round_trip(fmt):
    rgb = sample_rgb(9, 11)
    out = compressed_to_rgb(SimpleNamespace(format=fmt, data=encode(rgb, ".png")))
    assert_rgb(out, 9, 11)
    np.testing.assert_array_equal(out, rgb)


@pytest.mark.parametrize("fmt", ["jpeg", "rgb8; jpeg compressed bgr8", "jpg"])
def test_compressed_jpeg_flat_colour(fmt):
    rgb = np.empty((16, 24, 3), np.uint8)
    rgb[:] = COLOUR
    data = array.array("B", encode(rgb, ".jpg"))  # as rclpy delivers it
    out = compressed_to_rgb(SimpleNamespace(format=fmt, data=data))
    assert_rgb(out, 16, 24)
    assert np.abs(out.astype(int) - COLOUR).max() <= 4


def test_compressed_rgb_ordered_payload_is_not_swapped():
    rgb = sample_rgb(4, 4)
    # A payload declared as compressed rgb8 stores R first, so imdecode's "BGR" is RGB.
    ok, buf = cv2.imencode(".png", rgb)
    assert ok
    out = compressed_to_rgb(SimpleNamespace(format="rgb8; png compressed rgb8", data=buf))
    np.testing.assert_array_equal(out, rgb)


def test_compressed_numpy_data():
    rgb = sample_rgb(3, 5)
    data = np.frombuffer(encode(rgb, ".png"), np.uint8).copy()
    np.testing.assert_array_equal(compressed_to_rgb(SimpleNamespace(format="png", data=data)), rgb)


@pytest.mark.parametrize(
    ("fmt", "data", "message"),
    [
        ("jpeg", b"garbage, not a jpeg", r"data is unknown \(starts 67 61 72 62\), not JPEG"),
        ("jpeg", b"\xff\xd8\xff\xda\x00\x02" + bytes(40), "no JPEG frame header"),
        ("png", b"\x89PNG\r\n\x1a\n" + bytes(40), "no IHDR chunk"),
        ("png", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(30), "empty 0x0 image"),
        ("png", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + b"\x00\x00\x00\x01" * 2 + b"junk",
         "could not be decoded"),
        ("png", b"", "has no data"),
        ("tiff", b"II*\x00", "unsupported compressed format 'tiff'"),
        ("", b"\xff\xd8", "unsupported compressed format ''"),
        ("16UC1; compressedDepth png", b"\x00", "compressedDepth"),
        ("16UC1; png compressed 16UC1", b"\x00", "depth encoding '16uc1' on a colour input"),
        (None, b"\x00", "format must be a string"),
        ("png", 12, "int is not a byte sequence"),
    ],
)
def test_compressed_rejections(fmt, data, message):
    with pytest.raises(EncodingError, match=message) as info:
        compressed_to_rgb(SimpleNamespace(format=fmt, data=data))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_compressed_max_pixels_checked_from_header(ext, monkeypatch):
    data = encode(sample_rgb(10, 20), ext)
    msg = SimpleNamespace(format=ext[1:], data=data)
    assert compressed_to_rgb(msg, max_pixels=200).shape == (10, 20, 3)

    def must_not_decode(*_args):
        raise AssertionError("imdecode called for an oversized image")

    monkeypatch.setattr(cv2, "imdecode", must_not_decode)
    with pytest.raises(EncodingError, match="20x10 = 200 pixels exceeds max_pixels=199"):
        compressed_to_rgb(msg, max_pixels=199)


@pytest.mark.parametrize(
    ("fmt", "ext", "message"),
    [
        ("jpeg", ".webp", r"data is RIFF \(WebP\), not JPEG"),
        ("rgb8; jpeg compressed bgr8", ".png", "data is PNG, not JPEG"),
        ("png", ".bmp", "data is BMP, not PNG"),
        ("png", ".jpg", "data is JPEG, not PNG"),
    ],
)
def test_compressed_data_must_be_the_declared_codec(fmt, ext, message, monkeypatch):
    """imdecode decodes any format it knows, so a 4000x4000 WebP of a few hundred bytes
    declared as jpeg would skip the header size check; the codec must match the bytes."""
    ok, buf = cv2.imencode(ext, np.zeros((4000, 4000, 3), np.uint8))
    assert ok

    def must_not_decode(*_args):
        raise AssertionError("imdecode called for data of another format")

    monkeypatch.setattr(cv2, "imdecode", must_not_decode)
    for max_pixels in (None, 640 * 480):
        with pytest.raises(EncodingError, match=message) as info:
            compressed_to_rgb(SimpleNamespace(format=fmt, data=buf.tobytes()), max_pixels)
        assert "\n" not in str(info.value) and f"{buf.size} bytes" in str(info.value)


# --------------------------------------------------------------------------- encoding


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8"])
def test_rgb_to_fields_round_trip(encoding):
    rgb = sample_rgb(5, 7)
    fields = rgb_to_fields(rgb, encoding)
    assert (fields.height, fields.width, fields.encoding) == (5, 7, encoding)
    assert fields.is_bigendian == 0 and fields.step == 21
    assert isinstance(fields.data, bytes) and len(fields.data) == 5 * 21
    if encoding == "bgr8":
        assert fields.data[:3] == bytes(rgb[0, 0, ::-1])
    np.testing.assert_array_equal(image_to_rgb(SimpleNamespace(**fields.as_dict())), rgb)


def test_rgb_to_fields_accepts_non_contiguous_views():
    big = sample_rgb(10, 10)
    view = big[::2, 1::3]
    fields = rgb_to_fields(view, "bgr8")
    np.testing.assert_array_equal(image_to_rgb(fields.fill(SimpleNamespace(data=b""))), view)


@pytest.mark.parametrize(
    ("array", "encoding"),
    [
        (np.zeros((2, 2, 3), np.float32), "rgb8"),
        (np.zeros((2, 2, 4), np.uint8), "rgb8"),
        (np.zeros((2, 2), np.uint8), "rgb8"),
        (np.zeros((0, 2, 3), np.uint8), "rgb8"),
        ([[1, 2, 3]], "rgb8"),
        (np.zeros((2, 2, 3), np.uint8), "rgba8"),
    ],
)
def test_rgb_to_fields_rejects(array, encoding):
    with pytest.raises(EncodingError):
        rgb_to_fields(array, encoding)


def test_scalar_to_fields():
    metres = np.array([[0.5, 1.0, np.nan], [2.0, 3.5, 0.0]], np.float32)
    f = scalar_to_fields(metres)
    assert (f.encoding, f.step, f.is_bigendian, len(f.data)) == ("32FC1", 12, 0, 24)
    assert f.data[:4] == np.float32(0.5).astype("<f4").tobytes()
    expected = metres.copy()
    expected[1, 2] = np.nan
    np.testing.assert_array_equal(depth_to_metres(SimpleNamespace(**f.as_dict())), expected)

    mm = np.array([[1000, 2], [0, 65535]], np.uint16)
    f = scalar_to_fields(mm)
    assert (f.encoding, f.step) == ("16UC1", 4)
    assert f.data[:2] == b"\xe8\x03"
    np.testing.assert_allclose(depth_to_metres(SimpleNamespace(**f.as_dict()))[0], [1.0, 0.002])

    grey = np.array([[0, 128, 255]], np.uint8)
    f = scalar_to_fields(grey)
    assert (f.encoding, f.step) == ("mono8", 3)
    np.testing.assert_array_equal(image_to_rgb(SimpleNamespace(**f.as_dict()))[0, :, 0], grey[0])


@pytest.mark.parametrize(
    "array",
    [np.zeros((2, 2), np.float64), np.zeros((2, 2, 1), np.float32), np.zeros((0, 3), np.uint8),
     [[1.0]]],
)
def test_scalar_to_fields_rejects(array):
    with pytest.raises(EncodingError):
        scalar_to_fields(array)


def test_image_fields_is_frozen_and_dict_has_numpy_data():
    fields = rgb_to_fields(sample_rgb(1, 2))
    with pytest.raises(AttributeError):
        fields.height = 3  # type: ignore[misc]
    d = fields.as_dict()
    assert set(d) == {"height", "width", "encoding", "is_bigendian", "step", "data"}
    assert isinstance(d["data"], np.ndarray) and d["data"].dtype == np.uint8
    assert ImageFields(**{**d, "data": fields.data}) == fields


# --------------------------------------------------------------------------- property test

_ENCODINGS = st.sampled_from(
    [*COLOUR_ENCODINGS, *DEPTH_ENCODINGS, "8UC3", "rgb16", "", "bayer_rggb16"]
)
# Bytes per pixel on the wire, so generated steps and data lengths are often (nearly) valid.
_PIXEL_BYTES = {
    "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "mono16": 2, "yuv422": 2,
    "yuv422_yuy2": 2, "16UC1": 2, "32FC1": 4,
}
_WEIRD = st.sampled_from([-1, None, 2.0, "3", True, 2**40])


def _data(raw: bytes, kind: int):
    return [
        raw, bytearray(raw), memoryview(raw), array.array("B", raw), list(raw),
        np.frombuffer(raw, np.uint8),
    ][kind]


@st.composite
def image_msgs(draw):
    """Image-like messages that are valid, nearly valid (off by a few bytes) or nonsense."""
    encoding = draw(_ENCODINGS)
    height = draw(st.integers(0, 8))
    width = draw(st.integers(0, 8))
    pixel = _PIXEL_BYTES.get(encoding, 1)
    step = draw(st.one_of(st.integers(0, 4).map(lambda pad: width * pixel + pad),
                          st.integers(0, 40)))
    length = draw(st.one_of(st.integers(-2, 3).map(lambda d: max(0, step * height + d)),
                            st.integers(0, 300)))
    fields = {
        "height": height, "width": width, "encoding": encoding, "step": step,
        "is_bigendian": draw(st.integers(0, 1)),
        "data": _data(draw(st.binary(min_size=length, max_size=length)), draw(st.integers(0, 5))),
    }
    for name in draw(st.sets(st.sampled_from(["height", "width", "step", "is_bigendian"]),
                             max_size=1)):
        fields[name] = draw(_WEIRD)
    return SimpleNamespace(**fields)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msg=image_msgs(), max_pixels=st.one_of(st.none(), st.none(), st.integers(0, 60)))
def test_property_never_crashes(msg, max_pixels):
    try:
        out = image_to_rgb(msg, max_pixels=max_pixels)
    except EncodingError as exc:
        assert "\n" not in str(exc)
    else:
        assert_rgb(out, msg.height, msg.width)
        assert max_pixels is None or msg.height * msg.width <= max_pixels
    try:
        depth = depth_to_metres(msg)
    except EncodingError as exc:
        assert "\n" not in str(exc)
    else:
        assert depth.shape == (msg.height, msg.width) and depth.dtype == np.float32
        assert not (depth <= 0).any()


@settings(max_examples=200, deadline=None)
@given(
    fmt=st.sampled_from(["jpeg", "png", "bgr8; png compressed bgr8", "tiff", ""]),
    prefix=st.sampled_from([b"", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", b"\xff\xd8",
                            b"\xff\xd8\xff\xe0\x00\x10", b"\xff\xd8\xff\xc0\x00\x11\x08"]),
    raw=st.binary(max_size=200),
    max_pixels=st.one_of(st.none(), st.integers(0, 10_000)),
)
def test_property_compressed_never_crashes(fmt, prefix, raw, max_pixels):
    try:
        out = compressed_to_rgb(SimpleNamespace(format=fmt, data=prefix + raw),
                                max_pixels=max_pixels)
    except EncodingError as exc:
        assert "\n" not in str(exc)
    else:
        assert out.ndim == 3 and out.shape[2] == 3 and out.dtype == np.uint8


# --------------------------------------------------------------------------- real messages


def test_rclpy_and_rosbags_messages_decode_identically():
    pytest.importorskip("rclpy")
    sensor_msgs = pytest.importorskip("sensor_msgs.msg")
    typesys = pytest.importorskip("rosbags.typesys")
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    BagImage = store.types["sensor_msgs/msg/Image"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    header = Header(stamp=Time(sec=1, nanosec=2), frame_id="camera")

    rgb = sample_rgb(12, 10)
    fields = rgb_to_fields(rgb, "bgr8")

    ros_msg = fields.fill(sensor_msgs.Image())
    assert isinstance(ros_msg.data, array.array) and ros_msg.encoding == "bgr8"

    bag_msg = BagImage(header=header, **fields.as_dict())
    # Through CDR and back, as a bag reader would deliver it.
    raw = store.serialize_cdr(bag_msg, BagImage.__msgtype__)
    bag_read = store.deserialize_cdr(raw, BagImage.__msgtype__)
    assert isinstance(bag_read.data, np.ndarray)

    from_ros = image_to_rgb(ros_msg)
    from_bag = image_to_rgb(bag_read)
    np.testing.assert_array_equal(from_ros, rgb)
    np.testing.assert_array_equal(from_bag, from_ros)

    # fill() also works on an existing rosbags message, keeping numpy data.
    depth = np.array([[0.5, 1.5]], np.float32)
    scalar_to_fields(depth).fill(bag_read)
    assert isinstance(bag_read.data, np.ndarray) and bag_read.encoding == "32FC1"
    np.testing.assert_array_equal(depth_to_metres(bag_read), depth)
    store.serialize_cdr(bag_read, BagImage.__msgtype__)  # still a valid rosbags message

    ros_depth = scalar_to_fields(depth).fill(sensor_msgs.Image())
    np.testing.assert_array_equal(depth_to_metres(ros_depth), depth)


def test_rclpy_compressed_image():
    pytest.importorskip("rclpy")
    sensor_msgs = pytest.importorskip("sensor_msgs.msg")
    rgb = sample_rgb(6, 6)
    msg = sensor_msgs.CompressedImage(format="rgb8; png compressed bgr8")
    msg.data = array.array("B", encode(rgb, ".png"))
    np.testing.assert_array_equal(compressed_to_rgb(msg), rgb)
