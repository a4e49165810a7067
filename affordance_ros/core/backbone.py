"""The frozen DINOv2 backbone: loading any spec, preprocessing with its geometry, features.

Per image the backbone yields, on the patch grid: the final-layer patch tokens, the
class-to-patch attention of the last layer averaged over heads (the objectness signal of the
paper, section 3.2) and the L2 norm of each token (the DINO-norm baseline). The backbone is
never trained: eval mode, no gradients, ``torch.inference_mode``.

The forward runs as a TorchScript trace per input shape (the same ops, bit-identical
outputs): no Python between the ~250 ops of a ViT-S, and the GIL is released for the whole
forward, so the node's other threads do not stall it; ``bench/backbone_speed.py`` compares it
with the eager model. A model that cannot be traced runs eagerly, with a warning.

The ``engine`` picks where the forward runs: the torch trace, or ONNX Runtime on a graph
exported from the same feature network (:mod:`affordance_ros.core.engines`, float32 or
int8). ``auto`` with ``dtype=auto`` settles both, deterministically: bfloat16 on torch
where it is native and keeps the tokens, else int8 on ONNX Runtime where the downstream
fidelity probe passes, else float32 on torch. Either way :meth:`Backbone.forward` and
:meth:`Backbone.features` are the same, so the pipeline, the node and replay do not care.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import cv2
import numpy as np
import torch

from ..errors import AffordanceError
from . import embedded, engines
from .geometry import FrameGeometry, plan_geometry

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
_PIXEL_SCALE = (1.0 / (255.0 * IMAGENET_STD)).astype(np.float32)
_PIXEL_OFFSET = (-IMAGENET_MEAN / IMAGENET_STD).astype(np.float32)
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
#: dtype=auto picks a reduced precision only if every patch token keeps this cosine to float32.
AUTO_DTYPE_MIN_COSINE = 0.999
HUB_PROBE_TIMEOUT_S = 3.0
#: Traced forwards kept, one per (batch, channels, height, width) and dtype.
MAX_TRACES = 8
_UNTRACED = object()
_log = logging.getLogger(__name__)


class BackboneError(AffordanceError, RuntimeError):
    """A backbone that cannot be loaded or run; the message names the spec and the fix."""


@dataclass
class Features:
    """One image's backbone outputs on its patch grid (rows x cols)."""

    tokens: np.ndarray      # (rows, cols, D) float32, final layer (layer-normed)
    objectness: np.ndarray  # (rows, cols) float32, CLS->patch attention, heads averaged
    norms: np.ndarray       # (rows, cols) float32, L2 norm of each token
    geometry: FrameGeometry
    #: (rows, cols, DEPTH_WIDTH) float32 per-patch geometry from the frame's depth
    #: (:mod:`.depth_inputs`), for a depth head; None: the frame has none (or none asked)
    depth: np.ndarray | None = None

    @property
    def grid(self) -> tuple[int, int]:
        return self.tokens.shape[:2]


def resolve_device(device: str) -> torch.device:
    """``auto`` = CUDA when available; an explicit CUDA device without one is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError as exc:
        raise BackboneError(f"device {device!r} is not auto, cpu or cuda[:N]") from exc
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise BackboneError(f"device {device!r} requested but no CUDA GPU is available")
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise BackboneError(f"device {device!r}: only {torch.cuda.device_count()} GPU(s)")
    elif resolved.type != "cpu":
        raise BackboneError(f"device {device!r} is not auto, cpu or cuda[:N]")
    return resolved


def _hub_reachable() -> bool:
    """A quick TCP probe of the hub, so an offline machine fails in seconds, not minutes."""
    url = urlparse(os.environ.get("HF_ENDPOINT", "https://huggingface.co"))
    host, port = url.hostname or "huggingface.co", url.port or 443
    result: list[bool] = []

    def probe() -> None:
        try:
            with socket.create_connection((host, port), timeout=HUB_PROBE_TIMEOUT_S):
                result.append(True)
        except OSError:
            result.append(False)

    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    thread.join(HUB_PROBE_TIMEOUT_S + 0.5)
    return bool(result and result[0])


def load_model(spec: str) -> torch.nn.Module:
    """An HF DINOv2 model for ``spec``: ``embedded``, a local HF directory or a hub id."""
    from transformers import AutoModel
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    if spec == "embedded":
        try:
            source = str(embedded.prepare())
        except embedded.EmbeddedModelError as exc:
            raise BackboneError(str(exc)) from exc
        return AutoModel.from_pretrained(source, local_files_only=True)
    path = Path(spec).expanduser()
    if path.exists():
        if not path.is_dir():
            raise BackboneError(f"backbone {spec!r}: is a file, not a Hugging Face model "
                                "directory (config.json and weights)")
        if not (path / "config.json").is_file():
            raise BackboneError(f"backbone {spec!r}: directory has no config.json (HF format)")
        try:
            return AutoModel.from_pretrained(str(path), local_files_only=True)
        except (OSError, ValueError) as exc:
            raise BackboneError(f"backbone {spec!r}: cannot load: {exc}".splitlines()[0]) from exc
    try:
        return AutoModel.from_pretrained(spec, local_files_only=True)
    except (OSError, ValueError):
        pass
    hint = (f"backbone {spec!r} is not cached locally and the Hugging Face hub is unreachable; "
            f"download it on a connected machine (huggingface-cli download {spec}) and pass "
            "its directory, or use backbone 'embedded'")
    if os.environ.get("HF_HUB_OFFLINE") or not _hub_reachable():
        raise BackboneError(hint)
    try:
        return AutoModel.from_pretrained(spec)
    except (OSError, ValueError) as exc:
        raise BackboneError(f"backbone {spec!r}: {exc}".splitlines()[0]) from exc


def _query_key(layer) -> tuple[torch.nn.Module, torch.nn.Module]:
    """The last layer's query/key projections, across transformers versions."""
    attention = layer.attention
    if hasattr(attention, "q_proj"):
        return attention.q_proj, attention.k_proj
    return attention.attention.query, attention.attention.key


class _FeatureNet(torch.nn.Module):
    """The whole forward as one module, so it traces into one graph: (B,3,H,W) normalised
    pixels -> patch tokens (B,N,D) float32 and CLS->patch attention (B,N) of the last layer
    (recomputed from its normed input, captured by a hook, averaged over heads)."""

    def __init__(self, model: torch.nn.Module, num_registers: int, num_heads: int) -> None:
        super().__init__()
        self.model = model
        self.start = 1 + num_registers
        self.num_heads = num_heads
        last = model.encoder.layer[-1]
        self.query, self.key = _query_key(last)
        self._captured = threading.local()  # per thread: the node runs forwards in parallel
        last.norm1.register_forward_hook(self._capture)

    def _capture(self, _module: torch.nn.Module, _inputs: object, out: torch.Tensor) -> None:
        self._captured.normed = out

    def forward(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._captured.normed = None
        out = self.model(pixel_values=pixels).last_hidden_state
        tokens = out[:, self.start:].float()
        normed, self._captured.normed = self._captured.normed, None
        batch, seq, dim = normed.shape
        head_dim = dim // self.num_heads
        query = self.query(normed[:, :1]).view(batch, 1, self.num_heads, head_dim)
        key = self.key(normed).view(batch, seq, self.num_heads, head_dim)
        logits = torch.einsum("bqhd,bkhd->bhqk", query.float(), key.float()) / head_dim**0.5
        attention = logits.softmax(dim=-1)[:, :, 0, self.start:].mean(dim=1)
        return tokens, attention


class Backbone:
    """A frozen DINOv2 ViT with its preprocessing; call :meth:`features` on RGB frames."""

    def __init__(self, spec: str = "embedded", device: str = "auto", dtype: str = "auto",
                 mode: str = "crop", input_size: int = 224, batch_size: int = 8,
                 engine: str = "auto") -> None:
        self.spec = spec
        self.device = resolve_device(device)
        try:
            engines.check_choice(engine, dtype)
        except engines.EngineError as exc:
            raise BackboneError(f"backbone {spec!r}: {exc}") from None
        model = load_model(spec)
        config = model.config
        if getattr(config, "model_type", "") not in ("dinov2", "dinov2_with_registers"):
            raise BackboneError(f"backbone {spec!r} is a {config.model_type!r}, not a DINOv2")
        self.patch_size = int(config.patch_size)
        self.feature_dim = int(config.hidden_size)
        self.num_heads = int(config.num_attention_heads)
        self.num_registers = int(getattr(config, "num_register_tokens", 0) or 0)
        self.mode = mode
        self.input_size = int(input_size)
        try:
            plan_geometry(self.input_size, self.input_size, mode, self.input_size,
                          self.patch_size)
        except ValueError as exc:
            raise BackboneError(f"backbone {spec!r}: {exc}") from exc
        self.batch_size = batch_size
        model.requires_grad_(False)
        self.model = model.eval().to(self.device)
        self._net = _FeatureNet(self.model, self.num_registers, self.num_heads)
        self._traces: dict[tuple, torch.jit.ScriptModule | None] = {}
        self._trace_lock = threading.Lock()  # one trace per shape, whichever thread asks
        #: The int8 probe's figures when it was run (engine/dtype auto), else None.
        self.probe: engines.Fidelity | None = None
        self._model_fingerprint: str | None = None  # the ONNX graphs' cache key, when needed
        self._onnx: engines.OnnxForward | None = None
        self._onnx_runners: dict[str, engines.OnnxForward] = {}  # the probe's is reused
        self.engine_name, self.dtype_name = self._choose_engine(engine, dtype)
        if self.engine_name == "onnxruntime":
            self._onnx = self._onnx_forward(self.dtype_name)
        self.dtype = DTYPES.get(self.dtype_name, torch.float32)
        self.model.to(self.dtype)

    # -- preprocessing ---------------------------------------------------------------------
    def geometry(self, height: int, width: int) -> FrameGeometry:
        return plan_geometry(height, width, self.mode, self.input_size, self.patch_size)

    def preprocess(self, rgb: np.ndarray) -> tuple[np.ndarray, FrameGeometry]:
        """Resize (and crop) an HxWx3 uint8 RGB frame; return CHW float32 and its geometry."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected HxWx3 uint8 RGB, got {rgb.shape} {rgb.dtype}")
        geo = self.geometry(rgb.shape[0], rgb.shape[1])
        new_h, new_w = geo.resized_size
        shrink = new_h * new_w < rgb.shape[0] * rgb.shape[1]
        if shrink:
            rgb = _box_preshrink(rgb, new_h, new_w)
        resized = cv2.resize(rgb, (new_w, new_h),
                             interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
        crop = resized[geo.offset_y:geo.offset_y + geo.input_height,
                       geo.offset_x:geo.offset_x + geo.input_width]
        # (x / 255 - mean) / std as one multiply-add per channel, written straight into CHW.
        pixels = np.empty((3, geo.input_height, geo.input_width), np.float32)
        for channel in range(3):
            np.multiply(crop[..., channel], _PIXEL_SCALE[channel], out=pixels[channel],
                        dtype=np.float32)
            pixels[channel] += _PIXEL_OFFSET[channel]
        return pixels, geo

    # -- inference -------------------------------------------------------------------------
    @torch.inference_mode()
    def forward(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,3,H,W) normalised pixels -> patch tokens (B,N,D) and CLS->patch attention (B,N),
        through the trace for this shape (traced on first use), or ONNX Runtime's session."""
        if self._onnx is not None:
            tokens, attention = self._onnx(pixels.cpu().numpy())
            return torch.from_numpy(tokens), torch.from_numpy(attention)
        pixels = pixels.to(self.device, self.dtype)
        key = (*pixels.shape, self.dtype)
        if (traced := self._traces.get(key, _UNTRACED)) is _UNTRACED:
            with self._trace_lock:
                if (traced := self._traces.get(key, _UNTRACED)) is _UNTRACED:
                    if len(self._traces) >= MAX_TRACES:
                        del self._traces[next(iter(self._traces))]
                    traced = self._traces[key] = self._trace(pixels)
        return (traced or self._net)(pixels)

    def _trace(self, pixels: torch.Tensor) -> torch.jit.ScriptModule | None:
        """A trace of the forward for this input shape, or None (run eagerly) if the model
        does not trace. Its warnings are expected: the graph is only ever run on the shape
        it was traced for, and ``torch.jit.trace`` is deprecated in favour of
        ``torch.compile``, which needs a C++ compiler and a long first build for a forward
        that was no faster on the CPU."""
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return torch.jit.trace(self._net, pixels, check_trace=False)
        except Exception as exc:  # any tracing failure: fall back, never fail the frame
            _log.warning("backbone %s: cannot trace the forward (%s: %s); running it eagerly",
                         self.spec, type(exc).__name__, str(exc).splitlines()[0][:200])
            return None

    def features(self, images: Sequence[np.ndarray]) -> list[Features]:
        """Features for RGB frames (any sizes), batched ``batch_size`` at a time."""
        results: list[Features] = []
        for first in range(0, len(images), self.batch_size):
            prepared = [self.preprocess(img) for img in images[first:first + self.batch_size]]
            batch = torch.from_numpy(np.stack([p for p, _ in prepared]))
            tokens, attention = self.forward(batch)
            tokens_np = tokens.cpu().numpy()
            attention_np = attention.cpu().numpy()
            for i, (_, geo) in enumerate(prepared):
                rows, cols = geo.grid
                grid_tokens = tokens_np[i].reshape(rows, cols, -1)
                results.append(Features(
                    tokens=grid_tokens,
                    objectness=attention_np[i].reshape(rows, cols),
                    norms=np.linalg.norm(grid_tokens, axis=-1).astype(np.float32),
                    geometry=geo,
                ))
        return results

    def describe(self) -> str:
        engine = self.engine_name
        if self._onnx is not None:
            engine += f" on {self._onnx.provider()}"
        probe = f"; {self.probe.describe()}" if self.probe else ""
        return (f"{self.spec} (D={self.feature_dim}, {self.mode} {self.input_size}px, "
                f"{self.device}, {engine} {self.dtype_name}{probe})")

    def prepare_engine(self, precision: str) -> Path:
        """Export (and quantize) the ONNX graph for this input size now, as first use would;
        its path."""
        return engines.prepare_graph(self._net, self._fingerprint(), self.input_size,
                                     self.input_size, precision)

    # -- engine and dtype ------------------------------------------------------------------
    def _fingerprint(self) -> str:
        if self._model_fingerprint is None:
            self._model_fingerprint = engines.model_fingerprint(self.model)
        return self._model_fingerprint

    def _onnx_forward(self, precision: str) -> engines.OnnxForward:
        if precision not in self._onnx_runners:
            try:
                self._onnx_runners[precision] = engines.OnnxForward(
                    self._net, self._fingerprint(), precision, self.device.type,
                    self.device.index, torch.get_num_threads())
            except engines.EngineError as exc:
                raise BackboneError(f"backbone {self.spec!r}: {exc}") from None
        return self._onnx_runners[precision]

    def _choose_engine(self, engine: str, dtype: str) -> tuple[str, str]:
        """Resolve ``auto``s (the model is float32 here). An explicit dtype keeps today's
        torch forward unless it is int8; ``dtype=auto``: bfloat16 on torch where it is
        native and keeps the tokens (:meth:`_choose_dtype`), else int8 on ONNX Runtime
        where :meth:`probe_int8` passes, else float32 (on torch unless onnxruntime was
        asked for: ONNX Runtime's float32 is no faster). ONNX Runtime is only a candidate
        where it runs on this device. Deterministic: no timing enters the decision."""
        if dtype != "auto":
            return engines.engine_for(engine, dtype), dtype
        if engine != "onnxruntime" and self._choose_dtype("auto") == "bfloat16":
            return "torch", "bfloat16"
        onnx_here = self.device.type == "cpu" or engines.gpu_capable()
        if engine == "torch" or (engine == "auto" and not onnx_here):
            return "torch", "float32"
        self.probe = self.probe_int8()
        if self.probe.passed:
            return "onnxruntime", "int8"
        return ("torch" if engine == "auto" else "onnxruntime"), "float32"

    def probe_int8(self) -> engines.Fidelity:
        """The downstream fidelity of the int8 graph against the float32 torch forward on
        the fixed probe images (see :mod:`affordance_ros.core.engines`)."""
        frames = [self.preprocess(rgb)[0] for rgb in engines.probe_images()]
        pixels = np.stack(frames)
        with torch.inference_mode():  # eagerly: traces are made once the engine is settled
            reference = self._net(torch.from_numpy(pixels).to(self.device))[0].cpu().numpy()
        candidate = self._onnx_forward("int8")(pixels)[0]
        result = engines.fidelity("int8", reference, candidate)
        _log.info("backbone %s: %s", self.spec, result.describe())
        return result

    def _choose_dtype(self, dtype: str) -> str:
        """Resolve ``auto``: bfloat16 only on hardware with native bf16 (CUDA, or a CPU with
        AVX512-BF16/AMX, where bench/backbone_speed.py measured it 1.6-3.8x faster) and only if
        every patch token of a fixed probe image keeps ``AUTO_DTYPE_MIN_COSINE`` to float32.
        Deterministic: no timing enters the decision."""
        candidate = candidate_dtype(dtype, self.device)
        if dtype != "auto" or candidate != "bfloat16":
            return candidate
        probe = torch.from_numpy(self.preprocess(_probe_image())[0][None])
        with torch.inference_mode():  # eagerly: traces are made once the dtype is settled
            self.model.float()
            ref, _ = self._net(probe)
            self.model.to(torch.bfloat16)
            low, _ = self._net(probe.to(torch.bfloat16))
            self.model.float()
        cosine = torch.nn.functional.cosine_similarity(ref[0], low[0], dim=-1).min().item()
        return "bfloat16" if cosine >= AUTO_DTYPE_MIN_COSINE else "float32"


def candidate_dtype(dtype: str, device: torch.device, engine: str = "auto") -> str:
    """What ``dtype`` resolves to before the probes of ``auto``: an explicit dtype as it is,
    ``auto`` bfloat16 where ``device`` computes it natively (and the engine may be torch),
    else float32 (int8 runs on as many cores as float32). The node plans its workers from
    this, before any torch work."""
    try:
        engines.check_choice(engine, dtype)
    except engines.EngineError as exc:
        raise BackboneError(str(exc)) from None
    if dtype == "auto":
        native = engine != "onnxruntime" and native_bfloat16(device)
        return "bfloat16" if native else "float32"
    return dtype


def _box_preshrink(rgb: np.ndarray, new_h: int, new_w: int) -> np.ndarray:
    """Shrink by the largest integer factor k that divides both sides and stays at or above
    the target size: OpenCV's INTER_AREA has a fast path for integer factors, so a 640x480
    camera frame is box-filtered to 320x240 first and the final area resize has a quarter of
    the pixels (2.4x faster here). Pixel-centre geometry composes exactly, so FrameGeometry
    is unchanged; frames with no such k (odd sizes, small images) are left alone."""
    height, width = rgb.shape[:2]
    k = min(height // new_h, width // new_w)
    while k > 1 and (height % k or width % k):
        k -= 1
    if k < 2:
        return rgb
    return cv2.resize(rgb, (width // k, height // k), interpolation=cv2.INTER_AREA)


def native_bfloat16(device: torch.device) -> bool:
    """Whether ``device`` computes in bfloat16 natively (CUDA with bf16, or a CPU with
    AVX512-BF16/AMX): where ``dtype=auto`` may pick it."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return "AVX512" in torch.backends.cpu.get_cpu_capability().upper() and _cpu_has_bf16()


def _cpu_has_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def _probe_image() -> np.ndarray:
    """A deterministic textured frame for the dtype probe (no data files needed)."""
    yy, xx = np.mgrid[0:240, 0:320].astype(np.float32)
    rgb = np.stack([np.sin(xx / 9) * 120 + 128, np.cos(yy / 7) * 120 + 128,
                    ((xx + yy) % 64) * 4], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8)
