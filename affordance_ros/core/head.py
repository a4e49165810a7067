"""The graspability scorer on frozen patch tokens, its Bradley-Terry loss and its file format.

The paper's head is linear, g(z) = w.z + b; a small MLP is optional. Heads are saved as
safetensors (never pickle) with JSON metadata naming the backbone, feature dim,
preprocessing and grid they were trained with, so a mismatched head is refused at load, as
is a file of a newer format or with NaN or infinite weights (it would score every patch NaN:
a flat map, not an error).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..errors import AffordanceError
from .atomic import atomic_path

KINDS = ("linear", "mlp")
METADATA_KEY = "affordance"
FORMAT_VERSION = 1


class HeadError(AffordanceError, ValueError):
    """A head file that cannot be used; the message names the file and the reason."""


@dataclass
class HeadInfo:
    """What a head was trained on; stored beside the weights."""

    backbone: str
    feature_dim: int
    kind: str = "linear"
    hidden: int = 0
    mode: str = "crop"
    input_size: int = 224
    grid: tuple[int, int] = (16, 16)
    training: dict = field(default_factory=dict)

    def to_json(self) -> str:
        data = dict(self.__dict__, grid=list(self.grid), format_version=FORMAT_VERSION)
        return json.dumps(data, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> HeadInfo:
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError("metadata is not a JSON object")
        version = data.pop("format_version", FORMAT_VERSION)
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise ValueError(f"format_version must be an integer >= 1, got {version!r}")
        if version > FORMAT_VERSION:
            raise HeadError(f"head format version {version} is newer than this affordance "
                            f"reads ({FORMAT_VERSION}); update affordance to use it")
        data["grid"] = tuple(data.get("grid", (16, 16)))
        info = cls(**data)
        for name, least in (("feature_dim", 1), ("hidden", 0)):
            value = getattr(info, name)
            if not isinstance(value, int) or value < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
        return info


class ScoringHead(nn.Module):
    """g(z): one scalar graspability score per patch token."""

    def __init__(self, feature_dim: int, kind: str = "linear", hidden: int = 0) -> None:
        super().__init__()
        if kind not in KINDS:
            raise HeadError(f"head kind must be one of {KINDS}, got {kind!r}")
        if kind == "mlp" and hidden <= 0:
            raise HeadError("an mlp head needs hidden > 0")
        self.kind = kind
        self.feature_dim = feature_dim
        self.hidden = hidden if kind == "mlp" else 0
        if kind == "linear":
            self.net = nn.Linear(feature_dim, 1)
        else:
            self.net = nn.Sequential(nn.Linear(feature_dim, hidden), nn.GELU(),
                                     nn.Linear(hidden, 1))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.net(tokens).squeeze(-1)

    @torch.inference_mode()
    def score(self, tokens: np.ndarray) -> np.ndarray:
        """Scores for tokens of shape (..., D) as float32 of shape (...)."""
        if tokens.shape[-1] != self.feature_dim:
            raise HeadError(f"head expects {self.feature_dim}-d tokens, got {tokens.shape[-1]}")
        return self(torch.from_numpy(np.ascontiguousarray(tokens, np.float32))).numpy()


def bt_loss(score_i: torch.Tensor, score_j: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Bradley-Terry loss, mean of -log sigmoid(g_w - g_l); label 1 = patch i preferred."""
    sign = label.float() * 2 - 1
    return nn.functional.softplus(-sign * (score_i - score_j)).mean()


@dataclass
class Head:
    """A scoring head with its metadata; ``source`` is where it was loaded from."""

    module: ScoringHead
    info: HeadInfo
    source: str = ""

    def score(self, tokens: np.ndarray) -> np.ndarray:
        return self.module.score(tokens)

    def check_compatible(self, backbone_spec: str, feature_dim: int) -> None:
        """Refuse a head trained on another backbone or feature size, naming both."""
        where = self.source or "head"
        if self.info.feature_dim != feature_dim:
            raise HeadError(f"{where}: head has feature dim {self.info.feature_dim} but backbone "
                            f"{backbone_spec!r} gives {feature_dim}")
        if self.info.backbone != backbone_spec:
            raise HeadError(f"{where}: head was trained on backbone {self.info.backbone!r}, "
                            f"not {backbone_spec!r}")

    def preprocessing_differs(self, mode: str, input_size: int) -> bool:
        return (self.info.mode, self.info.input_size) != (mode, input_size)


def check_finite(tensors: Mapping[str, torch.Tensor], where: str | Path) -> None:
    """A one-line HeadError naming ``where`` and the first tensor with NaN or infinite
    values: such a head scores every patch NaN, a flat map rather than an error."""
    bad = {name: int((~torch.isfinite(t)).sum()) for name, t in tensors.items()
           if t.is_floating_point() and not torch.isfinite(t).all()}
    if bad:
        name, count = next(iter(bad.items()))
        more = f" (and {len(bad) - 1} more tensor(s))" if len(bad) > 1 else ""
        raise HeadError(f"{where}: tensor {name!r} has {count} NaN or infinite value(s) of "
                        f"{tensors[name].numel()}{more}")


def save_head(head: Head, path: str | Path) -> Path:
    """Write weights + metadata atomically (temp file in the same directory, then rename);
    weights that :func:`load_head` would refuse (NaN, inf) are refused here already."""
    from safetensors.torch import save_file

    path = Path(path)
    tensors = {k: v.detach().contiguous().cpu() for k, v in head.module.state_dict().items()}
    check_finite(tensors, path)
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={METADATA_KEY: head.info.to_json()})
    return path


def load_head(path: str | Path) -> Head:
    """Read a head file; any problem is a one-line HeadError naming the file."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if path.is_dir():
        raise HeadError(f"{path}: is a directory, not a head file")
    if not path.is_file():
        raise HeadError(f"{path}: no such head file")
    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = handle.metadata() or {}
            tensors = {k: handle.get_tensor(k) for k in handle.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise HeadError(f"{path}: not a safetensors head file ({exc})".splitlines()[0]) from exc
    if METADATA_KEY not in meta:
        raise HeadError(f"{path}: safetensors file has no '{METADATA_KEY}' metadata")
    try:
        info = HeadInfo.from_json(meta[METADATA_KEY])
    except HeadError as exc:
        raise HeadError(f"{path}: {exc}") from exc
    except (ValueError, TypeError) as exc:
        raise HeadError(f"{path}: unreadable head metadata ({exc})") from exc
    try:
        module = ScoringHead(info.feature_dim, info.kind, info.hidden)
    except HeadError as exc:
        raise HeadError(f"{path}: {exc}") from exc
    try:
        module.load_state_dict(tensors)
    except RuntimeError as exc:
        raise HeadError(f"{path}: weights do not match a {info.kind} head of dim "
                        f"{info.feature_dim}") from exc
    check_finite(tensors, path)
    module.eval()
    return Head(module, info, str(path))
