"""The annotation front ends: the desktop windows (matplotlib) and the web server.

The windows, the pairwise collector (``collector.py``) and the patch painter (``painter.py``),
are thin: they draw, turn key and mouse events into calls on ``collect.Session`` or the
``csvfiles`` writers, and redraw. They run headless (Agg) in the tests, which send real
matplotlib events to the canvas; :func:`show` refuses a non-interactive backend.

The web server (``affordance serve``: ``web.py``, the HTTP app, over ``web_sessions.py``,
the raters' and the painter's sessions, and the pages in ``static/``) draws the same boxes
(:func:`patch_box`, :func:`pair_boxes`) for many raters at once in a browser.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import matplotlib
import numpy as np

from ..core.geometry import FrameGeometry
from ..errors import AffordanceError

if TYPE_CHECKING:
    from ..learn.sampling import Query

#: Backends that cannot open a window.
NON_INTERACTIVE = ("agg", "pdf", "ps", "svg", "pgf", "cairo", "template")


class GuiError(AffordanceError, RuntimeError):
    """A window that cannot be opened (no display, no interactive matplotlib backend)."""


def patch_box(geo: FrameGeometry, row: int, col: int) -> tuple[float, float, float, float]:
    """(x, y, width, height) of patch (row, col) in the axes coordinates of ``imshow`` of the
    original image (pixel index i centred at i, so continuous coordinates minus 0.5)."""
    size = geo.patch_size
    x0, y0 = geo.input_to_original(col * size, row * size)
    x1, y1 = geo.input_to_original((col + 1) * size, (row + 1) * size)
    return float(x0) - 0.5, float(y0) - 0.5, float(x1 - x0), float(y1 - y0)


#: How a pair is marked, patch i then patch j: its label and colour.
PAIR_MARKS = (("1", "red"), ("2", "blue"))


class PairBox(NamedTuple):
    """One patch of a pair as drawn: its mark, the picture it is on (an index into the
    query's ``images``: one, or image i then image j side by side) and its
    :func:`patch_box` there."""

    label: str
    colour: str
    side: int
    box: tuple[float, float, float, float]


def pair_boxes(query: Query, geometries: Sequence[FrameGeometry]) -> list[PairBox]:
    """The two patches of a pair as the desktop and the web collector both draw them: patch
    i is the red "1" on the first picture, patch j the blue "2" on the last; ``geometries``
    are those of ``query.images``, in its order."""
    cells = ((query.row_i, query.col_i), (query.row_j, query.col_j))
    sides = (0, len(geometries) - 1)
    return [PairBox(label, colour, side, patch_box(geometries[side], row, col))
            for (label, colour), (row, col), side in zip(PAIR_MARKS, cells, sides, strict=True)]


def event_patch(geo: FrameGeometry, xdata: float, ydata: float) -> tuple[int, int] | None:
    """The patch (row, col) under a mouse position in ``imshow`` axes coordinates, or None
    outside the grid (the cropped-off border in crop mode, or outside the image)."""
    u, v = np.floor(xdata + 0.5), np.floor(ydata + 0.5)
    if not (0 <= u < geo.width and 0 <= v < geo.height):
        return None
    row, col, inside = geo.pixel_to_patch(int(u), int(v))
    return (int(row), int(col)) if inside else None


def check_interactive() -> None:
    """Refuse, before any work, a matplotlib backend that cannot open a window."""
    backend = matplotlib.get_backend().lower()
    if backend.split("_")[0].removeprefix("module://") in NON_INTERACTIVE:
        raise GuiError(f"matplotlib backend {backend!r} cannot open a window; run on a "
                       "desktop (DISPLAY set) or choose one with MPLBACKEND=TkAgg or QtAgg")


def show() -> None:
    """Open the pyplot windows and block until they are closed."""
    import matplotlib.pyplot as plt

    check_interactive()
    plt.show(block=True)
