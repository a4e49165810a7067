"""One camera frame and its partners as files of a data directory: what ``import-bag`` writes
for each frame it imports and what the node's ``~/snapshot`` writes for its newest frame.

:func:`frame_files` decodes the messages by the node's own frame path (:func:`frames.decode`:
rclpy and rosbags messages alike) into ``folder -> (content, suffix)``: ``images`` (the
compressed bytes themselves where they read back as the frame the node decodes, else a
lossless PNG), ``depth`` (16-bit PNG, millimetres, 0 = no depth) and ``camera_info`` (the
``camera_calibration_parsers`` YAML layout). :func:`write_snapshot` appends one such frame to
an object of a data directory through :class:`~affordance_ros.learn.dataimport.DataImport`
(all or nothing, as every import), as the object's next view.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..core.encodings import EncodingError
from ..core.images import decode_rgb, encode_png
from ..learn.dataimport import DataImport, check_object_id
from ..learn.import_images import sniff_suffix
from . import frames
from .frames import Frame, intrinsics_from_info


class PartnerError(EncodingError):
    """A depth or camera_info message that cannot go beside its frame: ``role`` says which."""

    def __init__(self, role: str, reason: str) -> None:
        super().__init__(f"{role}: {reason}")
        self.role, self.reason = role, reason


def camera_info_yaml(info: Any) -> bytes:
    """A CameraInfo message in the ``camera_calibration_parsers`` YAML layout."""
    def matrix(values: Any, rows: int, cols: int) -> dict:
        return {"rows": rows, "cols": cols, "data": [float(v) for v in values]}

    distortion = list(info.d)
    return yaml.safe_dump({
        "image_width": int(info.width), "image_height": int(info.height),
        "camera_name": str(info.header.frame_id),
        "camera_matrix": matrix(info.k, 3, 3),
        "distortion_model": str(info.distortion_model),
        "distortion_coefficients": matrix(distortion, 1, len(distortion)),
        "rectification_matrix": matrix(info.r, 3, 3),
        "projection_matrix": matrix(info.p, 3, 4),
    }, sort_keys=False).encode()


def _colour_file(msg: Any, rgb: np.ndarray, compressed: bool) -> tuple[bytes, str]:
    """The image file of a frame: the compressed bytes where they read back as ``rgb``
    (what the node decoded), else a PNG of it."""
    if compressed:
        data = bytes(msg.data)
        suffix = sniff_suffix(data)
        if suffix is not None and np.array_equal(decode_rgb(data, "frame"), rgb):
            return data, suffix
    return encode_png(rgb), ".png"


def frame_files(msgs: Mapping[str, Any], compressed: bool, max_pixels: int | None
                ) -> tuple[Frame, dict[str, tuple[bytes, str]]]:
    """The decoded frame of ``msgs["image"]`` and its files (module docstring), with a
    ``depth`` file when ``msgs`` has a depth message and a ``camera_info`` file when it has a
    camera_info. A colour frame that does not decode raises EncodingError; a depth or
    camera_info message that cannot be used, :class:`PartnerError`."""
    intrinsics = None
    if "camera_info" in msgs:
        try:
            intrinsics = intrinsics_from_info(msgs["camera_info"])
        except EncodingError as exc:
            raise PartnerError("camera_info", str(exc)) from None
    decoded = frames.decode(msgs["image"], compressed=compressed,
                            depth_msg=msgs.get("depth"), intrinsics=intrinsics,
                            max_pixels=max_pixels)
    if decoded.depth_error:
        raise PartnerError("depth", decoded.depth_error)
    files = {"images": _colour_file(msgs["image"], decoded.rgb, compressed)}
    if decoded.depth_m is not None:
        depth = decoded.depth_m
        millimetres = np.where(np.isfinite(depth), np.rint(depth * 1000), 0)
        files["depth"] = (encode_png(np.clip(millimetres, 0, 65535).astype(np.uint16)), ".png")
    if intrinsics is not None:
        files["camera_info"] = (camera_info_yaml(msgs["camera_info"]), ".yaml")
    return decoded, files


def write_snapshot(root: str | Path, object_id: str, split: str, msgs: Mapping[str, Any],
                   source: str, *, compressed: bool, max_pixels: int | None, mode: str,
                   input_size: int) -> tuple[str, list[str]]:
    """Append the frame of ``msgs`` to ``object_id`` (``split``) in the data directory
    ``root`` as its next view, with its partners; returns the image path (``images/...``)
    and the partner folders written. ``source`` and a hash of the image go to
    ``imports.csv``: the same frame twice is refused (a camera that leaves its stamps at
    zero still gets each new frame in), and so is a snapshot while another import writes
    into ``root``.
    Errors: DataError (the directory, the object, the split, a busy directory),
    EncodingError (the messages), OSError (the file system)."""
    check_object_id(object_id, "snapshot_object_id")
    _, files = frame_files(msgs, compressed, max_pixels)
    content, suffix = files.pop("images")
    source = f"{source}#{hashlib.blake2b(content, digest_size=8).hexdigest()}"
    with DataImport(root, mode, input_size, wait=False) as batch:   # answer, do not queue
        view = batch.append_to(object_id, split, root)
        image_path = batch.add_view(object_id, view, content, suffix, source, files)
        batch.commit({object_id: split})
    return image_path, sorted(files)
