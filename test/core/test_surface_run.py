"""Where a grasp's extent along a line stops at the surface its centre lies on
(``grasps._surface_run``): depth rows with known jumps, holes and a support plane, read
from the centre outwards on each side."""

from __future__ import annotations

import math

import numpy as np

from affordance_ros.core import grasps
from affordance_ros.core.geometry import Intrinsics
from affordance_ros.core.support import SupportPlane

INTRINSICS = Intrinsics(300.0, 300.0, 32.0, 4.0)


def _row(depths: dict[range, float], width: int = 64) -> np.ndarray:
    """An (8, width) depth image whose columns hold the given depths (NaN elsewhere)."""
    z = np.full((8, width), np.nan, np.float32)
    for columns, depth in depths.items():
        z[:, columns] = depth
    return z


def _run(depth: np.ndarray, u: int = 20, half: int = 15, angle: float = 0.0,
         ground: grasps.Ground | None = None) -> tuple[float, float]:
    return grasps._surface_run(depth, u, 4, math.cos(angle), math.sin(angle), -half, half,
                               half, ground)


def test_each_side_stops_half_way_through_the_hole_at_its_first_jump():
    # samples u = 5 .. 35 around u = 20: a jump on each side, the near side's through a hole
    depth = _row({range(0, 11): 0.9, range(13, 30): 1.0, range(30, 64): 1.1})
    assert _run(depth) == (-8.5, 9.5)          # (13 + 10) / 2 - 20, (29 + 30) / 2 - 20
    assert _run(depth, angle=math.pi) == (-9.5, 8.5)   # the same line read the other way


def test_no_jump_or_a_hole_at_the_centre_keeps_the_whole_extent():
    assert _run(_row({range(0, 64): 1.0})) == (-15.0, 15.0)
    # the centre itself a hole: both sides start from their first valid sample
    assert _run(_row({range(0, 19): 1.0, range(22, 64): 1.0})) == (-15.0, 15.0)
    assert _run(_row({})) == (-15.0, 15.0)     # no depth at all: nothing cuts it


def test_a_jump_next_to_the_centre_cuts_that_side_only():
    depth = _row({range(0, 21): 1.0, range(21, 64): 1.2})
    assert _run(depth) == (-15.0, 0.5)


def test_above_a_support_the_extent_ends_where_the_line_comes_down_onto_it():
    # the support: the plane z = 1.0 (up towards the camera); a part 2 cm above it on
    # u = 14 .. 25 meets it without a jump of more than DEPTH_BAND on either side
    support = SupportPlane((0.0, 0.0, -1.0), -1.0)
    depth = _row({range(0, 14): 1.0, range(14, 26): 0.988, range(26, 64): 1.0})
    assert _run(depth) == (-15.0, 15.0)   # no jump: without the support nothing cuts it
    # (13 + 14) / 2 - 20, (25 + 26) / 2 - 20
    assert _run(depth, ground=(INTRINSICS, support)) == (-6.5, 5.5)
    flat = _row({range(0, 64): 1.0})   # the centre on the support itself: no standing cut
    assert _run(flat, ground=(INTRINSICS, support)) == (-15.0, 15.0)
