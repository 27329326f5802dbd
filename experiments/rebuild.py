"""Rebuild the first view of a trial scene and test its first grasp's pad contact again.

A scene's first attempt is deterministic from the run's config and the scene's key: the same objects settle in the
same poses and the camera sees the same depth image. Later attempts depend on what the robot did before, so only
attempt 0 is rebuilt.

    python -m experiments.rebuild --run runs/trials --key flexlog-cluttered-03 --out view.npz

prints the recorded outcome and the contact test of the executed grasp at its depth, and writes the observed points
near the grasp (world frame), their shadow surface, the grasp row and the camera into `--out` (a compact fixture
for tests and for looking at a failure).
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments.trials import load_config, read_results, scenario_for, scene_jobs

NEAR = 0.15  # m: the points kept around the grasp point


def first_attempt(run: Path, key: str) -> dict:
    """The record of attempt 0 of scene `key` in the run folder's results.jsonl."""
    for row in read_results(run / "results.jsonl"):
        if row.get("type") == "attempt" and row.get("key") == key and row.get("attempt") == 0:
            return row
    raise SystemExit(f"{run}/results.jsonl has no attempt 0 of scene {key!r}")


def rebuild(run: Path, key: str) -> dict:
    """The first view of scene `key` of the run in `run`: observed points, surface, grasp row, K, X_WC."""
    from flexlog.geometry import Intrinsics
    from planning.collision import points_from_depth
    from planning.contact import surface_points
    from station.clutter import scene_for
    from station.render import render_scene

    config = load_config(file=str(run / "config.yaml"))
    job = next((j for j in scene_jobs(config) if j.key == key), None)
    if job is None:
        raise SystemExit(f"scene {key!r} is not a scene of the run's config ({run}/config.yaml)")
    scenario = scenario_for(config, job)
    view = render_scene(scenario, scene_for(scenario))[0]
    h, w = view.depth.shape
    points = points_from_depth(view.depth, Intrinsics.from_matrix(view.K, w, h), view.X_WC)
    surface = surface_points(points, view.depth, view.K, view.X_WC, above=config.pick.table_band)
    row = first_attempt(run, key)
    grasp = np.asarray(row["grasp"], dtype=float)

    def near(p: np.ndarray) -> np.ndarray:
        return p[np.linalg.norm(p - grasp[13:16], axis=1) < NEAR]

    return {"points": near(points).astype(np.float32), "surface": near(surface).astype(np.float32),
            "grasp": grasp, "K": view.K, "X_WC": view.X_WC, "outcome": row["outcome"], "reason": row["reason"],
            "object": str(row.get("grasped_object"))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, type=Path, help="a trials run folder")
    parser.add_argument("--key", required=True, help="a scene key, e.g. flexlog-cluttered-03")
    parser.add_argument("--out", type=Path, help="write the rebuilt view here (.npz)")
    args = parser.parse_args(argv)
    from flexlog.grasp import GraspSet
    from planning.contact import check_contacts
    from planning.pick import PickConfig

    view = rebuild(args.run, args.key)
    grasp = GraspSet.from_rows(view["grasp"][None], frame="W")
    verdict = check_contacts(view["surface"], grasp.X[0], PickConfig().open_width, float(grasp.depth[0]))
    print(f"{args.key} attempt 0: {view['outcome']} {view['reason']} ({view['object']})")
    print(f"contact at depth {grasp.depth[0] * 1000:.0f} mm: {json.dumps(verdict.summary())}")
    if args.out:
        np.savez_compressed(args.out, **{k: np.asarray(v) for k, v in view.items()})
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
