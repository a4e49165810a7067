"""The pairwise collector window: one image, patch 1 in red, patch 2 in blue.

Keys: ``1`` / ``2`` answer the session's question (its data directory's task: "Which patch
looks more graspable?", "Which region looks better to cut with?"), ``k`` skips the pair,
``q`` ends the session (closing the window does too). Everything else happens in
``collect.Session``.
"""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
from matplotlib.patches import Rectangle

from ..core.images import read_rgb
from ..learn.collect import Session
from ..learn.data import DataDir
from ..learn.sampling import Query
from . import pair_boxes

KEYS = {"1": 1, "2": 2, "k": "skip", "q": "quit"}


class CollectorWindow:
    """Draws :attr:`session.current` and forwards key presses as answers."""

    def __init__(self, session: Session, data: DataDir) -> None:
        self.session = session
        self.data = data
        self.figure = plt.figure(figsize=(8, 8.5))
        self.axes = self.figure.add_subplot()
        self.figure.canvas.mpl_connect("key_press_event", self.on_key)
        self.figure.canvas.mpl_connect("close_event", self.on_close)
        self._image_path = ""
        self._image = None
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
        if query.image_path != self._image_path:
            self._image = read_rgb(self.data.image_file(query.image_path))
            self._image_path = query.image_path
        ax = self.axes
        ax.clear()
        ax.imshow(self._image)
        ax.set_axis_off()
        geo = self.session.features[query.image_path].geometry
        for name, colour, (x, y, w, h) in pair_boxes(geo, query):
            ax.add_patch(Rectangle((x, y), w, h, fill=False, edgecolor=colour, linewidth=2.5))
            ax.text(x + w / 2, y - 2, name, color=colour, fontsize=14, fontweight="bold",
                    ha="center", va="bottom")
        ax.set_title(self.title(query), fontsize=10)
        self.figure.canvas.draw_idle()

    def title(self, query: Query) -> str:
        summary = self.session.summary
        target = f"/{self.session.pairs}" if self.session.pairs else ""
        return (f"{self.session.rater_id}: {summary.answered}{target} answered, "
                f"{summary.skipped} skipped{_uncertainty_text(query)}\n{query.image_path}\n"
                f"{self.session.question} 1 red / 2 blue, k skip, q quit")


def _uncertainty_text(query: Query) -> str:
    if math.isnan(query.pair_uncertainty):
        return ""
    text = f"  u={query.pair_uncertainty:.2f}"
    if not math.isnan(query.pool_mean_uncertainty):
        text += f" (pool mean {query.pool_mean_uncertainty:.2f})"
    return text
