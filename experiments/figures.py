"""The README's detection figure: the first camera view of a settled YCB scene with FlexLoG's best grasps drawn.

    python -m experiments.figures --out docs/images   # writes detection.png (a few seconds)
"""

import argparse
from pathlib import Path

import numpy as np


def detection_figure(out: Path, seed: int = 2, objects: int = 8, grasps: int = 10, spacing: float = 0.05) -> Path:
    """Renders the `demo` scenario's camera over `objects` YCB scans (seeded), runs the shipped FlexLoG with
    heatmap guidance inside the robot's workspace and draws its best grasps, at most `grasps`, each `spacing` m
    from the better ones (so that one object does not take them all; green: they are predictions, not
    attempts), numbered by rank."""
    from experiments.pipeline import station_workspace
    from experiments.trials.report import draw_grasps
    from flexlog.detector import FlexLoG
    from flexlog.geometry import Intrinsics
    from flexlog.guidance import Heatmap
    from station.clutter import resolve_clutter, scene_for
    from station.render import render_scene
    from station.scenario import load_scenario

    scenario = load_scenario("demo", text=f"seed: {seed}\nobjects: {{split: ycb, count: {objects}}}")
    scene = scene_for(scenario)
    scenario = resolve_clutter(scenario, scene.models())
    view = render_scene(scenario, scene)[0]
    detector = FlexLoG.pretrained()
    detector.config.workspace = station_workspace(scenario)
    intrinsics = Intrinsics.from_matrix(view.K, view.depth.shape[1], view.depth.shape[0])
    detection = detector.detect(view.depth, intrinsics, Heatmap(k=48), X_WC=view.X_WC, seed=seed)
    rows = []
    for row in detection.grasps.to_rows():
        if all(np.linalg.norm(row[13:16] - kept[13:16]) >= spacing for kept in rows):
            rows.append(row)
        if len(rows) == grasps:
            break
    return draw_grasps(Path(out) / "detection.png", view.rgb, view.X_WC, view.K, [(row, True) for row in rows])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--seed", type=int, default=2)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    print(detection_figure(args.out, seed=args.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
