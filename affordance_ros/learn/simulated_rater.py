"""A simulated rater: answers pairs from patch labels, wrong on purpose at a set rate.

It prefers the patch with more graspable area (a painted 0/1 grid, the share of painters who
marked the patch, or a fractional area such as ``FrameGeometry.patch_pixel_fraction``), each
patch read from its own image's grid (a cross-image pair compares two grids),
skips ties and unlabelled patches as a careful human would, and flips each answer with
probability ``flip`` to model rater noise. Its rater ids start with ``sim_`` so simulated
rows can never pass for human ones.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Mapping

import numpy as np

from ..errors import AffordanceError
from .records import PatchLabel
from .sampling import Query

SIM_PREFIX = "sim_"
SKIP = "skip"


class RaterError(AffordanceError, ValueError):
    """A simulated rater that cannot be set up (bad id, flip rate or labels)."""


def check_sim_rater_id(rater_id: str) -> str:
    if not rater_id.startswith(SIM_PREFIX) or rater_id == SIM_PREFIX:
        raise RaterError(f"simulated rater id {rater_id!r} must start with {SIM_PREFIX!r} "
                         "followed by a name")
    return rater_id


def graspable_grids(labels: Iterable[PatchLabel], grid: tuple[int, int]
                    ) -> dict[str, np.ndarray]:
    """image -> (rows, cols) float grid: the share of painters who marked each patch
    graspable (0/1 for one painter), NaN where nobody labelled the patch."""
    votes: dict[str, np.ndarray] = defaultdict(lambda: np.zeros(grid))
    counts: dict[str, np.ndarray] = defaultdict(lambda: np.zeros(grid))
    for label in labels:
        votes[label.image_path][label.row, label.col] += label.label
        counts[label.image_path][label.row, label.col] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        return {image: np.where(counts[image] > 0, votes[image] / counts[image], np.nan)
                for image in votes}


class SimulatedRater:
    """Answers 1 (patch i more graspable), 2 (patch j) or ``"skip"`` (tie or unknown)."""

    def __init__(self, graspable: Mapping[str, np.ndarray], flip: float = 0.0,
                 seed: int = 0) -> None:
        if not (math.isfinite(flip) and 0.0 <= flip <= 1.0):
            raise RaterError(f"flip probability must be in [0, 1], got {flip}")
        if not graspable:
            raise RaterError("the simulated rater has no labelled images")
        self.graspable = {image: np.asarray(g, float) for image, g in graspable.items()}
        self.flip = flip
        self.rng = np.random.default_rng(seed)
        self.answered = 0
        self.flipped = 0
        self.skipped = 0

    def images(self) -> list[str]:
        return sorted(self.graspable)

    def answer(self, query: Query) -> int | str:
        grid_i = self.graspable.get(query.image_path)
        grid_j = self.graspable.get(query.image_j)
        if grid_i is None or grid_j is None:
            self.skipped += 1
            return SKIP
        area_i = grid_i[query.row_i, query.col_i]
        area_j = grid_j[query.row_j, query.col_j]
        if not (math.isfinite(area_i) and math.isfinite(area_j)) or area_i == area_j:
            self.skipped += 1
            return SKIP
        choice = 1 if area_i > area_j else 2
        self.answered += 1
        if self.rng.random() < self.flip:
            self.flipped += 1
            choice = 3 - choice
        return choice
