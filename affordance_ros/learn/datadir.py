"""The data directory itself (paper appendix A): where its files are, read with one grid.

A data directory holds::

    images/<category>_<id>_view<k>.jpg   object id '<category>_<id>' parsed from the name
    object_split.csv                     object_id,split (train|eval); every view inherits it
    preferences_train.csv                one row per answered pair (PREFERENCE_COLUMNS,
                                         then optionally CROSS_COLUMNS)
    affordance_eval_allobjects.csv       one row per painted patch (LABEL_COLUMNS)
    regions/<image stem>.png             optional: the graspable pixels (255), import-umd

(the CSV formats: :mod:`.csvfiles`). The CSVs store PATCH-GRID coordinates (row, col), so a
data directory is tied to one grid: the grid of the preprocessing it was annotated with
(16x16 for crop or full at 224 px, 32x32 at 448). Nothing in the files records it; callers
pass the grid of the preprocessing in use, and readers reject coordinates outside it. Tools
that know the preprocessing (``import-umd``) also record it in ``preprocessing.json``
({"mode", "input_size"}), which :meth:`DataDir.check_preprocessing` compares with the one
in use.

A data directory holds the labels and preferences of one task (``graspable``, ``cut``, ...:
one directory per task, so the CSVs keep the paper's columns); ``task.json`` ({"task"})
records it, and a directory without one is of the task ``graspable``, as every directory
from before tasks.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from ..core.atomic import write_text
from ..core.tasks import DEFAULT_TASK, check_task
from .csvfiles import read_labels, read_preferences, read_splits
from .records import DataError, PatchLabel, Preference, error_at, parse_object_id

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
IMAGES_DIR = "images"
SPLIT_FILE = "object_split.csv"
PREFERENCES_FILE = "preferences_train.csv"
LABELS_FILE = "affordance_eval_allobjects.csv"
#: Optional record of the preprocessing the grid coordinates refer to (written by import-umd).
PREPROCESSING_FILE = "preprocessing.json"
#: Optional record of the task the labels and preferences are of (absent: graspable).
TASK_FILE = "task.json"
#: Optional pixel-level ground truth: ``regions/<image stem>.png``, 255 where the image is
#: graspable (written by import-umd), scored against by evaluate's pixel metrics.
REGIONS_DIR = "regions"
#: The grid of the default preprocessing (224 px input, patch 14); pass yours otherwise.
DEFAULT_GRID = (16, 16)
UNLABELLED = -1


def grid_for(input_size: int, patch_size: int = 14) -> tuple[int, int]:
    """The square patch grid of a preprocessing (crop and full both give a square input)."""
    return input_size // patch_size, input_size // patch_size


class DataDir:
    """A data directory (see the module docstring) read with one patch grid.

    Nothing needs to exist yet: the collector and the painter create the files.
    """

    def __init__(self, root: str | Path, grid: tuple[int, int] = DEFAULT_GRID) -> None:
        self.root = Path(root)
        self.grid = (int(grid[0]), int(grid[1]))
        self.images_dir = self.root / IMAGES_DIR
        self.split_path = self.root / SPLIT_FILE
        self.preferences_path = self.root / PREFERENCES_FILE
        self.labels_path = self.root / LABELS_FILE
        self.preprocessing_path = self.root / PREPROCESSING_FILE
        self.task_path = self.root / TASK_FILE
        self._label_memo: tuple[tuple, dict[str, list[PatchLabel]]] | None = None

    object_id = staticmethod(parse_object_id)

    def image_paths(self) -> list[str]:
        """``images/<file>`` paths (relative to the root) of every image file, sorted."""
        if not self.images_dir.is_dir():
            return []
        return sorted(f"{IMAGES_DIR}/{p.name}" for p in self.images_dir.iterdir()
                      if p.is_file() and not p.name.startswith(".")
                      and p.suffix.lower() in IMAGE_SUFFIXES)

    def image_file(self, image_path: str) -> Path:
        """The file of a relative ``images/...`` path."""
        return self.root / image_path

    def region_file(self, image_path: str) -> Path:
        """Where the pixel-level graspable region of ``image_path`` is kept (it may not be)."""
        return self.root / REGIONS_DIR / f"{Path(image_path).stem}.png"

    def region(self, image_path: str, shape: tuple[int, int]) -> np.ndarray | None:
        """The graspable region of ``image_path`` (H x W bool, >= 128 in its PNG), None when
        it has none; a DataError when the file is unreadable or not ``shape`` (the image's
        height and width)."""
        import cv2

        path = self.region_file(image_path)
        if not path.is_file():
            return None
        mask = cv2.imdecode(np.fromfile(str(path), np.uint8), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise DataError(f"{path}: not a readable PNG region")
        if mask.shape != tuple(shape):
            raise DataError(f"{path}: region is {mask.shape[1]}x{mask.shape[0]}, its image "
                            f"{image_path} is {shape[1]}x{shape[0]}")
        return mask >= 128

    def splits(self) -> dict[str, str]:
        return read_splits(self.split_path)

    def preprocessing(self) -> dict | None:
        """The recorded {"mode", "input_size"}, or None when nothing is recorded."""
        if not self.preprocessing_path.is_file():
            return None
        try:
            data = json.loads(self.preprocessing_path.read_text())
            return {"mode": str(data["mode"]), "input_size": int(data["input_size"])}
        except (ValueError, KeyError, TypeError) as exc:
            raise error_at(self.preprocessing_path, None, f"unreadable ({exc})") from None

    def check_preprocessing(self, mode: str, input_size: int) -> None:
        """Refuse a preprocessing other than the recorded one (the grid would not match)."""
        recorded = self.preprocessing()
        if recorded and (recorded["mode"], recorded["input_size"]) != (mode, int(input_size)):
            raise error_at(self.preprocessing_path, None,
                           f"data was annotated with {recorded['mode']} "
                           f"{recorded['input_size']}px, not {mode} {input_size}px")

    def record_preprocessing(self, mode: str, input_size: int) -> None:
        """Record the preprocessing (atomically); a different recorded one is an error."""
        self.check_preprocessing(mode, input_size)
        write_text(self.preprocessing_path,
                   json.dumps({"mode": mode, "input_size": int(input_size)}))

    def task(self) -> str:
        """The task of the labels and preferences: the recorded one, else graspable."""
        if not self.task_path.is_file():
            return DEFAULT_TASK
        try:
            return check_task(json.loads(self.task_path.read_text())["task"])
        except (ValueError, KeyError, TypeError) as exc:
            raise error_at(self.task_path, None, f"unreadable ({exc})") from None

    def check_task(self, task: str) -> None:
        """Refuse labels of ``task`` in a directory whose task is another one (recorded, or
        graspable for labels or preferences from before tasks)."""
        has_task = any(p.is_file() for p in (self.task_path, self.labels_path,
                                             self.preferences_path))
        if has_task and self.task() != task:
            raise error_at(self.task_path if self.task_path.is_file() else self.root, None,
                           f"the data is of the task {self.task()!r}, not {task!r} (one data "
                           "directory per task)")

    def resolve_task(self, task: str | None = None) -> str:
        """The task to train or evaluate this directory's data as: ``task``, else the
        directory's. A task other than the one it records is a DataError (one directory per
        task); a directory that records none (painted by hand) takes any."""
        if task is None:
            return self.task()
        try:
            check_task(task)
        except ValueError as exc:
            raise DataError(str(exc)) from None
        if self.task_path.is_file() and self.task() != task:
            raise error_at(self.task_path, None, f"the data is of the task {self.task()!r}, "
                                                 f"not {task!r}")
        return task

    def split_of(self, image_path: str) -> str:
        """The split of an image's object; an object missing from object_split.csv is an
        error naming both."""
        object_id = parse_object_id(image_path)
        split = self.splits().get(object_id)
        if split is None:
            raise error_at(self.split_path, None, f"object {object_id!r} of {image_path!r} has "
                                                  "no split")
        return split

    def preferences(self, raters: set[str] | None = None,
                    path: str | Path | None = None) -> list[Preference]:
        """The validated preferences (of ``raters`` only, when given); ``path`` reads another
        preferences CSV against this directory's images and grid."""
        splits = self.splits() if self.split_path.is_file() else None
        rows = read_preferences(path or self.preferences_path, self.grid,
                                set(self.image_paths()), splits)
        return rows if raters is None else [p for p in rows if p.rater_id in raters]

    def labels(self) -> list[PatchLabel]:
        """The validated patch labels; a label's split must agree with object_split.csv."""
        rows = read_labels(self.labels_path, self.grid, set(self.image_paths()))
        if self.split_path.is_file():
            splits = self.splits()
            for label in rows:
                split = splits.get(label.object_id)
                if split is not None and split != label.split:
                    raise error_at(self.labels_path, None,
                                   f"{label.image_path}: split {label.split!r} disagrees with "
                                   f"{SPLIT_FILE} ({split!r})")
        return rows

    def labels_by_image(self) -> dict[str, list[PatchLabel]]:
        """Labels grouped by image, re-read only when the file changes."""
        stat = self.labels_path.stat() if self.labels_path.is_file() else None
        key = (stat.st_mtime_ns, stat.st_size) if stat else None
        if self._label_memo is None or self._label_memo[0] != key:
            grouped: dict[str, list[PatchLabel]] = defaultdict(list)
            if stat is not None:
                for label in self.labels():
                    grouped[label.image_path].append(label)
            self._label_memo = (key, dict(grouped))
        return self._label_memo[1]

    def partly_labelled(self) -> list[tuple[str, str, int]]:
        """(image, rater_id, patches labelled) for each image a rater labelled in part: the
        painter and import-umd write a row for every patch of an image, so fewer rows mean
        a cut or hand-edited file, and metrics on the rest would pass for the image's."""
        counts = Counter((label.image_path, label.rater_id)
                         for labels in self.labels_by_image().values() for label in labels)
        patches = self.grid[0] * self.grid[1]
        return sorted((image, rater, n) for (image, rater), n in counts.items() if n < patches)

    def label_grid(self, image_path: str,
                   grid: tuple[int, int] | None = None) -> np.ndarray | None:
        """(rows, cols) int array: 1 graspable, 0 not, -1 unlabelled; None when the image has
        no labels. Several raters merge by majority; a tie stays -1 (undecided)."""
        rows, cols = grid or self.grid
        labels = self.labels_by_image().get(image_path)
        if not labels:
            return None
        votes = np.zeros((rows, cols), int)
        counts = np.zeros((rows, cols), int)
        for label in labels:
            if not (0 <= label.row < rows and 0 <= label.col < cols):
                raise error_at(self.labels_path, None, f"{image_path}: patch ({label.row},"
                                                       f"{label.col}) outside {rows}x{cols}")
            votes[label.row, label.col] += 1 if label.label else -1
            counts[label.row, label.col] += 1
        out = np.full((rows, cols), UNLABELLED, int)
        out[(counts > 0) & (votes > 0)] = 1
        out[(counts > 0) & (votes < 0)] = 0
        return out
