"""Scripted real-world-style trials in simulation: the paper's Cluttered, Random Arranged and Click-and-Grasp
settings (Section V-C, Table IV), with the full stack (station, detector block, OMPL + TOPPRA pick-and-place).

    python -m experiments.trials --out runs/trials --settings cluttered arranged click --scenes 6 \\
        --objects 7 9 --split novel [--detectors flexlog antipodal] [--workers 2] [--resume [--retry_errors]]
    flexlog-trials ...   (the same, as a console script)

The config (`TrialsConfig`, YAML through --config_file / --config_text) nests the station and the pick settings:
`station.objects` (split or mesh_dir, mesh scale, density, friction), `station.clutter` (the region: center,
extent; [] = sized to the objects) and `pick` (`planning.pick.PickConfig`: grip force, OMPL planner, ...), e.g.
`{station: {objects: {mesh_density: 400}, clutter: {extent: [0.5, 0.6]}}, pick: {grip_force: 60}}`. The flags
--split, --mesh_dir and --planner are shortcuts for station.objects.split, station.objects.mesh_dir and
pick.planner.planner.

Protocol, per scene: `objects` objects (drawn between the two bounds, seeded) of the split (or of the user's mesh
folder) are poured from a shaken box (`cluttered`, and `click`) or laid out in everyday poses (`arranged`). The
robot then perceives, picks and drops into the bin again and again. The scene ends when no object is left on the
table, when those left all lie outside the robot's workspace (pushed beside the bin or beyond the camera's view:
"nothing left in the workspace", not cleared, no attempt charged), after `max_failures_in_a_row` (3) failures in
a row, or after ceil(attempts_factor x objects) attempts (1.5 x). An attempt succeeds when the object it grasped
ends in the bin; in `click`, a scripted user (`experiments.clicker`) clicks the graspable part of a random visible
object on the table inside the robot's workspace before each attempt, the click is the detector's guidance, and
only that object in the bin counts; a `click` scene also ends when objects are left on the table inside the
workspace but the user can see none of them ("nothing left to click": no attempt is charged for it). Every attempt
records why it failed (the controller's reason: no grasp found, IK / planning failed, empty grasp, slipped; or the
judge's: object dropped outside the bin, wrong object) and which objects it knocked off the table.

Ground truth (object poses, the label image for the scripted user) serves the judge and the user only; the robot
sees the depth image, the camera pose, its joint state and the static environment.

Output (``--out``): results.jsonl (one line per attempt as it is judged, then one per scene), report.md,
summary.json, plots (success per setting, failure reasons, time per stage), and per scene ``scenes/<key>/``
with replay.html (Meshcat recording) and first_view.png (the first camera image with every chosen grasp drawn).
A crash or Ctrl-C loses nothing that was judged; ``--resume`` reruns only unfinished scenes (a scene restarts from
its beginning; everything is seeded, so the results are the same as an uninterrupted run). A scene whose
simulation fails is recorded as an error and the run goes on; ``--resume --retry_errors`` runs such scenes again
(after a fix, say). ``--workers N`` runs scenes in N local processes
(one Meshcat each); ``--ray_address`` sends them to a Ray cluster (``pip install ray``; optional).
"""

import argparse
import dataclasses
import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed

from flexlog.config import load_typed
from planning.pick import PickConfig
from station.scenario import ClutterConfig, ObjectsConfig
from station.station import TABLE_CENTRE_XY, TABLE_HALF_XY

SETTINGS = ("cluttered", "arranged", "click")
DETECTORS = ("flexlog", "antipodal")
GUIDANCE = ("heatmap", "uniform")
# Keys of the flat config that moved into the nested one; the CLI's --split, --mesh_dir and --planner write there.
MOVED_KEYS = {"split": "station.objects.split", "mesh_dir": "station.objects.mesh_dir",
              "planner": "pick.planner.planner"}


class TrialsConfigError(ValueError):
    """A trials config that cannot run; the message names the field."""


@dataclass
class TrialsStation:
    """The station of every scene: the `demo` scenario (camera, robot, physics) with these objects and clutter.

    objects: the split (or the user's `mesh_dir`) and the meshes' scale, density and friction (`ObjectsConfig`);
    clutter: the region (`center`, `extent`; [] = sized to the objects), the pouring box and the settling
    (`ClutterConfig`). Each scene sets its own seed, object count (drawn from `TrialsConfig.objects`) and clutter
    mode (its setting), so `objects.count`, `objects.names`, `clutter.mode` and `clutter.scene_file` stay unset."""

    objects: ObjectsConfig = field(default_factory=lambda: ObjectsConfig(split="novel"))
    clutter: ClutterConfig = field(default_factory=ClutterConfig)


@dataclass
class TrialsConfig:
    """One invocation of the trials.

    settings: any of cluttered, arranged, click; scenes: scenes per setting (the paper: 6); objects: [min, max]
    objects per scene, drawn per scene (the paper: 7-9); station: the objects (split or the user's meshes) and the
    clutter region (`TrialsStation`); pick: the grasp selection and execution settings, grip force and OMPL planner
    among them (`planning.pick.PickConfig`; each scene sets `max_attempts` and `planner.seed`); detectors: flexlog
    and / or antipodal (the baseline), each run on the same scenes; guidance: heatmap or uniform (scene-level
    guidance of flexlog in cluttered / arranged; click uses the clicks); log_checkpoint, heatmap_checkpoint:
    FlexLoG weights ("" = the shipped ones); seed: base seed of every scene; max_failures_in_a_row,
    attempts_factor (or a fixed max_attempts): the stopping rule; max_scene_time: simulated seconds after which a
    scene is cut off (recorded); replay: write a Meshcat replay per scene; step: simulated seconds between checks
    of the controller."""

    settings: list[str] = field(default_factory=lambda: list(SETTINGS))
    scenes: int = 6
    objects: list[int] = field(default_factory=lambda: [7, 9])
    station: TrialsStation = field(default_factory=TrialsStation)
    pick: PickConfig = field(default_factory=PickConfig)
    detectors: list[str] = field(default_factory=lambda: ["flexlog"])
    guidance: str = "heatmap"
    log_checkpoint: str = ""
    heatmap_checkpoint: str = ""
    seed: int = 0
    max_failures_in_a_row: int = 3
    attempts_factor: float = 1.5
    # A fixed attempt limit per scene instead of ceil(attempts_factor x objects) (0: the factor). 1 gives "first
    # picks": one attempt per freshly settled scene, so that attempts are independent samples (in a full scene one
    # different outcome changes every later attempt).
    max_attempts: int = 0
    max_scene_time: float = 300.0
    replay: bool = True
    step: float = 0.25

    def validate(self) -> "TrialsConfig":
        def fail(message):
            raise TrialsConfigError(message)

        if not self.settings or any(s not in SETTINGS for s in self.settings) or len(set(self.settings)) != len(
                self.settings):
            fail(f"settings must be distinct entries of {list(SETTINGS)}, got {self.settings}")
        if not self.detectors or any(d not in DETECTORS for d in self.detectors) or len(set(self.detectors)) != len(
                self.detectors):
            fail(f"detectors must be distinct entries of {list(DETECTORS)}, got {self.detectors}")
        if self.guidance not in GUIDANCE:
            fail(f"guidance must be one of {list(GUIDANCE)}, got {self.guidance!r}")
        if not 1 <= self.scenes <= 1000:
            fail(f"scenes must be in [1, 1000], got {self.scenes}")
        if len(self.objects) != 2 or not 1 <= self.objects[0] <= self.objects[1] <= 30:
            fail(f"objects must be [min, max] with 1 <= min <= max <= 30, got {self.objects}")
        if self.max_failures_in_a_row < 1 or not self.attempts_factor >= 1.0:
            fail("max_failures_in_a_row must be >= 1 and attempts_factor >= 1")
        if isinstance(self.max_attempts, bool) or not isinstance(self.max_attempts, int) or self.max_attempts < 0:
            fail(f"max_attempts must be an integer >= 0 (0: ceil(attempts_factor x objects)), got "
                 f"{self.max_attempts!r}")
        if not self.max_scene_time > 0 or not 0 < self.step <= 2.0:
            fail("max_scene_time must be > 0 and step in (0, 2] s")
        self._validate_station_and_pick()
        from station.objects.library import ALL_SPLITS as SPLITS

        objects = self.station.objects
        if objects.split not in SPLITS:
            fail(f"station.objects.split must be one of {list(SPLITS)}, got {objects.split!r}")
        if objects.mesh_dir:
            from station.objects.user_mesh import MeshLoadError, mesh_files_in

            try:
                files = mesh_files_in(objects.mesh_dir)
            except MeshLoadError as e:
                fail(f"station.objects.mesh_dir: {e}")
            if len(files) < self.objects[0]:
                fail(f"station.objects.mesh_dir {objects.mesh_dir} holds {len(files)} meshes, fewer than "
                     f"objects[0] = {self.objects[0]}")
        from planning.ompl_planner import available_planners

        if self.pick.planner.planner not in available_planners():
            fail(f"pick.planner.planner {self.pick.planner.planner!r} is not an OMPL planner here; available: "
                 f"{available_planners()}")
        if "flexlog" in self.detectors:
            for name in ("log_checkpoint", "heatmap_checkpoint"):
                path = getattr(self, name)
                if path and not Path(path).is_file():
                    fail(f"{name}: checkpoint not found: {path}")
        return self

    def _validate_station_and_pick(self) -> None:
        """The nested configs' own checks, and the fields that each scene sets left unset."""
        from station.scenario import ScenarioError, validate

        for prefix, config in (("station.", self.station), ("pick: ", self.pick)):
            try:
                validate(config)
            except ScenarioError as e:
                raise TrialsConfigError(f"{prefix}{e}") from e
        per_scene = {
            "station.objects.count": (self.station.objects.count, ObjectsConfig().count,
                                      "each scene's count is drawn from `objects: [min, max]`"),
            "station.objects.names": (self.station.objects.names, [], "the objects are drawn from the split or "
                                      "station.objects.mesh_dir"),
            "station.clutter.mode": (self.station.clutter.mode, ClutterConfig().mode, "it follows the setting"),
            "station.clutter.scene_file": (self.station.clutter.scene_file, "", "every scene is generated"),
            "pick.max_attempts": (self.pick.max_attempts, PickConfig().max_attempts,
                                  "the attempt limit is `max_attempts` (or `attempts_factor`)"),
            "pick.planner.seed": (self.pick.planner.seed, 0, "each scene seeds its planner"),
        }
        for name, (value, unset, why) in per_scene.items():
            if value != unset:
                raise TrialsConfigError(f"{name} is set per scene ({why}); leave it out, got {value!r}")


def load_config(file: str | None = None, text: str | None = None, **overrides) -> TrialsConfig:
    """TrialsConfig from defaults, then `file`, then `text` (YAML), then the non-None `overrides`; validated.
    `overrides` are top-level fields, or the shortcuts `split`, `mesh_dir` and `planner` (`MOVED_KEYS`), which
    set their nested fields."""
    for source, where in ((file, "file"), (text, "text")):
        if source and where == "text":
            _check_moved(source, "config text")
        elif source and Path(source).is_file():
            _check_moved(Path(source).read_text(), str(source))
    config = load_typed(TrialsConfig, file=file or None, text=text, error=TrialsConfigError, what="trials config")
    changes = {k: v for k, v in overrides.items() if v is not None}
    for key in sorted(set(changes) & set(MOVED_KEYS)):
        try:
            config = _replace_nested(config, MOVED_KEYS[key].split("."), changes.pop(key))
        except ValueError as e:  # the nested config's own check
            raise TrialsConfigError(f"{MOVED_KEYS[key]}: {e}") from e
    return dataclasses.replace(config, **changes).validate()


def _check_moved(text: str, where: str) -> None:
    """A TrialsConfigError naming the new key of each top-level key that moved into the nested config."""
    import yaml  # PyYAML ships with pydrake's dependencies

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError:
        return  # the loader reports it
    moved = [k for k in MOVED_KEYS if isinstance(data, dict) and k in data]
    if moved:
        raise TrialsConfigError(f"{where}: " + "; ".join(f"`{k}` is now `{MOVED_KEYS[k]}`" for k in moved))


def _replace_nested(config, path: list[str], value):
    """`config` with the field at `path` (names from the top) set to `value`."""
    if len(path) == 1:
        return dataclasses.replace(config, **{path[0]: value})
    return dataclasses.replace(config, **{path[0]: _replace_nested(getattr(config, path[0]), path[1:], value)})


# ------------------------------------------------------------------------------------------------------ jobs


@dataclass(frozen=True)
class SceneJob:
    detector: str
    setting: str
    index: int
    seed: int
    n_objects: int

    @property
    def key(self) -> str:
        return f"{self.detector}-{self.setting}-{self.index:02d}"


def scene_jobs(config: TrialsConfig) -> list[SceneJob]:
    """Every scene of the run. A scene's seed and object count depend on (seed, setting, index) only, so every
    detector sees the same scenes."""
    jobs = []
    for setting in config.settings:
        for i in range(config.scenes):
            rng = np.random.default_rng([config.seed, SETTINGS.index(setting), i, 1234])
            seed = int(rng.integers(0, 2**31 - 1))
            n = int(rng.integers(config.objects[0], config.objects[1] + 1))
            jobs.extend(SceneJob(d, setting, i, seed, n) for d in config.detectors)
    return jobs


def attempt_limit(config: TrialsConfig, n_objects: int) -> int:
    """The most attempts of a scene of n_objects objects: `max_attempts`, or ceil(attempts_factor x n_objects)."""
    return config.max_attempts if config.max_attempts > 0 else math.ceil(config.attempts_factor * n_objects)


def scenario_for(config: TrialsConfig, job: SceneJob):
    """The station Scenario of one scene: the `demo` scenario with `config.station`'s objects and clutter, and the
    job's seed, object count and clutter mode."""
    from station.scenario import load_scenario, validate

    base = load_scenario("demo")
    objects = dataclasses.replace(config.station.objects, count=job.n_objects, names=[])
    mode = "arranged" if job.setting == "arranged" else "cluttered"
    scenario = dataclasses.replace(base, seed=job.seed, objects=objects,
                                   clutter=dataclasses.replace(config.station.clutter, mode=mode))
    validate(scenario)
    return scenario


def pick_for(config: TrialsConfig, job: SceneJob) -> PickConfig:
    """The controller's pick settings in one scene: `config.pick` with the scene's attempt limit and planner seed."""
    return dataclasses.replace(config.pick, max_attempts=attempt_limit(config, job.n_objects),
                               planner=dataclasses.replace(config.pick.planner, seed=job.seed % 10000))


# ---------------------------------------------------------------------------------------------------- judging


def classify(p_W: np.ndarray) -> str:
    """'bin', 'table' or 'off' (fell off the table) for an object position."""
    from station.station import BIN_INNER, X_WBIN

    c = X_WBIN.translation()
    if abs(p_W[0] - c[0]) < BIN_INNER[0] / 2 + 0.01 and abs(p_W[1] - c[1]) < BIN_INNER[1] / 2 + 0.01 and \
            -0.02 < p_W[2] < BIN_INNER[2] + 0.05:
        return "bin"
    on = (abs(p_W[0] - TABLE_CENTRE_XY[0]) < TABLE_HALF_XY[0] and abs(p_W[1] - TABLE_CENTRE_XY[1]) < TABLE_HALF_XY[1]
          and p_W[2] > -0.03)
    return "table" if on else "off"


def reachable_in(scenario):
    """The test of an object position for being in play: on the table and inside the robot's workspace (the
    detector's box, `experiments.pipeline.station_workspace`). The scripted user clicks only such objects, and a
    scene ends when none is left on the table ("nothing left in the workspace"). An object dropped or pushed beside
    the bin, or rolled beyond the camera's view, stays on the table, so its scene is not cleared, but nobody asks the
    robot for it."""
    from experiments.pipeline import station_workspace

    box = np.asarray(station_workspace(scenario)).reshape(3, 2)

    def reachable(p_W: np.ndarray) -> bool:
        return classify(p_W) == "table" and bool(np.all((box[:, 0] <= p_W) & (p_W <= box[:, 1])))

    return reachable


def nothing_in_workspace(states: dict[str, str], positions: dict[str, np.ndarray], reachable) -> str:
    """The stop reason of a scene whose objects left on the table all lie outside the workspace (`reachable`, from
    `reachable_in`), or "" when one is inside it or none is left. The robot is charged no attempt for them (its
    detector would rightly find nothing); they leave the scene uncleared. states: name -> table / bin / off;
    positions: name -> world position."""
    left = [n for n, s in states.items() if s == "table"]
    if not left or any(reachable(positions[n]) for n in left):
        return ""
    return f"nothing left in the workspace ({len(left)} object{'s' * (len(left) != 1)} on the table outside it)"


def judge(report, before: dict, after: dict, positions: dict, target: str | None) -> tuple[str, str, str | None]:
    """(outcome 'success' / 'failure', reason, the object the grasp was on) of one controller report.
    before / after: object name -> 'bin' / 'table' / 'off'; positions: name -> position before the attempt."""
    grasped = None
    if report.grasp is not None and positions:
        centre = report.grasp.centre
        grasped = min(positions, key=lambda n: float(np.linalg.norm(positions[n] - centre)))
    if report.outcome != "released":
        return "failure", report.reason or "failed", grasped
    new_in_bin = [n for n in after if after[n] == "bin" and before.get(n) != "bin"]
    if target is not None:
        if target in new_in_bin:
            return "success", "", target
        if new_in_bin:
            return "failure", "wrong object", new_in_bin[0]
        return "failure", "object dropped outside the bin", grasped
    if new_in_bin:
        return "success", "", new_in_bin[0] if grasped not in new_in_bin else grasped
    return "failure", "object dropped outside the bin", grasped


# ----------------------------------------------------------------------------------------------- one scene


_MESHCAT = None


def _meshcat():
    global _MESHCAT
    if _MESHCAT is None:
        from station.meshcat_tools import start_meshcat

        _MESHCAT = start_meshcat()
    return _MESHCAT


def run_scene(config: TrialsConfig, job: SceneJob, out: Path, emit=None, use_meshcat: bool = True) -> list[dict]:
    """Runs one scene; returns its records (attempts, then the scene record) and passes each to `emit` as soon as
    it is judged. Never raises for a failing simulation: the scene record then carries the error."""
    emit = emit or (lambda record: None)
    records: list[dict] = []
    base = {"key": job.key, "detector": job.detector, "setting": job.setting, "scene": job.index, "seed": job.seed}
    start_wall = time.perf_counter()
    scene_dir = out / "scenes" / job.key
    scene_record = {"type": "scene", **base, "objects": job.n_objects}
    try:
        scene_record.update(_simulate(config, job, scene_dir, base, records, emit, use_meshcat))
    except Exception as e:  # one bad scene must not end the run
        scene_record.update({"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=6)})
    scene_record["wall_s"] = round(time.perf_counter() - start_wall, 2)
    emit(scene_record)
    records.append(scene_record)
    return records


def _simulate(config, job, scene_dir: Path, base: dict, records: list, emit, use_meshcat: bool) -> dict:
    from pydrake.systems.analysis import Simulator

    from experiments.clicker import ScriptedClicker
    from experiments.pipeline import PipelineConfig, build_pipeline
    from station.clutter import resolve_clutter, scene_for
    from station.meshcat_tools import save_replay
    from station.object_bodies import limit_spin

    scenario = scenario_for(config, job)
    t0 = time.perf_counter()
    scene = scene_for(scenario)
    settle_s = time.perf_counter() - t0
    scenario = resolve_clutter(scenario, scene.models())  # the workspace follows the region the scene was laid in
    pick = pick_for(config, job)
    max_attempts = pick.max_attempts
    pipeline_config = PipelineConfig(scenario=scenario, detector=job.detector, log_checkpoint=config.log_checkpoint,
                                     heatmap_checkpoint=config.heatmap_checkpoint, guidance=config.guidance,
                                     pick=pick, seed=job.seed)
    meshcat = _meshcat() if (use_meshcat and config.replay) else None
    if meshcat is not None:
        meshcat.Delete()
        meshcat.DeleteRecording()
    reachable = reachable_in(scenario)
    clicker = None
    if job.setting == "click":
        cam = scenario.camera
        clicker = ScriptedClicker(cam.width, cam.height, object_labels=[], q_home=scenario.robot.q0, seed=job.seed,
                                  clickable=reachable)
    diagram, parts = build_pipeline(pipeline_config, meshcat=meshcat, scene=scene, guidance_system=clicker)
    station_parts = parts.station_parts
    plant = station_parts.plant
    bodies = station_parts.object_bodies
    names = [f"{i:02d}:{m.name}" for i, m in enumerate(station_parts.object_models)]
    if clicker is not None:
        clicker.set_object_labels([int(b.index()) for b in bodies])
    label_to_name = {int(b.index()): n for b, n in zip(bodies, names, strict=True)}

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant_context = plant.GetMyContextFromRoot(context)
    station_context = parts.station.GetMyContextFromRoot(context)
    cam = scenario.camera.name
    first_rgb = np.array(parts.station.GetOutputPort(f"{cam}.rgb_image").Eval(station_context).data)[:, :, :3].copy()
    X_WC = parts.station.GetOutputPort(f"{cam}.X_WC").Eval(station_context).GetAsMatrix4()
    if station_parts.visualizer is not None:
        station_parts.visualizer.StartRecording()

    def states():
        poses = [plant.EvalBodyPoseInWorld(plant_context, b).translation() for b in bodies]
        return {n: classify(p) for n, p in zip(names, poses, strict=True)}, dict(zip(names, poses, strict=True))

    attempts_port = diagram.GetOutputPort("attempts")
    contacts_port = parts.station.GetOutputPort("contact_results")
    watched = _robot_bodies_to_watch(plant, station_parts)
    collisions: set[str] = set()  # robot-environment contacts seen since the last judged attempt
    before, positions = states()
    judged, failures_in_a_row, t, spin_limited = 0, 0, 0.0, 0
    chosen = []
    stop = ""
    sim_wall = time.perf_counter()
    while not stop:
        t = round(t + config.step, 6)
        simulator.AdvanceTo(t)
        # The numerical safeguard against runaway spins (`station.object_bodies.limit_spin`); the scene record
        # counts body x check ("spin_limited").
        spin_limited += len(limit_spin(plant, plant_context, bodies))
        collisions |= _robot_contacts(contacts_port.Eval(station_context), plant, watched)
        reports = attempts_port.Eval(context)
        # Judge a report once the released object had time to land (0.5 s after the report).
        while judged < len(reports) and t - reports[judged].end_time >= 0.5:
            report = reports[judged]
            after, new_positions = states()
            target = None
            if clicker is not None:
                history = clicker.state(clicker.GetMyContextFromRoot(context)).history
                clicks = {a: (lab, u, v) for a, lab, u, v in history}
                label = clicks.get(report.attempt, (-1, 0, 0))[0]
                target = label_to_name.get(label, "nothing visible")
            outcome, reason, grasped = judge(report, before, after, positions, target)
            knocked = sorted(n for n in after if after[n] == "off" and before.get(n) != "off")
            record = {"type": "attempt", **base, "attempt": report.attempt, "target": target,
                      "grasped_object": grasped,
                      "grasp": [round(float(x), 6) for x in report.grasp.to_row()] if report.grasp else [],
                      "detection_s": round(report.detection_time, 4), "planning_s": round(report.planning_time, 4),
                      "execution_s": round(report.end_time - report.start_time, 3),
                      "candidates_tried": report.candidates_tried, "contact": report.contact,
                      "outcome": outcome, "reason": reason,
                      "knocked_off": knocked, "robot_contacts": sorted(collisions),
                      "sim_time": round(report.end_time, 3)}
            if clicker is not None:
                lab, u, v = clicks.get(report.attempt, (-1, 0, 0))
                record["click"] = [int(u), int(v)]
            emit(record)
            records.append(record)
            if report.grasp is not None:
                chosen.append((report.grasp.to_row(), outcome == "success"))
            failures_in_a_row = 0 if outcome == "success" else failures_in_a_row + 1
            before, positions = after, new_positions
            collisions = set()
            judged += 1
            if not any(s == "table" for s in before.values()):
                stop = "table cleared"
            elif out_of_reach := nothing_in_workspace(before, positions, reachable):
                stop = out_of_reach
            elif failures_in_a_row >= config.max_failures_in_a_row:
                stop = f"{failures_in_a_row} failures in a row"
            elif judged >= max_attempts:
                stop = f"attempt limit ({max_attempts})"
            if stop:
                break
        if not stop and clicker is not None and judged == len(reports):
            stop = nothing_to_click(clicker.state(clicker.GetMyContextFromRoot(context)), judged, before)
        if not stop and t >= config.max_scene_time:
            stop = f"simulated time limit ({config.max_scene_time:.0f} s)"
    sim_wall = time.perf_counter() - sim_wall
    scene_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    from experiments.trial_report import draw_grasps

    files["first_view"] = str(draw_grasps(scene_dir / "first_view.png", first_rgb, X_WC,
                                          scenario.camera.intrinsics(), chosen))
    if station_parts.visualizer is not None:
        files["replay"] = str(save_replay(meshcat, station_parts.visualizer, scene_dir / "replay.html"))
    final, final_positions = states()
    return {"attempts": judged, "successes": sum(r["outcome"] == "success" for r in records),
            "in_bin": sum(s == "bin" for s in final.values()), "off_table": sum(s == "off" for s in final.values()),
            "left_on_table": sum(s == "table" for s in final.values()),
            "cleared": not any(s == "table" for s in final.values()), "stop": stop,
            "left_at": {n: [round(float(x), 3) for x in final_positions[n]] for n in names if final[n] == "table"},
            "sim_time": round(t, 2), "settle_s": round(settle_s, 2), "sim_wall_s": round(sim_wall, 2),
            "spin_limited": spin_limited,
            "object_names": names, "files": {k: os.path.relpath(v, scene_dir.parent.parent) for k, v in files.items()}}


def nothing_to_click(click, judged: int, states: dict[str, str]) -> str:
    """The stop reason of a Click-and-Grasp scene whose scripted user, asked for the next attempt (number `judged`),
    saw no object left to click (`ClickState.label` -1), or "" when it clicked one or has not been asked yet. The
    scene then ends without charging the robot an attempt it was given no target for; the objects still on the
    table (`states`: name -> table / bin / off) leave it uncleared."""
    if click.attempt != judged or click.label >= 0:
        return ""
    left = sum(s == "table" for s in states.values())
    return f"nothing left to click ({left} object{'s' * (left != 1)} on the table, none visible inside the workspace)"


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


# ------------------------------------------------------------------------------------------------------ run


def read_results(path: Path) -> list[dict]:
    """The records of results.jsonl; a torn last line (a crash mid-write) is ignored."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def _prepare_out(out: Path, config: TrialsConfig, resume: bool, overwrite: bool = False,
                 retry_errors: bool = False) -> list[dict]:
    """Creates the run folder; returns the records of finished scenes to keep (resume) or [] (fresh). overwrite:
    forget an earlier run in `out` (its results, config, report and scene folders). retry_errors: also drop the
    scenes whose simulation failed, so that they are run again."""
    out.mkdir(parents=True, exist_ok=True)
    if overwrite and not resume:
        import shutil

        for name in ("results.jsonl", "config.yaml", "report.md", "summary.json"):
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / "scenes", ignore_errors=True)
    text = yaml_dump_typed(config)
    file = out / "config.yaml"
    results = out / "results.jsonl"
    if file.exists() or results.exists():
        if not resume:
            raise TrialsConfigError(f"{out} already holds a run; pass --resume to continue it or use another --out")
        if file.exists() and file.read_text() != text:
            raise TrialsConfigError(f"{file} was written by a different trials config; use the same config to "
                                    "resume, or another --out")
    tmp = file.with_name(".config.yaml.tmp")
    tmp.write_text(text)
    os.replace(tmp, file)
    records = read_results(results)
    done = {r["key"] for r in records if r.get("type") == "scene" and not (retry_errors and "error" in r)}
    kept = [r for r in records if r.get("key") in done]
    tmp = results.with_name(".results.jsonl.tmp")  # drop the attempts of scenes to rerun
    tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
    os.replace(tmp, results)
    return kept


def _append(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()


class OrphanedWorker(BaseException):
    """A worker process whose run was killed (a BaseException: no scene's error handler records it)."""


def _append_while_parent(path: Path, record: dict, parent: int) -> None:
    """`_append`, unless the run that started this worker is gone: a worker process outlives a parent killed by a
    signal and would go on appending its scene to a results file that a later run (`--resume`) now owns."""
    if os.getppid() != parent:
        raise OrphanedWorker(f"the trial run (pid {parent}) is gone; record not written")
    _append(path, record)


def _worker(args) -> list[dict]:
    config_text, job, out, replay, workers, parent = args
    config = load_typed(TrialsConfig, text=config_text, error=TrialsConfigError)
    results = Path(out) / "results.jsonl"
    import torch

    from experiments.pipeline import torch_threads

    torch.set_num_threads(torch_threads(config.guidance, workers))
    try:
        return run_scene(config, job, Path(out), emit=lambda r: _append_while_parent(results, r, parent),
                         use_meshcat=replay)
    except OrphanedWorker:
        os._exit(1)  # nobody is left to return records to


def run(config: TrialsConfig, out: str | os.PathLike, workers: int = 1, resume: bool = False,
        ray_address: str | None = None, show_progress: bool = True, overwrite: bool = False,
        retry_errors: bool = False) -> dict:
    """Runs every unfinished scene of `config` into `out` and writes the report; returns the summary.
    retry_errors (with resume): run the scenes whose simulation failed again too."""
    from tqdm import tqdm

    from experiments.trial_report import write_report

    out = Path(out)
    if retry_errors and not resume:
        raise TrialsConfigError("retry_errors reruns the failed scenes of an earlier run: pass --resume with it")
    # Every object the run can draw is loaded first: a bad mesh stops the run here, not scene after scene.
    from station.scenario import ScenarioError
    from station.scene import preload_objects

    try:
        loaded = preload_objects(config.station.objects)
    except ScenarioError as e:
        raise TrialsConfigError(f"station.objects: {e}") from e
    kept = _prepare_out(out, config, resume, overwrite, retry_errors)
    (out / "objects.json").write_text(json.dumps(loaded, indent=1))
    done = {r["key"] for r in kept if r.get("type") == "scene"}
    todo = [j for j in scene_jobs(config) if j.key not in done]
    results = out / "results.jsonl"
    n_attempts = sum(r.get("type") == "attempt" for r in kept)
    n_success = sum(r.get("outcome") == "success" for r in kept)
    bar = tqdm(total=len(todo) + len(done), initial=len(done), unit="scene", disable=not show_progress)
    start = time.perf_counter()

    def tally(record):
        nonlocal n_attempts, n_success
        if record.get("type") == "attempt":
            n_attempts += 1
            n_success += record["outcome"] == "success"
            bar.set_postfix(attempts=n_attempts, success=f"{100 * n_success / n_attempts:.0f}%")
        elif record.get("type") == "scene":
            bar.update(1)

    try:
        if ray_address:
            _run_ray(config, todo, out, ray_address, results, tally)
        elif workers <= 1:
            import torch

            from experiments.pipeline import torch_threads

            torch.set_num_threads(torch_threads(config.guidance))
            for job in todo:
                run_scene(config, job, out, emit=lambda r: (_append(results, r), tally(r)))
        else:
            import multiprocessing

            text = yaml_dump_typed(config)
            ctx = multiprocessing.get_context("spawn")
            jobs = [(text, j, str(out), config.replay, workers, os.getpid()) for j in todo]
            with ctx.Pool(workers) as pool:
                for records in pool.imap_unordered(_worker, jobs):
                    for r in records:
                        tally(r)
    finally:
        bar.close()
    wall = time.perf_counter() - start
    summary = write_report(out, config, read_results(results), wall_s=wall)
    return summary


def _run_ray(config, jobs, out: Path, address: str, results: Path, tally) -> None:
    try:
        import ray
    except ImportError as e:
        raise TrialsConfigError("--ray_address needs Ray: pip install 'ray[default]' (an optional extra)") from e
    ray.init(address=address)
    text = yaml_dump_typed(config)

    @ray.remote(num_cpus=1)
    def remote_scene(job):
        import tempfile

        import torch

        from experiments.pipeline import torch_threads

        cfg = load_typed(TrialsConfig, text=text, error=TrialsConfigError)
        torch.set_num_threads(torch_threads(cfg.guidance, workers=os.cpu_count() or 1))  # one core per task
        with tempfile.TemporaryDirectory() as tmp:  # the node writes locally; records and files come back
            records = run_scene(cfg, job, Path(tmp), use_meshcat=cfg.replay)
            files = {str(p.relative_to(tmp)): p.read_bytes() for p in Path(tmp).rglob("*") if p.is_file()}
            return records, files

    pending = [remote_scene.remote(j) for j in jobs]
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        for records, files in ray.get(ready):
            for name, data in files.items():
                (out / name).parent.mkdir(parents=True, exist_ok=True)
                (out / name).write_bytes(data)
            for r in records:
                _append(results, r)
                tally(r)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.trials", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, type=Path, help="run folder")
    parser.add_argument("--config_file", help="YAML file of a TrialsConfig")
    parser.add_argument("--config_text", help="YAML overrides, e.g. '{max_failures_in_a_row: 2, station: {objects: "
                        "{mesh_density: 400}, clutter: {extent: [0.5, 0.6]}}, pick: {grip_force: 60}}'")
    parser.add_argument("--settings", nargs="+", choices=SETTINGS)
    parser.add_argument("--scenes", type=int, help="scenes per setting")
    parser.add_argument("--objects", type=int, nargs=2, metavar=("MIN", "MAX"), help="objects per scene")
    parser.add_argument("--split", help="object split (station.objects.split): seen, similar, novel, ycb")
    parser.add_argument("--mesh_dir", help="a folder of your own meshes instead of a split (station.objects.mesh_dir)")
    parser.add_argument("--detectors", nargs="+", choices=DETECTORS, help="flexlog and/or antipodal")
    parser.add_argument("--guidance", choices=GUIDANCE)
    parser.add_argument("--log_checkpoint")
    parser.add_argument("--heatmap_checkpoint")
    parser.add_argument("--planner", help="OMPL planner (pick.planner.planner)")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--no_replay", action="store_true", help="skip Meshcat and the replays")
    parser.add_argument("--workers", type=int, default=1, help="local processes, one Meshcat each")
    parser.add_argument("--ray_address", help="run the scenes on this Ray cluster (optional extra: ray)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out (alone: with the config stored there)")
    parser.add_argument("--retry_errors", action="store_true",
                        help="with --resume: also rerun the scenes whose simulation failed (their records are dropped)")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier run in --out")
    parser.add_argument("--no_progress", action="store_true")
    args = parser.parse_args(argv)
    overrides = dict(settings=args.settings, scenes=args.scenes, objects=list(args.objects) if args.objects else None,
                     split=args.split, mesh_dir=args.mesh_dir, detectors=args.detectors, guidance=args.guidance,
                     log_checkpoint=args.log_checkpoint, heatmap_checkpoint=args.heatmap_checkpoint,
                     planner=args.planner, seed=args.seed, replay=False if args.no_replay else None)
    config_file = args.config_file
    if args.resume and config_file is None and args.config_text is None and all(
            v is None for v in overrides.values()):
        config_file = str(args.out / "config.yaml")  # `--resume` alone continues the run with its own config
    try:
        config = load_config(config_file, args.config_text, **overrides)
        summary = run(config, args.out, workers=args.workers, resume=args.resume, ray_address=args.ray_address,
                      show_progress=not args.no_progress, overwrite=args.overwrite, retry_errors=args.retry_errors)
    except TrialsConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((args.out / "report.md").read_text())
    print(f"run folder: {args.out}  ({summary['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
