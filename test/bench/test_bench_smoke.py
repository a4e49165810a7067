"""The speed benchmarks behind the README's figures still run end to end (a few seconds of
each; the figures themselves are only meaningful from full runs, and are not checked)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _run(script: str, *args: str) -> str:
    done = subprocess.run([sys.executable, str(REPO / "bench" / script), *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{script} failed:\n{done.stdout[-2000:]}{done.stderr[-2000:]}"
    return done.stdout


def test_model_workers_compares_the_plans():
    out = _run("model_workers.py", "--seconds", "0.3", "--rounds", "1")
    cores = int(re.search(r"^(\d+) cores", out, re.MULTILINE).group(1))
    rows = re.findall(r"^\s+1\s+([\d.]+)\s+([\d.]+)\s+[\d.]+\s+[\d.]+\s+(\d+) model worker",
                      out, re.MULTILINE)
    counts = [w for w in range(1, cores + 1) if cores % w == 0]
    expected = sorted(counts + [w for w in counts if w > 1])  # several: pinned, then not
    assert sorted(int(workers) for _, _, workers in rows) == expected, out
    assert all(float(rate) > 0 and float(median) > 0 for rate, median, _ in rows), out


def test_node_latency_streams_to_the_node_and_checks_every_goal():
    out = _run("node_latency.py", "--seconds", "2", "--window", "1", "--repeats", "2",
               "--large-frames-shm")
    heatmaps = re.search(r"^output rate: [\d.]+ Hz \((\d+) heatmaps\)", out, re.MULTILINE)
    assert heatmaps and int(heatmaps.group(1)) > 0, out
    assert "node stages p50 / p99" in out and "lost in transport" in out
    goals = re.findall(r"^goal (.+): (PASS|FAIL)", out, re.MULTILINE)
    assert len(goals) == 5, out


def test_replay_throughput_compares_replay_with_the_backbone_alone():
    out = _run("replay_throughput.py", "--repeats", "1")
    ratios = re.findall(r"^replay(?: \+ label scoring)? / backbone-only = ([\d.]+) \(goal",
                        out, re.MULTILINE)
    assert len(ratios) == 2 and all(0 < float(r) for r in ratios), out


def test_grasp_cost_times_every_stage():
    out = _run("grasp_cost.py", "--repeats", "3")
    names = ["heatmap", "pixel picks", "grasps 2D", "grasps 3D", "unrefined", "patch top-K"]
    stages = re.findall(rf"^  ({'|'.join(names)})\s+([\d.]+)\s+([\d.]+)$", out, re.MULTILINE)
    assert [name for name, _, _ in stages] == names, out
    assert all(float(median) > 0 for _, median, _ in stages), out
    assert re.search(r"^640x480, refine radius 0.5 cells, 5 picks 20 px apart, [1-5] with 3D",
                     out, re.MULTILINE), out
