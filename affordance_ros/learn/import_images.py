"""Photos into the learning loop: ``affordance import-images``.

:func:`import_images` (``affordance import-images``): ordinary photos (JPEG or PNG, any
aspect ratio, up to ``max_pixels`` as the node), one sub-folder per object instance with
its views inside (a folder with no sub-folders is one object). The sub-folder name is the
object id (``mug_01``); with a category, it is ``<category>_<folder>`` (a folder ``red
mug`` of category ``mug`` becomes ``mug_red-mug``, a folder ``mug_02`` stays ``mug_02``).
Views are numbered in natural name order (``IMG_2`` before ``IMG_10``). Each file is
copied byte for byte as ``images/<object>_view<k>.jpg`` (``.png`` for PNG data), so a JPEG
keeps its EXIF orientation, which every reader here applies. Refused, before anything is
written: a file with a photo suffix that does not decode, two files with the same content
(or one whose content is already in the data directory), two folders giving one object id,
an object id already there.

Both write through :class:`dataimport.DataImport`: the data directory gets all of an import
or none of it, and ``imports.csv`` maps each source to its image.
"""

from __future__ import annotations

import hashlib
import re
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from ..core.images import ImageFileError, decode_rgb
from .dataimport import DataImport, ImportReport, check_object_id
from .records import DataError
from .umd import SPLIT_CHOICES, auto_split

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")
#: The first bytes of the two formats a data directory stores, and the suffix each gets.
_MAGIC = {b"\xff\xd8\xff": ".jpg", b"\x89PNG\r\n\x1a\n": ".png"}
_NAME_PART = re.compile(r"[A-Za-z0-9-]+(?:_[A-Za-z0-9-]+)*")


def sniff_suffix(data: bytes) -> str | None:
    """``.jpg`` or ``.png`` from a file's first bytes; None for anything else."""
    return next((suffix for magic, suffix in _MAGIC.items() if data.startswith(magic)), None)


@dataclass(frozen=True)
class Photo:
    """One photo to import: its file, object, and the suffix its content gets."""

    path: Path
    object_id: str
    suffix: str
    sha256: str


def _natural(path: Path) -> list:
    return [int(part) if part.isdigit() else part.lower()
            for part in re.split(r"(\d+)", path.name)]


def _visible(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if not p.name.startswith(".")), key=_natural)


def photo_object_id(folder_name: str, category: str | None, folder: Path) -> str:
    """The object id of a photo folder (see the module docstring)."""
    if category is None:
        try:
            return check_object_id(folder_name, f"{folder}: folder name")
        except DataError as exc:
            raise DataError(f"{exc}; rename the folder or give --category") from None
    instance = re.sub(r"[^A-Za-z0-9-]+", "-", folder_name.removeprefix(f"{category}_"))
    instance = instance.strip("-")
    if not instance:
        raise DataError(f"{folder}: folder name {folder_name!r} has no letters or digits")
    return check_object_id(f"{category}_{instance}", f"{folder}: object id")


def scan_photos(source: str | Path, category: str | None = None
                ) -> tuple[dict[str, list[Path]], list[str]]:
    """object id -> its photo files (view order), and notes on what was left out."""
    source = Path(source)
    if not source.is_dir():
        raise DataError(f"{source}: no such directory")
    if category is not None and not _NAME_PART.fullmatch(category):
        raise DataError(f"category {category!r}: letters, digits and '-', parts joined by '_'")
    entries = _visible(source)
    folders = [p for p in entries if p.is_dir()]
    loose = [p for p in entries if p.is_file()]
    if folders:
        stray = [p for p in loose if p.suffix.lower() in PHOTO_SUFFIXES]
        if stray:
            raise DataError(f"{stray[0]}: a photo outside the object sub-folders; put each "
                            f"object's photos in its own sub-folder of {source}")
        groups = [(folder, _visible(folder)) for folder in folders]
        others = loose
    else:
        groups, others = [(source, loose)], []
    objects: dict[str, list[Path]] = {}
    origin: dict[str, Path] = {}
    notes = []
    for folder, files in groups:
        photos = [p for p in files if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES]
        others += [p for p in files if p not in photos]
        if not photos:
            notes.append(f"skipped {folder}: no photos (.jpg, .jpeg, .png) in it")
            continue
        object_id = photo_object_id(folder.resolve().name, category, folder)
        if object_id in objects:
            raise DataError(f"{folder} and {origin[object_id]} both become object "
                            f"{object_id!r}")
        objects[object_id], origin[object_id] = photos, folder
    if not objects:
        what = f"; {len(others)} other entries, such as {others[0].name}" if others else ""
        raise DataError(f"{source}: no photos (.jpg, .jpeg, .png) in it or its sub-folders"
                        f"{what}")
    if others:
        names = ", ".join(str(p.relative_to(source)) for p in others[:5])
        notes.append(f"ignored {len(others)} entries that are not photos: {names}"
                     + (", ..." if len(others) > 5 else ""))
    return objects, notes


def check_photo(path: Path, object_id: str, max_pixels: int | None = None) -> Photo:
    """A photo file that decodes, with its stored suffix and content hash; more than
    ``max_pixels`` pixels is refused as the node and ``heatmap`` refuse it (one rule and
    message: core.encodings.check_pixels, from the header before decoding)."""
    data = path.read_bytes()
    suffix = sniff_suffix(data)
    if suffix is None:
        raise ImageFileError(f"{path}: not a JPEG or PNG file")
    decode_rgb(data, path, max_pixels)
    return Photo(path, object_id, suffix, hashlib.sha256(data).hexdigest())


def import_images(source: str | Path, destination: str | Path, split: str = "auto",
                  category: str | None = None, seed: int = 0, mode: str = "full",
                  input_size: int = 224, progress: bool = True,
                  max_pixels: int | None = None) -> ImportReport:
    """Import a folder of photos (see the module docstring); ``split`` auto is
    :func:`umd.auto_split`. ``mode`` and ``input_size`` only read the data directory's CSVs:
    photos come without labels, so none is recorded. ``max_pixels``: the node parameter
    (None: no limit)."""
    if split not in SPLIT_CHOICES:
        raise DataError(f"split {split!r} is not one of {', '.join(SPLIT_CHOICES)}")
    batch = DataImport(destination, mode, input_size)
    objects, notes = scan_photos(source, category)
    photos: list[Photo] = []
    seen: dict[str, Path] = {}
    files = [(obj, path) for obj, paths in objects.items() for path in paths]
    for obj, path in tqdm(files, desc="import-images", unit="img", file=sys.stderr,
                          disable=not progress):
        photo = check_photo(path, obj, max_pixels)
        if photo.sha256 in seen:
            raise DataError(f"{path}: the same image as {seen[photo.sha256]}")
        seen[photo.sha256] = path
        photos.append(photo)
    with batch:
        for obj in objects:
            batch.check_new(obj, source)
        for image_path in batch.data.image_paths():
            path = batch.data.image_file(image_path)
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            if digest in seen:
                raise DataError(f"{seen[digest]}: the same image as {path}, already in the "
                                "data directory")
        views: dict[str, int] = defaultdict(int)
        for photo in photos:
            batch.add_view(photo.object_id, views[photo.object_id], photo.path, photo.suffix,
                           str(photo.path))
            views[photo.object_id] += 1
        splits = auto_split(list(objects), seed=seed) if split == "auto" else \
            dict.fromkeys(objects, split)
        report = batch.commit(splits)
    report.notes += notes
    return report
