"""The station demo: build a scenario, settle its clutter, exercise the gripper and the arm, render the camera.

    python -m station --out_dir runs/station_demo [--config_name demo] [--config_text "seed: 3"]

Writes rgb.png, depth.png (colour-mapped), label.png, depth.npy, scene.yaml (the settled scene; reload it with
`clutter: {scene_file: ...}`), replay.html (Meshcat recording), scenario.yaml (the resolved config) and
summary.json (timings), and prints where everything is.
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.trajectories import PiecewisePolynomial

from flexlog.config import check_out_folder
from station import images
from station.clutter import scene_for
from station.drive import drive_station
from station.kinematics import solve_tool_pose
from station.meshcat_tools import meshcat_allowed, save_replay, start_meshcat
from station.scenario import Scenario, ScenarioError, dump_scenario, load_scenario
from station.scene import save_scene
from station.station import make_station_with_parts

# Tool positions (world, m; tool pointing down) the demo moves through after exercising the gripper.
DEMO_TOOL_POSITIONS = {
    "above_clutter": [0.5, 0.0, 0.30],
    "low_over_clutter": [0.5, 0.0, 0.16],
    "over_bin": [0.0, -0.48, 0.30],
}


def _git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _arm_trajectory(plant, q0: np.ndarray) -> tuple[PiecewisePolynomial, PiecewisePolynomial]:
    """Arm waypoints and gripper widths over time (first-order hold between waypoints)."""
    wp = {"home": q0}
    q_guess = q0
    for name, p_WT in DEMO_TOOL_POSITIONS.items():
        wp[name] = q_guess = solve_tool_pose(plant, np.asarray(p_WT), q_guess)
    # time, arm configuration, gripper width
    script = [(0.0, wp["home"], 0.085), (0.6, wp["home"], 0.085), (1.4, wp["home"], 0.0), (2.2, wp["home"], 0.085),
              (3.7, wp["above_clutter"], 0.085), (4.7, wp["low_over_clutter"], 0.085),
              (5.7, wp["above_clutter"], 0.085), (7.2, wp["over_bin"], 0.085), (8.7, wp["home"], 0.085),
              (9.2, wp["home"], 0.085)]
    times = [s[0] for s in script]
    arm = PiecewisePolynomial.FirstOrderHold(times, np.column_stack([s[1] for s in script]))
    width = PiecewisePolynomial.FirstOrderHold(times, np.array([[s[2] for s in script]]))
    return arm, width


def run(scenario: Scenario, out_dir: Path, use_meshcat: bool = True) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "scenario.yaml").write_text(f"# git revision {_git_revision()}\n" + dump_scenario(scenario))
    meshcat = start_meshcat() if use_meshcat else None

    t0 = time.perf_counter()
    scene = scene_for(scenario)
    settle_wall = time.perf_counter() - t0
    save_scene(scene, out_dir / "scene.yaml")

    builder = DiagramBuilder()
    station, parts = make_station_with_parts(scenario, meshcat=meshcat, scene=scene)
    builder.AddNamedSystem("station", station)
    arm_traj, width_traj = _arm_trajectory(parts.plant, np.asarray(scenario.robot.q0))
    drive_station(builder, station, arm_traj, width_traj, scenario.robot.gripper_force0)
    diagram = builder.Build()

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    station_context = station.GetMyContextFromRoot(context)
    simulator.Initialize()

    # Render the camera before the arm moves: the first view a perception system would get.
    cam = scenario.camera.name
    t_render = time.perf_counter()
    depth = images.depth_array(station.GetOutputPort(f"{cam}.depth_image").Eval(station_context))
    render_first = time.perf_counter() - t_render
    rgb = images.rgb_array(station.GetOutputPort(f"{cam}.rgb_image").Eval(station_context))
    label = images.label_array(station.GetOutputPort(f"{cam}.label_image").Eval(station_context))
    files = {
        "rgb": images.write_rgb_png(out_dir / "rgb.png", rgb),
        "depth": images.write_png(out_dir / "depth.png", images.depth_to_colormap(depth)),
        "label": images.write_png(out_dir / "label.png", images.label_to_colormap(label)),
    }
    np.save(out_dir / "depth.npy", depth)
    files["depth_npy"] = out_dir / "depth.npy"

    if parts.visualizer is not None:
        parts.visualizer.StartRecording()
    # Simulate in chunks; after each, time one depth render (ideal image: a new time means a new render).
    ideal_port = parts.camera.sensor.depth_image_32F_output_port()
    sensor_context = parts.camera.sensor.GetMyContextFromRoot(context)
    end_time = arm_traj.end_time()
    render_times, sim_wall = [], 0.0
    for t in np.arange(0.5, end_time + 1e-9, 0.5):
        t_sim = time.perf_counter()
        simulator.AdvanceTo(min(t, end_time))
        sim_wall += time.perf_counter() - t_sim
        t_render = time.perf_counter()
        ideal_port.Eval(sensor_context)
        render_times.append(time.perf_counter() - t_render)
    if parts.visualizer is not None:
        files["replay"] = save_replay(meshcat, parts.visualizer, out_dir / "replay.html")

    state = station.GetOutputPort("ur5e.state_estimated").Eval(station_context)
    tracking_error = float(np.max(np.abs(state[:6] - arm_traj.value(end_time).ravel())))
    summary = {
        "objects": len(scene.objects),
        "scene_generation_s": round(settle_wall, 3),
        "simulated_s": end_time,
        "simulation_wall_s": round(sim_wall, 3),
        "real_time_factor": round(end_time / sim_wall, 3),
        "first_depth_render_s": round(render_first, 4),
        "depth_render_s": round(float(np.median(render_times)), 4),
        "final_arm_tracking_error_rad": tracking_error,
        "valid_depth_fraction": float(np.mean(depth > 0)),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    files["summary"] = out_dir / "summary.json"
    files["scene"] = out_dir / "scene.yaml"
    files["scenario"] = out_dir / "scenario.yaml"
    print(json.dumps(summary, indent=2))
    print(f"Wrote to {out_dir}:")
    for name, path in files.items():
        print(f"  {name:10s} {path}")
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m station", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out_dir", type=Path, default=Path("runs/station_demo"))
    parser.add_argument("--config_file", type=Path, default=None, help="scenario YAML (default: the shipped one)")
    parser.add_argument("--config_name", default="demo", help="scenario name in the file")
    parser.add_argument("--config_text", default=None, help="YAML overrides, e.g. 'seed: 3'")
    parser.add_argument("--no_meshcat", action="store_true", help="skip Meshcat and the replay")
    args = parser.parse_args(argv)
    try:  # everything checked before anything is written to --out_dir
        scenario = load_scenario(name=args.config_name, file=args.config_file, text=args.config_text)
        check_out_folder(args.out_dir, "--out_dir")
        if not args.no_meshcat and not meshcat_allowed():
            raise ValueError("Meshcat is disabled here (DRAKE_ALLOW_NETWORK); pass --no_meshcat")
    except (ScenarioError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    run(scenario, args.out_dir, use_meshcat=not args.no_meshcat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
