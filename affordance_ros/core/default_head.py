"""The head the package ships, and what the ``head`` setting names.

A new user has no head of their own; the DINO feature-norm baseline never puts its picks on
a graspable part of a real object, so an empty ``head`` means the shipped one: a linear
graspable head trained on the real UMD-i dev images (``bench/shipped_head.py`` writes it,
its record and its provenance note, ``heads/README.md``). ``baseline`` selects the
baseline explicitly; anything else is a head file. The shipped head fits only the backbone
it was trained on: on another, the baseline runs with one warning saying how to train a
head for that backbone.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

from .head import HeadError, HeadFile, load_heads

#: The ``head`` value that selects the DINO feature-norm baseline.
BASELINE = "baseline"
HEADS_DIR = Path(__file__).resolve().parents[1] / "heads"
SHIPPED_HEAD = HEADS_DIR / "umd_i_graspable.safetensors"
#: What bench/shipped_head.py recorded about the file it wrote (its sha256, settings,
#: figures); a test checks the shipped file against it.
SHIPPED_RECORD = HEADS_DIR / "umd_i_graspable.json"
SHIPPED_NOTE = HEADS_DIR / "README.md"


def is_shipped(source: str | Path) -> bool:
    return bool(source) and Path(source).resolve() == SHIPPED_HEAD


def head_label(source: str) -> str:
    """How diagnostics, logs and panels name a head file: the shipped one as such."""
    return f"shipped head {source}" if is_shipped(source) else source or "head"


def shipped_record() -> dict:
    """The record bench/shipped_head.py wrote beside the shipped head."""
    try:
        return json.loads(SHIPPED_RECORD.read_text())
    except (OSError, ValueError) as exc:
        raise HeadError(f"{SHIPPED_RECORD}: cannot read the shipped head's record ({exc})"
                        ) from exc


def fallback_warning(backbone_spec: str, heads: HeadFile) -> str:
    """The one warning for a backbone the shipped head does not fit."""
    return (f"the shipped head was trained on backbone {heads.info.backbone!r} "
            f"({heads.info.feature_dim}-d), which is not {backbone_spec!r}: the DINO "
            "feature-norm baseline runs instead. Train a head for this backbone (affordance "
            f"train DATA_DIR --backbone {backbone_spec} -o head.safetensors, README "
            "workflow) and set head to it; head 'baseline' chooses the baseline unwarned")


def load_setting(value: str, tasks: Sequence[str] = ()) -> HeadFile | None:
    """The head file a ``head`` setting names, ``tasks`` of it in that order (empty: every
    task; :func:`.head.load_heads`): the shipped one for an empty value, None for
    ``baseline``, else that file (a HeadError naming it if unusable or lacking a task)."""
    if value == BASELINE:
        return None
    return load_heads(value or SHIPPED_HEAD, tasks)


def fitted(heads: HeadFile | None, backbone_spec: str, feature_dim: int,
           warn: Callable[[str], object] | None) -> HeadFile | None:
    """``heads`` if they fit the backbone. The shipped head on a backbone it does not fit
    gives way to the baseline (None) with :func:`fallback_warning`; any other head that does
    not fit is a HeadError, as the user chose it."""
    if heads is None:
        return None
    try:
        heads.check_compatible(backbone_spec, feature_dim)
    except HeadError:
        if not is_shipped(heads.source):
            raise
        if warn:
            warn(fallback_warning(backbone_spec, heads))
        return None
    return heads
