"""Per-frame cost of the heatmap refinement, the pixel picks and the grasps at 640x480.

A ray-cast tabletop frame (``scenes.sequence``, with its metric depth and intrinsics) and a
heatmap as the pipeline makes it (``heatmap.heatmap`` of a 16x16 grid: the frame's
graspable fraction per patch plus noise, full mode 224 px). Each stage runs ``--repeats``
times, the stages interleaved round by round so that a busy core slows all of them alike;
printed: median and fastest per frame, in milliseconds:

- ``heatmap``: ``refine.refined_heatmap`` at the configured radius (what the pipeline
  publishes), and for scale ``unrefined``: ``heatmap.heatmap``;
- ``pixel picks``: ``picks.pixel_picks``, top-K with the node's separation;
- ``grasps 2D`` / ``grasps 3D``: ``grasps.propose`` for those K picks without depth / with
  depth and intrinsics (today's grasp stage before #25);
- ``grasps 3D+check``: the grasp stage as the pipeline runs it since #25 (``grasps.propose``
  with the frame's support plane, then ``collision.check_grasps``: each 3D grasp checked
  against the depth, candidates where the proposal does not clear it), and ``check``
  alone (the candidates and the check, the support plane given);
- for scale, ``patch top-K``: ``picks.top_k``, the patch-centre picks.

Run: ``python bench/grasp_cost.py [--repeats 300] [--k 5] [--clock wall|process]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np

from affordance_ros.config import load_defaults
from affordance_ros.core import collision, grasps, refine
from affordance_ros.core import heatmap as hm
from affordance_ros.core.geometry import Intrinsics, plan_geometry
from affordance_ros.core.picks import pixel_picks, top_k
from affordance_ros.core.support import support_plane
from affordance_ros.synthetic import scenes

WIDTH, HEIGHT = 640, 480


def frame_inputs(seed: int = 0):
    """The frame, its depth (m, NaN = hole), intrinsics, geometry and grid scores."""
    frame = next(scenes.sequence(seed, n_scenes=1, frames_per_scene=1, width=WIDTH,
                                 height=HEIGHT))
    depth = frame.depth_mm.astype(np.float32) / 1000.0
    depth[depth == 0] = np.nan
    geo = plan_geometry(HEIGHT, WIDTH, "full", 224)
    rng = np.random.default_rng(seed)
    scores = geo.patch_pixel_fraction(frame.mask > 0) + rng.normal(0.0, 0.1, geo.grid)
    return frame.rgb, depth, Intrinsics.from_k(frame.camera.k), geo, scores


def timed(stages: dict[str, Callable[[], object]], repeats: int,
          clock: Callable[[], float] = time.perf_counter) -> dict[str, list[float]]:
    """Seconds per call of each stage, the stages taking turns each round, by ``clock``."""
    times: dict[str, list[float]] = {name: [] for name in stages}
    for stage in stages.values():
        stage()   # warm up (first-call allocations, OpenCV's thread pool)
    for _ in range(repeats):
        for name, stage in stages.items():
            start = clock()
            stage()
            times[name].append(clock() - start)
    return times


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--k", type=int, default=5, help="picks per frame (default: 5)")
    parser.add_argument("--clock", choices=("wall", "process"), default="wall",
                        help="wall time, or this process's CPU time (all its threads: "
                             "on a machine shared with others' jobs their time slices do not "
                             "count; default: %(default)s)")
    args = parser.parse_args(argv)
    defaults = load_defaults()
    separation, radius = float(defaults["min_separation"]), float(defaults["refine_radius"])
    jaw = {"gripper_max_width": float(defaults["gripper_max_width"]),
           "margin": float(defaults["grasp_margin"])}
    rgb, depth, intrinsics, geo, scores = frame_inputs()
    refined = refine.refined_heatmap(scores, rgb, geo, radius)
    picks = pixel_picks(refined, scores, geo, args.k, separation)
    gripper = collision.Gripper.from_settings(defaults)
    support = support_plane(depth, intrinsics)
    proposed = grasps.propose(refined, picks, geo, depth, intrinsics, support=support, **jaw)

    def checked() -> list[grasps.Grasp]:
        plane = support_plane(depth, intrinsics)
        return collision.check_grasps(
            grasps.propose(refined, picks, geo, depth, intrinsics, support=plane, **jaw),
            depth, intrinsics, gripper, plane, jaw["margin"])

    stages = {
        "heatmap": lambda: refine.refined_heatmap(scores, rgb, geo, radius),
        "pixel picks": lambda: pixel_picks(refined, scores, geo, args.k, separation),
        "grasps 2D": lambda: grasps.propose(refined, picks, geo, **jaw),
        "grasps 3D": lambda: grasps.propose(refined, picks, geo, depth, intrinsics, **jaw),
        "grasps 3D+check": checked,
        "check": lambda: collision.check_grasps(proposed, depth, intrinsics, gripper, support,
                                                jaw["margin"]),
        "unrefined": lambda: hm.heatmap(scores, geo),
        "patch top-K": lambda: top_k(scores, geo, args.k, separation),
    }
    times = timed(stages, args.repeats,
                  time.process_time if args.clock == "process" else time.perf_counter)
    found = checked()
    print(f"{WIDTH}x{HEIGHT}, refine radius {radius:g} cells, {len(picks)} picks "
          f"{separation:g} px apart, {sum(g.has_3d for g in found)} with 3D, "
          f"{sum(g.collision_free for g in found)} free of the depth; {args.repeats} rounds, "
          f"{args.clock} clock")
    print(f"  {'stage':<16} {'median ms':>10} {'fastest ms':>11}")
    for name, values in times.items():
        print(f"  {name:<16} {1e3 * statistics.median(values):>10.3f} "
              f"{1e3 * min(values):>11.3f}")
    total = sum(statistics.median(times[n]) for n in ("heatmap", "pixel picks", "grasps 3D"))
    before = sum(statistics.median(times[n]) for n in ("unrefined", "patch top-K"))
    print(f"heatmap + pixel picks + grasps 3D: {1e3 * total:.3f} ms per frame (medians), "
          f"against {1e3 * before:.3f} ms for the unrefined heatmap and patch top-K")
    extra = (statistics.median(times["grasps 3D+check"]) - statistics.median(times["grasps 3D"]))
    print(f"the check and its candidates: {1e3 * extra:+.3f} ms over today's grasps 3D "
          f"(medians; goal <= 1.5 ms for 5 picks)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
