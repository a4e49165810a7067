"""Backbone forward time per engine, reduced-precision fidelity and the pipeline's overhead.

Engines first: for the embedded ViT-S/14 at 224 on one 640x480 frame, every engine and
precision this machine can run (torch float32/bfloat16, onnxruntime float32/int8), timed in
interleaved rounds in one process (each round runs every engine once, so all see the same
load), with each one's worst token cosine to torch float32 and the fidelity probe's top-5
agreement and Spearman (:mod:`affordance_ros.core.engines`) on the frame and the probe
images; then what ``engine=auto dtype=auto`` picks here. ``--json OUT`` writes
``engines.<engine>-<precision>.{forward_ms, min_cosine, top5_overlap, spearman}``,
``auto.{engine, precision}`` and ``cpu``; ``--engines-only`` stops there.

Then, as before:

For one 640x480 frame (skimage's coffee photo resized, or --image): the median backbone
forward (after warm-up) of the embedded ViT-S/14 and of a random dinov2-base-sized model
(built here, nothing downloaded) in float32 and bfloat16; per-token cosine of bfloat16 to
float32; what ``dtype=auto`` picks; and the time the pipeline spends around the backbone
(preprocess + head + refined heatmap + pixel picks + grasps + overlay), against the goal of
<= 10% of the backbone; also without the overlay, which the node computes only while
someone subscribes to it.

Run: ``python bench/backbone_speed.py`` (a few minutes on two busy cores), or
``python bench/backbone_speed.py --engines-only --repeats 20 --json engines.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

from affordance_ros.core import engines, grasps
from affordance_ros.core.backbone import AUTO_DTYPE_MIN_COSINE, Backbone, _cpu_has_bf16
from affordance_ros.core.draw import overlay as draw_overlay
from affordance_ros.core.geometry import Intrinsics
from affordance_ros.core.head import Head, HeadInfo, ScoringHead
from affordance_ros.core.images import read_rgb
from affordance_ros.core.picks import pixel_picks
from affordance_ros.core.pipeline import Pipeline, PipelineSettings
from affordance_ros.core.refine import refined_heatmap

OVERHEAD_GOAL = 0.10
BASE_SIZE = dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12,
                 intermediate_size=3072, patch_size=14, image_size=518)


def median_ms(run: Callable[[], object], repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def frame(path: Path | None) -> np.ndarray:
    if path is not None:
        rgb = read_rgb(path)
    else:
        from skimage import data

        rgb = data.coffee()
    return cv2.resize(rgb, (640, 480), interpolation=cv2.INTER_AREA)


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def forward_row(name: str, spec: str, input_size: int, rgb: np.ndarray, args) -> dict:
    """Median forward ms in both dtypes and the bf16-vs-fp32 per-token cosine."""
    row: dict = {"model": name, "input": input_size}
    tokens = {}
    for dtype in ("float32", "bfloat16"):
        bb = Backbone(spec, device="cpu", dtype=dtype, mode="full", input_size=input_size)
        pixels = torch.from_numpy(bb.preprocess(rgb)[0][None])
        repeats = max(3, args.repeats // (2 if input_size > 224 else 1))
        row[dtype] = median_ms(lambda bb=bb, px=pixels: bb.forward(px), repeats, args.warmup)
        tokens[dtype] = bb.forward(pixels)[0][0]
        row["tokens"] = tokens[dtype].shape[0]
        del bb
    cosine = torch.nn.functional.cosine_similarity(tokens["float32"], tokens["bfloat16"], dim=-1)
    row["cos_min"], row["cos_mean"] = cosine.min().item(), cosine.mean().item()
    return row


ENGINE_RUNS = (("torch", "float32"), ("torch", "bfloat16"), ("onnxruntime", "float32"),
               ("onnxruntime", "int8"))


def engine_rows(rgb: np.ndarray, args) -> dict[str, dict]:
    """Per engine-precision: median forward ms over interleaved rounds, worst token cosine
    to torch float32 and the probe's top-5 agreement and Spearman (frame + probe images)."""
    built = {f"{e}-{p}": Backbone("embedded", device="cpu", dtype=p, mode="full",
                                  input_size=224, engine=e) for e, p in ENGINE_RUNS}
    pixels = torch.from_numpy(built["torch-float32"].preprocess(rgb)[0][None])
    images = [rgb, *engines.probe_images()]
    batch = torch.from_numpy(np.stack([built["torch-float32"].preprocess(i)[0] for i in images]))
    times: dict[str, list[float]] = {name: [] for name in built}
    for round_ in range(args.warmup + args.repeats):
        for name, bb in built.items():
            start = time.perf_counter()
            bb.forward(pixels)
            if round_ >= args.warmup:
                times[name].append(1000 * (time.perf_counter() - start))
    reference = built["torch-float32"].forward(batch)[0].numpy()
    rows = {}
    for name, bb in built.items():
        fid = engines.fidelity(bb.dtype_name, reference, bb.forward(batch)[0].numpy())
        rows[name] = {"forward_ms": statistics.median(times[name]),
                      "forward_min_ms": min(times[name]), "min_cosine": fid.min_cosine,
                      "top5_overlap": fid.top5, "spearman": fid.spearman}
    return rows


class StageTimer:
    """Calls a stage and, unless warming up, appends its ms to ``times[stage]``."""

    def __init__(self, times: dict[str, list[float]], keep: bool) -> None:
        self.times, self.keep = times, keep

    def __call__(self, stage: str, run: Callable[[], object]):
        start = time.perf_counter()
        out = run()
        if self.keep:
            self.times.setdefault(stage, []).append(1000 * (time.perf_counter() - start))
        return out


def overhead_rows(rgb: np.ndarray, args) -> list[dict]:
    """Per-stage ms of everything the pipeline does besides the backbone forward, measured
    frame by frame in the pipeline's own order (small torch ops right after a forward, as in
    ``process``), with that frame's backbone time for the share."""
    rows = []
    depth = np.full(rgb.shape[:2], 1.2, np.float32)
    intrinsics = Intrinsics(525.0, 525.0, 319.5, 239.5)
    radius = {} if args.refine_radius is None else {"refine_radius": args.refine_radius}
    settings = PipelineSettings.from_settings({"top_k": 5, "min_separation": 20.0, **radius})
    for mode, dtype in (("full", "float32"), ("full", "bfloat16"), ("crop", "bfloat16")):
        bb = Backbone("embedded", device="cpu", dtype=dtype, mode=mode, input_size=224)
        torch.manual_seed(0)
        info = HeadInfo("embedded", bb.feature_dim, mode=mode, input_size=224)
        pipeline = Pipeline(bb, Head(ScoringHead(bb.feature_dim).eval(), info), settings)
        times: dict[str, list[float]] = {}
        # Frames take turns: the stages one by one, Pipeline.finish as a whole, finish
        # without the overlay; each right after that frame's backbone call, as in
        # process.
        for i in range(3 * (args.warmup + args.repeats)):
            timed = StageTimer(times, keep=i >= 3 * args.warmup)
            timed("preprocess", lambda bb=bb: bb.preprocess(rgb))
            feats = timed("features", lambda bb=bb: bb.features([rgb])[0])
            if i % 3:
                overlay = i % 3 == 1
                timed("finish" if overlay else "finish, no overlay",
                      lambda p=pipeline, f=feats, o=overlay: p.finish(
                          rgb, f, p.score(f), depth, intrinsics, want_overlay=o))
                continue
            geo, c = feats.geometry, settings.grasp
            scores = timed("head", lambda p=pipeline, f=feats: p.head.score(f.tokens))
            heat = timed("heatmap", lambda s=scores, g=geo, c=c: refined_heatmap(
                s, rgb, g, c.refine_radius))
            picks = timed("picks", lambda h=heat, s=scores, g=geo: pixel_picks(
                h, s, g, 5, 20.0))
            found = timed("grasps", lambda h=heat, p=picks, g=geo, c=c: grasps.propose(
                h, p, g, depth, intrinsics, gripper_max_width=c.gripper_max_width,
                margin=c.grasp_margin))
            timed("overlay", lambda h=heat, f=found: draw_overlay(rgb, h, grasps=f))
        row = {"mode": mode, "dtype": dtype, **{k: statistics.median(v) for k, v in times.items()}}
        row["total"] = row["preprocess"] + row["finish"]
        row["bare"] = row["preprocess"] + row["finish, no overlay"]
        row["forward"] = statistics.median(
            f - p for f, p in zip(times["features"], times["preprocess"], strict=True))
        rows.append(row)
        del bb, pipeline
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10, help="timed runs per figure")
    parser.add_argument("--warmup", type=int, default=3, help="untimed runs first")
    parser.add_argument("--image", type=Path, help="image file (default: skimage coffee)")
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--refine-radius", type=float, metavar="CELLS",
                        help="the pipeline's refine_radius (default: the configured one)")
    parser.add_argument("--json", type=Path, metavar="OUT", help="write the engines' figures")
    parser.add_argument("--engines-only", action="store_true",
                        help="only the engines' table (and --json)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rgb = frame(args.image)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"affordance bench: {rgb.shape[1]}x{rgb.shape[0]} frame, {cpu_name()}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"load average {load:.1f} at start")

    capability = torch.backends.cpu.get_cpu_capability()
    cpu = (f"{cpu_name()}, torch capability {capability}, avx512_bf16/amx_bf16 in "
           f"/proc/cpuinfo: {'yes' if _cpu_has_bf16() else 'no'}")
    rows = engine_rows(rgb, args)
    base = rows["torch-float32"]["forward_ms"]
    print(f"\nengines, embedded ViT-S/14 full 224 ({cpu}); forward ms median of {args.repeats} "
          f"interleaved rounds after {args.warmup}; cosine, top-5 and Spearman against torch "
          f"float32 on the frame and the {len(engines.probe_images())} probe images")
    print(f"{'engine-precision':22} {'forward':>8} {'min':>7} {'speed-up':>8} {'cos min':>8} "
          f"{'top-5':>6} {'Spearman':>8}")
    for name, r in rows.items():
        print(f"{name:22} {r['forward_ms']:>8.1f} {r['forward_min_ms']:>7.1f} "
              f"{base / r['forward_ms']:>7.2f}x {r['min_cosine']:>8.5f} "
              f"{r['top5_overlap']:>6.3f} {r['spearman']:>8.4f}")
    auto = Backbone("embedded", device="cpu", dtype="auto", mode="full", input_size=224,
                    engine="auto")
    picked = f"{auto.engine_name}-{auto.dtype_name}"
    print(f"engine=auto dtype=auto picks {picked} here"
          + (f" ({auto.probe.describe()})" if auto.probe else "")
          + (f": {base / rows[picked]['forward_ms']:.2f}x torch float32's forward in this run"
             if picked in rows else ""))
    if args.json:
        report = {"engines": rows, "auto": {"engine": auto.engine_name,
                                            "precision": auto.dtype_name,
                                            "probe": auto.probe and auto.probe.__dict__},
                  "cpu": cpu, "load_average_at_start": load, "repeats": args.repeats}
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"figures -> {args.json}")
    del auto
    if args.engines_only:
        return

    rows = [forward_row("embedded ViT-S/14 (D=384)", "embedded", 224, rgb, args),
            forward_row("embedded ViT-S/14 (D=384)", "embedded", 448, rgb, args)]
    with tempfile.TemporaryDirectory() as tmp:
        from transformers import Dinov2Config, Dinov2Model

        torch.manual_seed(0)
        Dinov2Model(Dinov2Config(**BASE_SIZE)).eval().save_pretrained(tmp)
        rows.append(forward_row("random dinov2-base size (D=768)", tmp, 224, rgb, args))

    print(f"\nbackbone forward, ms (median of {args.repeats} after {args.warmup} warm-up; "
          f"448 rows median of {max(3, args.repeats // 2)}); cosine = bf16 vs fp32 per token")
    print(f"{'model':34} {'input':>5} {'tokens':>6} {'float32':>8} {'bfloat16':>8} "
          f"{'bf16 x':>6} {'cos min':>8} {'cos mean':>8}")
    for r in rows:
        print(f"{r['model']:34} {r['input']:>5} {r['tokens']:>6} {r['float32']:>8.1f} "
              f"{r['bfloat16']:>8.1f} {r['float32'] / r['bfloat16']:>6.2f} "
              f"{r['cos_min']:>8.5f} {r['cos_mean']:>8.5f}")

    auto = Backbone("embedded", device="cpu", dtype="auto", mode="full", input_size=224,
                    engine="torch")
    print(f"\ndtype=auto: CPU capability {capability}, avx512_bf16/amx_bf16 in /proc/cpuinfo: "
          f"{'yes' if _cpu_has_bf16() else 'no'}; the probe needs every token's cosine >= "
          f"{AUTO_DTYPE_MIN_COSINE} -> embedded picks {auto.dtype_name} here")
    del auto

    refine = "configured" if args.refine_radius is None else f"{args.refine_radius:g} cells"
    print(f"\npipeline overhead per frame besides the backbone, ms (embedded 224, linear head, "
          f"heatmap refined ({refine}), top-5 pixel picks 20 px apart, their 3D grasps and "
          f"points on a flat depth frame, overlay with the grasps; median of {args.repeats} "
          f"frames per column after {args.warmup}, timed in pipeline order)")
    stages = ("preprocess", "head", "heatmap", "picks", "grasps", "overlay")
    print(f"{'mode':5} {'dtype':9} " + " ".join(f"{s:>10}" for s in stages)
          + f" {'total':>7} {'forward':>8} {'share':>6} {'no overlay':>11}")
    for r in overhead_rows(rgb, args):
        share, bare = r["total"] / r["forward"], r["bare"] / r["forward"]
        verdict = "ok" if share <= OVERHEAD_GOAL else "MISSED"
        print(f"{r['mode']:5} {r['dtype']:9} " + " ".join(f"{r[s]:>10.2f}" for s in stages)
              + f" {r['total']:>7.2f} {r['forward']:>8.1f} {100 * share:>5.1f}% {verdict}"
              + f" {r['bare']:>5.2f} {100 * bare:>4.1f}%")
    print(f"(total = preprocess + Pipeline.finish; no overlay = preprocess + finish without "
          f"it; forward = the same frames' backbone call less preprocess; share = total / "
          f"forward, goal <= {100 * OVERHEAD_GOAL:.0f}%)")

if __name__ == "__main__":
    main()
