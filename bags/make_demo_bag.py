#!/usr/bin/env python3
"""Regenerate the committed demo bag ``bags/tabletop_demo`` from scratch.

    python bags/make_demo_bag.py            # writes bags/tabletop_demo (must not exist)
    python bags/make_demo_bag.py --check    # regenerate into a temp dir, compare sha256

Every pixel is drawn by ``affordance_ros.synthetic.scenes`` from a fixed seed; stamps and receive
times are fixed numbers, never the wall clock, so the same library versions give the same
bytes (see bags/README.md). Beside the bag's own files, ``parts.json`` holds each frame's
graspable parts, their exact geometry from the scenes (``affordance_ros.learn.parts``), so
``affordance replay`` can score 3D grasps against them; ``--check`` compares it too.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from affordance_ros.core.encodings import scalar_to_fields
from affordance_ros.learn.parts import PARTS_FILE, write_parts
from affordance_ros.rosbag.storage import TYPESTORE, BagWriter
from affordance_ros.synthetic.scenes import SceneFrame, graspable_rods, sequence

HERE = Path(__file__).resolve().parent
BAG = HERE / "tabletop_demo"
SEED = 2026
SCENES, FRAMES_PER_SCENE = 3, 10
WIDTH, HEIGHT = 320, 240
RATE_HZ = 5.0
START_S = 1_767_225_600  # 2026-01-01T00:00:00Z, a fixed recording start
JPEG_QUALITY = 90
FRAME_ID = "camera_color_optical_frame"

COLOUR_TOPIC = "/camera/color/image_raw/compressed"
INFO_TOPIC = "/camera/color/camera_info"
DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
MASK_TOPIC = "/ground_truth/graspable_mask"
#: topic -> (stamp offset, receive delay) in ns: depth is stamped 3 ms after its colour
#: frame (so pairing is by nearest stamp, not equality); camera_info and depth arrive just
#: before the colour frame (as a live node, which pairs on arrival, needs them).
TIMING_NS = {INFO_TOPIC: (0, 11_000_000), DEPTH_TOPIC: (3_000_000, 12_000_000),
             COLOUR_TOPIC: (0, 15_000_000), MASK_TOPIC: (0, 16_000_000)}

Msg = TYPESTORE.types


def _header(stamp_ns: int):
    stamp = Msg["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000,
                                               nanosec=stamp_ns % 1_000_000_000)
    return Msg["std_msgs/msg/Header"](stamp=stamp, frame_id=FRAME_ID)


def _image(fields, stamp_ns: int):
    return Msg["sensor_msgs/msg/Image"](header=_header(stamp_ns), **fields.as_dict())


def _compressed(rgb: np.ndarray, stamp_ns: int):
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    assert ok, "JPEG encoding failed"
    return Msg["sensor_msgs/msg/CompressedImage"](header=_header(stamp_ns),
                                                  format="rgb8; jpeg compressed bgr8",
                                                  data=jpeg.reshape(-1))


def _camera_info(frame: SceneFrame, stamp_ns: int):
    cam = frame.camera
    roi = Msg["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                  do_rectify=False)
    return Msg["sensor_msgs/msg/CameraInfo"](
        header=_header(stamp_ns), height=cam.height, width=cam.width,
        distortion_model="plumb_bob", d=np.zeros(5), k=np.array(cam.k, dtype=np.float64),
        r=np.eye(3).reshape(-1),
        p=np.array([cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0], dtype=np.float64),
        binning_x=0, binning_y=0, roi=roi)


def demo_frames(count: int | None = None) -> Iterable[SceneFrame]:
    """The demo sequence (or its first ``count`` frames)."""
    for index, frame in enumerate(sequence(SEED, SCENES, FRAMES_PER_SCENE, WIDTH, HEIGHT)):
        if count is not None and index >= count:
            return
        yield frame


def write_demo_bag(path: Path, count: int | None = None, storage: str = "mcap") -> Path:
    """Write the demo bag (or its first ``count`` frames) to ``path``, and its frames'
    graspable parts to ``path/parts.json``."""
    parts = []
    with BagWriter(path, storage, compress=True) as writer:
        for index, frame in enumerate(demo_frames(count)):
            base = START_S * 1_000_000_000 + round(index * 1e9 / RATE_HZ)
            parts.append((base + TIMING_NS[COLOUR_TOPIC][0], graspable_rods(frame)))
            messages = {
                INFO_TOPIC: ("sensor_msgs/msg/CameraInfo", _camera_info),
                COLOUR_TOPIC: ("sensor_msgs/msg/CompressedImage", _compressed),
                DEPTH_TOPIC: ("sensor_msgs/msg/Image",
                              lambda f, s: _image(scalar_to_fields(f.depth_mm), s)),
                MASK_TOPIC: ("sensor_msgs/msg/Image",
                             lambda f, s: _image(scalar_to_fields(f.mask), s)),
            }
            for topic, (msgtype, build) in messages.items():
                offset, delay = TIMING_NS[topic]
                arg = frame.rgb if topic == COLOUR_TOPIC else frame
                writer.write_message(topic, msgtype, base + offset + delay,
                                     build(arg, base + offset))
    write_parts(path / PARTS_FILE, FRAME_ID, parts)
    return path


def bag_digest(path: Path) -> str:
    """sha256 over the bag's files (names and bytes), in name order."""
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(file.relative_to(path).as_posix().encode() + b"\0")
        digest.update(file.read_bytes())
    return digest.hexdigest()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=BAG)
    parser.add_argument("--check", action="store_true",
                        help="regenerate into a temporary directory and compare with --output")
    args = parser.parse_args(argv)
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            fresh = write_demo_bag(Path(tmp) / args.output.name)
            same = bag_digest(fresh) == bag_digest(args.output)
        print(f"{args.output}: {'identical' if same else 'DIFFERENT'} "
              f"(sha256 {bag_digest(args.output)})")
        return 0 if same else 1
    write_demo_bag(args.output)
    size = sum(p.stat().st_size for p in args.output.rglob("*") if p.is_file())
    print(f"wrote {args.output} ({size / 1e6:.2f} MB, sha256 {bag_digest(args.output)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
