"""IK + motion planning over pick problems in settled clutter scenes, for several OMPL planners in one run.

    python -m experiments.benchmark_planning --out runs/benchmark_planning --scenes 12 --grasps 10 \
        --planners RRTConnect BKPIECE1

A pick problem: in a settled cluttered scene seen by the station camera, a ranked grasp from the antipodal
detector (any grasp source works; the baseline needs no weights) and the arm at home. IK gives the pre-grasp
configuration (8 cm back along the approach); a problem is "feasible" when that configuration exists within the
joint limits and is collision-free in the planning scene built from the observed cloud. Each planner then plans
from home to it, and the plan is timed with TOPPRA. Reports, per planner: success rate over feasible problems,
planning time median and p95, trajectory duration, plus IK/feasibility counts. Writes report.json / report.md.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from experiments.pipeline import station_workspace
from flexlog.baselines.antipodal import AntipodalConfig, AntipodalDetector
from flexlog.geometry import Intrinsics
from planning.collision import CollisionConfig, PlanningScene, obstacle_boxes, points_from_depth
from planning.ik import solve_grasp
from planning.ompl_planner import PlannerConfig, plan
from planning.pick import first_valid_configuration
from planning.timing import TimingConfig, retime
from station import ur5e
from station.clutter import scene_for
from station.render import render_scene
from station.scenario import load_scenario

PREGRASP = 0.08


def pick_problems(seed: int, objects: int, grasps_per_scene: int, collision: CollisionConfig):
    """(planning scene, q_home, [(grasp index, q_pre or None, reason)]) for one rendered scene."""
    scenario = load_scenario("demo", text=f"seed: {seed}\nobjects: {{split: novel, count: {objects}}}")
    view = render_scene(scenario, scene_for(scenario))[0]
    intrinsics = Intrinsics.from_matrix(view.K, view.depth.shape[1], view.depth.shape[0])
    baseline = AntipodalDetector(AntipodalConfig(workspace=station_workspace(scenario)))
    grasps = baseline.detect(view.depth, intrinsics, None, X_WC=view.X_WC, seed=seed).grasps
    points = points_from_depth(view.depth, intrinsics, view.X_WC)
    scene = PlanningScene.build(scenario, obstacle_boxes(points, collision), collision.voxel, config=collision)
    q_home = np.asarray(scenario.robot.q0)
    problems = []
    for i in range(min(grasps_per_scene, len(grasps))):
        X_pre = grasps.X[i].copy()
        X_pre[:3, 3] -= PREGRASP * X_pre[:3, 0]
        if not solve_grasp(X_pre, float(grasps.depth[i]), q_home).ok:
            problems.append((i, None, "unreachable"))
            continue
        # Among all IK solutions (both jaw orders), the collision-free one closest to home, as pick.py chooses.
        found = first_valid_configuration(X_pre, float(grasps.depth[i]), q_home, scene.is_valid)
        problems.append((i, None, "pre-grasp in collision") if found is None else (i, found[0], ""))
    return scene, q_home, problems


def run(out: Path, scenes: int, objects: int, grasps_per_scene: int, planners: list[str], time_limit: float,
        seed_offset: int) -> dict:
    collision = CollisionConfig()
    rows = {name: {"times": [], "durations": [], "ok": 0, "failures": {}} for name in planners}
    counts = {"problems": 0, "feasible": 0, "unreachable": 0, "pre-grasp in collision": 0, "straight_line_free": 0}
    for s in range(scenes):
        scene, q_home, problems = pick_problems(seed_offset + s, objects, grasps_per_scene, collision)
        for _, q_goal, reason in problems:
            counts["problems"] += 1
            if q_goal is None:
                counts[reason] += 1
                continue
            counts["feasible"] += 1
            counts["straight_line_free"] += int(scene.edge_valid(q_home, q_goal))
            for name in planners:
                # Always through OMPL: the straight-line shortcut would otherwise solve most problems alone.
                config = PlannerConfig(planner=name, time_limit=time_limit, seed=s, straight_line_first=False)
                start = time.perf_counter()
                result = plan(q_home, [q_goal], scene.is_valid, scene.edge_valid, ur5e.Q_LOWER, ur5e.Q_UPPER, config)
                elapsed = time.perf_counter() - start
                row = rows[name]
                row["times"].append(elapsed)
                if result.ok:
                    timed = retime(result.path, TimingConfig())
                    if timed.ok:
                        row["ok"] += 1
                        row["durations"].append(timed.duration)
                        continue
                    reason = f"timing: {timed.reason}"
                else:
                    reason = result.reason
                row["failures"][reason] = row["failures"].get(reason, 0) + 1
        print(f"scene {s + 1}/{scenes}: {counts}", flush=True)
    summary = []
    for name, row in rows.items():
        t = np.asarray(row["times"]) if row["times"] else np.array([np.nan])
        summary.append({"planner": name, "feasible_problems": counts["feasible"],
                        "success_rate": row["ok"] / max(counts["feasible"], 1),
                        "planning_time_median_s": float(np.median(t)),
                        "planning_time_p95_s": float(np.percentile(t, 95)),
                        "trajectory_duration_median_s": (float(np.median(row["durations"])) if row["durations"]
                                                         else None),
                        "failures": row["failures"]})
    report = {"scenes": scenes, "objects": objects, "grasps_per_scene": grasps_per_scene, "time_limit": time_limit,
              "counts": counts, "planners": summary}
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = ["# Planning benchmark", "",
             f"{scenes} cluttered scenes of {objects} novel objects, up to {grasps_per_scene} antipodal grasps each: "
             f"{counts['problems']} pick problems, {counts['feasible']} with a reachable, collision-free pre-grasp "
             f"({counts['unreachable']} unreachable, {counts['pre-grasp in collision']} pre-grasp in collision); "
             f"{counts['straight_line_free']} of the feasible ones are solvable by the direct move. "
             f"Home -> pre-grasp, always through OMPL (no straight-line shortcut), time limit {time_limit} s.", "",
             "| planner | success (feasible) | planning median | planning p95 | trajectory median | failures |",
             "|---|---|---|---|---|---|"]
    for r in summary:
        dur = f"{r['trajectory_duration_median_s']:.2f} s" if r["trajectory_duration_median_s"] else "-"
        lines.append(f"| {r['planner']} | {100 * r['success_rate']:.1f} % | "
                     f"{1e3 * r['planning_time_median_s']:.1f} ms | {1e3 * r['planning_time_p95_s']:.1f} ms | {dur} | "
                     f"{r['failures'] or '-'} |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.benchmark_planning",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/benchmark_planning"))
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--objects", type=int, default=8)
    parser.add_argument("--grasps", type=int, default=10, help="grasps (pick problems) per scene")
    parser.add_argument("--planners", nargs="+", default=["RRTConnect", "BKPIECE1"])
    parser.add_argument("--time_limit", type=float, default=1.0)
    parser.add_argument("--seed_offset", type=int, default=2_000_000)
    args = parser.parse_args(argv)
    run(args.out, args.scenes, args.objects, args.grasps, args.planners, args.time_limit, args.seed_offset)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
