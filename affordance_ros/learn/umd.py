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
- ``object_split.csv``: the given split, or ``auto`` (:func:`auto_split`);
- ``affordance_eval_allobjects.csv``: one row per patch of the grid, rater ``umd_gt``: a
  patch is graspable when at least 30% of its ORIGINAL pixels lie in the object's primary
  grasp region (grasp rank 1, else wrap-grasp rank 1). An object with a frame that has
  neither is skipped whole, with the reason in the report (its other views are not imported
  either, so every imported object has ground truth in every view);
- ``preprocessing.json``: the mode and input size the patch labels were computed for.
"""

from __future__ import annotations

import shutil
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.atomic import atomic_path
from ..core.geometry import patch_labels, plan_geometry
from ..core.images import read_rgb
from .data import (
    LABEL_COLUMNS,
    SPLIT_COLUMNS,
    SPLITS,
    DataDir,
    DataError,
    PatchLabel,
    category_of,
    grid_for,
    parse_object_id,
    write_csv_atomic,
)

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


@dataclass
class ImportReport:
    """What an import did: per imported object its split, and the skipped objects."""

    destination: Path
    splits: dict[str, str] = field(default_factory=dict)
    images: int = 0
    labels: int = 0
    positives: int = 0
    skipped: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        counts = {s: sum(v == s for v in self.splits.values()) for s in SPLITS}
        lines = [f"imported {len(self.splits)} objects ({counts['train']} train, "
                 f"{counts['eval']} eval), {self.images} images, {self.labels} patch labels "
                 f"({self.positives} graspable) into {self.destination}"]
        by_reason: dict[str, list[str]] = defaultdict(list)
        for obj, why in sorted(self.skipped.items()):
            by_reason[why].append(obj)
        lines += [f"skipped {len(objs)} ({why}): {', '.join(objs)}"
                  for why, objs in by_reason.items()]
        lines += self.notes
        return "\n".join(lines)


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
            try:
                parsed = parse_object_id(f"{object_id}_view0.jpg")
            except DataError:
                parsed = None
            if parsed != object_id:
                raise DataError(f"{folder}: folder name is not <category>_<id>")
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


def _copy(source: Path, target: Path) -> None:
    with atomic_path(target) as tmp:
        shutil.copyfile(source, tmp)


def import_umd(source: str | Path, destination: str | Path, split: str = "auto",
               mode: str = "full", input_size: int = 224, seed: int = 0,
               progress: bool = True) -> ImportReport:
    """Import UMD-i folders into a (new or existing) data directory; see the module text.

    Everything is read and checked before anything is written; an object id that already
    exists in the destination is a DataError.
    """
    if split not in SPLIT_CHOICES:
        raise DataError(f"split {split!r} is not one of {', '.join(SPLIT_CHOICES)}")
    try:
        plan_geometry(input_size, input_size, mode, input_size)
    except ValueError as exc:
        raise DataError(f"import-umd: {exc}") from None
    grid = grid_for(input_size)
    data = DataDir(destination, grid)
    data.check_preprocessing(mode, input_size)
    existing_splits = data.splits() if data.split_path.is_file() else {}
    existing_labels = data.labels() if data.labels_path.is_file() else []
    existing_objects = set(existing_splits) | {
        parse_object_id(p) for p in data.image_paths()}
    report = ImportReport(Path(destination))

    frames = scan(source)
    grids: dict[UmdFrame, np.ndarray] = {}
    for frame in tqdm(frames, desc="import-umd", unit="img", file=sys.stderr,
                      disable=not progress):
        if frame.object_id in existing_objects:
            raise DataError(f"{frame.rgb}: object {frame.object_id!r} is already in "
                            f"{data.root}")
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
            report.skipped[frame.object_id] = "no grasp or wrap-grasp rank-1 region"
            continue
        grids[frame] = patch_labels(region, mode, input_size)
    objects = sorted({f.object_id for f in grids} - set(report.skipped))
    if split == "auto":
        report.splits = auto_split(objects, seed=seed)
    else:
        report.splits = dict.fromkeys(objects, split)

    views: dict[str, int] = defaultdict(int)
    new_labels: list[PatchLabel] = []
    for frame, labels in grids.items():
        if frame.object_id not in report.splits:
            continue
        name = f"{frame.object_id}_view{views[frame.object_id]}"
        views[frame.object_id] += 1
        _copy(frame.rgb, data.images_dir / f"{name}.jpg")
        for extra, folder, suffix in ((frame.depth, "depth", "png"), (frame.mask, "masks", "jpg")):
            if extra is None:
                report.notes.append(f"{frame.rgb.name}: no {folder} file of this frame, "
                                    "none copied")
            else:
                _copy(extra, data.root / folder / f"{name}.{suffix}")
        object_split = report.splits[frame.object_id]
        new_labels += [PatchLabel(f"images/{name}.jpg", frame.object_id, object_split, r, c,
                                  int(labels[r, c]), RATER_ID)
                       for r in range(grid[0]) for c in range(grid[1])]
        report.images += 1
    report.labels = len(new_labels)
    report.positives = sum(label.label for label in new_labels)
    write_csv_atomic(data.labels_path, LABEL_COLUMNS, [*existing_labels, *new_labels])
    merged = {**existing_splits, **report.splits}
    write_csv_atomic(data.split_path, SPLIT_COLUMNS,
                     [{"object_id": o, "split": s} for o, s in sorted(merged.items())])
    data.record_preprocessing(mode, input_size)
    return report
