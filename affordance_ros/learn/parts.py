"""Ground-truth part geometry for a bag (``parts.json`` beside it), so 3D grasps can be scored.

For each colour frame, by its header stamp, the graspable parts of the scene as rods
(:class:`metrics.Rod`: axis end points, radius at each end) in that frame's camera optical
frame (x right, y down, z forward; metres), whether or not the camera sees them: a grasp is
checked against the part it lies on (:func:`metrics.grasp_part_checks`). The file::

    {"format": "affordance-parts/1", "frame_id": "camera_color_optical_frame",
     "frames": [{"stamp": {"sec": 1767225600, "nanosec": 0},
                 "parts": [{"a": [x, y, z], "b": [x, y, z], "radius": 0.013,
                            "radius_b": 0.012}, ...]}, ...]}

``radius_b`` is left out for a rod of one radius (a capsule). ``bags/make_demo_bag.py``
writes one for the demo bag from the scenes' exact geometry; ``affordance replay`` reads it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

from ..core.atomic import write_text
from .metrics import Rod
from .records import DataError

FORMAT = "affordance-parts/1"
PARTS_FILE = "parts.json"
#: Coordinates are written to this many decimals (0.1 um), so the file does not depend on
#: the last bits of the arithmetic that made them.
_DECIMALS = 7


def _rounded(values: Sequence[float]) -> list[float]:
    return [round(float(v), _DECIMALS) for v in values]


def write_parts(path: str | Path, frame_id: str,
                frames: Iterable[tuple[int, Sequence[Rod]]]) -> Path:
    """Write ``frames`` ((stamp in ns, that frame's rods), in order) as a parts file."""
    rows = []
    for stamp_ns, rods in frames:
        parts = []
        for rod in rods:
            part: dict[str, object] = {"a": _rounded(rod.a), "b": _rounded(rod.b),
                                       "radius": round(float(rod.radius), _DECIMALS)}
            if rod.radius_b is not None:
                part["radius_b"] = round(float(rod.radius_b), _DECIMALS)
            parts.append(part)
        rows.append({"stamp": {"sec": stamp_ns // 1_000_000_000,
                               "nanosec": stamp_ns % 1_000_000_000}, "parts": parts})
    text = json.dumps({"format": FORMAT, "frame_id": frame_id, "frames": rows},
                      separators=(",", ":"), allow_nan=False)
    return write_text(path, text + "\n")


def _finite(value: object) -> bool:
    """Whether a JSON value is a finite number (an integer too large for a float is not)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _vector(value: object, where: str) -> tuple[float, float, float]:
    if not (isinstance(value, list) and len(value) == 3 and all(map(_finite, value))):
        raise DataError(f"{where}: expected [x, y, z] in metres, got {value!r}")
    return float(value[0]), float(value[1]), float(value[2])


def _length(value: object, where: str) -> float:
    if not (_finite(value) and value > 0):
        raise DataError(f"{where}: expected a positive radius in metres, got {value!r}")
    return float(value)


def read_parts(path: str | Path) -> dict[int, list[Rod]]:
    """Stamp (ns) -> that frame's rods; a DataError naming the file and the entry when it
    is unreadable or malformed, or repeats an earlier entry's stamp (one frame, two sets
    of parts: which to measure against is not the reader's to choose)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DataError(f"{path}: not a readable parts file ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or \
            not isinstance(data.get("frames"), list):
        raise DataError(f"{path}: not an {FORMAT} file (format and frames expected)")
    out: dict[int, list[Rod]] = {}
    first: dict[int, int] = {}   # stamp -> the entry that gave it
    for index, frame in enumerate(data["frames"]):
        where = f"{path}: frames[{index}]"
        try:
            stamp = frame["stamp"]
            sec, nanosec = stamp["sec"], stamp["nanosec"]
            parts = frame["parts"]
        except (KeyError, TypeError):
            raise DataError(f"{where}: expected a stamp (sec, nanosec) and parts") from None
        if not (isinstance(sec, int) and isinstance(nanosec, int) and 0 <= nanosec < 10 ** 9
                and isinstance(parts, list)):
            raise DataError(f"{where}: expected integer sec and nanosec and a list of parts")
        ns = sec * 1_000_000_000 + nanosec
        if ns in first:
            raise DataError(f"{where}: stamp {sec}.{nanosec:09d} repeats frames[{first[ns]}]")
        first[ns] = index
        rods = []
        for number, part in enumerate(parts):
            spot = f"{where}.parts[{number}]"
            if not isinstance(part, dict):
                raise DataError(f"{spot}: expected an object with a, b and radius")
            a, b = _vector(part.get("a"), f"{spot}.a"), _vector(part.get("b"), f"{spot}.b")
            if a == b:
                raise DataError(f"{spot}: a and b are the same point: no axis")
            radius_b = part.get("radius_b")
            rods.append(Rod(a, b, _length(part.get("radius"), f"{spot}.radius"),
                            None if radius_b is None else _length(radius_b,
                                                                  f"{spot}.radius_b")))
        out[ns] = rods
    return out
