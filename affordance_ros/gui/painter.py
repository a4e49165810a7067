"""The patch painter (paper 3.1): mark each image's graspable patches on its patch grid.

Left-drag marks patches, right-drag erases, ``n`` / ``p`` save the image and move to the
next / previous one, ``q`` (or closing the window) saves and ends.

Saving writes one row per patch of the image (label 0 or 1) for this rater. Rows of the
same image and rater already in the labels file are REPLACED, never duplicated: the whole
labels file is rewritten atomically (:func:`csvfiles.write_csv_atomic`) with that image's rows
swapped, so the file is always either the old or the new version; two painters saving
into one data directory take turns on a lock file beside it (``<labels>.lock``), so
neither drops the other's rows. It is small (one row per
patch; 64 images x 256 patches is 16k rows), so a rewrite per image is cheap, and a crash
loses at most the strokes on the image being painted. Resuming: the rater's saved labels
are shown, and the painter opens at the first image that rater has not painted yet. The
first save records the preprocessing (``preprocessing.json``) whose grid was painted; a
later session with another one is refused.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np

from ..core.atomic import exclusive
from ..core.geometry import FrameGeometry, plan_geometry
from ..core.images import read_rgb
from ..learn.csvfiles import LABEL_COLUMNS, write_csv_atomic
from ..learn.datadir import DataDir
from ..learn.records import DataError, PatchLabel
from . import event_patch, patch_box

MARK_RGBA = (0.1, 0.9, 0.2, 0.45)
BUTTONS = {1: True, 3: False}   # left marks, right erases


def painted_grid(data: DataDir, image_path: str, rater_id: str) -> np.ndarray | None:
    """The rater's saved labels of an image as a bool grid, or None if not painted."""
    if not data.labels_path.is_file():
        return None
    labels = [label for label in data.labels_by_image().get(image_path, [])
              if label.rater_id == rater_id]
    if not labels:
        return None
    grid = np.zeros(data.grid, bool)
    for label in labels:
        grid[label.row, label.col] = bool(label.label)
    return grid


def save_image_labels(data: DataDir, image_path: str, rater_id: str, marked: np.ndarray
                      ) -> None:
    """Replace the rater's rows for the image by one row per patch (see module docstring)."""
    if marked.shape != data.grid:
        raise DataError(f"{image_path}: painted grid {marked.shape} is not the data "
                        f"directory's {data.grid}")
    object_id = data.object_id(image_path)
    split = data.split_of(image_path)
    rows, cols = marked.shape
    new = [PatchLabel(image_path, object_id, split, r, c, int(marked[r, c]), rater_id)
           for r in range(rows) for c in range(cols)]
    with exclusive(data.labels_path):  # another painter may be saving into the same file
        existing = data.labels() if data.labels_path.is_file() else []
        keep = [label for label in existing
                if (label.image_path, label.rater_id) != (image_path, rater_id)]
        write_csv_atomic(data.labels_path, LABEL_COLUMNS, keep + new)


class PainterWindow:
    """One image at a time with its grid; mouse strokes edit :attr:`marked`."""

    def __init__(self, data: DataDir, rater_id: str, image_paths: Sequence[str], mode: str,
                 input_size: int, patch_size: int = 14) -> None:
        if not image_paths:
            raise DataError(f"{data.images_dir}: no images to paint")
        self.data = data
        self.rater_id = rater_id
        self.image_paths = list(image_paths)
        self.mode, self.input_size, self.patch_size = mode, input_size, patch_size
        data.check_preprocessing(mode, input_size)
        for path in self.image_paths:  # now, not in a save callback where strokes are lost
            data.split_of(path)
        done = [painted_grid(data, p, rater_id) is not None for p in self.image_paths]
        self.index = done.index(False) if False in done else 0
        self.figure = plt.figure(figsize=(8, 8.5))
        self.axes = self.figure.add_subplot()
        canvas = self.figure.canvas
        canvas.mpl_connect("button_press_event", self.on_press)
        canvas.mpl_connect("motion_notify_event", self.on_motion)
        canvas.mpl_connect("button_release_event", self.on_release)
        canvas.mpl_connect("key_press_event", self.on_key)
        canvas.mpl_connect("close_event", self.on_close)
        self.closed = False
        self._stroke: bool | None = None
        self._load()

    # -- state -----------------------------------------------------------------------------
    @property
    def image_path(self) -> str:
        return self.image_paths[self.index]

    def _load(self) -> None:
        rgb = read_rgb(self.data.image_file(self.image_path))
        self.geometry: FrameGeometry = plan_geometry(rgb.shape[0], rgb.shape[1], self.mode,
                                                     self.input_size, self.patch_size)
        if self.geometry.grid != self.data.grid:
            raise DataError(f"{self.image_path}: grid {self.geometry.grid} of {self.mode} "
                            f"{self.input_size}px is not the data directory's {self.data.grid}")
        saved = painted_grid(self.data, self.image_path, self.rater_id)
        self.painted_before = saved is not None
        self.marked = saved if saved is not None else np.zeros(self.data.grid, bool)
        self.dirty = False
        self._draw_image(rgb)

    def save(self) -> None:
        self.data.record_preprocessing(self.mode, self.input_size)
        save_image_labels(self.data, self.image_path, self.rater_id, self.marked)
        self.painted_before, self.dirty = True, False

    def move(self, step: int) -> None:
        """Save this image, then show the one ``step`` away (staying put at either end)."""
        self.save()
        target = min(max(self.index + step, 0), len(self.image_paths) - 1)
        if target != self.index:
            self.index = target
            self._load()
        else:
            self._draw_marks()

    # -- events ----------------------------------------------------------------------------
    def on_press(self, event) -> None:
        if event.inaxes is not self.axes or event.button not in BUTTONS:
            return
        self._stroke = BUTTONS[event.button]
        self._paint(event)

    def on_motion(self, event) -> None:
        if self._stroke is not None and event.inaxes is self.axes:
            self._paint(event)

    def on_release(self, _event) -> None:
        self._stroke = None

    def on_key(self, event) -> None:
        if event.key == "n":
            self.move(1)
        elif event.key == "p":
            self.move(-1)
        elif event.key == "q":
            self.save()
            self.closed = True
            plt.close(self.figure)

    def on_close(self, _event) -> None:
        if not self.closed:
            self.closed = True
            self.save()

    def _paint(self, event) -> None:
        if event.xdata is None or event.ydata is None:
            return
        cell = event_patch(self.geometry, event.xdata, event.ydata)
        if cell is not None and self.marked[cell] != self._stroke:
            self.marked[cell] = self._stroke
            self.dirty = True
            self._draw_marks()

    # -- drawing ---------------------------------------------------------------------------
    def _draw_image(self, rgb: np.ndarray) -> None:
        ax = self.axes
        ax.clear()
        ax.imshow(rgb)
        ax.set_axis_off()
        rows, cols = self.data.grid
        x0, y0, _, _ = patch_box(self.geometry, 0, 0)
        x1, y1, w, h = patch_box(self.geometry, rows - 1, cols - 1)
        extent = (x0, x1 + w, y1 + h, y0)
        ax.vlines(np.linspace(x0, x1 + w, cols + 1), y0, y1 + h, colors="white",
                  linewidth=0.5, alpha=0.6)
        ax.hlines(np.linspace(y0, y1 + h, rows + 1), x0, x1 + w, colors="white",
                  linewidth=0.5, alpha=0.6)
        self._marks = ax.imshow(self._mark_image(), extent=extent, interpolation="nearest")
        ax.set_xlim(-0.5, rgb.shape[1] - 0.5)
        ax.set_ylim(rgb.shape[0] - 0.5, -0.5)
        self._draw_marks()

    def _mark_image(self) -> np.ndarray:
        rgba = np.zeros((*self.data.grid, 4), np.float32)
        rgba[self.marked] = MARK_RGBA
        return rgba

    def _draw_marks(self) -> None:
        self._marks.set_data(self._mark_image())
        state = "saved" if self.painted_before and not self.dirty else "unsaved"
        self.axes.set_title(
            f"{self.rater_id}: image {self.index + 1}/{len(self.image_paths)} "
            f"{self.image_path}\n{int(self.marked.sum())} patches marked graspable ({state})\n"
            "left-drag mark, right-drag erase, n / p save and next / previous, q save and quit",
            fontsize=10)
        self.figure.canvas.draw_idle()
