"""What a replay did: one record per frame, and the report made of them (Markdown and JSON)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..core import atomic
from ..learn import metrics


@dataclass(frozen=True)
class ReplayTopics:
    """Which input topics play which role."""

    image: str
    compressed: bool = False
    depth: str | None = None
    camera_info: str | None = None
    labels: str | None = None


@dataclass
class FrameRecord:
    """One replayed frame: when, how long each stage took (ms), what it found."""

    index: int
    stamp: float
    timings_ms: dict[str, float]
    best_uv: tuple[int, int] | None
    depth_used: bool
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)
    grasp: dict[str, float] = field(default_factory=dict)  # the best grasp against the
    #                                                        frame's parts, when they are known
    grasps_3d: int = 0     # the frame's picks with a 3D grasp (with depth)
    grasps_free: int = 0   # of those, the ones free of the observed depth (on ~/grasps)


@dataclass
class ReplayResult:
    """What a replay did; ``summary()`` is the JSON report."""

    input: str
    output: str
    topics: ReplayTopics
    backbone: str
    scorer: str
    frames: list[FrameRecord] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    interrupted: bool = False
    wall_s: float = 0.0

    def metric_means(self) -> dict[str, dict[str, float | None]]:
        """Per scorer, each metric averaged over the labelled frames (None if undefined)."""
        out: dict[str, dict[str, float | None]] = {}
        scorers = dict.fromkeys(scorer for f in self.frames for scorer in f.metrics)
        for scorer in scorers:  # baseline, head, then each other task ("task cut")
            rows = [f.metrics[scorer] for f in self.frames if scorer in f.metrics]
            out[scorer] = _means(rows, rows[0])
        return out

    def grasp_means(self) -> dict[str, float | None] | None:
        """Each grasp metric averaged over the frames scored against part geometry (the
        checks of the part, over the frames whose best grasp is on one); None without."""
        rows = [f.grasp for f in self.frames if f.grasp]
        return _means(rows, metrics.GRASP_METRICS) if rows else None

    def collision_free(self) -> float | None:
        """The share of the 3D grasps, over the frames with depth, that the check against
        the depth found free (those ``~/grasps`` carries); None without any."""
        total = sum(f.grasps_3d for f in self.frames)
        return sum(f.grasps_free for f in self.frames) / total if total else None

    def grasp_summary(self) -> dict[str, float | None] | None:
        """The grasp metrics (:meth:`grasp_means`) and ``collision_free``, where defined."""
        means, free = self.grasp_means(), self.collision_free()
        if free is None:
            return means
        return {**(means or {}), "collision_free": free}

    def timing_stats(self) -> dict[str, dict[str, float]]:
        stages = sorted({k for f in self.frames for k in f.timings_ms})
        stats = {}
        for stage in [*stages, "total"]:
            values = np.array([f.timings_ms.get(stage, 0.0) if stage != "total"
                               else sum(f.timings_ms.values()) for f in self.frames])
            if values.size:
                stats[stage] = {"mean": float(values.mean()),
                                "p50": float(np.percentile(values, 50)),
                                "p90": float(np.percentile(values, 90)),
                                "max": float(values.max())}
        return stats

    def fps(self) -> float:
        return len(self.frames) / self.wall_s if self.wall_s > 0 else float("nan")

    def summary(self) -> dict:
        """The JSON report; undefined values (a frame's metrics, fps) are None, so it stays
        valid JSON."""
        return metrics.json_ready({
            "input": self.input, "output": self.output, "topics": asdict(self.topics),
            "backbone": self.backbone, "scorer": self.scorer,
            "frames": len(self.frames), "rejected": self.rejected,
            "interrupted": self.interrupted, "wall_s": self.wall_s, "fps": self.fps(),
            "output_counts": self.counts, "timing_ms": self.timing_stats(),
            "metrics": self.metric_means(), "grasps": self.grasp_summary(),
            "per_frame": [asdict(f) for f in self.frames]})

    def markdown(self) -> str:
        lines = [f"# Replay of `{self.input}`", "",
                 f"- output bag: `{self.output}`" + (" (interrupted: partial)"
                                                      if self.interrupted else ""),
                 f"- image topic: `{self.topics.image}`"
                 + (f", depth `{self.topics.depth}`" if self.topics.depth else "")
                 + (f", labels `{self.topics.labels}`" if self.topics.labels else ""),
                 f"- backbone: {self.backbone}; scorer: {self.scorer}",
                 f"- frames: {len(self.frames)} in {self.wall_s:.2f} s ({self.fps():.2f} fps)"
                 + (f"; rejected {len(self.rejected)}" if self.rejected else ""), ""]
        if (free := self.collision_free()) is not None:
            lines[-1:-1] = [f"- 3D grasps free of the depth (on `~/grasps`): {free:.3f}"]
        means = self.metric_means()
        if means:
            lines += ["## Against the ground-truth graspable masks", "",
                      "Patch labels: a patch is graspable when >= 30% of its pixels are in the "
                      "mask. Score gap on per-frame min-max normalised scores.", "",
                      "| scorer | top-5 precision | top-10 precision | score gap | AUROC |",
                      "|---|---|---|---|---|"]
            names = {"baseline": "DINO-norm baseline", "head": self.scorer}
            for scorer, row in means.items():
                cells = " | ".join(metrics.format_metric(row[m])
                                   for m in ("top5", "top10", "score_gap", "auroc"))
                lines.append(f"| {names.get(scorer, scorer)} | {cells} |")
            lines.append("")
        grasp = self.grasp_means()
        if grasp:
            lines += ["## Grasps against the part geometry", "",
                      f"The best grasp of each of {grasp['n_frames']} frames with depth: on a "
                      "graspable part (within 1 cm of its surface); of those on one, closing "
                      "axis within 30 deg of perpendicular to the part's axis, width between "
                      "its diameter and the gripper's opening, approach within 30 deg of its "
                      "inward surface normal.", "",
                      "| top-1 on part | axis ok | width ok | approach ok |", "|---|---|---|---|",
                      "| " + " | ".join(metrics.format_metric(grasp[m])
                                        for m in metrics.GRASP_METRICS) + " |", ""]
        stats = self.timing_stats()
        if stats:
            lines += ["## Timing (ms per frame)", "", "| stage | mean | p50 | p90 | max |",
                      "|---|---|---|---|---|"]
            lines += [f"| {stage} | {s['mean']:.1f} | {s['p50']:.1f} | {s['p90']:.1f} | "
                      f"{s['max']:.1f} |" for stage, s in stats.items()]
            stages = [k for k in stats if k != "total"]
            lines += ["", "## Per frame", "",
                      "| frame | stamp (s) | " + " | ".join(stages) + " | total | best (u,v) |",
                      "|---" * (len(stages) + 4) + "|"]
            for f in self.frames:
                cells = " | ".join(f"{f.timings_ms.get(s, 0.0):.1f}" for s in stages)
                lines.append(f"| {f.index} | {f.stamp:.3f} | {cells} | "
                             f"{sum(f.timings_ms.values()):.1f} | {f.best_uv} |")
        if self.rejected:
            lines += ["", "## Rejected frames", ""] + [f"- {r}" for r in self.rejected]
        return "\n".join(lines) + "\n"


def _means(rows: list[dict[str, float]], names: Iterable[str]) -> dict[str, float | None]:
    """Each of ``names`` averaged over ``rows``, NaNs left out (None where every row's is
    NaN), and ``n_frames``: how many rows."""
    out: dict[str, float | None] = {
        name: metrics.finite_or_none(np.nanmean([r[name] for r in rows]))
        if any(np.isfinite(r[name]) for r in rows) else None for name in names}
    out["n_frames"] = len(rows)
    return out


def write_report(result: ReplayResult, markdown: str | Path | None = None,
                 json_path: str | Path | None = None) -> None:
    """The replay report as Markdown and / or JSON (strict: no NaN tokens), each written
    atomically."""
    for path, text in ((markdown, result.markdown()),
                       (json_path, json.dumps(result.summary(), indent=2, allow_nan=False)
                        + "\n")):
        if path is not None:
            atomic.write_text(path, text)
