"""The feature cache: one backbone pass per image, ever, for training and evaluation.

Each image's patch tokens, objectness and norms are stored as one ``.npz`` file under the
cache directory (default ``DATA_DIR/.cache/features``). The file name is a hash of the
image's CONTENT (sha256 of its bytes) and of the backbone settings: spec, engine and dtype
as requested, mode, input size. A renamed or re-copied image therefore still hits; a changed
image or setting misses. A backbone given as a local model directory is keyed by its files
as well (name, size, modification time): a directory retrained or overwritten in place
misses, where its path alone would hand back the old model's features. The backbone is
only loaded when something misses, so a fully cached re-run never loads it. Files are
written atomically (temp + rename).

Note: the engine and dtype in the key are the ones asked for (``auto`` stays ``auto``), so
lookups need no backbone; ``auto`` resolves the same way on the same machine (its probes are
deterministic). Features of torch float32 and of onnxruntime int8 are kept apart, so a head
can be scored on the features the node's engine gives (``affordance evaluate --engine``).
"""

from __future__ import annotations

import hashlib
import json
import stat
import sys
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.atomic import atomic_path
from ..core.backbone import Backbone, Features
from ..core.engines import engine_for
from ..core.geometry import plan_geometry
from ..core.images import read_rgb
from .datadir import DataDir
from .records import DataError, pair_images

CACHE_VERSION = 2  # 2: the engine joined the key
CACHE_SUBDIR = ".cache/features"


@dataclass(frozen=True)
class BackboneSettings:
    """What determines a backbone's features (the cache key, minus the image)."""

    spec: str = "embedded"
    dtype: str = "auto"
    mode: str = "full"
    input_size: int = 224
    device: str = "auto"
    engine: str = "auto"

    def key_text(self) -> str:
        # The device is not part of the key: CPU and GPU features agree to float tolerance.
        key = {"version": CACHE_VERSION, "spec": self.spec, "dtype": self.dtype,
               "engine": engine_for(self.engine, self.dtype),
               "mode": self.mode, "input_size": int(self.input_size)}
        files = model_files(self.spec)
        if files is not None:
            key["files"] = files
        return json.dumps(key, sort_keys=True)

    @classmethod
    def of(cls, backbone: Backbone) -> BackboneSettings:
        return cls(backbone.spec, backbone.dtype_name, backbone.mode, backbone.input_size,
                   str(backbone.device), backbone.engine_name)

    def load(self) -> Backbone:
        return Backbone(self.spec, self.device, self.dtype, self.mode, self.input_size,
                        engine=self.engine)


def model_files(spec: str) -> list[list] | None:
    """[name, size, mtime_ns] of every file of a local model directory ``spec`` (``~``
    expanded, as the backbone loads it), sorted; None for ``embedded`` or a spec that is
    not a directory (a hub id). Hidden entries (``.git``, a downloader's ``.cache``) are
    bookkeeping that changes without the model changing, so they are left out. Stat calls
    only: hashing a large model's weights on every command would cost seconds."""
    root = Path(spec).expanduser()
    if spec == "embedded" or not root.is_dir():
        return None
    out = []
    for path in sorted(root.rglob("*")):
        relative = path.relative_to(root)
        if any(part.startswith(".") for part in relative.parts):
            continue
        try:
            info = path.stat()
        except OSError:   # removed while listed
            continue
        if stat.S_ISREG(info.st_mode):
            out.append([relative.as_posix(), info.st_size, info.st_mtime_ns])
    return out


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class FeatureCache:
    """Features of image files, computed once per (content, settings) and kept on disk.

    Pass a loaded ``backbone`` to use it, or only ``settings`` to load one lazily on the
    first miss. ``computed`` counts the images that went through the backbone.
    """

    def __init__(self, directory: str | Path, settings: BackboneSettings | None = None,
                 backbone: Backbone | None = None,
                 loader: Callable[[BackboneSettings], Backbone] | None = None) -> None:
        if settings is None and backbone is None:
            raise ValueError("FeatureCache needs backbone settings or a backbone")
        self.directory = Path(directory)
        self.settings = settings or BackboneSettings.of(backbone)
        self._backbone = backbone
        self._loader = loader or BackboneSettings.load
        self.computed = 0
        self._key_prefix = self.settings.key_text()

    @property
    def backbone(self) -> Backbone:
        """The backbone, loaded on first use."""
        if self._backbone is None:
            self._backbone = self._loader(self.settings)
        return self._backbone

    def key(self, image_file: str | Path) -> str:
        return hashlib.sha256(f"{self._key_prefix}\n{file_sha256(image_file)}".encode()
                              ).hexdigest()

    def _entry(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.npz"

    def _read(self, entry: Path) -> Features | None:
        try:
            with np.load(entry) as stored:
                h, w, patch = (int(v) for v in stored["frame"])
                tokens = stored["tokens"].astype(np.float32)
                objectness = stored["objectness"]
                norms = stored["norms"]
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
            # Unreadable entry (a truncated zip, an empty file, ...): recompute, overwrite.
            return None
        geo = plan_geometry(h, w, self.settings.mode, self.settings.input_size, patch)
        if tokens.shape[:2] != geo.grid:
            return None
        return Features(tokens, objectness, norms, geo)

    def _write(self, entry: Path, features: Features) -> None:
        geo = features.geometry
        with atomic_path(entry, suffix=".npz") as tmp:
            np.savez(tmp, tokens=features.tokens, objectness=features.objectness,
                     norms=features.norms,
                     frame=np.array([geo.height, geo.width, geo.patch_size]),
                     settings=np.array(json.dumps(asdict(self.settings))))

    def features(self, image_files: Iterable[str | Path], progress: bool = True,
                 desc: str = "features") -> list[Features]:
        """Features for each file (order kept), computing only the misses, in batches."""
        files = [Path(f) for f in image_files]
        keys = [self.key(f) for f in files]
        unique = dict(zip(keys, files, strict=True))   # one pass per distinct content
        found: dict[str, Features] = {}
        for key in unique:
            entry = self._entry(key)
            cached = self._read(entry) if entry.is_file() else None
            if cached is not None:
                found[key] = cached
        missing = [(file, key) for key, file in unique.items() if key not in found]
        if missing:
            batch = max(1, int(getattr(self.backbone, "batch_size", 8)))
            with tqdm(total=len(missing), desc=desc, unit="img", file=sys.stderr,
                      disable=not progress) as bar:
                for first in range(0, len(missing), batch):
                    chunk = missing[first:first + batch]
                    computed = self.backbone.features([read_rgb(f) for f, _ in chunk])
                    for (_, key), feats in zip(chunk, computed, strict=True):
                        self._write(self._entry(key), feats)
                        found[key] = feats
                    self.computed += len(chunk)
                    bar.update(len(chunk))
        return [found[k] for k in keys]


def named_images(data: DataDir) -> list[str]:
    """The images the data directory's CSVs name (preferences and labels), sorted."""
    names: set[str] = set()
    if data.preferences_path.is_file():
        names.update(pair_images(data.preferences()))
    if data.labels_path.is_file():
        names.update(label.image_path for label in data.labels())
    return sorted(names)


def data_features(data: DataDir, cache: FeatureCache, image_paths: Iterable[str] | None = None,
                  progress: bool = True) -> dict[str, Features]:
    """``image_path -> Features`` for the given images (default: those the CSVs name),
    checking that their grid is the data directory's grid."""
    paths = sorted(set(image_paths)) if image_paths is not None else named_images(data)
    feats = cache.features([data.image_file(p) for p in paths], progress=progress)
    out = dict(zip(paths, feats, strict=True))
    for path, item in out.items():
        if item.grid != data.grid:
            raise DataError(f"{data.image_file(path)}: backbone grid {item.grid[0]}x"
                            f"{item.grid[1]} is not the data directory's "
                            f"{data.grid[0]}x{data.grid[1]} (another input size?)")
    return out


def default_cache_dir(data: DataDir) -> Path:
    return data.root / CACHE_SUBDIR
