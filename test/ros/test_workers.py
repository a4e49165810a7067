"""How the node shares the CPU among model workers (pure: no torch work, no ROS)."""

from __future__ import annotations

import pytest
import torch

from affordance_ros.ros.workers import WorkerPlan, pin_current_thread, plan_workers

CPU, GPU = torch.device("cpu"), torch.device("cuda")


@pytest.mark.parametrize(("requested", "device", "cores", "bf16", "plan"), [
    (0, CPU, 2, True, WorkerPlan(2, 1)),    # this machine: two workers on a core each
    (0, CPU, 2, False, WorkerPlan(1, 2)),   # float32 scales with threads: one worker
    (0, CPU, 1, True, WorkerPlan(1, 1)),
    (0, CPU, 8, True, WorkerPlan(2, 4)),
    (0, CPU, 8, False, WorkerPlan(1, 8)),
    (0, CPU, 7, True, WorkerPlan(2, 3)),    # never more torch threads than cores
    (0, GPU, 8, True, WorkerPlan(1, 8)),    # the GPU does the work: one worker
    (1, CPU, 2, True, WorkerPlan(1, 2)),    # one worker on every core
    (2, CPU, 2, False, WorkerPlan(2, 1)),   # asked for, in any dtype
    (3, CPU, 2, True, WorkerPlan(3, 1)),    # at least one thread each
    (2, GPU, 4, False, WorkerPlan(2, 4)),
    (0, CPU, 0, True, WorkerPlan(1, 1)),
])
def test_plan(requested, device, cores, bf16, plan):
    assert plan_workers(requested, device, cores, bfloat16=bf16) == plan


@pytest.mark.parametrize(("requested", "cores", "allowed", "cpus"), [
    (0, 2, {0, 1}, ({0}, {1})),              # this machine: a core each
    (0, 4, {0, 1, 2, 3}, ({0, 1}, {2, 3})),
    (0, 4, {4, 5, 6, 7}, ({4, 5}, {6, 7})),  # a cpuset: slices of what is allowed
    (0, 4, range(8), ()),                    # more CPUs than threads (hyper-threads?): unpinned
    (0, 2, {0}, ()),                         # fewer: unpinned
    (1, 2, {0, 1}, ()),                      # one worker: nothing to keep apart
    (3, 2, {0, 1}, ()),                      # three on two CPUs: cannot be kept apart
])
def test_pinning(requested, cores, allowed, cpus):
    plan = plan_workers(requested, CPU, cores, allowed, bfloat16=True)
    assert plan.cpus == tuple(frozenset(c) for c in cpus)
    expected = [frozenset(c) for c in cpus] or [frozenset()] * plan.workers
    assert [plan.cpus_of(i) for i in range(plan.workers)] == expected


def test_a_gpu_plan_is_not_pinned():
    assert plan_workers(0, GPU, 2, {0, 1}, bfloat16=True).cpus == ()
    assert plan_workers(0, CPU, 2, {0, 1}).cpus == ()  # float32: one worker, nothing to pin


def test_pin_current_thread_pins_only_that_thread():
    import os
    import threading

    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("this platform cannot pin threads")
    before = os.sched_getaffinity(0)
    target = frozenset({min(before)})
    seen: dict[str, object] = {}

    def work() -> None:
        seen["problem"] = pin_current_thread(target)
        seen["cpus"] = os.sched_getaffinity(0)

    thread = threading.Thread(target=work)
    thread.start()
    thread.join()
    assert seen == {"problem": None, "cpus": target}
    assert os.sched_getaffinity(0) == before
    assert pin_current_thread(frozenset()) is None
    assert "cannot pin to CPUs [100000]" in pin_current_thread(frozenset({100000}))


def test_negative_workers_are_refused():
    with pytest.raises(ValueError, match="model_workers must be >= 0"):
        plan_workers(-1, CPU, 2)


def test_describe():
    assert WorkerPlan(2, 1).describe() == "2 model workers x 1 torch thread"
    assert WorkerPlan(2, 1, (frozenset({0}), frozenset({1}))).describe() == \
        "2 model workers x 1 torch thread, pinned to CPUs 0 | 1"
    assert WorkerPlan(1, 4).describe() == "1 model worker x 4 torch threads"


def test_more_workers_than_cores_oversubscribe_a_cpu_only():
    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    assert plan_workers(3, cpu, 2).oversubscribes(cpu, 2)
    assert not plan_workers(2, cpu, 2).oversubscribes(cpu, 2)
    assert not plan_workers(0, cpu, 4, bfloat16=True).oversubscribes(cpu, 4)
    assert not plan_workers(3, gpu, 2).oversubscribes(gpu, 2)
