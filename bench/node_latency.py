"""Live node latency: 640x480 rgb8 at 30 Hz into `affordance node` with the embedded backbone.

Starts the node as a subprocess (what `ros2 run affordance node` runs), publishes frames
stamped with the wall clock from this process, and on each ``~/heatmap`` that comes back
measures stamp -> received. Prints the output rate, p50/p99 end-to-end latency, what the
node received, lost in transport, dropped as stale and rejected, where its latency goes
(p50 and p99 of queue, decode, backbone, output: from its /diagnostics), its CPU share
and page faults, its RSS after warm-up and at the end, and the backbone forward time
measured alone (in this process, on all cores, on the thread that built the backbone,
interleaved with the streaming windows while the node idles, so both see the same load
from whatever else shares the CPU), then checks:

- output rate >= 0.9 x (1 / forward time), against the median and against the mean (a rate
  is one over the mean time per frame; on a shared CPU the forward time is heavy-tailed),
  and against 0.9 x the input rate where that is lower (no node outputs more frames than it
  gets: with a 29 ms forward the first form asks for 31 Hz out of 30 Hz in)
- p99 latency <= 2 x median forward time + 20 ms
- RSS growth < 20 MB over the run

Run: ``python bench/node_latency.py`` (60 s of streaming; ``--seconds 20`` for a quick look;
``--large-frames-shm`` gives this process, the camera side, ``config/fastdds_large_frames.xml``
too; the node gives it to itself either way, which is what keeps a best-effort reader from
losing frames larger than the publisher's 512 KiB shared-memory segment). The load average is
printed with the figures.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image

from affordance_ros.core.backbone import Backbone
from affordance_ros.core.encodings import rgb_to_fields
from affordance_ros.ros.diagnostics import STAGES

RATE_GOAL = 0.9
P99_FACTOR, P99_SLACK_S = 2.0, 0.020
RSS_GOAL_MB = 20.0
WARMUP_OUTPUTS = 5
DRAIN_S = 0.5
STAMP_OFFSET = 4  # after the XCDR1 encapsulation header
PROFILE = Path(__file__).resolve().parents[1] / "config" / "fastdds_large_frames.xml"


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="measured run length")
    parser.add_argument("--rate", type=float, default=30.0, help="input frames per second")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--backbone", default="embedded")
    parser.add_argument("--dtype", default="auto", help="resolved here, then given to the node")
    parser.add_argument("--engine", default="auto", choices=("auto", "torch", "onnxruntime"),
                        help="resolved here with --dtype, then given to the node")
    parser.add_argument("--overlay", action="store_true", help="also subscribe to ~/overlay")
    parser.add_argument("--window", type=float, default=10.0,
                        help="seconds of streaming between forward-alone measurements")
    parser.add_argument("--repeats", type=int, default=10,
                        help="forward-alone runs before each window")
    parser.add_argument("--model-workers", type=int, default=0,
                        help="the node's model_workers (0 = its auto choice)")
    parser.add_argument("--reliability", choices=("best_effort", "reliable"),
                        default="best_effort", help="the node's image_reliability")
    parser.add_argument("--large-frames-shm", action="store_true",
                        help=f"give this process (the publisher) the Fast DDS profile "
                             f"{PROFILE.name} too")
    return parser.parse_args()


def test_frame(height: int, width: int) -> np.ndarray:
    """A deterministic textured frame (content does not change the cost)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    rgb = np.stack([np.sin(xx / 17) * 100 + 128, np.cos(yy / 11) * 100 + 128,
                    (xx + 2 * yy) % 256], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def forward_samples(backbone: Backbone, rgb: np.ndarray, repeats: int) -> list[float]:
    """Times of ``backbone.features`` on one frame, after a warm-up call, on the thread that
    built the backbone (torch on any second thread gets its own OpenMP pool, and two pools
    on a 2-core CPU double the forward time) with all the cores: the fastest one forward
    runs here, so the goals are held to the strictest forward time. The node forwards each
    frame on its worker's share of the cores (``model_workers``), more slowly but two at
    once; its backbone stage is printed beside this."""
    backbone.features([rgb])
    times: list[float] = []
    for _ in range(repeats):
        start = time.perf_counter()
        backbone.features([rgb])
        times.append(time.perf_counter() - start)
    return times


def cpu_and_faults(pid: int) -> tuple[float, int]:
    """CPU seconds (user + system) and minor page faults of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), int(fields[7])


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def cdr_order(data: bytes | bytearray) -> str:
    """The struct byte order of a serialized message, from its encapsulation header."""
    return "<" if data[1] & 1 else ">"


def cdr_stamp(data: bytes) -> float:
    """The header stamp of a serialized message with a std_msgs/Header first (XCDR1)."""
    sec, nanosec = struct.unpack_from(cdr_order(data) + "iI", data, STAMP_OFFSET)
    return sec + nanosec * 1e-9


class Probe:
    """Publishes stamped frames; records heatmap arrival latency and the node's diagnostics.

    Frames go out serialized once, with only the stamp rewritten, and heatmaps come in
    serialized, with only the stamp read: like a C++ camera driver and planner, the
    harness then costs the shared CPU little, and the figures are the node's."""

    def __init__(self, node, rgb: np.ndarray, overlay: bool) -> None:
        self.node = node
        self.latencies: list[tuple[float, float]] = []  # (received at, latency)
        self.diagnostics: dict[str, str] = {}
        self._lock = threading.Lock()
        qos = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(Image, "/affordance/heatmap", self._on_heatmap, qos, raw=True)
        if overlay:
            node.create_subscription(Image, "/affordance/overlay", lambda _: None, qos,
                                     raw=True)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self.publisher = node.create_publisher(Image, "/image", 10)
        frame = Image()
        rgb_to_fields(rgb).fill(frame)
        self.frame = bytearray(serialize_message(frame))
        self.published = 0

    def publish(self) -> None:
        now = time.time()
        struct.pack_into(cdr_order(self.frame) + "iI", self.frame, STAMP_OFFSET, int(now),
                         int((now % 1) * 1e9))
        self.publisher.publish(bytes(self.frame))
        self.published += 1

    def _on_heatmap(self, data: bytes) -> None:
        now = time.time()
        stamp = cdr_stamp(data)
        with self._lock:
            self.latencies.append((time.monotonic(), now - stamp))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name == "affordance: frames":
                self.diagnostics = {kv.key: kv.value for kv in status.values}

    def outputs_since(self, start: float) -> list[float]:
        with self._lock:
            return [latency for at, latency in self.latencies if at >= start]


def publish_for(probe: Probe, seconds: float, rate: float, until=None) -> None:
    """Publish at ``rate`` on a fixed schedule for ``seconds`` (or until ``until()``)."""
    period = 1.0 / rate
    start = next_at = time.monotonic()
    while time.monotonic() - start < seconds and not (until and until()):
        probe.publish()
        next_at += period
        time.sleep(max(0.0, next_at - time.monotonic()))


def main() -> int:
    args = parse_args()
    rgb = test_frame(args.height, args.width)
    backbone = Backbone(args.backbone, "cpu", args.dtype, "full", 224, engine=args.engine)
    dtype, engine = backbone.dtype_name, backbone.engine_name
    threads = torch.get_num_threads()  # the node's too (OMP_NUM_THREADS sets both)
    print(f"backbone {backbone.describe()}, {threads} torch threads", flush=True)

    domain = os.getpid() % 200 + 20
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    if args.large_frames_shm:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    os.environ.update(env)
    command = [sys.executable, "-m", "affordance_ros.cli", "node", "--ros-args",
               "-p", f"backbone:={args.backbone}", "-p", f"dtype:={dtype}",
               "-p", f"engine:={engine}", "-p", "device:=cpu",
               "-p", "mode:=full", "-p", "input_size:=224",
               "-p", f"image_reliability:={args.reliability}",
               "-p", f"model_workers:={args.model_workers}"]
    node_process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.STDOUT)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    client = rclpy.create_node("node_latency_bench", context=context)
    probe = Probe(client, rgb, args.overlay)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(client)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    forward: list[float] = []
    windows = max(1, round(args.seconds / args.window))
    elapsed, outputs, latencies = 0.0, 0, []
    node_cpu, node_faults, received = 0.0, 0, 0
    try:
        publish_for(probe, 180.0, args.rate,
                    until=lambda: len(probe.outputs_since(0.0)) >= WARMUP_OUTPUTS)
        if len(probe.outputs_since(0.0)) < WARMUP_OUTPUTS:
            print("node produced no output in 180 s", file=sys.stderr)
            return 1
        time.sleep(DRAIN_S)
        rss_start = rss_mb(node_process.pid)
        first = dict(probe.diagnostics)
        published_start = probe.published
        for _ in range(windows):
            # Forward alone while the node idles, then the node under the camera stream:
            # interleaved, so both see the same load from whatever else shares the CPU.
            forward += forward_samples(backbone, rgb, args.repeats)
            start = time.monotonic()
            cpu_before, faults_before = cpu_and_faults(node_process.pid)
            published_before = probe.published
            publish_for(probe, args.seconds / windows, args.rate)
            elapsed += time.monotonic() - start
            time.sleep(DRAIN_S)  # the last frame's outputs
            cpu_after, faults_after = cpu_and_faults(node_process.pid)
            node_cpu += cpu_after - cpu_before
            node_faults += faults_after - faults_before
            received += probe.published - published_before
            window = probe.outputs_since(start)
            outputs += len(window)
            latencies += window
        time.sleep(1.0)  # a diagnostics message after the last frame
        rss_end = rss_mb(node_process.pid)
        last = dict(probe.diagnostics)
        published = probe.published - published_start
    finally:
        node_process.send_signal(signal.SIGINT)
        node_process.wait(timeout=30)
        executor.shutdown()
        spinner.join(timeout=10)  # its spin may still hold the node: never destroy under it
        client.destroy_node()
        rclpy.try_shutdown(context=context)

    def grew(key: str) -> int:
        return int(last.get(key, 0)) - int(first.get(key, 0))

    median, mean = statistics.median(forward), statistics.mean(forward)
    rate = outputs / elapsed
    p50, p99 = (np.percentile(np.array(latencies) * 1000, [50, 99]) if latencies
                else (float("nan"), float("nan")))
    in_node = float(last.get("backbone p50 (ms)", "nan")) / 1000.0
    growth = rss_end - rss_start
    print(f"load average (1, 5, 15 min): {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"input: {published} frames {args.width}x{args.height} rgb8 in {elapsed:.1f} s "
          f"({published / elapsed:.1f} Hz, {windows} windows); overlay subscribed: "
          f"{args.overlay}; image QoS {args.reliability}; publisher's transport: "
          f"{PROFILE.name if args.large_frames_shm else 'Fast DDS default'}")
    print(f"forward alone ({threads} thread(s), {engine} {dtype}, {len(forward)} runs "
          f"interleaved with "
          f"the windows): median {1000 * median:.1f} ms, mean {1000 * mean:.1f} ms, p90 "
          f"{1000 * np.percentile(forward, 90):.1f} ms, p99 "
          f"{1000 * np.percentile(forward, 99):.1f} ms; in the node: median "
          f"{1000 * in_node:.1f} ms (its last 200 frames)")
    print(f"output rate: {rate:.2f} Hz ({outputs} heatmaps)")
    print(f"latency stamp -> received: p50 {p50:.1f} ms, p99 {p99:.1f} ms")
    print(f"node: received {grew('frames received')} frames, "
          f"{grew('frames lost in transport')} lost in transport, dropped "
          f"{grew('dropped frames')} stale ones, rejected {grew('rejected messages')}; "
          f"receive -> publish p50 {last.get('latency p50 (ms)')} ms, p99 "
          f"{last.get('latency p99 (ms)')} ms (its last 200 frames)")
    print("node stages p50 / p99 (ms, its last 200 frames): " + ", ".join(
        f"{stage} {last.get(f'{stage} p50 (ms)')} / {last.get(f'{stage} p99 (ms)')}"
        for stage in STAGES))
    print(f"node CPU: {100 * node_cpu / elapsed:.0f}% of one core, "
          f"{1000 * node_cpu / max(outputs, 1):.1f} ms per heatmap; "
          f"{node_faults / max(received, 1):.0f} page faults per input frame")
    print(f"node RSS: {rss_start:.1f} MB after warm-up, {rss_end:.1f} MB at the end "
          f"({growth:+.1f} MB)")
    rate_goal_hz = RATE_GOAL * min(published / elapsed, 1 / median)
    p99_goal_ms = 1000 * (P99_FACTOR * median + P99_SLACK_S)
    goals = [
        ("output rate >= 0.9 / median forward", rate >= RATE_GOAL / median,
         f"{rate:.2f} Hz vs {RATE_GOAL / median:.2f} Hz"),
        ("output rate >= 0.9 / mean forward", rate >= RATE_GOAL / mean,
         f"{rate:.2f} Hz vs {RATE_GOAL / mean:.2f} Hz"),
        ("output rate >= 0.9 x min(input rate, 1 / median forward) (the rate above, "
         "where the forward is faster than the camera)", rate >= rate_goal_hz,
         f"{rate:.2f} Hz vs {rate_goal_hz:.2f} Hz"),
        ("p99 <= 2 x forward + 20 ms", p99 <= p99_goal_ms,
         f"{p99:.1f} ms vs {p99_goal_ms:.1f} ms"),
        ("RSS growth < 20 MB", growth < RSS_GOAL_MB, f"{growth:+.1f} MB"),
    ]
    for name, ok, detail in goals:
        print(f"goal {name}: {'PASS' if ok else 'FAIL'} ({detail})")
    print(f"for scale: the forward alone, with nothing around it, has a p99 of "
          f"{1000 * np.percentile(forward, 99):.1f} ms against the {p99_goal_ms:.1f} ms "
          f"the p99 goal allows end to end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
