"""The speed benchmarks behind the README's figures still run end to end (a few seconds of
each; the figures themselves are only meaningful from full runs, and are not checked)."""

from __future__ import annotations

import hashlib
import json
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
    # timed by the process's CPU time (a shared machine's other jobs do not count)
    out = _run("grasp_cost.py", "--repeats", "3", "--clock", "process")
    assert re.search(r"; 3 rounds, process clock$", out, re.MULTILINE), out
    names = ["heatmap", "pixel picks", "grasps 2D", "grasps 3D", "unrefined", "patch top-K"]
    stages = re.findall(rf"^  ({'|'.join(names)})\s+([\d.]+)\s+([\d.]+)$", out, re.MULTILINE)
    assert [name for name, _, _ in stages] == names, out
    assert all(float(median) > 0 for _, median, _ in stages), out
    assert re.search(r"^640x480, refine radius 0.5 cells, 5 picks 20 px apart, [1-5] with 3D",
                     out, re.MULTILINE), out
    checked = re.findall(r"^  (grasps 3D\+check|check)\s+([\d.]+)\s+([\d.]+)$", out, re.MULTILINE)
    assert [name for name, _, _ in checked] == ["grasps 3D+check", "check"], out
    assert re.search(r"^the check and its candidates: [+-][\d.]+ ms over today's grasps 3D",
                     out, re.MULTILINE), out


def test_grasp_success_runs_two_scenes_for_every_scorer(tmp_path):
    """Two scenes, a seeded random head: the table, the picture, the per-grasp log and the
    JSON figures the issue names, for each of the four scorers."""
    import json

    import torch

    from affordance_ros.core.embedded import HIDDEN_SIZE as dim
    from affordance_ros.core.head import Head, HeadInfo, ScoringHead, save_head

    torch.manual_seed(0)
    head = save_head(Head(ScoringHead(dim).eval(),
                          HeadInfo(backbone="embedded", feature_dim=dim, mode="full",
                                   input_size=224)), tmp_path / "head.safetensors")
    out = _run("grasp_success.py", "--scenes", "2", "--head", str(head), "--pictures", "1",
               "--output", str(tmp_path / "out"), "--json", str(tmp_path / "figures.json"))
    figures = json.loads((tmp_path / "figures.json").read_text())
    for scorer in ("head", "head-unchecked", "baseline", "centroid", "random"):
        row = figures["success"][scorer]
        assert row["n"] == 2 and 0 <= row["ci_low"] <= row["rate"] <= row["ci_high"] <= 1
        assert 0 <= row["on_part"] <= 1
    assert "| preference head |" in out and "Part check" in out
    assert "| preference head, grasps unchecked (before #25) |" in out
    assert (tmp_path / "out" / "grasps.png").stat().st_size > 0
    log = (tmp_path / "out" / "outcomes.csv").read_text().splitlines()
    assert log[0].startswith("scene,scorer,u,v") and len(log) > 8


def test_grasp_success_refuses_the_demo_seeds():
    done = subprocess.run([sys.executable, str(REPO / "bench" / "grasp_success.py"),
                           "--seed", "2026"], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "the demo bag" in done.stderr


def test_task_cost_times_each_extra_task(tiny_dinov2_dir):
    out = _run("task_cost.py", "--backbone", str(tiny_dinov2_dir), "--tasks", "2",
               "--repeats", "3")
    assert "16x16 patches of 32-d tokens; linear heads" in out, out
    rows = re.findall(r"^  torch (\d+) thread\(s\), (1 extra task \(grasp\)|2 extra tasks, per "
                      r"task)\s+median ([\d.]+)  p90 ([\d.]+)$", out, re.MULTILINE)
    assert {threads for threads, *_ in rows} >= {"1"} and len(rows) in (2, 4), out
    assert all(0 < float(median) <= float(p90) for *_, median, p90 in rows), out
    assert re.search(r"^goal per extra task <= 1.5 ms \(median, worst row\): (PASS|FAIL)", out,
                     re.MULTILINE), out


def test_task_heads_imports_collects_trains_and_evaluates_a_task(umd_dir, tmp_path):
    out = _run("task_heads.py", "--source", str(umd_dir), "--tasks", "cut", "--pairs", "10",
               "--output", str(tmp_path))
    row = re.search(r"^  cut\s+4\s+19\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s", out, re.MULTILINE)
    assert row and all(0 <= float(v) <= 1 for v in row.groups()), out
    assert re.search(r"^  cut\s+(PASS|FAIL)", out, re.MULTILINE), out
    assert (tmp_path / "tasks.safetensors").is_file() and (tmp_path / "report.json").is_file()


def test_node_lifecycle_drives_every_transition_and_measures(tiny_dinov2_dir):
    out = _run("node_lifecycle.py", "--seconds", "1", "--backbone", str(tiny_dinov2_dir))
    rss = re.search(r"^node RSS \(MB\): unconfigured \d+, active \d+, inactive \d+, "
                    r"after cleanup \d+$", out, re.MULTILINE)
    assert rss and "inactive with a 30 Hz 640x480 camera" in out, out
    goals = dict(re.findall(r"^goal (.+): (PASS|FAIL)$", out, re.MULTILINE))
    assert len(goals) == 4, out
    assert goals["no heatmap while inactive"] == "PASS" == goals["node exited after shutdown"]


def test_shipped_head_script_refuses_to_replace_a_different_head(umd_dir, tmp_path):
    """bench/shipped_head.py on few pairs: a different head file is left as it is (exit 1)
    until --replace, which writes the head with its record and note."""
    head = tmp_path / "head.safetensors"
    head.write_bytes(b"an older head")
    argv = [sys.executable, str(REPO / "bench" / "shipped_head.py"), "--pairs", "40",
            "--source", str(umd_dir), "--output", str(head), "--cache-dir",
            str(tmp_path.parent / f"{tmp_path.name}_cache")]   # the second run reuses it
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 1 and "NOT replaced" in done.stderr, done.stderr[-2000:]
    assert head.read_bytes() == b"an older head" and sorted(tmp_path.iterdir()) == [head]
    done = subprocess.run([*argv, "--replace"], cwd=REPO, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    record = json.loads(head.with_suffix(".json").read_text())
    assert record["sha256"] == hashlib.sha256(head.read_bytes()).hexdigest()
    assert record["pairs"] == 40 and "--pairs 40" in record["command"]
    assert "--replace" not in record["command"] and "--cache-dir" not in record["command"]
    assert record["sha256"] in (tmp_path / "README.md").read_text()


def test_head_cost_times_every_head_kind(tiny_dinov2_dir):
    from affordance_ros.core.head import KINDS

    out = _run("head_cost.py", "--backbone", str(tiny_dinov2_dir), "--repeats", "3",
               "--hidden", "8")
    kinds = re.findall(r"^  (\w+)\s+\d+\s+\d+\s+\d+\s+[\d.]+\s+[\d.]+  (?:ok|MISSED)$", out,
                       re.MULTILINE)
    assert sorted(set(kinds)) == sorted(KINDS), out


def test_backbone_speed_writes_every_engine_and_the_auto_choice(tmp_path):
    import json

    out = _run("backbone_speed.py", "--engines-only", "--repeats", "1", "--warmup", "0",
               "--json", str(tmp_path / "engines.json"))
    report = json.loads((tmp_path / "engines.json").read_text())
    assert set(report["engines"]) == {"torch-float32", "torch-bfloat16", "onnxruntime-float32",
                                      "onnxruntime-int8"}
    assert all({"forward_ms", "min_cosine", "top5_overlap"} <= set(row)
               for row in report["engines"].values())
    assert report["engines"]["torch-float32"]["top5_overlap"] == 1.0
    assert f"picks {report['auto']['engine']}-{report['auto']['precision']} here" in out
    assert "torch capability" in report["cpu"]
