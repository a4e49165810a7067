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
  patch is positive when at least 30% of its ORIGINAL pixels lie in the frame's region of
  the affordance imported (:func:`affordance_region`);
- ``preprocessing.json``: the mode and input size the patch labels were computed for;
- ``task.json``: the affordance, the data directory's task;
- ``imports.csv``: each image's source file.

The affordance is one of the seven ``label_rank.npy`` channels, whose region is the
channel's rank-1 region, or ``graspable`` (the default): the primary grasp region, grasp
rank 1, else wrap-grasp rank 1. For a channel, an object without the affordance (no rank-1
pixel in any frame: a mug for ``cut``) is imported with all-negative labels, which a task
head must learn to keep low, unless ``only_with_affordance`` skips it. For ``graspable``,
an object with a frame without a grasp region is skipped whole (its other views are not
imported either), as before tasks: UMD-i leaves the bowls' grasp unlabelled rather than
absent, and a bowl can be grasped. Either way the skipped objects are in the report.

The auto split does not depend on the affordance: the objects with a graspable region are
split first, the others (the bowls) in a draw of their own, so one source imported for
several tasks gives every object the same split in each task's directory.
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
from ..core.tasks import DEFAULT_TASK
from .datadir import REGIONS_DIR
from .dataimport import DataImport, ImportReport, check_object_id
from .records import SPLITS, DataError, category_of

RATER_ID = "umd_gt"
#: label_rank.npy channel order of UMD-i, as task names (its README writes "wrap-grasp").
AFFORDANCES = ("grasp", "cut", "scoop", "contain", "pound", "support", "wrap_grasp")
GRASP, WRAP_GRASP = 0, 6
#: What ``--affordance`` may name: the channels, or graspable (grasp, else wrap-grasp).
AFFORDANCE_CHOICES = (DEFAULT_TASK, *AFFORDANCES)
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


def affordance_region(label_rank: np.ndarray, affordance: str = DEFAULT_TASK
                      ) -> np.ndarray | None:
    """The region of ``affordance`` (bool H x W), None where the frame has none: a channel's
    rank-1 region; for graspable the primary grasp region, grasp rank 1, else wrap-grasp
    rank 1."""
    channels = (GRASP, WRAP_GRASP) if affordance == DEFAULT_TASK else \
        (AFFORDANCES.index(affordance),)
    for channel in channels:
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
               progress: bool = True, affordance: str = DEFAULT_TASK,
               only_with_affordance: bool = False) -> ImportReport:
    """Import UMD-i folders into a (new or existing) data directory of the task
    ``affordance``; see the module text.

    Everything is read and checked before anything is written, and the data directory
    gets all of it or nothing (:class:`dataimport.DataImport`); an object id that already
    exists in the destination, or a destination of another task, is a DataError.
    """
    if split not in SPLIT_CHOICES:
        raise DataError(f"split {split!r} is not one of {', '.join(SPLIT_CHOICES)}")
    if affordance not in AFFORDANCE_CHOICES:
        raise DataError(f"affordance {affordance!r} is not one of "
                        f"{', '.join(AFFORDANCE_CHOICES)}")
    batch = DataImport(destination, mode, input_size, affordance)
    frames = scan(source)
    skipped: dict[str, str] = {}
    notes: list[str] = []
    with batch:
        grids: dict[UmdFrame, np.ndarray] = {}
        graspable: dict[str, bool] = {}   # object -> every frame has a grasp region
        having: set[str] = set()          # objects with the affordance in some frame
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
            graspable[frame.object_id] = graspable.get(frame.object_id, True) and \
                affordance_region(ranks) is not None
            region = affordance_region(ranks, affordance)
            if region is None and affordance == DEFAULT_TASK:
                skipped[frame.object_id] = "no grasp or wrap-grasp rank-1 region"
                continue
            if region is not None:
                having.add(frame.object_id)
                grids[frame] = patch_labels(region, mode, input_size)
            else:
                grids[frame] = np.zeros(batch.data.grid, int)
                region = np.zeros(rgb.shape[:2], bool)
            regions[frame] = encode_png(region.view(np.uint8) * np.uint8(255), frame.label_rank)
        without = sorted({f.object_id for f in grids} - having - set(skipped))
        if without and only_with_affordance:
            skipped.update(dict.fromkeys(without, f"no {affordance} rank-1 region"))
        elif without:
            notes.append(f"{len(without)} object(s) without {affordance}, all their labels "
                         f"negative: {', '.join(without)}")
        splits = dict.fromkeys(graspable, split)
        if split == "auto":   # drawn over every object of the source (module text)
            splits = auto_split([o for o, g in graspable.items() if g], seed=seed)
            splits.update(auto_split([o for o, g in graspable.items() if not g], seed=seed))
        splits = {o: splits[o] for o in sorted({f.object_id for f in grids} - set(skipped))}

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
