"""How the node shares the CPU among model workers (pure: no torch work, no ROS)."""

from __future__ import annotations

import pytest
import torch

from affordance_ros.workers import WorkerPlan, plan_workers

CPU, GPU = torch.device("cpu"), torch.device("cuda")


@pytest.mark.parametrize(("requested", "device", "cores", "plan"), [
    (0, CPU, 2, WorkerPlan(2, 1)),   # this machine: two workers on a core each
    (0, CPU, 1, WorkerPlan(1, 1)),
    (0, CPU, 8, WorkerPlan(2, 4)),
    (0, CPU, 7, WorkerPlan(2, 3)),   # never more torch threads than cores
    (0, GPU, 8, WorkerPlan(1, 8)),   # the GPU does the work: one worker
    (1, CPU, 2, WorkerPlan(1, 2)),   # one worker on every core
    (3, CPU, 2, WorkerPlan(3, 1)),   # asked for: at least one thread each
    (2, GPU, 4, WorkerPlan(2, 4)),
    (0, CPU, 0, WorkerPlan(1, 1)),
])
def test_plan(requested, device, cores, plan):
    assert plan_workers(requested, device, cores) == plan


def test_negative_workers_are_refused():
    with pytest.raises(ValueError, match="model_workers must be >= 0"):
        plan_workers(-1, CPU, 2)


def test_describe():
    assert WorkerPlan(2, 1).describe() == "2 model workers x 1 torch thread"
    assert WorkerPlan(1, 4).describe() == "1 model worker x 4 torch threads"
