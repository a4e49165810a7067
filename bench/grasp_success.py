"""Do the grasps hold? Each scorer's top-1 grasp executed in MuJoCo on unseen scenes (#16).

For each of ``--scenes`` synthetic tabletop scenes (one view each, ``scenes.sequence`` from
``--seed``: never the demo bag's seed nor the demo's training seed):

1. render RGB-D with ``scenes.py`` and run the node's frame path (``Pipeline.infer`` and
   ``Pipeline.finish``, with depth and intrinsics) once with the head and once with no head
   (the DINO-norm baseline), on the same features; each one's top-1 pick is a pixel;
2. two geometry-only planners pick a pixel too: the centroid of the largest visible object
   whose grasp there fits the gripper, and a random pixel on an object (seeded per scene);
3. the head's and the baseline's picks come with the node's own grasp proposals (the 3D
   grasps of ``core/grasps.py`` that ``~/grasps`` publishes, from the rendered depth); the
   geometry-only planners' picks (and a node grasp without 3D fields) become a grasp by
   ``simulation.pose_at_pixel`` (the scene's exact geometry). Each is executed by
   ``simulation.GraspSimulator``: same scene, same start, each.

Beside the scorers, the *part check* grasps every object once at the centre of its visible
graspable part and once at the centre of the rest, so the report says per object kind
whether the human-aligned grasp is also the one that holds.

Writes to ``--output``: ``grasp_success.md`` (the tables), ``grasps.png`` (before / after
views of the first ``--pictures`` scenes from the scene camera, MuJoCo ray cast),
``outcomes.csv`` (one row per grasp, flushed as it is executed) and ``head.safetensors`` with
its training data when no ``--head`` is given (the demo's head: ``make demo``'s steps);
``--json FILE`` gets ``success.<scorer>.{rate, ci_low, ci_high, on_part, n}`` and more.

Run: ``python bench/grasp_success.py [--scenes 30] [--seed 16] [--head HEAD]
[--output results/grasp_success] [--json FILE] [--no-part-check]``.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np

from affordance_ros.config import load_defaults
from affordance_ros.core import atomic, embedded
from affordance_ros.core.backbone import Backbone
from affordance_ros.core.geometry import Intrinsics
from affordance_ros.core.head import Head, load_head
from affordance_ros.core.images import panel, write_png
from affordance_ros.core.pipeline import Pipeline, PipelineSettings, score_features
from affordance_ros.errors import AffordanceError
from affordance_ros.learn.metrics import format_metric, json_ready
from affordance_ros.synthetic import demo, scenes
from affordance_ros.synthetic import simulation as sim

REPO = Path(__file__).resolve().parents[1]
SCORERS = ("head", "head-unchecked", "baseline", "centroid", "random")
NAMES = {"head": "preference head", "head-unchecked": "preference head, grasps unchecked "
         "(before #25)", "baseline": "DINO-norm baseline",
         "centroid": "object centroid (geometry)", "random": "random point on an object"}
SEED, SCENES, WIDTH, HEIGHT = 16, 30, 320, 240
COLUMNS = ("scene", "scorer", "u", "v", "kind", "pick_on_part", "success", "cause", "target",
           "held", "on_part", "lifted", "slip", "sim_seconds")


def used_seeds() -> dict[int, str]:
    """Seeds whose scenes the demo has seen: the bag's (bags/make_demo_bag.py) and the
    head's training scenes'."""
    spec = importlib.util.spec_from_file_location("make_demo_bag",
                                                  REPO / "bags" / "make_demo_bag.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return {module.SEED: "the demo bag", demo.TRAIN_SEED: "the demo's training scenes"}


def _frames(seed: int, count: int) -> list[scenes.SceneFrame]:
    return list(scenes.sequence(seed, count, 1, WIDTH, HEIGHT))


def pipeline_picks(pipeline: Pipeline, frame: scenes.SceneFrame
                   ) -> tuple[dict[str, tuple[int, int]], dict[str, sim.GraspPose | None]]:
    """The head's and the baseline's grasp through the node's frame path (one backbone
    forward, scored both ways), with the grasp check against the depth (the simulator's
    gripper, :data:`simulation.GRIPPER`): the first grasp ``~/grasps`` publishes, the best
    pick's with a free grasp (its pose None where no pick has one: nothing to execute);
    and the head's as before the check (``head-unchecked``): its top-1 pick's grasp as
    proposed. Poses in the world frame; a scorer whose grasp has no 3D fields gets none."""
    depth = frame.depth_mm.astype(np.float32) / 1000.0
    intrinsics = Intrinsics.from_k(frame.camera.k)
    features, scores = pipeline.infer(frame.rgb, {})
    picks, poses = {}, {}
    settings = pipeline.settings
    for scorer, grid, checked in (("head", scores, True), ("head-unchecked", scores, False),
                                  ("baseline", score_features(features, None), True)):
        pipeline.settings = settings if checked else replace(settings, check_grasps=False)
        result = pipeline.finish(frame.rgb, features, grid, depth, intrinsics)
        grasps = [g for g in result.grasps if g.collision_free] if checked else \
            result.grasps[:1]
        grasp = grasps[0] if grasps else None
        top = grasp.pick if grasp is not None else result.picks[0]
        picks[scorer] = (top.u, top.v)
        if checked and grasp is None and any(g.has_3d for g in result.grasps):
            poses[scorer] = None   # every 3D grasp failed the check: ~/grasps is empty
        elif grasp is not None and grasp.has_3d:
            position, rotation = sim.camera_to_world(frame.camera, grasp.position,
                                                     grasp.rotation)
            poses[scorer] = sim.GraspPose(position, rotation, float(grasp.width))
    pipeline.settings = settings
    return picks, poses


def _part_centres(scene: scenes.Scene, parts: np.ndarray) -> list[tuple[str, bool, int, int]]:
    """(kind, graspable, u, v): per object, the visible pixel nearest the centroid of its
    graspable parts and of its other parts."""
    out = []
    for obj, kind in enumerate(scene.kinds):
        for graspable in (True, False):
            ids = [i for i, (part, owner) in enumerate(zip(scene.parts, scene.owners,
                                                           strict=True))
                   if owner == obj and part.graspable == graspable]
            vs, us = np.nonzero(np.isin(parts, ids))
            if len(us):
                k = int(np.argmin((us - us.mean()) ** 2 + (vs - vs.mean()) ** 2))
                out.append((kind, graspable, int(us[k]), int(vs[k])))
    return out


def _mark(rgb: np.ndarray, picks: dict[str, tuple[int, int]]) -> np.ndarray:
    out = rgb.copy()
    for scorer, (u, v) in picks.items():
        cv2.circle(out, (u, v), 5, (255, 255, 255), 2, cv2.LINE_AA)
        cv2.putText(out, scorer[0].upper(), (u + 6, v - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return out


def run(args: argparse.Namespace) -> dict:
    start = time.perf_counter()
    output: Path = args.output
    output.mkdir(parents=True, exist_ok=True)
    defaults = load_defaults()
    scorers = [s for s in SCORERS if s in args.scorers]
    pipeline = None
    if "head" in scorers or "baseline" in scorers:
        given = load_head(args.head) if args.head else None  # a bad file fails at once
        embedded.prepare()
        backbone = Backbone("embedded", "cpu", "float32", defaults["mode"],
                            int(defaults["input_size"]))
        head: Head | None = given
        if head is None and "head" in scorers:
            head = demo.train_head(output, backbone, args.pairs, progress=False)
        pipeline = Pipeline(backbone, head, replace(PipelineSettings.from_settings(defaults),
                                                    gripper=sim.GRIPPER))
    outcomes: dict[str, list[sim.Outcome]] = {s: [] for s in scorers}
    checks: dict[tuple[str, bool], list[sim.Outcome]] = {}
    rows, pictures, sim_seconds = [], [], 0.0
    with open(output / "outcomes.csv", "w", newline="", encoding="utf-8") as log:
        writer = csv.DictWriter(log, COLUMNS)
        writer.writeheader()
        for index, frame in enumerate(_frames(args.seed, args.scenes)):
            scene, camera = frame.scene, frame.camera
            parts = sim.part_image(scene, camera)
            picks, poses = pipeline_picks(pipeline, frame) if pipeline else ({}, {})
            if (centre := sim.centroid_pick(scene, camera, parts)) is not None:
                picks["centroid"] = centre
            if (point := sim.random_pick(parts, np.random.default_rng([args.seed, index]))):
                picks["random"] = point
            simulator = sim.GraspSimulator(scene)
            views = [_mark(frame.rgb, {s: picks[s] for s in scorers if s in picks})]
            titles = [f"scene {index}"]
            trials = [(s, None, *picks[s]) for s in scorers if s in picks]
            if args.part_check:
                trials += [("check-part" if graspable else "check-rest", kind, u, v)
                           for kind, graspable, u, v in _part_centres(scene, parts)]
            for name, kind, u, v in trials:
                t0 = time.perf_counter()
                pose = poses.get(name) if kind is None and args.poses == "node" else None
                if kind is None and args.poses == "node" and name in poses and pose is None:
                    outcome = sim.Outcome(False, "no_grasp", None, None, None, None, 0.0, 0.0)
                    simulator.states = {}
                else:
                    outcome = simulator.execute(pose or sim.pose_at_pixel(scene, camera, u, v))
                seconds = time.perf_counter() - t0
                sim_seconds += seconds
                if kind is not None:
                    checks.setdefault((kind, name == "check-part"), []).append(outcome)
                else:
                    outcomes[name].append(outcome)
                    if index < args.pictures and simulator.states:
                        views += [simulator.render(camera, simulator.states["grasp"]),
                                  simulator.render(camera, simulator.states["end"])]
                        titles += [f"{name}: grasp", f"{name}: end ({outcome.cause or 'held'})"]
                part = int(parts[v, u])
                target = outcome.target
                row = {"scene": index, "scorer": name, "u": u, "v": v,
                       "kind": scene.kinds[target] if target is not None else "",
                       "pick_on_part": part >= 0 and scene.parts[part].graspable,
                       "sim_seconds": round(seconds, 4),
                       **{k: val for k, val in asdict(outcome).items() if k in COLUMNS}}
                writer.writerow(row)
                log.flush()
                rows.append(row)
            if index < args.pictures:
                pictures.append(panel(views, titles, height=180))
    if pictures:
        width = max(p.shape[1] for p in pictures)
        write_png(output / "grasps.png", np.vstack([
            np.pad(p, ((0, 0), (0, width - p.shape[1]), (0, 0)), constant_values=255)
            for p in pictures]))
    report = _report(args, outcomes, checks, rows, time.perf_counter() - start,
                     sim_seconds / max(1, len(rows)))
    atomic.write_text(output / "grasp_success.md", report["markdown"])
    return report


def _report(args, outcomes, checks, rows, seconds: float, per_grasp: float) -> dict:
    success = {s: sim.summarize(o) for s, o in outcomes.items()}
    for s in success:
        mine = [r for r in rows if r["scorer"] == s]
        success[s]["pick_on_part"] = (sum(r["pick_on_part"] for r in mine) / len(mine)
                                      if mine else float("nan"))
    lines = [f"# Do the grasps hold? {args.scenes} unseen scenes (seed {args.seed})", "",
             "| scorer | success | 95% interval | grip on a graspable part | pick on a "
             "graspable part | slip (mm) | n | missed | collided | slipped | wrong object | "
             "unstable | no free grasp |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s, row in success.items():
        causes = " | ".join(str(row["causes"][c]) for c in sim.CAUSES)
        lines.append(f"| {NAMES[s]} | {format_metric(row['rate'], 2)} | "
                     f"{format_metric(row['ci_low'], 2)}–{format_metric(row['ci_high'], 2)} | "
                     f"{format_metric(row['on_part'], 2)} | "
                     f"{format_metric(row['pick_on_part'], 2)} | "
                     f"{format_metric(row['slip'] * 1000, 1)} | {row['n']} | {causes} |")
    by_kind = {}
    lines += ["", "Part check: per object kind, a grasp at the centre of its visible graspable "
              "part vs one at the centre of the rest:", "",
              "| kind | graspable part: success | n | rest: success | n |",
              "| --- | --- | --- | --- | --- |"]
    for kind in scenes.OBJECT_KINDS:
        on, off = (sim.summarize(checks.get((kind, g), [])) for g in (True, False))
        if on["n"] or off["n"]:
            by_kind[kind] = {"graspable": on, "rest": off}
            lines.append(f"| {kind} | {format_metric(on['rate'], 2)} | {on['n']} | "
                         f"{format_metric(off['rate'], 2)} | {off['n']} |")
    lines += ["", f"{len(rows)} grasps simulated, {per_grasp:.3f} s each (wall, including "
              f"the model build); whole run {seconds:.0f} s."]
    goals = _goals(success)
    lines += [""] + [f"goal {name}: {'PASS' if ok else 'FAIL'}" for name, ok in goals.items()]
    return {"success": success, "by_kind": by_kind, "goals": goals, "scenes": args.scenes,
            "seed": args.seed, "seconds": seconds, "seconds_per_grasp": per_grasp,
            "markdown": "\n".join(lines) + "\n"}


def _goals(success: dict) -> dict[str, bool]:
    """The issue's goals, where the scorers they compare were run."""
    goals = {}
    head, base, centre = (success.get(s) for s in ("head", "baseline", "centroid"))
    if head and base:
        goals["head >= baseline + 0.3"] = head["rate"] >= base["rate"] + 0.3
    if head:
        goals["head >= 0.7"] = head["rate"] >= 0.7
        goals["head >= 0.95, <= 1 collision (#25)"] = (head["rate"] >= 0.95 and
                                                      head["causes"]["collided"] <= 1)
    if head and centre:
        goals["head >= centroid"] = head["rate"] >= centre["rate"]
        goals["head on a graspable part far more often than centroid (+0.3)"] = \
            head["on_part"] >= centre["on_part"] + 0.3
    return goals


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=SCENES)
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--head", type=Path, help="trained head (default: train the demo's)")
    parser.add_argument("--pairs", type=int, default=demo.PAIRS,
                        help="simulated preferences when training the demo's head")
    parser.add_argument("--scorers", default=",".join(SCORERS),
                        help=f"comma-separated, of {', '.join(SCORERS)}")
    parser.add_argument("--pictures", type=int, default=3, help="scenes in grasps.png")
    parser.add_argument("--no-part-check", dest="part_check", action="store_false",
                        help="leave out the part check (two grasps per object and scene: "
                             "most of the simulation time)")
    parser.add_argument("--poses", choices=("node", "geometry"), default="node",
                        help="how the head's and the baseline's picks become grasps: the "
                             "node's own 3D grasps (core/grasps.py, from the rendered depth), "
                             "or simulation.pose_at_pixel from the scene's exact geometry "
                             "(default: %(default)s)")
    parser.add_argument("--output", type=Path, default=Path("results/grasp_success"))
    parser.add_argument("--json", type=Path, help="write the figures here as JSON")
    args = parser.parse_args(argv)
    args.scorers = [s.strip() for s in args.scorers.split(",") if s.strip()]
    if unknown := sorted(set(args.scorers) - set(SCORERS)):
        parser.error(f"--scorers: unknown {', '.join(unknown)} (of {', '.join(SCORERS)})")
    if args.scenes < 1:
        parser.error("--scenes must be at least 1")
    if (used := used_seeds().get(args.seed)) is not None:
        parser.error(f"--seed {args.seed} draws the scenes of {used}: pick another")
    try:
        report = run(args)
    except AffordanceError as exc:
        print(f"grasp_success: {exc}", file=sys.stderr)
        return 2
    print(report.pop("markdown"))
    if args.json:
        atomic.write_text(args.json, json.dumps(json_ready(report), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
