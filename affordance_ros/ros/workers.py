"""How the node spreads the model over the CPU: how many model workers, torch threads each.

A small ViT's bfloat16 forward parallelises poorly inside one frame: each of its ~250 ops
ends in an OpenMP barrier, and its bfloat16 kernels are short, so a late thread stalls the
others at every one. Frames, though, are independent. So on a CPU that runs the forward in
bfloat16 the node runs :data:`AUTO_CPU_WORKERS` model workers, each forwarding its own frame
on its share of the cores. A float32 forward scales with threads far better, and two workers
cost more latency than they gain in rate: it keeps one worker on all the cores. On CUDA the
GPU does the work: one worker. ``bench/model_workers.py`` measures the plans and
``bench/node_latency.py`` the node (their figures: docs/benchmarks.md).

Every worker thread that runs torch gets its own OpenMP pool, so the cores are shared out
among the workers (workers x threads = the cores where they divide evenly): more pools than
cores throttle each other's spin-waits into futex sleeps. Asking for more workers than cores
still gives each one thread, and the node warns that they oversubscribe the CPU. Where the
workers' threads cover exactly the CPUs the process may use, each worker is pinned to its own
slice of them, so the kernel never stacks both forwards on one core while the camera and
output threads take the other (docs/architecture.md).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass

import torch

#: Model workers on a CPU with a bfloat16 forward when ``model_workers`` is 0 (auto), if
#: there are as many cores.
AUTO_CPU_WORKERS = 2


@dataclass(frozen=True)
class WorkerPlan:
    """Model worker threads, the torch intra-op threads each one runs on, and the CPUs each
    is pinned to (none: left to the scheduler)."""

    workers: int
    threads: int
    cpus: tuple[frozenset[int], ...] = ()

    def cpus_of(self, worker: int) -> frozenset[int]:
        return self.cpus[worker] if self.cpus else frozenset()

    def oversubscribes(self, device: torch.device, cores: int) -> bool:
        """More torch threads on a CPU than ``cores``: the pools will throttle each other."""
        return device.type == "cpu" and self.workers * self.threads > max(1, cores)

    def describe(self) -> str:
        sets = " | ".join(",".join(map(str, sorted(cpus))) for cpus in self.cpus)
        pinned = f", pinned to CPUs {sets}" if sets else ""
        return f"{self.workers} model worker{'s' * (self.workers != 1)} x " \
               f"{self.threads} torch thread{'s' * (self.threads != 1)}{pinned}"


def plan_workers(requested: int, device: torch.device, cores: int,
                 allowed_cpus: Iterable[int] = (), bfloat16: bool = False) -> WorkerPlan:
    """``requested`` workers (0 = auto: up to :data:`AUTO_CPU_WORKERS` on a CPU whose forward
    runs in ``bfloat16``, else 1), with the ``cores`` shared out among them on a CPU, each
    pinned to its slice of ``allowed_cpus`` (the process's affinity) if several workers
    cover them exactly."""
    if requested < 0:
        raise ValueError(f"model_workers must be >= 0 (0 = auto), got {requested}")
    cores = max(1, cores)
    if device.type != "cpu":
        return WorkerPlan(requested or 1, cores)
    workers = requested or (min(AUTO_CPU_WORKERS, cores) if bfloat16 else 1)
    threads = max(1, cores // workers)
    allowed = sorted(allowed_cpus)
    if workers == 1 or len(allowed) != workers * threads:
        return WorkerPlan(workers, threads)
    return WorkerPlan(workers, threads, tuple(
        frozenset(allowed[i * threads:(i + 1) * threads]) for i in range(workers)))


def process_cpus() -> frozenset[int]:
    """The CPUs this process may run on (empty where the platform does not say)."""
    return frozenset(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") \
        else frozenset()


def pin_current_thread(cpus: frozenset[int]) -> str | None:
    """Pin the calling thread (and the OpenMP pool it starts later) to ``cpus``; the reason
    if that cannot be done here, None once done or when there is nothing to pin."""
    if not cpus:
        return None
    if not hasattr(os, "sched_setaffinity"):
        return "this platform cannot pin threads"
    try:
        os.sched_setaffinity(0, cpus)  # 0: the calling thread, on Linux
    except OSError as exc:
        return f"cannot pin to CPUs {sorted(cpus)}: {exc}"
    return None
