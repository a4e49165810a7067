"""How the node spreads the model over the CPU: how many model workers, torch threads each.

A small ViT's forward parallelises poorly inside one frame: each of its ~250 ops ends in an
OpenMP barrier, and on a shared CPU a late thread stalls the others at every one. Frames,
though, are independent. So on a CPU the node runs two model workers, each forwarding its
own frame on its share of the cores. ``bench/model_workers.py`` measures the plans; on
this 2-core CPU (224 px bfloat16 ViT-S/14, 3 rounds) one worker on both cores did 28-33
forwards/s at 29-31 ms a forward, two workers on one core each did 48-53 at 36-39 ms. A
30 Hz camera then loses no frames to the model, and each frame waits for no other. On CUDA
the GPU does the work: one worker.

Every worker thread that runs torch gets its own OpenMP pool, so workers x threads is kept
at the core count: more pools than cores throttle each other's spin-waits into futex sleeps
(a second, idle pool doubled the forward time here).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

#: Model workers on a CPU when ``model_workers`` is 0 (auto), if there are as many cores.
AUTO_CPU_WORKERS = 2


@dataclass(frozen=True)
class WorkerPlan:
    """Model worker threads, and the torch intra-op threads each one runs on."""

    workers: int
    threads: int

    def describe(self) -> str:
        return f"{self.workers} model worker{'s' * (self.workers != 1)} x " \
               f"{self.threads} torch thread{'s' * (self.threads != 1)}"


def plan_workers(requested: int, device: torch.device, cores: int) -> WorkerPlan:
    """``requested`` workers (0 = auto: 1 on a GPU, up to :data:`AUTO_CPU_WORKERS` on a CPU),
    with the ``cores`` shared out among them on a CPU."""
    if requested < 0:
        raise ValueError(f"model_workers must be >= 0 (0 = auto), got {requested}")
    cores = max(1, cores)
    if device.type != "cpu":
        return WorkerPlan(requested or 1, cores)
    workers = requested or min(AUTO_CPU_WORKERS, cores)
    return WorkerPlan(workers, max(1, cores // workers))
