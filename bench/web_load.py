"""Web collector under load: simulated raters answering at once over HTTP on 127.0.0.1.

Starts ``affordance serve`` as its own process (as in use) on rendered tabletop scenes
(``demo.make_scene_data``, in a temporary directory) with the embedded backbone and the
active sampler, then runs ``--raters`` raters for ``--seconds``. Each rater, with its own
HTTP connection, waits a think time (uniform in 0.5x-1.5x ``--think``), answers its current
pair (1 or 2, a skip now and then) and waits for the reply, which carries the next pair:
the time from sending the answer to that reply is the "answer -> next pair" latency (the
row written and fsynced, the online head updated, the next pair drawn). A share of the
answers is sent twice at once, as a double click or a browser retry would.

Then the server is stopped and the CSV is checked: every acknowledged answer is there
exactly once (rows = acknowledged answers per rater, no duplicate (rater, query_index)).
Goal: p99 under 100 ms. Every request goes to 127.0.0.1 only, and the run stops by itself.

Run: ``python bench/web_load.py [--raters 20] [--seconds 30] [--think 0.5]``.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import random
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from affordance_ros.learn.csvfiles import read_preferences
from affordance_ros.learn.datadir import DataDir
from affordance_ros.synthetic.demo import make_scene_data

REPO = Path(__file__).resolve().parents[1]
GOAL_P99_MS = 100.0
START_TIMEOUT_S = 300


def start_server(data: DataDir, raters: list[str], cache_dir: Path, backbone: str
                 ) -> tuple[subprocess.Popen, dict[str, str]]:
    """``affordance serve`` on a free loopback port; (process, rater -> URL)."""
    command = [sys.executable, "-m", "affordance_ros.cli", "serve", str(data.root),
               "--raters", ",".join(raters), "--port", "0", "--backbone", backbone,
               "--cache-dir", str(cache_dir)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                               text=True, env=env)
    urls: dict[str, str] = {}
    deadline = time.monotonic() + START_TIMEOUT_S
    while len(urls) < len(raters) and time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        match = re.match(r"^(\S+): (http://127\.0\.0\.1:\d+/#\S+)$", line.strip())
        if match:
            urls[match.group(1)] = match.group(2)
    if len(urls) < len(raters):
        process.kill()
        raise SystemExit(f"affordance serve did not start (exit {process.wait()})")
    return process, urls


async def rater(url: str, until: float, think: float, twice: float, skip: float,
                seed: int, latencies: list[float], stats: dict) -> set[str]:
    """One rater's loop until ``until``; returns the ids of the pairs it answered 1 or 2
    and got acknowledged."""
    base, token = url.split("/#")
    rng = random.Random(seed)
    acked: set[str] = set()
    async with httpx.AsyncClient(base_url=base, timeout=30,
                                 headers={"Authorization": f"Bearer {token}"}) as client:
        state = (await client.get("/api/state")).json()
        while state["pair"] is not None and time.monotonic() < until:
            await asyncio.sleep(think * rng.uniform(0.5, 1.5))
            value = "skip" if rng.random() < skip else rng.choice(["1", "2"])
            body = {"pair": state["pair"]["id"], "answer": value}
            sends = 2 if rng.random() < twice else 1
            start = time.perf_counter()
            replies = await asyncio.gather(*[client.post("/api/answer", json=body)
                                             for _ in range(sends)])
            latencies.append(time.perf_counter() - start)
            if any(r.status_code != 200 for r in replies):
                raise SystemExit(f"answer refused: {[r.status_code for r in replies]}")
            stats["twice"] += sends - 1
            stats["skipped" if value == "skip" else "answered"] += 1
            if value != "skip":
                acked.add(body["pair"])
            state = replies[0].json()
    return acked


async def load(urls: dict[str, str], seconds: float, think: float, twice: float, skip: float
               ) -> tuple[list[float], dict, dict[str, set[str]]]:
    latencies: list[float] = []
    stats = {"answered": 0, "skipped": 0, "twice": 0}
    until = time.monotonic() + seconds
    acked = await asyncio.gather(*[rater(url, until, think, twice, skip, k, latencies, stats)
                                   for k, url in enumerate(urls.values())])
    return latencies, stats, dict(zip(urls, acked, strict=True))


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raters", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--think", type=float, default=0.5,
                        help="mean seconds a rater looks at a pair (default: %(default)s)")
    parser.add_argument("--twice", type=float, default=0.1,
                        help="share of answers sent twice at once (default: %(default)s)")
    parser.add_argument("--skip", type=float, default=0.05, help="share of skips")
    parser.add_argument("--images", type=int, default=12, help="rendered views (2 a scene)")
    parser.add_argument("--backbone", default="embedded")
    args = parser.parse_args(argv)

    names = [f"rater{k:02d}" for k in range(args.raters)]
    with tempfile.TemporaryDirectory(prefix="web_load_") as tmp:
        root = Path(tmp)
        data = make_scene_data(root / "data", "full", 224, n_scenes=max(1, args.images // 2),
                               views=2 if args.images > 1 else 1)
        started = time.perf_counter()
        process, urls = start_server(data, names, root / "features", args.backbone)
        print(f"affordance serve up in {time.perf_counter() - started:.1f} s: "
              f"{len(data.image_paths())} images, {args.backbone} backbone, active sampler")
        try:
            latencies, stats, acked = asyncio.run(load(urls, args.seconds, args.think,
                                                       args.twice, args.skip))
        finally:
            process.terminate()
            process.wait(30)
        rows = read_preferences(data.preferences_path, data.grid)  # refuses a duplicate
    per_rater = {name: sum(r.rater_id == name for r in rows) for name in names}
    lost = sum(max(0, len(acked[n]) - per_rater[n]) for n in names)
    extra = sum(max(0, per_rater[n] - len(acked[n])) for n in names)
    acknowledged = sum(len(a) for a in acked.values())
    ms = [1000 * s for s in latencies]
    p99 = percentile(ms, 99)
    print(f"{args.raters} raters for {args.seconds:g} s against 127.0.0.1 (think "
          f"{args.think:g} s mean, {100 * args.twice:.0f}% of answers sent twice)")
    print(f"answers: {stats['answered']} ({stats['answered'] / args.seconds:.1f}/s), "
          f"{stats['skipped']} skipped, {stats['twice']} sent twice")
    print(f"answer -> next pair: p50 {statistics.median(ms):.1f} ms, p99 {p99:.1f} ms, "
          f"max {max(ms):.1f} ms over {len(ms)} answers")
    same = "=" if not lost and not extra else "!="
    print(f"rows: {len(rows)} written {same} {acknowledged} acknowledged, {extra} duplicated, "
          f"{lost} lost")
    print(f"goal p99 < {GOAL_P99_MS:g} ms: {'PASS' if p99 < GOAL_P99_MS else 'FAIL'}")
    return 0 if not lost and not extra else 1


if __name__ == "__main__":
    sys.exit(main())
