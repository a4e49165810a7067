"""The reference a grasp's quaternion is checked against (test/core/test_rotation.py,
test_grasps.py): the rotation matrix of a unit quaternion, written out."""

from __future__ import annotations

import numpy as np


def quaternion_matrix(q: tuple[float, float, float, float]) -> np.ndarray:
    """The rotation matrix of a unit quaternion (x, y, z, w), written out (the reference the
    quaternions are checked against here and in test_grasps.py)."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
