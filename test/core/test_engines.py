"""Tests for affordance_ros.core.engines (and the Backbone's engine choice) on tiny random
DINOv2 models: ONNX export, int8 quantization, the graph cache keys and the fidelity rule."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from affordance_ros.core import backbone, engines
from affordance_ros.core.backbone import Backbone, BackboneError


def frame(rng, height=240, width=320) -> np.ndarray:
    return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


def tiny(path, engine="onnxruntime", dtype="float32", input_size=224) -> Backbone:
    return Backbone(str(path), device="cpu", dtype=dtype, mode="full", input_size=input_size,
                    engine=engine)


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))


def test_the_exported_graph_gives_the_torch_features(tiny_dinov2_dir, rng):
    torch_bb = tiny(tiny_dinov2_dir, engine="torch")
    onnx_bb = tiny(tiny_dinov2_dir)
    images = [frame(rng), frame(rng, 100, 400)]
    for ref, got in zip(torch_bb.features(images), onnx_bb.features(images), strict=True):
        np.testing.assert_allclose(got.tokens, ref.tokens, atol=1e-4)
        np.testing.assert_allclose(got.objectness, ref.objectness, atol=1e-5)
        np.testing.assert_allclose(got.norms, ref.norms, rtol=1e-4)
        assert got.geometry == ref.geometry
    path = engines.graph_path(onnx_bb._fingerprint(), 224, 224, "float32")
    graph = onnx.load(str(path))
    assert [o.name for o in graph.graph.output] == ["tokens", "attention"]
    assert graph.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"
    assert onnx_bb.engine_name == "onnxruntime" and onnx_bb.dtype_name == "float32"
    assert "onnxruntime on CPUExecutionProvider float32" in onnx_bb.describe()


def test_int8_quantizes_the_weight_matmuls_only(tiny_dinov2_dir, rng):
    bb = tiny(tiny_dinov2_dir, dtype="int8")
    path = bb.prepare_engine("int8")
    graph = onnx.load(str(path)).graph
    ops = [node.op_type for node in graph.node]
    weights = {init.name for init in graph.initializer}
    assert "DynamicQuantizeLinear" in ops
    # 2 layers x (q, k, v, o, fc1, fc2) at least; no float MatMul keeps a weight.
    assert ops.count("MatMulInteger") >= 12
    float_matmuls = [node for node in graph.node if node.op_type in ("MatMul", "Gemm")]
    assert float_matmuls   # query x key and attention x value stay float
    assert not [node.name for node in float_matmuls if set(node.input) & weights]
    ref = tiny(tiny_dinov2_dir, engine="torch").features([frame(rng)])[0]
    got = bb.features([frame(np.random.default_rng(0))])[0]
    assert got.tokens.dtype == np.float32 and got.tokens.shape == ref.tokens.shape
    assert cosine(got.tokens, ref.tokens).min() > 0.99


def test_graphs_are_cached_per_model_shape_and_precision(tiny_dinov2_dir, registers_dir,
                                                         monkeypatch):
    bb = tiny(tiny_dinov2_dir)
    other = tiny(registers_dir)
    assert bb._fingerprint() != other._fingerprint()
    paths = {engines.graph_path(bb._fingerprint(), 224, 224, "float32"),
             engines.graph_path(bb._fingerprint(), 112, 112, "float32"),
             engines.graph_path(bb._fingerprint(), 224, 224, "int8"),
             engines.graph_path(other._fingerprint(), 224, 224, "float32")}
    assert len(paths) == 4
    assert bb.prepare_engine("int8").parent == engines.graph_path(
        bb._fingerprint(), 224, 224, "float32").parent
    # A changed weight is another model: its own graphs.
    changed = tiny(tiny_dinov2_dir)
    with torch.no_grad():
        next(changed.model.parameters()).add_(1.0)
    changed._model_fingerprint = None
    assert changed._fingerprint() != bb._fingerprint()
    # Prepared once: a second backbone reads the cached graphs, exports nothing.
    monkeypatch.setattr(engines, "export_graph", pytest.fail)
    monkeypatch.setattr(engines, "quantize_graph", pytest.fail)
    again = tiny(tiny_dinov2_dir, dtype="int8")
    again.features([frame(np.random.default_rng(1))])
    with pytest.raises(engines.EngineError, match="no ONNX graph for dtype 'bfloat16'"):
        engines.graph_path(bb._fingerprint(), 224, 224, "bfloat16")


@pytest.fixture(scope="module")
def registers_dir(tmp_path_factory):
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    torch.manual_seed(1)
    path = tmp_path_factory.mktemp("tiny_registers")
    config = Dinov2WithRegistersConfig(num_register_tokens=4, hidden_size=32,
                                       num_hidden_layers=2, num_attention_heads=2,
                                       intermediate_size=64, patch_size=14, image_size=224)
    Dinov2WithRegistersModel(config).eval().save_pretrained(path)
    return path


def test_registers_are_skipped_in_the_graph_too(registers_dir, rng):
    images = [frame(rng)]
    ref = tiny(registers_dir, engine="torch").features(images)[0]
    got = tiny(registers_dir).features(images)[0]
    np.testing.assert_allclose(got.tokens, ref.tokens, atol=1e-4)


@pytest.fixture
def no_native_bfloat16(monkeypatch):
    """A CPU without native bfloat16, the one the int8 choice is for: on a CPU with it
    (AVX512-BF16/AMX), auto picks torch bfloat16 before any int8 probe."""
    monkeypatch.setattr(backbone, "native_bfloat16", lambda _device: False)


def test_auto_picks_int8_where_the_probe_passes(tiny_dinov2_dir, no_native_bfloat16):
    bb = tiny(tiny_dinov2_dir, engine="auto", dtype="auto")
    assert (bb.engine_name, bb.dtype_name) == ("onnxruntime", "int8")
    assert bb.probe is not None and bb.probe.passed
    assert bb.probe.describe() in bb.describe()
    # The same machine, model and graphs: the same figures (no timing in the decision).
    again = tiny(tiny_dinov2_dir, engine="auto", dtype="auto")
    assert again.probe == bb.probe


def _break_int8_graph(path) -> None:
    """Scramble the int8 weights of a quantized graph (a bad quantizer, a corrupt file)."""
    graph = onnx.load(str(path))
    rng = np.random.default_rng(0)
    for init in graph.graph.initializer:
        if init.data_type == onnx.TensorProto.INT8:
            values = onnx.numpy_helper.to_array(init)
            init.CopyFrom(onnx.numpy_helper.from_array(
                rng.integers(-127, 128, values.shape).astype(np.int8), init.name))
    onnx.save(graph, str(path))


def test_a_broken_int8_graph_is_refused_by_the_probe(tiny_dinov2_dir, no_native_bfloat16):
    path = tiny(tiny_dinov2_dir).prepare_engine("int8")
    _break_int8_graph(path)
    auto = tiny(tiny_dinov2_dir, engine="auto", dtype="auto")
    assert (auto.engine_name, auto.dtype_name) == ("torch", "float32")
    assert auto.probe is not None and not auto.probe.passed
    assert "int8 probe refused" in auto.describe()
    onnx_auto = tiny(tiny_dinov2_dir, engine="onnxruntime", dtype="auto")
    assert (onnx_auto.engine_name, onnx_auto.dtype_name) == ("onnxruntime", "float32")


def test_the_fidelity_rule(rng):
    reference = rng.normal(size=(4, 256, 32)).astype(np.float32)
    same = engines.fidelity("int8", reference, reference)
    assert same.passed and same.top5 == 1.0 and same.spearman == pytest.approx(1.0)
    slight = engines.fidelity("int8", reference,
                              reference + 1e-3 * rng.normal(size=reference.shape))
    assert slight.passed and slight.min_cosine > 0.999
    # Per-token cosines stay high while one image's ranking is lost: refused.
    shuffled = reference.copy()
    shuffled[2] = shuffled[2][rng.permutation(256)]
    lost = engines.fidelity("int8", reference, shuffled)
    assert not lost.passed and lost.spearman < engines.PROBE_MIN_SPEARMAN
    noisy = engines.fidelity("int8", reference, reference + rng.normal(size=reference.shape))
    assert not noisy.passed and "refused" in noisy.describe()


def test_probe_images_are_fixed_real_frames():
    images = engines.probe_images()
    assert len(images) == 4
    assert all(image.shape == (240, 320, 3) and image.dtype == np.uint8 for image in images)
    assert all(image.std() > 20 for image in images)


@pytest.mark.parametrize(("engine", "dtype", "message"), (
    ("tensorflow", "float32", "engine 'tensorflow' is not auto, torch, onnxruntime"),
    ("torch", "int8", "dtype int8 runs on engine onnxruntime"),
    ("onnxruntime", "bfloat16", "engine onnxruntime runs float32 or int8, not bfloat16"),
))
def test_impossible_choices_are_refused_by_name(tiny_dinov2_dir, engine, dtype, message):
    with pytest.raises(BackboneError, match=message):
        tiny(tiny_dinov2_dir, engine=engine, dtype=dtype)


def test_explicit_dtypes_keep_torch_under_auto(tiny_dinov2_dir):
    bb = tiny(tiny_dinov2_dir, engine="auto", dtype="float32")
    assert (bb.engine_name, bb.dtype_name, bb.probe) == ("torch", "float32", None)
    assert tiny(tiny_dinov2_dir, engine="auto", dtype="int8").engine_name == "onnxruntime"


def test_execution_providers(monkeypatch):
    import onnxruntime

    assert engines.execution_providers("cpu") == ["CPUExecutionProvider"]
    monkeypatch.setattr(onnxruntime, "get_available_providers",
                        lambda: ["CPUExecutionProvider"])
    with pytest.raises(engines.EngineError, match="needs the onnxruntime-gpu wheel"):
        engines.execution_providers("cuda", 0)
    assert not engines.gpu_capable()
    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: [
        "TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"])
    assert engines.execution_providers("cuda", 1) == [
        ("TensorrtExecutionProvider", {"device_id": 1}),
        ("CUDAExecutionProvider", {"device_id": 1}), "CPUExecutionProvider"]
    assert engines.gpu_capable()
