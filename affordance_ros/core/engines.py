"""Where the backbone's forward runs: the torch trace, or ONNX Runtime in float32 or int8.

On CPUs without native bfloat16 (AMD Ryzen/EPYC, older Intel, ARM) a float32 ViT forward
already runs near the FMA peak, so only fewer bits make it faster: the feature network of
:mod:`affordance_ros.core.backbone` (tokens and the CLS attention) is exported once to ONNX
and its MatMul/Gemm weights dynamically quantized to int8 per channel (activations stay
float and are quantized on the fly, so no calibration data is needed).

Graphs live in the user cache beside the converted embedded model, one file per model
fingerprint, input shape and precision, written atomically; the batch axis is dynamic.

Whether int8 is good enough is decided by a downstream fidelity probe, never by timing:
on the fixed real images of ``core/probe/`` the float32 torch features and the candidate's
are scored by reference linear heads (the DINO-norm baseline and the leading principal
directions of the float32 tokens, where a trained linear head's weight mostly lies); the
candidate passes when the top-5 patches agree on average to ``PROBE_MIN_TOP5`` and every
image's score map keeps a Spearman correlation of ``PROBE_MIN_SPEARMAN``. Per-token
cosines are not the rule: int8 moves a few tokens (worst cosine ~0.99) without changing
which patches a head ranks first. ``bench/backbone_speed.py`` prints the figures.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import AffordanceError
from .atomic import atomic_path
from .embedded import cache_root
from .images import read_rgb

ENGINES = ("auto", "torch", "onnxruntime")
PRECISIONS = ("auto", "float32", "bfloat16", "float16", "int8")
#: What the ONNX Runtime engine runs (its CPU provider has no fast bfloat16/float16 MatMul).
ONNX_PRECISIONS = ("float32", "int8")
#: Bump when the export or the quantization changes, so stale graphs are rebuilt.
GRAPH_VERSION = 1
OPSET = 17
PROBE_MIN_TOP5 = 0.9
PROBE_MIN_SPEARMAN = 0.98
PROBE_TOP_K = 5
PROBE_DIRECTIONS = 4
PROBE_DIR = Path(__file__).with_name("probe")
_log = logging.getLogger(__name__)


class EngineError(AffordanceError, RuntimeError):
    """An engine or precision that cannot run here; the message names it and the fix."""


def check_choice(engine: str, precision: str) -> None:
    """Refuse an unknown engine or precision, or a pair no engine runs."""
    if engine not in ENGINES:
        raise EngineError(f"engine {engine!r} is not {', '.join(ENGINES)}")
    if precision not in PRECISIONS:
        raise EngineError(f"dtype {precision!r} is not {', '.join(PRECISIONS)}")
    if engine == "torch" and precision == "int8":
        raise EngineError("dtype int8 runs on engine onnxruntime (or auto), not torch")
    if engine == "onnxruntime" and precision not in (*ONNX_PRECISIONS, "auto"):
        raise EngineError(f"engine onnxruntime runs float32 or int8, not {precision}; "
                          f"{precision} runs on engine torch")


def engine_for(engine: str, precision: str) -> str:
    """The engine an explicit precision runs on under ``engine=auto`` (int8 on onnxruntime,
    the rest on torch); ``auto`` with ``dtype=auto`` is left to the backbone's probes."""
    if engine != "auto" or precision == "auto":
        return engine
    return "onnxruntime" if precision == "int8" else "torch"


def model_fingerprint(model) -> str:
    """A short content hash of a torch model: its config and a strided sample of every
    parameter (cheap for a ViT-g, and a retrained local directory gets new graphs)."""
    digest = hashlib.sha256(model.config.to_json_string().encode())
    for name, param in sorted(model.state_dict().items()):
        flat = param.detach().reshape(-1).float()
        sample = flat[::max(1, flat.numel() // 4096)].cpu().numpy()
        digest.update(f"{name}{tuple(param.shape)}".encode())
        digest.update(sample.tobytes())
    return digest.hexdigest()[:16]


def graph_path(fingerprint: str, height: int, width: int, precision: str) -> Path:
    """The cached graph of a model, input shape and precision."""
    if precision not in ONNX_PRECISIONS:
        raise EngineError(f"no ONNX graph for dtype {precision!r}")
    return (cache_root() / "onnx" / fingerprint
            / f"{height}x{width}-{precision}-v{GRAPH_VERSION}.onnx")


def export_graph(net, height: int, width: int, path: Path) -> Path:
    """Export ``net`` ((B,3,H,W) pixels -> tokens, attention) for this H x W, any batch.
    The TorchScript-based exporter: the graph is fixed per shape anyway, and the dynamo
    exporter needs onnxscript, which is not a dependency. The position table interpolated
    to this shape goes in as a constant (the same values; ONNX has no antialiased bicubic
    resize, which DINOv2 with registers uses)."""
    import torch

    example = torch.zeros(1, 3, height, width, device=next(net.parameters()).device)
    embeddings = net.model.embeddings
    patches = (height // net.model.config.patch_size) * (width // net.model.config.patch_size)
    with torch.inference_mode():
        table = embeddings.interpolate_pos_encoding(
            example.new_zeros(1, 1 + patches, net.model.config.hidden_size), height, width)
    embeddings.interpolate_pos_encoding = lambda _embeddings, _height, _width: table
    try:
        with atomic_path(path, suffix=".onnx") as tmp, warnings.catch_warnings(), \
                torch.inference_mode():
            warnings.simplefilter("ignore")
            torch.onnx.export(net, (example,), str(tmp), input_names=["pixels"],
                              output_names=["tokens", "attention"], opset_version=OPSET,
                              dynamic_axes={"pixels": {0: "batch"}, "tokens": {0: "batch"},
                                            "attention": {0: "batch"}}, dynamo=False)
    finally:
        del embeddings.interpolate_pos_encoding   # the class's method again
    return path


def quantize_graph(source: Path, path: Path) -> Path:
    """int8 weights for every MatMul/Gemm with a constant weight (per output channel);
    the attention's activation-by-activation MatMuls stay float32."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quant_logger = logging.getLogger()  # the quantizer warns on the root logger
    level = quant_logger.level
    quant_logger.setLevel(logging.ERROR)
    try:
        with atomic_path(path, suffix=".onnx") as tmp:
            quantize_dynamic(source, tmp, op_types_to_quantize=["MatMul", "Gemm"],
                             per_channel=True, weight_type=QuantType.QInt8,
                             extra_options={"MatMulConstBOnly": True})
    finally:
        quant_logger.setLevel(level)
    return path


def prepare_graph(net, fingerprint: str, height: int, width: int, precision: str) -> Path:
    """The cached graph for this model, shape and precision, exported (and quantized) once."""
    path = graph_path(fingerprint, height, width, precision)
    if path.is_file():
        return path
    source = graph_path(fingerprint, height, width, "float32")
    if not source.is_file():
        _log.info("exporting the backbone to ONNX (%dx%d, once) -> %s", height, width, source)
        export_graph(net, height, width, source)
    if precision == "int8":
        _log.info("quantizing the backbone to int8 (once) -> %s", path)
        quantize_graph(source, path)
    return path


def execution_providers(device_type: str, index: int | None = None) -> list:
    """ONNX Runtime providers for a torch device type: on CUDA, TensorRT then CUDA (from the
    onnxruntime-gpu wheel; untested here), then the CPU; an error if a GPU is asked for and
    the installed wheel has no CUDA provider."""
    import onnxruntime

    available = onnxruntime.get_available_providers()
    if device_type != "cuda":
        return ["CPUExecutionProvider"]
    if "CUDAExecutionProvider" not in available:
        raise EngineError("engine onnxruntime on CUDA needs the onnxruntime-gpu wheel (pip "
                          "install onnxruntime-gpu instead of onnxruntime), or device cpu")
    options = {"device_id": index or 0}
    gpu = [(name, options) for name in ("TensorrtExecutionProvider", "CUDAExecutionProvider")
           if name in available]
    return [*gpu, "CPUExecutionProvider"]


def gpu_capable() -> bool:
    """Whether the installed ONNX Runtime can run on a CUDA GPU."""
    import onnxruntime

    return "CUDAExecutionProvider" in onnxruntime.get_available_providers()


class OnnxForward:
    """The ONNX Runtime forward of one model and precision: a session per input shape,
    each made (and its graph prepared) on first use; safe to call from several threads."""

    def __init__(self, net, fingerprint: str, precision: str, device_type: str = "cpu",
                 device_index: int | None = None, threads: int = 0) -> None:
        check_choice("onnxruntime", precision)
        self.net, self.fingerprint, self.precision = net, fingerprint, precision
        self.providers = execution_providers(device_type, device_index)
        self.threads = threads
        self._sessions: dict[tuple[int, int], object] = {}
        self._lock = threading.Lock()

    def session(self, height: int, width: int):
        if (found := self._sessions.get((height, width))) is not None:
            return found
        with self._lock:
            if (height, width) not in self._sessions:
                import onnxruntime

                path = prepare_graph(self.net, self.fingerprint, height, width, self.precision)
                options = onnxruntime.SessionOptions()
                options.intra_op_num_threads = self.threads
                options.inter_op_num_threads = 1
                # Idle pool threads sleep instead of spinning: on a busy 2-core CPU a
                # spinning pool fights for the cores it waits on (bench/backbone_speed.py).
                options.add_session_config_entry("session.intra_op.allow_spinning", "0")
                self._sessions[(height, width)] = onnxruntime.InferenceSession(
                    str(path), options, providers=self.providers)
        return self._sessions[(height, width)]

    def __call__(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B,3,H,W) float32 pixels -> tokens (B,N,D) and CLS->patch attention (B,N)."""
        pixels = np.ascontiguousarray(pixels, dtype=np.float32)
        tokens, attention = self.session(*pixels.shape[2:]).run(None, {"pixels": pixels})
        return tokens, attention

    def provider(self) -> str:
        """The provider the sessions run on first (e.g. CPUExecutionProvider)."""
        first = self.providers[0]
        return first[0] if isinstance(first, tuple) else first


@dataclass(frozen=True)
class Fidelity:
    """The downstream probe of a reduced-precision engine against float32 torch."""

    precision: str
    top5: float      # mean share of the reference heads' top-5 patches kept, per image
    spearman: float  # lowest per-image, per-head Spearman correlation of the score maps
    min_cosine: float

    @property
    def passed(self) -> bool:
        return self.top5 >= PROBE_MIN_TOP5 and self.spearman >= PROBE_MIN_SPEARMAN

    def describe(self) -> str:
        verdict = "passed" if self.passed else "refused"
        return (f"{self.precision} probe {verdict}: top-5 {self.top5:.3f} (>= "
                f"{PROBE_MIN_TOP5}), Spearman {self.spearman:.4f} (>= {PROBE_MIN_SPEARMAN}), "
                f"token cosine >= {self.min_cosine:.4f}")


def _ranks(values: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(values, axis=-1), axis=-1).astype(np.float64)


def _spearman(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Spearman correlation of (M, N) score maps."""
    ra, rb = _ranks(a), _ranks(b)
    ra -= ra.mean(axis=-1, keepdims=True)
    rb -= rb.mean(axis=-1, keepdims=True)
    return (ra * rb).sum(-1) / np.sqrt((ra * ra).sum(-1) * (rb * rb).sum(-1))


def reference_directions(reference: np.ndarray) -> np.ndarray:
    """The first :data:`PROBE_DIRECTIONS` principal directions of ``reference``'s tokens
    (images, N, D): the reference heads beside the norm baseline."""
    flat = reference.reshape(-1, reference.shape[-1]).astype(np.float64)
    _, _, vt = np.linalg.svd(flat - flat.mean(0), full_matrices=False)
    return vt[:PROBE_DIRECTIONS]


def reference_scores(directions: np.ndarray, tokens: np.ndarray) -> np.ndarray:
    """(images, heads, N) score maps of ``tokens`` (images, N, D) under the reference heads:
    the norm baseline and ``directions`` (:func:`reference_directions`)."""
    tokens = tokens.astype(np.float64)
    return np.concatenate([np.linalg.norm(tokens, axis=-1)[:, None],
                           np.einsum("ind,hd->ihn", tokens, directions)], axis=1)


def fidelity(precision: str, reference: np.ndarray, candidate: np.ndarray) -> Fidelity:
    """How well ``candidate`` tokens (images, N, D) keep the reference heads' picks on the
    ``reference`` (float32) tokens."""
    directions = reference_directions(reference)   # one SVD for both score sets
    ref = reference_scores(directions, reference)
    cand = reference_scores(directions, candidate)
    k = min(PROBE_TOP_K, ref.shape[-1])
    top_ref = np.argsort(-ref, axis=-1)[..., :k]
    top_cand = np.argsort(-cand, axis=-1)[..., :k]
    kept = np.mean([len(set(a) & set(b)) / k for a, b in
                    zip(top_ref.reshape(-1, k), top_cand.reshape(-1, k), strict=True)])
    spearman = _spearman(ref.reshape(-1, ref.shape[-1]), cand.reshape(-1, cand.shape[-1]))
    cosine = (reference * candidate).sum(-1) / (
        np.linalg.norm(reference, axis=-1) * np.linalg.norm(candidate, axis=-1) + 1e-12)
    return Fidelity(precision, float(kept), float(spearman.min()), float(cosine.min()))


def probe_images() -> list[np.ndarray]:
    """The probe's fixed real frames (RGB, 320x240; see core/probe/SOURCE.txt)."""
    return [read_rgb(path) for path in sorted(PROBE_DIR.glob("*.jpg"))]
