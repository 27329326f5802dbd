"""Station speed: scene generation and settling, depth rendering, real-time factor while the arm moves.

    python -m experiments.benchmark_station --out runs/benchmark_station [--scenes 3] [--objects 8]

For each of `--scenes` seeds: generates and settles a cluttered scene of `--objects` objects, builds the
station, renders the camera (ideal depth, noisy depth, RGB + label) several times, and simulates the arm
sweeping between two tool poses over the clutter (gripper opening and closing) without Meshcat. Writes
`report.json` and `report.md` with medians and per-scene numbers.
"""

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.trajectories import PiecewisePolynomial

from station.clutter import SettleReport, generate_scene
from station.drive import drive_station
from station.kinematics import solve_tool_pose
from station.scenario import load_scenario
from station.station import make_station_with_parts


def _time(fn, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def bench_scene(seed: int, objects: int, sim_seconds: float) -> dict:
    scenario = load_scenario("demo", text=f"seed: {seed}\nobjects: {{count: {objects}}}")
    reports: list[SettleReport] = []
    t = time.perf_counter()
    scene = generate_scene(scenario, report=reports)
    generate_s = time.perf_counter() - t

    t = time.perf_counter()
    station, parts = make_station_with_parts(scenario, scene=scene)
    build_s = time.perf_counter() - t
    q0 = np.asarray(scenario.robot.q0)
    q_a = solve_tool_pose(parts.plant, np.array([0.45, -0.1, 0.25]), q0)
    q_b = solve_tool_pose(parts.plant, np.array([0.55, 0.12, 0.18]), q_a)

    builder = DiagramBuilder()
    builder.AddSystem(station)
    period = sim_seconds / 4
    times = np.linspace(0.0, sim_seconds, 5)
    arm = PiecewisePolynomial.CubicShapePreserving(times, np.column_stack([q0, q_a, q_b, q_a, q_b]),
                                                   zero_end_point_derivatives=True)
    width = PiecewisePolynomial.ZeroOrderHold(times, np.array([[0.085, 0.0, 0.085, 0.0, 0.085]]))
    drive_station(builder, station, arm, width, 40.0)
    simulator = Simulator(builder.Build())
    simulator.Initialize()
    context = simulator.get_mutable_context()
    station_context = station.GetMyContextFromRoot(context)
    sensor = parts.camera.sensor
    sensor_context = sensor.GetMyContextFromRoot(context)

    renders: dict[str, list[float]] = {"depth_ideal": [], "depth_noisy": [], "rgb": [], "label": []}
    sim_wall = 0.0
    for t_end in np.arange(period / 2, sim_seconds + 1e-9, period / 2):
        t = time.perf_counter()
        simulator.AdvanceTo(t_end)
        sim_wall += time.perf_counter() - t
        # A new time invalidates the cached images: each Eval below renders once.
        renders["depth_ideal"] += _time(lambda: sensor.depth_image_32F_output_port().Eval(sensor_context), 1)
        renders["depth_noisy"] += _time(lambda: station.GetOutputPort("camera0.depth_image").Eval(station_context),
                                        1)
        renders["rgb"] += _time(lambda: sensor.color_image_output_port().Eval(sensor_context), 1)
        renders["label"] += _time(lambda: sensor.label_image_output_port().Eval(sensor_context), 1)
    q = station.GetOutputPort("ur5e.state_estimated").Eval(station_context)[:6]
    return {
        "seed": seed,
        "objects": len(scene.objects),
        "generate_and_settle_s": generate_s,
        "settle_sim_s": reports[0].sim_time,
        "pours": reports[0].pours,
        "station_build_s": build_s,
        "simulated_s": sim_seconds,
        "sim_wall_s": sim_wall,
        "real_time_factor": sim_seconds / sim_wall,
        "final_tracking_error_rad": float(np.max(np.abs(q - q_b))),
        # The first render of a station includes the renderer's start-up; report the steady state.
        **{f"render_{k}_ms": 1e3 * float(np.median(v[1:])) for k, v in renders.items()},
    }


def run(out: Path, scenes: int, objects: int, sim_seconds: float) -> dict:
    rows = [bench_scene(seed, objects, sim_seconds) for seed in range(scenes)]
    keys = [k for k in rows[0] if k not in ("seed",)]
    summary = {k: float(np.median([r[k] for r in rows])) for k in keys}
    report = {"machine": {"processor": platform.processor() or platform.machine(), "python": platform.python_version()},
              "scenes": scenes, "objects": objects, "median": summary, "per_scene": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = ["# Station benchmark", "", f"{scenes} cluttered scenes of {objects} seen objects, no Meshcat.", "",
             "| quantity | median |", "|---|---|"]
    lines += [f"| {k} | {v:.4g} |" for k, v in summary.items()]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.benchmark_station",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/benchmark_station"))
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--objects", type=int, default=8)
    parser.add_argument("--sim_seconds", type=float, default=6.0)
    args = parser.parse_args(argv)
    run(args.out, args.scenes, args.objects, args.sim_seconds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
