"""Tests for affordance_ros.core.backbone on tiny random DINOv2 models, saved and reloaded."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from affordance_ros.core import backbone as backbone_module
from affordance_ros.core.backbone import Backbone, BackboneError, resolve_device
from affordance_ros.core.geometry import plan_geometry

TINY = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
            patch_size=14, image_size=224)


@pytest.fixture(scope="module")
def registers_dir(tmp_path_factory):
    """A tiny random DINOv2 with 4 register tokens, saved in HF format."""
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    torch.manual_seed(1)
    path = tmp_path_factory.mktemp("tiny_dinov2_registers")
    config = Dinov2WithRegistersConfig(num_register_tokens=4, **TINY)
    Dinov2WithRegistersModel(config).eval().save_pretrained(path)
    return path


@pytest.fixture
def offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


def frames(rng, sizes=((37, 53), (481, 641), (200, 1000), (120, 120), (64, 300))):
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in sizes]


def reference_outputs(model_dir, pixels: np.ndarray, skip: int):
    """Patch tokens and head-averaged CLS->patch attention straight from HF (eager attention)."""
    from transformers import AutoModel

    model = AutoModel.from_pretrained(str(model_dir), attn_implementation="eager",
                                      local_files_only=True).eval()
    with torch.inference_mode():
        out = model(pixel_values=torch.from_numpy(pixels[None]), output_attentions=True)
    tokens = out.last_hidden_state[0, skip:].numpy()
    attention = out.attentions[-1][0, :, 0, skip:].mean(dim=0).numpy()
    return tokens, attention


@pytest.mark.parametrize("mode", ("crop", "full"))
@pytest.mark.parametrize("input_size", (224, 448))
def test_grid_for_mode_and_size(tiny_dinov2_dir, offline, rng, mode, input_size):
    bb = Backbone(str(tiny_dinov2_dir), device="cpu", dtype="float32", mode=mode,
                  input_size=input_size)
    side = input_size // 14
    for rgb, feats in zip(images := frames(rng), bb.features(images), strict=True):
        assert feats.tokens.shape == (side, side, 32) and feats.tokens.dtype == np.float32
        assert feats.objectness.shape == feats.norms.shape == (side, side)
        assert feats.grid == (side, side)
        assert feats.geometry == plan_geometry(*rgb.shape[:2], mode, input_size)
    assert bb.feature_dim == 32 and bb.patch_size == 14 and bb.num_registers == 0
    assert "D=32" in bb.describe() and f"{mode} {input_size}px" in bb.describe()


def test_outputs_match_hf_model(tiny_dinov2_dir, offline, rng):
    bb = Backbone(str(tiny_dinov2_dir), device="cpu", dtype="float32", mode="crop")
    rgb = frames(rng)[1]
    feats = bb.features([rgb])[0]
    tokens, attention = reference_outputs(tiny_dinov2_dir, bb.preprocess(rgb)[0], skip=1)
    np.testing.assert_allclose(feats.tokens.reshape(256, 32), tokens, atol=1e-5)
    np.testing.assert_allclose(feats.objectness.ravel(), attention, atol=1e-6)
    np.testing.assert_allclose(feats.norms, np.linalg.norm(feats.tokens, axis=-1), rtol=1e-5)


def test_register_tokens_are_dropped(registers_dir, offline, rng):
    bb = Backbone(str(registers_dir), device="cpu", dtype="float32", mode="full")
    assert bb.num_registers == 4
    rgb = frames(rng)[0]
    feats = bb.features([rgb])[0]
    assert feats.tokens.shape == (16, 16, 32)
    tokens, attention = reference_outputs(registers_dir, bb.preprocess(rgb)[0], skip=1 + 4)
    assert tokens.shape == (256, 32)
    np.testing.assert_allclose(feats.tokens.reshape(256, 32), tokens, atol=1e-5)
    np.testing.assert_allclose(feats.objectness.ravel(), attention, atol=1e-6)
    assert bb._traces and all(trace is not None for trace in bb._traces.values())


@pytest.mark.parametrize("which", ("plain", "registers"))
def test_objectness_is_a_partial_distribution(tiny_dinov2_dir, registers_dir, offline, rng,
                                              which):
    path = tiny_dinov2_dir if which == "plain" else registers_dir
    bb = Backbone(str(path), device="cpu", dtype="float32", mode="crop")
    for feats in bb.features(frames(rng)):
        assert feats.objectness.min() >= 0.0
        # CLS (and registers) take part of the attention, so patches get at most all of it.
        assert feats.objectness.sum() <= 1.0 + 1e-5
        assert feats.objectness.sum() > 0.5


def test_batched_features_equal_one_by_one(tiny_dinov2_dir, offline, rng):
    images = frames(rng)
    batched = Backbone(str(tiny_dinov2_dir), device="cpu", dtype="float32", mode="full",
                       batch_size=3).features(images)
    single = Backbone(str(tiny_dinov2_dir), device="cpu", dtype="float32", mode="full",
                      batch_size=1)
    assert len(batched) == len(images)
    for rgb, many in zip(images, batched, strict=True):
        one = single.features([rgb])[0]
        np.testing.assert_allclose(many.tokens, one.tokens, atol=1e-5)
        np.testing.assert_allclose(many.objectness, one.objectness, atol=1e-6)
        assert many.geometry == one.geometry


def test_explicit_bfloat16_stays_close(tiny_dinov2_dir, offline, rng):
    rgb = frames(rng)[1]
    ref = Backbone(str(tiny_dinov2_dir), device="cpu", dtype="float32").features([rgb])[0]
    low_bb = Backbone(str(tiny_dinov2_dir), device="cpu", dtype="bfloat16")
    assert low_bb.dtype == torch.bfloat16 and low_bb.dtype_name == "bfloat16"
    low = low_bb.features([rgb])[0]
    assert low.tokens.dtype == np.float32
    cosine = (ref.tokens * low.tokens).sum(-1) / (ref.norms * low.norms)
    assert cosine.min() > 0.99


def test_preprocess_rejects_non_rgb(tiny_backbone):
    for bad in (np.zeros((10, 10), np.uint8), np.zeros((10, 10, 4), np.uint8),
                np.zeros((10, 10, 3), np.float32)):
        with pytest.raises(ValueError, match="HxWx3 uint8"):
            tiny_backbone.preprocess(bad)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA GPU is present")
@pytest.mark.parametrize("device", ("cuda", "cuda:1"))
def test_cuda_without_gpu_is_an_error(tiny_dinov2_dir, device):
    with pytest.raises(BackboneError, match="no CUDA GPU"):
        Backbone(str(tiny_dinov2_dir), device=device)


@pytest.mark.parametrize("device", ("tpu", "xla", "gpu"))
def test_unknown_device_is_an_error(device):
    with pytest.raises(BackboneError, match=f"device '{device}' is not auto, cpu or cuda"):
        resolve_device(device)


def test_auto_device_on_this_machine():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected


def test_unknown_dtype_is_an_error(tiny_dinov2_dir):
    with pytest.raises(BackboneError, match="dtype 'int4'"):
        Backbone(str(tiny_dinov2_dir), device="cpu", dtype="int4")


@pytest.mark.parametrize(("mode", "input_size"), (("zoom", 224), ("crop", 230)))
def test_bad_preprocessing_is_a_backbone_error(tiny_dinov2_dir, mode, input_size):
    with pytest.raises(BackboneError, match=re.escape(str(tiny_dinov2_dir))):
        Backbone(str(tiny_dinov2_dir), device="cpu", dtype="float32", mode=mode,
                 input_size=input_size)


def test_unknown_hub_id_offline_fails_naming_the_spec(offline):
    spec = "facebook/dinov2-no-such-model"
    with pytest.raises(BackboneError) as info:
        Backbone(spec, device="cpu")
    message = str(info.value)
    assert spec in message and f"huggingface-cli download {spec}" in message
    assert "\n" not in message


def test_unreachable_hub_fails_without_downloading(monkeypatch):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr(backbone_module, "_hub_reachable", lambda: False)
    with pytest.raises(BackboneError, match="hub is unreachable"):
        Backbone("facebook/dinov2-no-such-model", device="cpu")


def test_directory_without_config_is_an_error(tmp_path):
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(BackboneError, match=r"no config\.json"):
        Backbone(str(tmp_path), device="cpu")


def test_a_file_given_as_backbone_is_named_a_file(tmp_path):
    """A weights file passed where the model directory belongs: say it is a file."""
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(b"")
    with pytest.raises(BackboneError) as info:
        Backbone(str(weights), device="cpu")
    assert str(info.value) == (f"backbone {str(weights)!r}: is a file, not a Hugging Face "
                               "model directory (config.json and weights)")


def test_unreadable_config_is_an_error(tmp_path):
    (tmp_path / "config.json").write_text("{ not json")
    with pytest.raises(BackboneError, match=re.escape(str(tmp_path))) as info:
        Backbone(str(tmp_path), device="cpu")
    assert "\n" not in str(info.value)


def test_non_dinov2_model_is_an_error(tmp_path, offline):
    from transformers import ViTConfig, ViTModel

    config = ViTConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                       intermediate_size=64, image_size=28, patch_size=14)
    ViTModel(config).save_pretrained(tmp_path)
    with pytest.raises(BackboneError, match="is a 'vit', not a DINOv2"):
        Backbone(str(tmp_path), device="cpu")


def test_box_preshrink_picks_an_exact_integer_factor():
    from affordance_ros.core.backbone import _box_preshrink

    def shape(h, w, new_h, new_w):
        return _box_preshrink(np.zeros((h, w, 3), np.uint8), new_h, new_w).shape[:2]

    assert shape(480, 640, 224, 224) == (240, 320)
    assert shape(1080, 1920, 224, 224) == (270, 480)
    assert shape(481, 641, 224, 224) == (481, 641)  # no common integer factor
    assert shape(390, 390, 224, 224) == (390, 390)  # less than 2x larger


def test_preshrunk_preprocessing_matches_a_direct_area_resize(tiny_backbone):
    """The two-step resize keeps the geometry: on fine sine patterns, where a one-pixel
    shift of the frame gives differences up to 17 grey levels (mean 3.1), it matches one
    INTER_AREA resize to within 3 levels (mean < 1)."""
    import cv2

    from affordance_ros.core.backbone import IMAGENET_MEAN, IMAGENET_STD

    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    rgb = np.stack([127.5 + 120 * np.sin(xx / 8), 127.5 + 120 * np.sin(yy / 6),
                    127.5 + 120 * np.sin((xx + yy) / 10)], -1).astype(np.uint8)
    pixels, geo = tiny_backbone.preprocess(rgb)
    direct = cv2.resize(rgb, (geo.input_width, geo.input_height), interpolation=cv2.INTER_AREA)
    diff = np.abs((pixels.transpose(1, 2, 0) * IMAGENET_STD + IMAGENET_MEAN) * 255 - direct)
    assert diff.max() <= 3.5 and diff.mean() < 1.0


def test_traced_forward_matches_eager_per_shape(tiny_backbone):
    """The traced forward is the eager one, bit for bit, with one trace per input shape."""
    import torch

    tiny_backbone._traces.clear()
    for shape in ((1, 3, 224, 224), (2, 3, 224, 224), (1, 3, 98, 140)):
        pixels = torch.randn(shape, generator=torch.Generator().manual_seed(shape[0]))
        tokens, attention = tiny_backbone.forward(pixels)
        with torch.inference_mode():
            eager_tokens, eager_attention = tiny_backbone._net(pixels)
        assert torch.equal(tokens, eager_tokens) and torch.equal(attention, eager_attention)
        assert tokens.shape == (shape[0], (shape[2] // 14) * (shape[3] // 14), 32)
    assert all(trace is not None for trace in tiny_backbone._traces.values())
    assert len(tiny_backbone._traces) == 3


def test_untraceable_model_runs_eagerly_with_a_warning(tiny_backbone, monkeypatch, caplog):
    import torch

    def fail(*_args, **_kwargs):
        raise RuntimeError("cannot trace this")

    monkeypatch.setattr(torch.jit, "trace", fail)
    tiny_backbone._traces.clear()
    pixels = torch.randn(1, 3, 224, 224)
    with caplog.at_level("WARNING", logger="affordance_ros.core.backbone"):
        tokens, _ = tiny_backbone.forward(pixels)
    assert "cannot trace the forward (RuntimeError: cannot trace this)" in caplog.text
    with torch.inference_mode():
        assert torch.equal(tokens, tiny_backbone._net(pixels)[0])
    tiny_backbone._traces.clear()


@pytest.mark.parametrize("traced", [True, False])
def test_concurrent_forwards_match_sequential_ones(tiny_backbone, monkeypatch, traced):
    """The node's model workers share one backbone: forwards from several threads at once
    (the first ones racing to trace the shape) give each thread its own frame's result."""
    import threading

    import torch

    if not traced:
        monkeypatch.setattr(torch.jit, "trace", lambda *_a, **_k: 1 / 0)
    tiny_backbone._traces.clear()
    inputs = [torch.randn(1, 3, 224, 224, generator=torch.Generator().manual_seed(i))
              for i in range(4)]
    with torch.inference_mode():
        expected = [tiny_backbone._net(pixels) for pixels in inputs]
    got: dict[int, list] = {i: [] for i in range(len(inputs))}
    start = threading.Barrier(len(inputs))

    def work(i: int) -> None:
        start.wait()
        for _ in range(5):
            got[i].append(tiny_backbone.forward(inputs[i]))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(inputs))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for i, (tokens, attention) in enumerate(expected):
        assert len(got[i]) == 5
        for got_tokens, got_attention in got[i]:
            assert torch.equal(got_tokens, tokens) and torch.equal(got_attention, attention)
    assert len(tiny_backbone._traces) == 1
    assert (next(iter(tiny_backbone._traces.values())) is not None) == traced
    tiny_backbone._traces.clear()


def test_candidate_dtype_is_the_choice_before_the_probe(monkeypatch):
    import torch

    from affordance_ros.core import backbone

    cpu = torch.device("cpu")
    assert backbone.candidate_dtype("float16", cpu) == "float16"
    for native, expected in ((True, "bfloat16"), (False, "float32")):
        monkeypatch.setattr(backbone, "native_bfloat16", lambda _device, n=native: n)
        assert backbone.candidate_dtype("auto", cpu) == expected
        assert backbone.candidate_dtype("float32", cpu) == "float32"
    assert backbone.candidate_dtype("int8", cpu) == "int8"
    monkeypatch.setattr(backbone, "native_bfloat16", lambda _device: True)
    assert backbone.candidate_dtype("auto", cpu, "onnxruntime") == "float32"
    with pytest.raises(backbone.BackboneError, match="dtype 'int4' is not auto"):
        backbone.candidate_dtype("int4", cpu)
    with pytest.raises(backbone.BackboneError, match="int8 runs on engine onnxruntime"):
        backbone.candidate_dtype("int8", cpu, "torch")
