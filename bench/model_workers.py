"""Backbone throughput of the node's worker plans: W model workers x T torch threads each.

Each plan runs in a fresh process (OpenMP pools and thread counts stick to the threads that
made them): W threads, planned and pinned by ``plan_workers`` as in the node, share one
embedded 224 px torch backbone (the engine the plans are for) and forward a 640x480 frame
back to back for ``--seconds``. Prints forwards per second and each forward's
median/p90/p99 for every worker count that shares the cores out evenly (several workers
pinned, then not), in ``--rounds`` interleaved rounds (the figures of a shared CPU drift;
interleaving shows the spread). The figures in
affordance_ros/ros/workers.py and docs/architecture.md come from here.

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
from node_latency import test_frame  # bench/ is on sys.path when run as a script

from affordance_ros.core.backbone import Backbone, candidate_dtype
from affordance_ros.ros.workers import pin_current_thread, plan_workers, process_cpus


def run_plan(workers: int, seconds: float, dtype: str, pin: bool) -> dict:
    """Forwards of ``workers`` threads, planned (and pinned, if ``pin``) as the node does,
    for ``seconds``: {"rate": per s, "times": [s, ...], "dtype": ..., "plan": ...}."""
    allowed = process_cpus() if pin else ()
    plan = plan_workers(workers, torch.device("cpu"), torch.get_num_threads(), allowed)
    torch.set_num_threads(plan.threads)
    rgb = test_frame(480, 640)  # the frame bench/node_latency.py streams
    built: list[Backbone] = []
    ready = threading.Barrier(workers + 1)
    times: list[list[float]] = [[] for _ in range(workers)]
    stop = threading.Event()

    def work(i: int) -> None:
        pin_current_thread(plan.cpus_of(i))
        if i == 0:  # built on a worker, as in the node
            built.append(Backbone("embedded", "cpu", dtype, "full", 224, engine="torch"))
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
    return {"rate": len(every) / elapsed, "times": every, "dtype": built[0].dtype_name,
            "plan": plan.describe()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="timed seconds per plan")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds")
    parser.add_argument("--dtype", default="auto")
    parser.add_argument("--plan", type=int, metavar="W",
                        help=argparse.SUPPRESS)  # the child process: run one plan
    parser.add_argument("--unpinned", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.plan:
        print(json.dumps(run_plan(args.plan, args.seconds, args.dtype, not args.unpinned)))
        return 0
    cores = torch.get_num_threads()
    cpu = torch.device("cpu")
    bfloat16 = candidate_dtype(args.dtype, cpu) == "bfloat16"
    print(f"{cores} cores (torch threads); the node's auto plan for a "
          f"{'bfloat16' if bfloat16 else 'float32'} forward is the one with "
          f"{plan_workers(0, cpu, cores, bfloat16=bfloat16).workers} worker(s)")
    print(f"{'round':>5} {'forwards/s':>10} {'median ms':>9} {'p90 ms':>7} {'p99 ms':>7}  plan")
    counts = [w for w in range(1, cores + 1) if cores % w == 0]
    runs = [(w, True) for w in counts] + [(w, False) for w in counts if w > 1]
    for round_ in range(1, args.rounds + 1):
        for workers, pin in runs:
            child = subprocess.run(
                [sys.executable, __file__, "--plan", str(workers), "--seconds",
                 str(args.seconds), "--dtype", args.dtype, *([] if pin else ["--unpinned"])],
                capture_output=True, text=True, check=True)
            result = json.loads(child.stdout.strip().splitlines()[-1])
            ms = 1000 * np.percentile(result["times"], [50, 90, 99])
            print(f"{round_:>5} {result['rate']:>10.1f} {ms[0]:>9.1f} {ms[1]:>7.1f} "
                  f"{ms[2]:>7.1f}  {result['plan']} ({result['dtype']})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
