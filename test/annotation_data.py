"""A small synthetic data directory for the collection and GUI tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from affordance_ros.core.images import write_png
from affordance_ros.learn.csvfiles import LABEL_COLUMNS, SPLIT_COLUMNS, write_csv_atomic
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.records import PatchLabel

GRID = (16, 16)          # full mode at 224 px
OBJECTS = {"mug_01": "train", "knife_01": "train", "hammer_01": "eval"}


def graspable_block(k: int) -> np.ndarray:
    """Each image's ground truth: a 4x6 block of graspable patches at a per-image place."""
    grid = np.zeros(GRID, int)
    grid[3 + k:7 + k, 4:10] = 1
    return grid


def graded_truth(k: int) -> np.ndarray:
    """A tie-free graded graspability for image k (a fractional-area stand-in): highest at the
    block's centre, falling off with distance, with a tiny per-patch ramp to break ties."""
    rows, cols = np.mgrid[0:GRID[0], 0:GRID[1]]
    distance = np.hypot(rows - (4.5 + k), cols - 6.5)
    return 1.0 / (1.0 + distance) + 1e-4 * (rows * GRID[1] + cols) / (GRID[0] * GRID[1])


def image_names(objects: dict[str, str] = OBJECTS, views: int = 2) -> list[str]:
    """The image paths :func:`make_data_dir` writes, in the order of their index k."""
    return [f"images/{o}_view{v}.png" for o in objects for v in range(views)]


def make_data_dir(root: Path, objects: dict[str, str] = OBJECTS, size: int = 224,
                  views: int = 2, labels: bool = True) -> DataDir:
    """images/<object>_view<k>.png (textured noise with a bright block), object_split.csv and,
    with ``labels``, a painter's 0/1 labels (rater ``gt``) of :func:`graspable_block`."""
    rng = np.random.default_rng(0)
    data = DataDir(root, GRID)
    rows = []
    for k, path in enumerate(image_names(objects, views)):
        object_id = data.object_id(path)
        image = rng.integers(0, 80, (size, size, 3), dtype=np.uint8)
        truth = graspable_block(k)
        cell = size // GRID[0]
        image[np.kron(truth, np.ones((cell, cell), int)).astype(bool)] += 150
        write_png(data.image_file(path), image)
        rows += [PatchLabel(path, object_id, objects[object_id], r, c, int(truth[r, c]), "gt")
                 for r in range(GRID[0]) for c in range(GRID[1])]
    write_csv_atomic(data.split_path, SPLIT_COLUMNS,
                     [{"object_id": o, "split": s} for o, s in objects.items()])
    if labels:
        write_csv_atomic(data.labels_path, LABEL_COLUMNS, rows)
    return data
