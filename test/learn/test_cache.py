"""Tests for affordance_ros.learn.cache: one backbone pass per image content and settings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from affordance_ros.core.images import read_rgb, write_png
from affordance_ros.learn.cache import (
    BackboneSettings,
    FeatureCache,
    data_features,
    model_files,
    named_images,
)
from affordance_ros.learn.csvfiles import LABEL_COLUMNS, write_csv_atomic
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.records import DataError


class Counting:
    """Wraps a backbone, counting the images it is asked to embed."""

    def __init__(self, backbone):
        self.inner = backbone
        self.images = 0
        for name in ("spec", "dtype_name", "mode", "input_size", "device", "batch_size",
                     "engine_name"):
            setattr(self, name, getattr(backbone, name))

    def features(self, images):
        self.images += len(images)
        return self.inner.features(images)


def images(tmp_path, rng, n=3):
    paths = []
    for k in range(n):
        path = tmp_path / "images" / f"thing_{k:02d}_view0.png"
        write_png(path, rng.integers(0, 255, (60 + 10 * k, 80, 3), dtype=np.uint8))
        paths.append(path)
    return paths


def test_second_run_never_loads_or_runs_the_backbone(tmp_path, rng, tiny_backbone):
    files = images(tmp_path, rng)
    copy = tmp_path / "images" / "copy_01_view0.png"
    copy.write_bytes(files[0].read_bytes())   # same content, other name: one pass
    counting = Counting(tiny_backbone)
    cache = FeatureCache(tmp_path / "cache", backbone=counting)
    first = cache.features([*files, copy], progress=False)
    assert counting.images == 3 and cache.computed == 3
    direct = tiny_backbone.features([read_rgb(files[1])])[0]
    np.testing.assert_allclose(first[1].tokens, direct.tokens, atol=1e-5)

    loads = []
    again = FeatureCache(tmp_path / "cache", settings=BackboneSettings.of(tiny_backbone),
                         loader=lambda s: loads.append(s) or counting)
    second = again.features([copy, *files], progress=False)
    assert loads == [] and again.computed == 0 and counting.images == 3
    np.testing.assert_array_equal(second[0].tokens, first[0].tokens)
    np.testing.assert_array_equal(second[2].objectness, first[1].objectness)
    np.testing.assert_array_equal(second[3].norms, first[2].norms)
    assert second[3].geometry == first[2].geometry
    assert not list((tmp_path / "cache").rglob("*.tmp")) and \
        not list((tmp_path / "cache").rglob(".*"))


def test_key_covers_content_and_settings(tmp_path, rng, tiny_backbone):
    files = images(tmp_path, rng, 1)
    settings = BackboneSettings.of(tiny_backbone)
    cache = FeatureCache(tmp_path / "c", backbone=Counting(tiny_backbone))
    base = cache.key(files[0])
    for changed in (dict(mode="crop"), dict(input_size=448), dict(dtype="bfloat16"),
                    dict(spec="other"), dict(engine="onnxruntime"),
                    dict(engine="onnxruntime", dtype="int8")):
        other = FeatureCache(tmp_path / "c", settings=BackboneSettings(**{
            **settings.__dict__, **changed}))
        assert other.key(files[0]) != base, changed
    assert FeatureCache(tmp_path / "c", settings=BackboneSettings(
        **{**settings.__dict__, "device": "cuda"})).key(files[0]) == base
    write_png(files[0], rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
    assert cache.key(files[0]) != base


def test_a_model_directory_overwritten_in_place_misses(tmp_path, rng, monkeypatch):
    """A retrained local model saved over the old one, under the same path: its features
    are computed again, not the old model's read back."""
    import torch
    from transformers import Dinov2Config, Dinov2Model

    model_dir = tmp_path / "model"
    config = Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                          intermediate_size=64, patch_size=14, image_size=224)
    settings = BackboneSettings(str(model_dir), "float32", "full", 224, "cpu", "torch")
    files = images(tmp_path, rng, 2)
    tokens = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        Dinov2Model(config).eval().save_pretrained(model_dir)
        cache = FeatureCache(tmp_path / "cache", settings=settings)
        tokens.append(cache.features(files, progress=False)[0].tokens)
        assert cache.computed == 2, seed
    assert not np.allclose(tokens[0], tokens[1])
    again = FeatureCache(tmp_path / "cache", settings=settings)   # unchanged: hits
    np.testing.assert_array_equal(again.features(files, progress=False)[0].tokens, tokens[1])
    assert again.computed == 0
    (model_dir / ".git").mkdir()   # bookkeeping that changes without the model: still hits
    (model_dir / ".git" / "FETCH_HEAD").write_text("x")
    assert FeatureCache(tmp_path / "cache", settings=settings).key(files[0]) == \
        again.key(files[0])
    home = tmp_path / "home"   # a ~ path is keyed by its files as the backbone loads it
    monkeypatch.setenv("HOME", str(home))
    (home / "m").mkdir(parents=True)
    (home / "m" / "config.json").write_text("{}")
    assert model_files("~/m") == model_files(str(home / "m")) != []
    monkeypatch.chdir(tmp_path)   # a directory named embedded is not the embedded backbone
    (tmp_path / "embedded").mkdir()
    (tmp_path / "embedded" / "config.json").write_text("{}")
    assert "files" not in json.loads(BackboneSettings().key_text())


def test_corrupt_entry_is_recomputed(tmp_path, rng, tiny_backbone):
    files = images(tmp_path, rng, 1)
    counting = Counting(tiny_backbone)
    cache = FeatureCache(tmp_path / "c", backbone=counting)
    cache.features(files, progress=False)
    entry = next((tmp_path / "c").rglob("*.npz"))
    entry.write_bytes(b"truncated")
    assert cache.features(files, progress=False)[0].tokens.shape == (16, 16, 32)
    assert counting.images == 2


@pytest.mark.parametrize("keep", [0.5, 0.0])
def test_truncated_entry_is_recomputed(tmp_path, rng, tiny_backbone, keep):
    """A real entry cut short (half of it: a zip without its directory; nothing: empty)."""
    files = images(tmp_path, rng, 1)
    counting = Counting(tiny_backbone)
    cache = FeatureCache(tmp_path / "c", backbone=counting)
    first = cache.features(files, progress=False)[0]
    entry = next((tmp_path / "c").rglob("*.npz"))
    whole = entry.read_bytes()
    entry.write_bytes(whole[:int(len(whole) * keep)])
    again = cache.features(files, progress=False)[0]
    assert counting.images == 2
    np.testing.assert_allclose(again.tokens, first.tokens, atol=1e-5)
    assert entry.stat().st_size == len(whole)   # rewritten whole
    assert cache.features(files, progress=False)[0].geometry == first.geometry
    assert counting.images == 2


def test_data_features_for_named_images_and_grid_check(tmp_path, rng, tiny_backbone):
    files = images(tmp_path, rng)
    data = DataDir(tmp_path)
    write_csv_atomic(data.labels_path, LABEL_COLUMNS, [
        dict(image_path=f"images/{files[k].name}", object_id=f"thing_{k:02d}", split="train",
             row=0, col=0, label=1, rater_id="a") for k in (0, 2)])
    assert named_images(data) == [f"images/{files[0].name}", f"images/{files[2].name}"]
    cache = FeatureCache(tmp_path / "c", backbone=Counting(tiny_backbone))
    feats = data_features(data, cache, progress=False)
    assert sorted(feats) == named_images(data) and cache.computed == 2
    with pytest.raises(DataError, match="backbone grid 16x16 is not the data directory's 32x32"):
        data_features(DataDir(tmp_path, grid=(32, 32)), cache, [f"images/{files[1].name}"],
                      progress=False)
