"""The parts file (ground-truth part geometry beside a bag): round trip, bad files."""

from __future__ import annotations

import json

import pytest

from affordance_ros.learn.metrics import Rod
from affordance_ros.learn.parts import read_parts, write_parts
from affordance_ros.learn.records import DataError

STAMP = 1_767_225_600_200_000_000


def test_rods_round_trip_by_stamp(tmp_path):
    rods = [Rod((0.1, -0.05, 0.5), (0.2, 0.0, 0.45), 0.013),
            Rod((0.0, 0.0, 0.4), (0.0, -0.05, 0.33), 0.016, 0.015)]
    path = write_parts(tmp_path / "parts.json", "camera", [(STAMP, rods), (STAMP + 1, [])])
    assert read_parts(path) == {STAMP: rods, STAMP + 1: []}
    data = json.loads(path.read_text())
    assert data["frame_id"] == "camera"
    assert data["frames"][0]["stamp"] == {"sec": 1_767_225_600, "nanosec": 200_000_000}
    assert "radius_b" not in data["frames"][0]["parts"][0]   # one radius: a capsule
    rounded = write_parts(tmp_path / "r.json", "c", [(0, [Rod((1 / 3, 0, 1), (0, 0, 2), 0.01)])])
    assert read_parts(rounded)[0][0].a[0] == 0.3333333     # 0.1 um: no last-bit noise


@pytest.mark.parametrize("content, message", [
    ("{", "not a readable parts file"),
    ('{"format": "other", "frames": []}', "not an affordance-parts/1 file"),
    ('{"format": "affordance-parts/1", "frames": [{"parts": []}]}',
     r"frames\[0\]: expected a stamp"),
    ('{"format": "affordance-parts/1", "frames": [{"stamp": {"sec": 1, "nanosec": 2e9}, '
     '"parts": []}]}', r"frames\[0\]: expected integer sec"),
    ('{"format": "affordance-parts/1", "frames": [{"stamp": {"sec": 1, "nanosec": 0}, '
     '"parts": [{"a": [0, 0], "b": [0, 0, 1], "radius": 0.01}]}]}',
     r"frames\[0\].parts\[0\].a: expected \[x, y, z\]"),
    ('{"format": "affordance-parts/1", "frames": [{"stamp": {"sec": 1, "nanosec": 0}, '
     '"parts": [{"a": [0, 0, 1], "b": [0, 0, 1], "radius": 0.01}]}]}', "no axis"),
    ('{"format": "affordance-parts/1", "frames": [{"stamp": {"sec": 1, "nanosec": 0}, '
     '"parts": [{"a": [0, 0, 1], "b": [0, 1, 1], "radius": -1}]}]}',
     r"parts\[0\].radius: expected a positive radius"),
    ('{"format": "affordance-parts/1", "frames": [{"stamp": {"sec": 1, "nanosec": 0}, '
     '"parts": [{"a": [0, 0, 1' + '0' * 400 + '], "b": [0, 1, 1], "radius": 0.01}]}]}',
     r"parts\[0\].a: expected \[x, y, z\]"),
    ('{"format": "affordance-parts/1", "frames": [{"stamp": {"sec": 1, "nanosec": 0}, '
     '"parts": [{"a": [0, 0, 1], "b": [0, 1, 1], "radius": true}]}]}',
     r"parts\[0\].radius: expected a positive radius"),
    ('{"format": "affordance-parts/1", "frames": [{"stamp": {"sec": 1, "nanosec": 5}, '
     '"parts": [{"a": [0, 0, 1], "b": [0, 1, 1], "radius": 0.01}]}, '
     '{"stamp": {"sec": 2, "nanosec": 0}, "parts": []}, '
     '{"stamp": {"sec": 1, "nanosec": 5}, "parts": []}]}',
     r"frames\[2\]: stamp 1\.000000005 repeats frames\[0\]"),
])
def test_a_bad_parts_file_is_one_line_naming_the_entry(tmp_path, content, message):
    path = tmp_path / "parts.json"
    path.write_text(content)
    with pytest.raises(DataError, match=message) as info:
        read_parts(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(DataError, match="not a readable parts file"):
        read_parts(tmp_path / "missing.json")
