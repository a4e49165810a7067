"""Backbone throughput of the node's worker plans: W model workers x T torch threads each.

Each plan runs in a fresh process (OpenMP pools and thread counts stick to the threads that
made them): W threads share one embedded 224 px backbone, as the node's model workers do,
and forward a 640x480 frame back to back for ``--seconds``. Prints forwards per second and
each forward's median/p90/p99, for every plan that shares the cores out evenly, in ``--rounds``
interleaved rounds (the figures of a shared CPU drift; interleaving shows the spread).
``plan_workers`` (affordance_ros/workers.py) picks the node's plan; its figures come from here.

Run: ``python bench/model_workers.py`` (about a minute on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time

import numpy as np
import torch

from affordance_ros.backbone import Backbone
from affordance_ros.workers import plan_workers


def test_frame() -> np.ndarray:
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    rgb = np.stack([np.sin(xx / 17) * 100 + 128, np.cos(yy / 11) * 100 + 128,
                    (xx + 2 * yy) % 256], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def run_plan(workers: int, threads: int, seconds: float, dtype: str) -> dict:
    """Forwards of ``workers`` threads for ``seconds``: {"rate": per s, "times": [s, ...]}."""
    torch.set_num_threads(threads)
    rgb = test_frame()
    built: list[Backbone] = []
    ready = threading.Barrier(workers + 1)
    times: list[list[float]] = [[] for _ in range(workers)]
    stop = threading.Event()

    def work(i: int) -> None:
        if i == 0:  # built on a worker, as in the node
            built.append(Backbone("embedded", "cpu", dtype, "full", 224))
        ready.wait()
        backbone = built[0]
        for _ in range(3):
            backbone.features([rgb])
        ready.wait()
        while not stop.is_set():
            start = time.perf_counter()
            backbone.features([rgb])
            times[i].append(time.perf_counter() - start)

    pool = [threading.Thread(target=work, args=(i,)) for i in range(workers)]
    for thread in pool:
        thread.start()
    ready.wait()  # built
    ready.wait()  # warmed up
    start = time.perf_counter()
    time.sleep(seconds)
    stop.set()
    for thread in pool:
        thread.join()
    elapsed = time.perf_counter() - start
    every = [t for per_worker in times for t in per_worker]
    return {"rate": len(every) / elapsed, "times": every, "dtype": built[0].dtype_name}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="timed seconds per plan")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds")
    parser.add_argument("--dtype", default="auto")
    parser.add_argument("--plan", nargs=2, type=int, metavar=("W", "T"),
                        help=argparse.SUPPRESS)  # the child process: run one plan
    args = parser.parse_args()
    if args.plan:
        print(json.dumps(run_plan(*args.plan, args.seconds, args.dtype)))
        return 0
    cores = torch.get_num_threads()
    plans = [(w, cores // w) for w in range(1, cores + 1) if cores % w == 0]
    auto = plan_workers(0, torch.device("cpu"), cores)
    print(f"{cores} cores (torch threads); the node's auto plan on a CPU: {auto.describe()}")
    print(f"{'round':>5} {'workers x threads':>17} {'forwards/s':>10} {'median ms':>9} "
          f"{'p90 ms':>7} {'p99 ms':>7}")
    for round_ in range(1, args.rounds + 1):
        for workers, threads in plans:
            child = subprocess.run(
                [sys.executable, __file__, "--plan", str(workers), str(threads),
                 "--seconds", str(args.seconds), "--dtype", args.dtype],
                capture_output=True, text=True, check=True)
            result = json.loads(child.stdout.strip().splitlines()[-1])
            ms = 1000 * np.percentile(result["times"], [50, 90, 99])
            print(f"{round_:>5} {f'{workers} x {threads}':>17} {result['rate']:>10.1f} "
                  f"{ms[0]:>9.1f} {ms[1]:>7.1f} {ms[2]:>7.1f}  ({result['dtype']})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
