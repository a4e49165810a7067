"""Import UMD-i style object folders into a data directory, with ground-truth patch labels.

Source layout (see ``../shared/data/umd_i_dev/README.md``)::

    <category>_<nn>/<category>_<nn>_<frame>_rgb.jpg          RGB crop
    <category>_<nn>/<category>_<nn>_<frame>_mask.jpg         object mask
    <category>_<nn>/<category>_<nn>_<frame>_depth.png        16-bit depth, millimetres
    <category>_<nn>/<category>_<nn>_<frame>_label_rank.npy   H x W x 7 affordance ranks

The folder name is the object id (``mug_01``; a category may itself contain underscores,
``wrap_tool_03``, the id is what follows the last one). Frames of one object become views
0, 1, ... in frame order. Written into the data directory:

- ``images/<object>_view<k>.jpg``: the RGB file, copied byte for byte;
- ``depth/<object>_view<k>.png`` and ``masks/<object>_view<k>.jpg``: the depth and mask
  of the same frame, kept for 3D checks and objectness studies (nothing here reads them);
  a frame without them (mug_13's depth is of another frame) is noted, not paired;
- ``regions/<object>_view<k>.png``: the primary grasp region below (255, else 0) at the
  image's own pixels, the pixel-level ground truth ``evaluate`` scores picks against;
- ``object_split.csv``: the given split, or ``auto`` (:func:`auto_split`);
- ``affordance_eval_allobjects.csv``: one row per patch of the grid, rater ``umd_gt``: a
  patch is graspable when at least 30% of its ORIGINAL pixels lie in the object's primary
  grasp region (grasp rank 1, else wrap-grasp rank 1). An object with a frame that has
  neither is skipped whole, with the reason in the report (its other views are not imported
  either, so every imported object has ground truth in every view);
- ``preprocessing.json``: the mode and input size the patch labels were computed for;
- ``imports.csv``: each image's source file.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.geometry import patch_labels
from ..core.images import encode_png, read_rgb
from .data import REGIONS_DIR, SPLITS, DataError, category_of
from .dataimport import DataImport, ImportReport, check_object_id

RATER_ID = "umd_gt"
#: label_rank.npy channel order of UMD-i.
AFFORDANCES = ("grasp", "cut", "scoop", "contain", "pound", "support", "wrap-grasp")
GRASP, WRAP_GRASP = 0, 6
PRIMARY_RANK = 1
EVAL_FRACTION = 1 / 3
SPLIT_CHOICES = (*SPLITS, "auto")


@dataclass(frozen=True)
class UmdFrame:
    """One annotated frame of a UMD-i object folder."""

    object_id: str
    category: str
    rgb: Path
    mask: Path | None    # None where the folder has no file of this frame
    depth: Path | None
    label_rank: Path


def scan(source: str | Path) -> list[UmdFrame]:
    """Every complete frame under ``source``, sorted by object then frame."""
    source = Path(source)
    if not source.is_dir():
        raise DataError(f"{source}: no such directory")
    frames = []
    for folder in sorted(p for p in source.iterdir() if p.is_dir()):
        object_id = folder.name
        for rgb in sorted(folder.glob(f"{object_id}_*_rgb.jpg")):
            stem = rgb.name[:-len("_rgb.jpg")]
            parts = {kind: folder / f"{stem}_{kind}" for kind in
                     ("mask.jpg", "depth.png", "label_rank.npy")}
            if not parts["label_rank.npy"].is_file():
                raise DataError(f"{rgb}: missing {stem}_label_rank.npy beside it")
            extras = {k: p if p.is_file() else None for k, p in parts.items()}
            check_object_id(object_id, f"{folder}: folder name")
            frames.append(UmdFrame(object_id, category_of(object_id), rgb, extras["mask.jpg"],
                                   extras["depth.png"], parts["label_rank.npy"]))
    if not frames:
        raise DataError(f"{source}: no UMD-i object folders (<category>_<nn>/*_rgb.jpg)")
    return frames


def grasp_region(label_rank: np.ndarray) -> np.ndarray | None:
    """The primary grasp region (bool H x W): grasp rank 1, else wrap-grasp rank 1, else None."""
    for channel in (GRASP, WRAP_GRASP):
        region = label_rank[..., channel] == PRIMARY_RANK
        if region.any():
            return region
    return None


def auto_split(object_ids: list[str], eval_fraction: float = EVAL_FRACTION,
               seed: int = 0) -> dict[str, str]:
    """Object-level split stratified by category: in each category round(n * fraction)
    objects (chosen by a seeded shuffle) are eval, the rest train; deterministic."""
    by_category: dict[str, list[str]] = defaultdict(list)
    for object_id in sorted(set(object_ids)):
        by_category[category_of(object_id)].append(object_id)
    rng = np.random.default_rng(seed)
    out: dict[str, str] = {}
    for category in sorted(by_category):
        members = by_category[category]
        chosen = set(rng.permutation(members)[:round(len(members) * eval_fraction)].tolist())
        out.update({m: "eval" if m in chosen else "train" for m in members})
    return out


def import_umd(source: str | Path, destination: str | Path, split: str = "auto",
               mode: str = "full", input_size: int = 224, seed: int = 0,
               progress: bool = True) -> ImportReport:
    """Import UMD-i folders into a (new or existing) data directory; see the module text.

    Everything is read and checked before anything is written, and the data directory
    gets all of it or nothing (:class:`dataimport.DataImport`); an object id that already
    exists in the destination is a DataError.
    """
    if split not in SPLIT_CHOICES:
        raise DataError(f"split {split!r} is not one of {', '.join(SPLIT_CHOICES)}")
    batch = DataImport(destination, mode, input_size)
    frames = scan(source)
    skipped: dict[str, str] = {}
    notes: list[str] = []
    with batch:
        grids: dict[UmdFrame, np.ndarray] = {}
        regions: dict[UmdFrame, bytes] = {}   # as PNG bytes: a few kB a frame, not a mask
        for frame in tqdm(frames, desc="import-umd", unit="img", file=sys.stderr,
                          disable=not progress):
            batch.check_new(frame.object_id, frame.rgb)
            rgb = read_rgb(frame.rgb)
            try:
                ranks = np.load(frame.label_rank)
            except (OSError, ValueError) as exc:
                raise DataError(f"{frame.label_rank}: unreadable ({exc})") from None
            if ranks.ndim != 3 or ranks.shape[:2] != rgb.shape[:2] or \
                    ranks.shape[2] != len(AFFORDANCES):
                raise DataError(f"{frame.label_rank}: shape {ranks.shape}, expected "
                                f"{rgb.shape[0]}x{rgb.shape[1]}x{len(AFFORDANCES)}")
            region = grasp_region(ranks)
            if region is None:
                skipped[frame.object_id] = "no grasp or wrap-grasp rank-1 region"
                continue
            grids[frame] = patch_labels(region, mode, input_size)
            regions[frame] = encode_png(region.view(np.uint8) * np.uint8(255), frame.label_rank)
        objects = sorted({f.object_id for f in grids} - set(skipped))
        splits = auto_split(objects, seed=seed) if split == "auto" else \
            dict.fromkeys(objects, split)

        views: dict[str, int] = defaultdict(int)
        for frame, labels in grids.items():
            if frame.object_id not in splits:
                continue
            partners = {REGIONS_DIR: (regions[frame], ".png")}
            for extra, folder, suffix in ((frame.depth, "depth", ".png"),
                                          (frame.mask, "masks", ".jpg")):
                if extra is None:
                    notes.append(f"{frame.rgb.name}: no {folder} file of this frame, "
                                 "none copied")
                else:
                    partners[folder] = (extra, suffix)
            image_path = batch.add_view(frame.object_id, views[frame.object_id], frame.rgb,
                                        ".jpg", str(frame.rgb), partners)
            views[frame.object_id] += 1
            batch.add_labels(image_path, labels, RATER_ID)
        report = batch.commit(splits)
    report.skipped = skipped
    report.notes += notes
    return report
