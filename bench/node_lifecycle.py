"""The lifecycle node's idle cost and what cleanup gives back.

Starts `affordance node` as a subprocess with ``autostart:=false`` (what a lifecycle
manager brings up) and drives it through ``~/change_state`` as a manager would. Prints the
node's resident memory (VmRSS) unconfigured, active (after frames went through), inactive
and after cleanup, and its CPU share over ``--seconds`` (default 10 s) while unconfigured
and while inactive with a camera still publishing at 30 Hz, then checks:

- inactive CPU <= 2% of one core, with and without a camera publishing (no frame is
  forwarded: the subscriptions are gone, and deactivate waits for a forward in progress);
- cleanup gives back at least the backbone's parameter bytes (RSS active - after cleanup).

Run: ``python bench/node_lifecycle.py`` (``--backbone`` as the node's; embedded is the real
ViT-S/14). The load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time

import numpy as np
import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from node_latency import cpu_and_faults, rss_mb
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Image

from affordance_ros.core.backbone import Backbone

INACTIVE_CPU_GOAL = 0.02  # of one core
SETTLE_S = 2.0  # after deactivate, for a frame still in the workers to finish
CALL_S = 300.0


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backbone", default="embedded")
    parser.add_argument("--seconds", type=float, default=10.0)
    return parser.parse_args()


def call(client, request):
    done = threading.Event()
    future = client.call_async(request)
    future.add_done_callback(lambda _: done.set())
    if not done.wait(CALL_S):
        raise RuntimeError(f"no answer from {client.srv_name}")
    return future.result()


def cpu_share(pid: int, seconds: float, during=None) -> float:
    """The process's CPU seconds per second over ``seconds`` (``during()`` run meanwhile)."""
    before, _ = cpu_and_faults(pid)
    start = time.monotonic()
    while (left := seconds - (time.monotonic() - start)) > 0:
        if during is not None:
            during()
        time.sleep(min(left, 1 / 30))
    after, _ = cpu_and_faults(pid)
    return (after - before) / (time.monotonic() - start)


def main() -> int:
    args = parse_args()
    params_mb = sum(p.numel() * p.element_size()
                    for p in Backbone(args.backbone, "cpu", "float32", "full", 224)
                    .model.parameters()) / 2**20
    domain = os.getpid() % 200 + 20
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    os.environ.update(env)
    node = subprocess.Popen(
        [sys.executable, "-m", "affordance_ros.cli", "node", "--ros-args", "-r",
         "__ns:=/bench", "-p", "autostart:=false", "-p", f"backbone:={args.backbone}",
         "-p", "device:=cpu", "-p", "dtype:=float32"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    client = rclpy.create_node("node_lifecycle_bench", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(client)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    change = client.create_client(ChangeState, "/bench/affordance/change_state")
    state = client.create_client(GetState, "/bench/affordance/get_state")
    heatmaps: list[int] = []
    client.create_subscription(Image, "/bench/affordance/heatmap",
                               lambda msg: heatmaps.append(msg.header.stamp.sec), 10)
    camera = client.create_publisher(Image, "/bench/image", 10)
    rgb = np.random.default_rng(0).integers(0, 256, (480, 640, 3), np.uint8)
    frame = Image(height=480, width=640, encoding="rgb8", step=640 * 3, data=rgb.tobytes())

    def publish() -> None:
        frame.header.stamp.sec += 1
        camera.publish(frame)

    def transition(which: int) -> None:
        if not call(change, ChangeState.Request(transition=Transition(id=which))).success:
            raise RuntimeError(f"transition {which} failed (see the node's log)")

    try:
        if not change.wait_for_service(timeout_sec=120):
            raise RuntimeError("the node's ~/change_state did not come up")
        time.sleep(2.0)  # let start-up settle
        print(f"state: {call(state, GetState.Request()).current_state.label}")
        figures = {"unconfigured": rss_mb(node.pid)}
        idle_cpu = cpu_share(node.pid, args.seconds)
        transition(Transition.TRANSITION_CONFIGURE)
        transition(Transition.TRANSITION_ACTIVATE)
        deadline = time.monotonic() + 120
        while len(heatmaps) < 10 and time.monotonic() < deadline:
            publish()
            time.sleep(0.1)
        figures["active"] = rss_mb(node.pid)
        transition(Transition.TRANSITION_DEACTIVATE)
        figures["inactive"] = rss_mb(node.pid)
        published = len(heatmaps)
        time.sleep(SETTLE_S)
        quiet_cpu = cpu_share(node.pid, args.seconds)
        inactive_cpu = cpu_share(node.pid, args.seconds, during=publish)
        after_deactivate = len(heatmaps) - published
        transition(Transition.TRANSITION_CLEANUP)
        time.sleep(1.0)
        figures["after cleanup"] = rss_mb(node.pid)
        transition(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        node.wait(timeout=30)
    finally:
        if node.poll() is None:
            node.terminate()
            node.wait(timeout=30)
        executor.shutdown()
        spinner.join(timeout=10)
        rclpy.try_shutdown(context=context)
    print(f"backbone {args.backbone}: {params_mb:.1f} MB of parameters; "
          f"load average {os.getloadavg()[0]:.2f}")
    print("node RSS (MB): " + ", ".join(f"{k} {v:.0f}" for k, v in figures.items()))
    print(f"node CPU over {args.seconds:.0f} s, of one core: unconfigured {100 * idle_cpu:.2f}%; "
          f"inactive {100 * quiet_cpu:.2f}%; inactive with a 30 Hz 640x480 camera "
          f"{100 * inactive_cpu:.2f}% ({after_deactivate} heatmaps after deactivate)")
    freed = figures["active"] - figures["after cleanup"]
    checks = {f"inactive CPU <= {100 * INACTIVE_CPU_GOAL:.0f}%":
              max(quiet_cpu, inactive_cpu) <= INACTIVE_CPU_GOAL,
              f"cleanup gives back >= {params_mb:.0f} MB ({freed:.0f} MB)": freed >= params_mb,
              "no heatmap while inactive": after_deactivate == 0,
              "node exited after shutdown": node.returncode == 0}
    for what, ok in checks.items():
        print(f"goal {what}: {'PASS' if ok else 'FAIL'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
