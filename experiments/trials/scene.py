"""One trial scene: settle the scene, build the pipeline (with the scripted user in Click-and-Grasp), step the
simulator, let the referee judge each attempt once the released object has landed, and stop by the protocol's
rules. Ground truth (body poses, the clicker's target) reaches the referee only; the robot's blocks never see it.

    records = run_scene(config, job, out, emit=print)   # AttemptRecord ... SceneRecord, as JSON dicts
"""

import os
import time
import traceback
from pathlib import Path

import numpy as np

from experiments.trials import referee
from experiments.trials.config import SceneJob, TrialsConfig, pick_for, scenario_for
from experiments.trials.records import AttemptRecord, SceneRecord

# Seconds after a report before its attempt is judged: the released object has landed by then.
LANDING_TIME = 0.5

_MESHCAT = None


def _meshcat():
    global _MESHCAT
    if _MESHCAT is None:
        from station.meshcat_tools import start_meshcat

        _MESHCAT = start_meshcat()
    return _MESHCAT


def run_scene(config: TrialsConfig, job: SceneJob, out: Path, emit=None, use_meshcat: bool = True) -> list[dict]:
    """Runs one scene; returns its records as JSON dicts (attempts, then the scene record) and passes each to
    `emit` as soon as it is judged. Never raises for a failing simulation: the scene record then carries the
    error."""
    emit = emit or (lambda record: None)
    records: list[dict] = []
    start_wall = time.perf_counter()
    scene = SceneRecord(job.key, job.detector, job.setting, job.index, job.seed, objects=job.n_objects)

    def judged(record: AttemptRecord) -> None:
        data = record.to_json()
        emit(data)
        records.append(data)

    try:
        _simulate(config, job, out / "scenes" / job.key, scene, judged, use_meshcat)
    except Exception as e:  # one bad scene must not end the run
        scene = SceneRecord(job.key, job.detector, job.setting, job.index, job.seed, objects=job.n_objects,
                            error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc(limit=6))
    scene.wall_s = round(time.perf_counter() - start_wall, 2)
    data = scene.to_json()
    emit(data)
    records.append(data)
    return records


class _Simulation:
    """The built pipeline of one scene with the handles the loop reads (the simulator's ground truth included)."""

    def __init__(self, config: TrialsConfig, job: SceneJob, use_meshcat: bool):
        from pydrake.systems.analysis import Simulator

        from experiments.pipeline import PipelineConfig, build_pipeline
        from experiments.trials.clicker import ScriptedClicker
        from station.clutter import resolve_clutter, scene_for

        scenario = scenario_for(config, job)
        t0 = time.perf_counter()
        scene = scene_for(scenario)
        self.settle_s = time.perf_counter() - t0
        self.scenario = scenario = resolve_clutter(scenario, scene.models())  # the workspace follows the region
        pick = pick_for(config, job)
        self.max_attempts = pick.max_attempts
        detector = config.detector
        pipeline_config = PipelineConfig(scenario=scenario, detector=job.detector,
                                         log_checkpoint=detector.log_checkpoint,
                                         heatmap_checkpoint=detector.heatmap_checkpoint,
                                         graspness_checkpoint=detector.graspness_checkpoint, guidance=detector.guidance,
                                         flexlog=detector.flexlog, antipodal=detector.antipodal, pick=pick,
                                         seed=job.seed)
        self.meshcat = _meshcat() if (use_meshcat and config.replay) else None
        if self.meshcat is not None:
            self.meshcat.Delete()
            self.meshcat.DeleteRecording()
        self.reachable = referee.reachable_in(scenario)
        self.clicker = None
        if job.setting == "click":
            cam = scenario.camera
            self.clicker = ScriptedClicker(cam.width, cam.height, object_labels=[], q_home=scenario.robot.q0,
                                           seed=job.seed, clickable=self.reachable)
        self.diagram, parts = build_pipeline(pipeline_config, meshcat=self.meshcat, scene=scene,
                                             guidance_system=self.clicker)
        self.station, self.station_parts = parts.station, parts.station_parts
        self.plant, self.bodies = self.station_parts.plant, self.station_parts.object_bodies
        self.names = [f"{i:02d}:{m.name}" for i, m in enumerate(self.station_parts.object_models)]
        if self.clicker is not None:
            self.clicker.set_object_labels([int(b.index()) for b in self.bodies])
        self.label_to_name = {int(b.index()): n for b, n in zip(self.bodies, self.names, strict=True)}
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self.station_context = self.station.GetMyContextFromRoot(self.context)
        cam = scenario.camera.name
        self.first_rgb = np.array(self.station.GetOutputPort(f"{cam}.rgb_image").Eval(
            self.station_context).data)[:, :, :3].copy()
        self.X_WC = self.station.GetOutputPort(f"{cam}.X_WC").Eval(self.station_context).GetAsMatrix4()
        if self.station_parts.visualizer is not None:
            self.station_parts.visualizer.StartRecording()
        self.attempts_port = self.diagram.GetOutputPort("attempts")
        self.contacts_port = self.station.GetOutputPort("contact_results")
        self.watched = _robot_bodies_to_watch(self.plant, self.station_parts)

    def positions(self) -> dict[str, np.ndarray]:
        poses = [self.plant.EvalBodyPoseInWorld(self.plant_context, b).translation() for b in self.bodies]
        return dict(zip(self.names, poses, strict=True))

    def reports(self) -> list:
        return self.attempts_port.Eval(self.context)

    def robot_contacts(self) -> set[str]:
        return _robot_contacts(self.contacts_port.Eval(self.station_context), self.plant, self.watched)

    def click(self):
        """The scripted user's latest click (its `click` port), None outside Click-and-Grasp."""
        if self.clicker is None:
            return None
        return self.clicker.GetOutputPort("click").Eval(self.clicker.GetMyContextFromRoot(self.context))


def _simulate(config: TrialsConfig, job: SceneJob, scene_dir: Path, scene: SceneRecord, judged,
              use_meshcat: bool) -> None:
    """Runs the scene, passing each judged AttemptRecord to `judged` and filling in `scene`."""
    from station.object_bodies import limit_spin

    sim = _Simulation(config, job, use_meshcat)
    base = dict(key=job.key, detector=job.detector, setting=job.setting, scene=job.index, seed=job.seed)
    collisions: set[str] = set()  # robot-environment contacts seen since the last judged attempt
    positions = sim.positions()
    before = referee.states_of(positions)
    n_judged, successes, failures_in_a_row, t, spin_limited = 0, 0, 0, 0.0, 0
    chosen = []
    stop = ""
    sim_wall = time.perf_counter()
    while not stop:
        t = round(t + config.step, 6)
        sim.simulator.AdvanceTo(t)
        # The numerical safeguard against runaway spins (`station.object_bodies.limit_spin`); the scene record
        # counts body x check ("spin_limited").
        spin_limited += len(limit_spin(sim.plant, sim.plant_context, sim.bodies))
        collisions |= sim.robot_contacts()
        reports = sim.reports()
        while n_judged < len(reports) and t - reports[n_judged].end_time >= LANDING_TIME:
            report = reports[n_judged]
            new_positions = sim.positions()
            after = referee.states_of(new_positions)
            click = sim.click()
            target, pixel = None, None
            if click is not None:
                label, u, v = click.click_for(report.attempt)
                target, pixel = sim.label_to_name.get(label, "nothing visible"), [int(u), int(v)]
            outcome, reason, grasped = referee.judge(report, before, after, positions, target)
            record = AttemptRecord(
                **base, attempt=report.attempt, outcome=outcome, reason=reason, target=target,
                grasped_object=grasped,
                grasp=[round(float(x), 6) for x in report.grasp.to_row()] if report.grasp is not None else [],
                detection_s=round(report.detection_time, 4), planning_s=round(report.planning_time, 4),
                execution_s=round(report.end_time - report.start_time, 3),
                candidates_tried=report.candidates_tried, contact=report.contact,
                knocked_off=referee.knocked_off(before, after), robot_contacts=sorted(collisions),
                sim_time=round(report.end_time, 3), detection_reason=report.detection_reason, click=pixel)
            judged(record)
            if report.grasp is not None:
                chosen.append((report.grasp.to_row(), outcome == "success"))
            successes += outcome == "success"
            failures_in_a_row = 0 if outcome == "success" else failures_in_a_row + 1
            before, positions = after, new_positions
            collisions = set()
            n_judged += 1
            stop = referee.stop_after_attempt(before, positions, sim.reachable, failures_in_a_row, n_judged,
                                              config.max_failures_in_a_row, sim.max_attempts)
            if stop:
                break
        if not stop and sim.clicker is not None and n_judged == len(reports):
            stop = referee.nothing_to_click(sim.click(), n_judged, before)
        if not stop and t >= config.max_scene_time:
            stop = f"simulated time limit ({config.max_scene_time:.0f} s)"
    sim_wall = time.perf_counter() - sim_wall
    files = _write_files(sim, scene_dir, chosen)
    final_positions = sim.positions()
    final = referee.states_of(final_positions)
    scene.attempts, scene.successes = n_judged, successes
    scene.in_bin = sum(s == "bin" for s in final.values())
    scene.off_table = sum(s == "off" for s in final.values())
    scene.left_on_table = sum(s == "table" for s in final.values())
    scene.cleared, scene.stop = not any(s == "table" for s in final.values()), stop
    scene.left_at = {n: [round(float(x), 3) for x in final_positions[n]] for n in sim.names if final[n] == "table"}
    scene.sim_time, scene.settle_s, scene.sim_wall_s = round(t, 2), round(sim.settle_s, 2), round(sim_wall, 2)
    scene.spin_limited, scene.object_names = spin_limited, sim.names
    scene.files = {k: os.path.relpath(v, scene_dir.parent.parent) for k, v in files.items()}


def _write_files(sim: _Simulation, scene_dir: Path, chosen: list) -> dict[str, str]:
    """The first view with every chosen grasp drawn, and the Meshcat replay when one was recorded."""
    from experiments.trials.report import draw_grasps
    from station.meshcat_tools import save_replay

    scene_dir.mkdir(parents=True, exist_ok=True)
    files = {"first_view": str(draw_grasps(scene_dir / "first_view.png", sim.first_rgb, sim.X_WC,
                                           sim.scenario.camera.intrinsics(), chosen))}
    if sim.station_parts.visualizer is not None:
        files["replay"] = str(save_replay(sim.meshcat, sim.station_parts.visualizer, scene_dir / "replay.html"))
    return files


def _robot_bodies_to_watch(plant, station_parts) -> dict[int, str]:
    """Robot bodies whose contacts count as collisions: every arm link, and the gripper's bodies except the
    fingers (the fingers touch what they grasp)."""
    watched = {}
    for instance in (station_parts.arm, station_parts.gripper):
        for index in plant.GetBodyIndices(instance):
            body = plant.get_body(index)
            if instance == station_parts.gripper and ("finger" in body.name() or "pad" in body.name()):
                continue
            watched[int(index)] = body.name()
    return watched


def _robot_contacts(contact_results, plant, watched: dict[int, str]) -> set[str]:
    """'robot body / other body' for each point contact of a watched robot body (sampled every step)."""
    found = set()
    for i in range(contact_results.num_point_pair_contacts()):
        info = contact_results.point_pair_contact_info(i)
        pair = (info.bodyA_index(), info.bodyB_index())
        for mine, other in (pair, pair[::-1]):
            if int(mine) in watched and int(other) not in watched:
                found.add(f"{watched[int(mine)]} / {plant.get_body(other).name()}")
    return found
