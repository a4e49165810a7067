"""Shared by the import tests: photo files, what a data directory holds, one-line failures."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np
from PIL import Image

from affordance_ros import cli


# -- helpers -----------------------------------------------------------------------------------
def photo(path: Path, rgb: np.ndarray, fmt: str = "PNG", orientation: int | None = None
          ) -> Path:
    """Write ``rgb`` as a JPEG or PNG file, with an EXIF orientation tag if given."""
    path.parent.mkdir(parents=True, exist_ok=True)
    exif = Image.Exif()
    if orientation is not None:
        exif[0x0112] = orientation
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, fmt, exif=exif.tobytes(), quality=95)
    path.write_bytes(buf.getvalue())
    return path


def pattern(height: int, width: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8)


def directory_contents(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (lock files aside: they stay once made) and its bytes."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not p.name.endswith(".lock")}


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def fail(capsys, argv: list[str]) -> str:
    """Run a command that must fail: exit 2 and one error line on stderr (after any progress
    bar), which is returned."""
    assert cli.main(argv) == 2
    *before, error, end = capsys.readouterr().err.split("\n")
    assert end == "" and error.startswith(f"affordance {argv[0]}: error: "), error
    assert not any("error" in line for line in before), before
    return error
