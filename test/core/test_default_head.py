"""The shipped head (affordance_ros/heads/): it loads, fits the embedded backbone, is the file
bench/shipped_head.py recorded, and is what an empty ``head`` setting runs; ``baseline`` and
a backbone it does not fit give the DINO-norm baseline. No UMD-i data needed."""

from __future__ import annotations

import hashlib
from dataclasses import asdict

import numpy as np
import pytest
import torch

from affordance_ros.config import load_defaults
from affordance_ros.core import default_head as dh
from affordance_ros.core.head import Head, HeadError, HeadInfo, ScoringHead, save_head
from affordance_ros.core.pipeline import build_pipeline
from affordance_ros.learn.collect import CollectOptions
from affordance_ros.learn.training import TrainConfig

RERUN = "rerun python bench/shipped_head.py (--replace) and commit affordance_ros/heads/"


def test_the_shipped_file_is_the_one_the_script_recorded():
    record = dh.shipped_record()
    data = dh.SHIPPED_HEAD.read_bytes()
    assert record["file"] == dh.SHIPPED_HEAD.name
    assert (hashlib.sha256(data).hexdigest(), len(data)) == (record["sha256"], record["bytes"])
    assert len(data) < 1 << 20   # small in the package (an MLP head of 256 units: 0.4 MB)
    heads = dh.load_setting("")
    assert heads.source == str(dh.SHIPPED_HEAD) and heads.tasks == ("graspable",)
    info = heads.info
    backbone = record["backbone"]
    assert (info.backbone, info.feature_dim, info.mode, info.input_size, info.kind) == (
        backbone["spec"], backbone["feature_dim"], backbone["mode"], backbone["input_size"],
        record["kind"])
    assert sum(p.numel() for p in heads.first.module.parameters()) == record["parameters"]
    config = dict(record["training"])
    assert info.kind == config.pop("kind")
    hidden = config.pop("hidden")
    assert info.hidden == (hidden if info.kind == "mlp" else 0)
    assert {k: info.training[k] for k in config} == config
    assert info.training["dtype"] == backbone["dtype"] == "float32"


def test_the_shipped_head_was_trained_with_the_current_defaults():
    """A changed default of train, collect or the pipeline makes the shipped head stale."""
    record = dh.shipped_record()
    defaults = load_defaults()
    assert record["training"] == asdict(TrainConfig()), RERUN
    assert record["cross_share"] == CollectOptions().cross_share, RERUN
    assert (record["backbone"]["spec"], record["backbone"]["mode"],
            record["backbone"]["input_size"]) == (
        defaults["backbone"], defaults["mode"], defaults["input_size"]), RERUN


def test_the_shipped_head_fits_the_embedded_backbone(embedded_backbone):
    heads = dh.load_setting("")
    assert dh.fitted(heads, embedded_backbone.spec, embedded_backbone.feature_dim,
                     pytest.fail) is heads
    tokens = np.random.default_rng(0).normal(size=(16, 16, embedded_backbone.feature_dim))
    assert np.isfinite(heads.first.score(tokens.astype(np.float32))).all()


def test_the_note_names_the_data_its_terms_and_the_command():
    note = dh.SHIPPED_NOTE.read_text()
    record = dh.shipped_record()
    for words in ("UCL-AffCorrs", "Myers et al.", "states no terms of use", record["sha256"],
                  record["command"], "affordance crossval", "Cross-validated head kinds",
                  "One split"):
        assert words in note, words


def test_the_setting_names_a_head_the_baseline_or_the_shipped_head(tmp_path):
    assert dh.load_setting(dh.BASELINE) is None
    assert dh.load_setting("").source == str(dh.SHIPPED_HEAD)
    torch.manual_seed(0)
    own = save_head(Head(ScoringHead(8), HeadInfo("mine", 8)), tmp_path / "own.safetensors")
    assert dh.load_setting(str(own)).source == str(own)
    with pytest.raises(HeadError, match="no such head file"):
        dh.load_setting(str(tmp_path / "absent.safetensors"))
    assert dh.head_label(str(dh.SHIPPED_HEAD)) == f"shipped head {dh.SHIPPED_HEAD}"
    assert dh.head_label(str(own)) == str(own)


def test_a_backbone_the_shipped_head_does_not_fit_falls_back_with_one_warning(tmp_path):
    warnings: list[str] = []
    assert dh.fitted(dh.load_setting(""), "facebook/dinov2-base", 768, warnings.append) is None
    assert len(warnings) == 1
    assert "trained on backbone 'embedded' (384-d), which is not 'facebook/dinov2-base'" \
        in warnings[0]
    assert "affordance train DATA_DIR --backbone facebook/dinov2-base" in warnings[0]
    torch.manual_seed(0)
    own = save_head(Head(ScoringHead(384), HeadInfo("embedded", 384)),
                    tmp_path / "own.safetensors")
    with pytest.raises(HeadError, match="feature dim 384"):   # a head the user chose
        dh.fitted(dh.load_setting(str(own)), "facebook/dinov2-base", 768, warnings.append)
    assert len(warnings) == 1


def test_build_pipeline_defaults_to_the_shipped_head(tiny_dinov2_dir):
    settings = dict(load_defaults(), backbone=str(tiny_dinov2_dir), device="cpu",
                    dtype="float32")
    warnings: list[str] = []
    pipeline = build_pipeline(settings, warnings.append)   # head "" on a tiny backbone
    assert pipeline.head is None and pipeline.scorer_name() == "dino-norm baseline"
    assert len(warnings) == 1 and "feature-norm baseline runs instead" in warnings[0]
    baseline = build_pipeline(dict(settings, head=dh.BASELINE), warnings.append)
    assert baseline.head is None and len(warnings) == 1   # chosen: no warning


def test_build_pipeline_runs_the_shipped_head_on_the_embedded_backbone():
    settings = dict(load_defaults(), device="cpu", dtype="float32")
    pipeline = build_pipeline(settings, pytest.fail)
    assert pipeline.heads.source == str(dh.SHIPPED_HEAD)
    assert pipeline.scorer_name() == f"shipped head {dh.SHIPPED_HEAD}"
