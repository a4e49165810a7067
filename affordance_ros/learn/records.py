"""The pair and label records of a data directory, and the object and view its image names
give (paper appendix A): what the CSV readers build and every learner reads.

A preference compares two patches of one image, or (a cross-image pair: "which of these
two patches looks better to cut with?", a knife blade against a mug's rim) patch i of
``image_path`` with patch j of ``image_path_j``. :class:`DataError` is the one error of the
data directory's readers and writers (:mod:`.csvfiles`, :mod:`.datadir`).
"""

from __future__ import annotations

import re
from collections.abc import Container, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import AffordanceError

if TYPE_CHECKING:
    from ..core.backbone import Features

SPLITS = ("train", "eval")

_IMAGE_NAME = re.compile(r"^(?P<object>[A-Za-z0-9-]+(?:_[A-Za-z0-9-]+)*_[0-9A-Za-z-]+)"
                         r"_view(?P<view>\d+)\.(?:jpg|jpeg|png)$", re.IGNORECASE)


class DataError(AffordanceError, ValueError):
    """Bad data-directory content; the message is one line, ``<file>:<line>: <what>``."""


def error_at(path: Path | str, line: int | None, what: str) -> DataError:
    """The one-line DataError ``<file>:<line>: <what>`` (``<file>: <what>`` without a line)."""
    where = f"{path}:{line}" if line is not None else f"{path}"
    return DataError(f"{where}: {what}")


#: A pair of patches whichever is shown first: its two (image, row, col), sorted.
Pair = tuple[tuple[str, int, int], tuple[str, int, int]]


def unordered_pair(image_i: str, cell_i: tuple[int, int], image_j: str,
                   cell_j: tuple[int, int]) -> Pair:
    """The dedupe and matching key of a pair: the same whichever patch was shown first,
    and a pair within one image sorts its patches by (row, col)."""
    a, b = sorted([(image_i, int(cell_i[0]), int(cell_i[1])),
                   (image_j, int(cell_j[0]), int(cell_j[1]))])
    return a, b


class PatchPair:
    """What a pair to show (``sampling.Query``) and an answered one (:class:`Preference`)
    share: patch i at (row_i, col_i) of ``image_path`` and patch j at (row_j, col_j) of
    ``image_path_j``, empty for the same image."""

    image_path: str
    row_i: int
    col_i: int
    row_j: int
    col_j: int
    image_path_j: str

    def _same_image_is_empty(self, *also: str) -> None:
        """A frozen dataclass's ``__post_init__``: an ``image_path_j`` equal to
        ``image_path`` (and with it the fields ``also``) becomes empty."""
        if self.image_path_j == self.image_path:
            for name in ("image_path_j", *also):
                object.__setattr__(self, name, "")

    @property
    def image_j(self) -> str:
        """The image of patch j."""
        return self.image_path_j or self.image_path

    @property
    def images(self) -> tuple[str, ...]:
        """The pair's images: its one image, or image i then image j across two."""
        return (self.image_path, self.image_path_j) if self.image_path_j else \
            (self.image_path,)

    def on(self, images: Container[str]) -> bool:
        """Whether both patches are on images of ``images``."""
        return all(image in images for image in self.images)

    @property
    def unordered_pair(self) -> Pair:
        """The pair whichever patch is shown first: the dedupe key of the samplers and the
        match of two raters' answers (:func:`unordered_pair`)."""
        return unordered_pair(self.image_path, (self.row_i, self.col_i), self.image_j,
                              (self.row_j, self.col_j))

    def tokens(self, features_by_image: Mapping[str, Features]
               ) -> tuple[np.ndarray, np.ndarray]:
        """The features of patch i and patch j."""
        return (features_by_image[self.image_path].tokens[self.row_i, self.col_i],
                features_by_image[self.image_j].tokens[self.row_j, self.col_j])


@dataclass(frozen=True)
class Preference(PatchPair):
    """One answered pair; ``label`` 1 = patch i judged more graspable than patch j.

    The two uncertainties are NaN where the sampler had no score (written as empty cells).
    ``image_path_j`` / ``object_id_j`` are patch j's image and object in a cross-image pair,
    empty when patch j is on ``image_path`` (a j equal to ``image_path`` becomes empty).
    """

    image_path: str
    object_id: str
    row_i: int
    col_i: int
    row_j: int
    col_j: int
    label: int
    rater_id: str
    query_index: int
    pair_uncertainty: float
    pool_mean_uncertainty: float
    image_path_j: str = ""
    object_id_j: str = ""

    def __post_init__(self) -> None:
        self._same_image_is_empty("object_id_j")

    @property
    def object_j(self) -> str:
        """The object of patch j."""
        return self.object_id_j or self.object_id

    @property
    def prefers_smaller(self) -> int:
        """1 when the rater preferred the patch that sorts first in :attr:`unordered_pair`."""
        i_first = self.unordered_pair[0] == (self.image_path, self.row_i, self.col_i)
        return int(self.label == 1) if i_first else int(self.label == 0)


def pair_images(preferences: Iterable[Preference]) -> set[str]:
    """Every image a patch of the preferences is on."""
    return {image for p in preferences for image in p.images}


@dataclass(frozen=True)
class PatchLabel:
    """One painted patch: ``label`` 1 = graspable, 0 = not."""

    image_path: str
    object_id: str
    split: str
    row: int
    col: int
    label: int
    rater_id: str


def category_of(object_id: str) -> str:
    """``mug_01`` -> ``mug``; ``wrap_tool_03`` -> ``wrap_tool``."""
    return object_id.rsplit("_", 1)[0]


def parse_view(image_path: str) -> tuple[str, int]:
    """``images/mug_01_view3.jpg`` -> (``mug_01``, 3); a name not in the layout is a
    DataError."""
    name = Path(image_path).name
    match = _IMAGE_NAME.match(name)
    if not match:
        raise DataError(f"{image_path}: image name is not <category>_<id>_view<k>.jpg")
    return match.group("object"), int(match.group("view"))


def parse_object_id(image_path: str) -> str:
    """``images/mug_01_view0.jpg`` -> ``mug_01``; a name not in the layout is a DataError."""
    return parse_view(image_path)[0]
