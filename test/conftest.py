"""Shared fixtures: the real embedded backbone, a tiny random DINOv2, the UMD-i dev data."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
UMD_DIR = Path(os.environ.get("AFFORDANCE_UMD_DIR", REPO.parent / "shared" / "data" / "umd_i_dev"))


@pytest.fixture(scope="session")
def umd_dir() -> Path:
    """The 64-image UMD-i dev set beside the checkout; tests skip when it is absent."""
    if not (UMD_DIR / "README.md").is_file():
        pytest.skip(f"UMD-i dev data not found at {UMD_DIR} (set AFFORDANCE_UMD_DIR)")
    return UMD_DIR


@pytest.fixture(autouse=True)
def onnx_cache(tmp_path, monkeypatch) -> Path:
    """ONNX graphs of every test's models go to a temporary cache, never the user's."""
    from affordance_ros.core import engines

    root = tmp_path / "cache"
    monkeypatch.setattr(engines, "cache_root", lambda: root)
    return root


@pytest.fixture(scope="session")
def embedded_backbone():
    """The real embedded ViT-S/14 (converted once into the user cache), crop 224, float32."""
    from affordance_ros.core.backbone import Backbone

    return Backbone("embedded", device="cpu", dtype="float32", mode="crop", input_size=224)


@pytest.fixture(scope="session")
def tiny_dinov2_dir(tmp_path_factory) -> Path:
    """A tiny random Dinov2 saved in HF format (offline), for fast pipeline tests."""
    import torch
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    config = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                          intermediate_size=64, patch_size=14, image_size=224)
    path = tmp_path_factory.mktemp("tiny_dinov2")
    Dinov2Model(config).eval().save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def tiny_backbone(tiny_dinov2_dir):
    from affordance_ros.core.backbone import Backbone

    return Backbone(str(tiny_dinov2_dir), device="cpu", dtype="float32", mode="full",
                    input_size=224)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
