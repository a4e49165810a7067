"""The pairwise collector window: patch 1 in red, patch 2 in blue, on one image or, for a
cross-image pair, on two images side by side.

Keys: ``1`` / ``2`` answer the session's question (its data directory's task: "Which patch
looks more graspable?", "Which region looks better to cut with?"), ``k`` skips the pair,
``q`` ends the session (closing the window does too). Everything else happens in
``collect.Session``.
"""

from __future__ import annotations

import functools
import math

import matplotlib.pyplot as plt
from matplotlib.axes import Axes
from matplotlib.patches import Rectangle

from ..core.images import read_rgb
from ..learn.collect import Session
from ..learn.datadir import DataDir
from ..learn.sampling import Query
from . import PAIR_MARKS, pair_boxes

KEYS = {"1": 1, "2": 2, "k": "skip", "q": "quit"}
#: Images kept decoded: the pictures of the last few pairs (a cross-image pair shows two).
IMAGE_CACHE = 8


class CollectorWindow:
    """Draws :attr:`session.current` and forwards key presses as answers. A pair within one
    image is one picture, titled with the progress, the image and the question; a
    cross-image pair is two pictures side by side (image i with the red "1", image j with
    the blue "2"), each titled with its file name under the progress and the question."""

    def __init__(self, session: Session, data: DataDir) -> None:
        self.session = session
        self.data = data
        self.figure = plt.figure(figsize=(8, 8.5))
        self.axes: list[Axes] = []
        self.figure.canvas.mpl_connect("key_press_event", self.on_key)
        self.figure.canvas.mpl_connect("close_event", self.on_close)
        self._rgb = functools.lru_cache(maxsize=IMAGE_CACHE)(
            lambda image: read_rgb(data.image_file(image)))
        self.draw()

    def on_key(self, event) -> None:
        answer = KEYS.get(event.key)
        if answer is None or self.session.current is None:
            return
        self.session.submit(answer)
        self.draw()

    def on_close(self, _event) -> None:
        self.session.close()

    def draw(self) -> None:
        query = self.session.current
        if query is None:
            plt.close(self.figure)
            return
        images = query.images
        if len(self.axes) != len(images):
            self.figure.clear()
            self.axes = [self.figure.add_subplot(1, len(images), k + 1)
                         for k in range(len(images))]
        for ax, image in zip(self.axes, images, strict=True):
            ax.clear()
            ax.imshow(self._rgb(image))
            ax.set_axis_off()
        geometries = [self.session.features[image].geometry for image in images]
        for mark in pair_boxes(query, geometries):
            x, y, w, h = mark.box
            ax = self.axes[mark.side]
            ax.add_patch(Rectangle((x, y), w, h, fill=False, edgecolor=mark.colour,
                                   linewidth=2.5))
            ax.text(x + w / 2, y - 2, mark.label, color=mark.colour, fontsize=14,
                    fontweight="bold", ha="center", va="bottom")
        progress, question = self.heading(query)
        if len(images) == 1:
            self.axes[0].set_title(f"{progress}\n{images[0]}\n{question}", fontsize=10)
        else:
            self.figure.suptitle(f"{progress}\n{question}", fontsize=10)
            for ax, image, (label, colour) in zip(self.axes, images, PAIR_MARKS, strict=True):
                ax.set_title(f"{label}: {image}", fontsize=10, color=colour)
        self.figure.canvas.draw_idle()

    def heading(self, query: Query) -> tuple[str, str]:
        """The progress line and the question line of the window's title."""
        summary = self.session.summary
        target = f"/{self.session.pairs}" if self.session.pairs else ""
        return (f"{self.session.rater_id}: {summary.answered}{target} answered, "
                f"{summary.skipped} skipped{_uncertainty_text(query)}",
                f"{self.session.question} 1 red / 2 blue, k skip, q quit")


def _uncertainty_text(query: Query) -> str:
    if math.isnan(query.pair_uncertainty):
        return ""
    text = f"  u={query.pair_uncertainty:.2f}"
    if not math.isnan(query.pool_mean_uncertainty):
        text += f" (pool mean {query.pool_mean_uncertainty:.2f})"
    return text
