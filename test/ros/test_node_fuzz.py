"""Hundreds of malformed messages over DDS: each is rejected and counted, none stops the node,
and the node still publishes the right heatmap afterwards."""

from __future__ import annotations

import functools
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from node_harness import Collector, header, image_msg, overrides, ros_session
from sensor_msgs.msg import CompressedImage, Image

from affordance_ros.core.encodings import COLOUR_ENCODINGS
from affordance_ros.core.pipeline import Pipeline
from affordance_ros.ros.node import AffordanceNode

MAX_PIXELS = 4096
PIXEL_BYTES = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "mono16": 2,
               "yuv422": 2, "yuv422_yuy2": 2, "bayer_rggb8": 1, "bayer_bggr8": 1,
               "bayer_gbrg8": 1, "bayer_grbg8": 1}
assert set(PIXEL_BYTES) == set(COLOUR_ENCODINGS)
UINT32 = 2**32 - 1


_overrides = functools.partial(overrides, image_reliability="reliable", max_pixels=MAX_PIXELS)


@pytest.fixture(scope="module")
def fuzz(tiny_dinov2_dir):
    tiny = str(tiny_dinov2_dir)

    def make(context):
        return [AffordanceNode(context=context, parameter_overrides=_overrides(tiny)),
                AffordanceNode(context=context, namespace="/fuzzc",
                               parameter_overrides=_overrides(tiny, use_compressed=True))]

    with ros_session(make) as session:
        session.raw, session.compressed = session.nodes
        session.image_pub = session.client.create_publisher(Image, "/image", 10)
        session.compressed_pub = session.client.create_publisher(
            CompressedImage, "/fuzzc/image/compressed", 10)
        session.out = Collector(session.client, "/affordance", outputs=("heatmap",))
        session.sent = {"raw": 0, "compressed": 0}
        yield session


# -- malformed sensor_msgs/Image -----------------------------------------------------------
_colour = st.sampled_from(COLOUR_ENCODINGS)
_side = st.integers(1, 24)


@st.composite
def _bad_encoding(draw):
    encoding = draw(st.one_of(
        st.sampled_from(["16UC1", "32FC1", "8UC1", "64FC1", "RGB8", "jpeg", ""]),
        st.text(max_size=12).filter(lambda text: text not in COLOUR_ENCODINGS)))
    h, w = draw(_side), draw(_side)
    return dict(encoding=encoding, height=h, width=w, step=w * 4, data=bytes(h * w * 4))


@st.composite
def _short_data(draw):
    encoding, h, w = draw(_colour), draw(_side), draw(_side)
    step = w * PIXEL_BYTES[encoding] + draw(st.integers(0, 8))
    size = draw(st.integers(0, step * h - 1))
    return dict(encoding=encoding, height=h, width=w, step=step, data=bytes(size))


@st.composite
def _small_step(draw):
    encoding, h, w = draw(_colour), draw(_side), draw(_side)
    row = w * PIXEL_BYTES[encoding]
    return dict(encoding=encoding, height=h, width=w, step=draw(st.integers(0, row - 1)),
                data=bytes(row * h))


@st.composite
def _zero_size(draw):
    encoding = draw(_colour)
    h, w = draw(st.sampled_from([(0, 0), (0, 8), (8, 0)]))
    return dict(encoding=encoding, height=h, width=w, step=draw(st.integers(0, 64)),
                data=bytes(draw(st.integers(0, 256))))


@st.composite
def _too_many_pixels(draw):
    encoding = draw(_colour)
    h = draw(st.integers(1, UINT32 // 8))
    w = draw(st.integers(MAX_PIXELS // h + 1, UINT32 // 8))
    return dict(encoding=encoding, height=h, width=w, step=min(w * 4, UINT32),
                data=bytes(draw(st.integers(0, 1024))))


@st.composite
def _odd_width_yuv(draw):
    encoding = draw(st.sampled_from(["yuv422", "yuv422_yuy2"]))
    h, w = draw(_side), 2 * draw(st.integers(0, 11)) + 1
    return dict(encoding=encoding, height=h, width=w, step=2 * w, data=bytes(2 * w * h))


MALFORMED_IMAGES = st.one_of(_bad_encoding(), _short_data(), _small_step(), _zero_size(),
                             _too_many_pixels(), _odd_width_yuv())


# -- malformed sensor_msgs/CompressedImage -------------------------------------------------
def _jpeg_header(height: int, width: int) -> bytes:
    """SOI + a baseline SOF0 declaring height x width, then junk: a decompression bomb."""
    sof = b"\xff\xc0\x00\x11\x08" + height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return b"\xff\xd8" + sof + b"\x03\x01\x22\x00\x02\x11\x01\x03\x11\x01" + b"\x00" * 32


_huge_side = st.integers(MAX_PIXELS // 64 + 1, 65535)
MALFORMED_COMPRESSED = st.one_of(
    st.builds(dict, format=st.sampled_from(["jpeg", "png", "rgb8; jpeg compressed bgr8"]),
              data=st.binary(max_size=512)),
    st.builds(dict, format=st.sampled_from(["png"]),
              data=st.binary(max_size=64).map(lambda tail: b"\x89PNG\r\n\x1a\n" + tail)),
    st.builds(dict, format=st.just("jpeg"),
              data=st.tuples(_huge_side, _huge_side).map(lambda hw: _jpeg_header(*hw))),
    st.builds(dict, format=st.sampled_from(["tiff", "16UC1; compressedDepth", "", "bmp"]),
              data=st.binary(min_size=1, max_size=64)),
)


def _wait_rejected(node, count: int) -> None:
    deadline = time.monotonic() + 10
    while node.stats.rejected < count and time.monotonic() < deadline:
        time.sleep(0.002)
    assert node.stats.rejected == count, node.stats.last_rejection
    assert all(thread.is_alive() for thread in node._scheduler.threads)


@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
@given(fields=MALFORMED_IMAGES)
def test_malformed_images_are_rejected_never_fatal(fuzz, fields):
    msg = Image(header=header(1), is_bigendian=0, **{k: v for k, v in fields.items()
                                                     if k != "data"})
    msg.data = fields["data"]
    fuzz.sent["raw"] += 1
    fuzz.image_pub.publish(msg)
    _wait_rejected(fuzz.raw, fuzz.sent["raw"])


@settings(max_examples=120, deadline=None, suppress_health_check=list(HealthCheck))
@given(fields=MALFORMED_COMPRESSED)
def test_garbage_compressed_is_rejected_never_fatal(fuzz, fields):
    msg = CompressedImage(header=header(1), format=fields["format"], data=fields["data"])
    fuzz.sent["compressed"] += 1
    fuzz.compressed_pub.publish(msg)
    _wait_rejected(fuzz.compressed, fuzz.sent["compressed"])


def test_node_still_publishes_correct_output_after_the_fuzzing(fuzz, tiny_backbone):
    assert fuzz.sent["raw"] >= 100 and fuzz.sent["compressed"] >= 50  # the fuzz tests ran
    rgb = np.random.default_rng(3).integers(0, 256, (40, 56, 3), dtype=np.uint8)
    expected = Pipeline(tiny_backbone).process(rgb).heatmap
    msg = image_msg(rgb, "bgr8", header(4242, 1))
    got = fuzz.out.wait((4242, 1), ("heatmap",), lambda: fuzz.image_pub.publish(msg))
    heat = np.frombuffer(bytes(got["heatmap"].data), "<f4").reshape(40, 56)
    np.testing.assert_allclose(heat, expected, atol=1e-5)
    assert fuzz.raw.stats.published >= 1
    assert fuzz.raw.stats.rejected == fuzz.sent["raw"]
