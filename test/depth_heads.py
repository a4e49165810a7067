"""Depth heads and RGB-D frames for the tests of every frame path (pipeline, node, replay,
heatmap): a synthetic table scene's colour and depth, and head files of depth kinds."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from affordance_ros.core.encodings import millimetres_to_metres
from affordance_ros.core.head import Head, HeadFile, HeadInfo, ScoringHead, save_heads
from affordance_ros.synthetic import scenes


def scene_frame(seed: int = 4, width: int = 160, height: int = 120) -> scenes.SceneFrame:
    """One synthetic table scene: colour, depth (mm) and its camera."""
    return next(scenes.sequence(seed, n_scenes=1, frames_per_scene=1, width=width,
                                height=height))


def depth_heads(backbone: str, dim: int, kinds: Sequence[tuple[str, str]] = (
        ("graspable", "depth"),), seed: int = 0) -> HeadFile:
    """A head file of one head per (task, kind), random weights (seeded), full 224 px."""
    heads = []
    for offset, (task, kind) in enumerate(kinds):
        torch.manual_seed(seed + offset)
        heads.append(Head(ScoringHead(dim, kind).eval(),
                          HeadInfo(backbone=backbone, feature_dim=dim, kind=kind, mode="full",
                                   input_size=224, task=task)))
    return HeadFile(heads)


def write_depth_heads(path: Path, backbone: str, dim: int,
                      kinds: Sequence[tuple[str, str]] = (("graspable", "depth"),),
                      seed: int = 0) -> str:
    return str(save_heads(depth_heads(backbone, dim, kinds, seed), path))


def metres(depth_mm: np.ndarray) -> np.ndarray:
    return millimetres_to_metres(depth_mm)
