"""The trials program (experiments.trials): a tiny run end to end, resume, and bad configs."""

import json

import numpy as np
import pytest

from experiments import trials
from experiments.trials import TrialsConfigError, judge, load_config, runner
from experiments.trials import scene as scene_module
from experiments.trials.report import summarize, wilson_interval, write_report

TIMING_KEYS = {"detection_s", "planning_s", "wall_s", "sim_wall_s", "settle_s", "traceback"}


def _tiny(**overrides):
    args = dict(settings=["cluttered", "click"], scenes=1, objects=[1, 2], detectors=["antipodal"], replay=False)
    args.update(overrides)
    return load_config(**args)


def _strip(records):
    return sorted(json.dumps({k: v for k, v in r.items() if k not in TIMING_KEYS}, sort_keys=True)
                   for r in records)


@pytest.mark.slow
def test_tiny_trial_end_to_end_with_report(tmp_path):
    config = _tiny(replay=True, settings=["click"], objects=[2, 2])
    summary = trials.run(config, tmp_path, show_progress=False)
    records = trials.read_results(tmp_path / "results.jsonl")
    attempts = [r for r in records if r["type"] == "attempt"]
    (scene,) = [r for r in records if r["type"] == "scene"]
    assert "error" not in scene, scene.get("traceback")
    assert 1 <= len(attempts) <= 3 and scene["attempts"] == len(attempts)
    for a in attempts:
        assert a["target"] is not None and len(a["click"]) == 2 and a["outcome"] in ("success", "failure")
        assert a["outcome"] == "success" or a["reason"]
    row = summary["results"]["antipodal"]["click"]
    assert row["attempts"] == len(attempts) and row["successes"] == sum(a["outcome"] == "success" for a in attempts)
    assert row["cleared"] == int(scene["cleared"]) and scene["in_bin"] + scene["left_on_table"] + \
        scene["off_table"] == 2
    report = (tmp_path / "report.md").read_text()
    assert "Click-and-Grasp" in report and "Success / Attempt" in report
    for name in ("summary.json", "success_per_setting.png", "failure_reasons.png", "time_per_stage.png",
                 f"scenes/{scene['key']}/first_view.png", f"scenes/{scene['key']}/replay.html"):
        assert (tmp_path / name).stat().st_size > 1000, name


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    """Two one-object scenes (cluttered, click) run serially, uninterrupted."""
    out = tmp_path_factory.mktemp("serial")
    trials.run(_tiny(objects=[1, 1]), out, show_progress=False)
    return trials.read_results(out / "results.jsonl")


@pytest.mark.slow
def test_resume_after_interrupt_gives_the_same_results(tmp_path, monkeypatch, serial_run):
    config = _tiny(objects=[1, 1])
    full = serial_run
    assert sum(r["type"] == "scene" for r in full) == 2 and all("error" not in r for r in full)
    real = runner._append
    count = {"n": 0}

    def crashing(path, record):
        real(path, record)
        count["n"] += 1
        if count["n"] == len(full) - 1:  # the second scene's last attempt is written, its scene record is not
            raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(runner, "_append", crashing)
        with pytest.raises(KeyboardInterrupt):
            trials.run(config, tmp_path / "cut", show_progress=False)
    partial = trials.read_results(tmp_path / "cut" / "results.jsonl")
    assert sum(r["type"] == "scene" for r in partial) == 1
    with pytest.raises(TrialsConfigError, match="--resume"):
        trials.run(config, tmp_path / "cut", show_progress=False)
    # `--resume` alone continues with the config stored in the run folder.
    assert trials.main(["--out", str(tmp_path / "cut"), "--resume", "--no_progress"]) == 0
    assert _strip(trials.read_results(tmp_path / "cut" / "results.jsonl")) == _strip(full)


@pytest.mark.slow
def test_resume_with_retry_errors_reruns_the_scenes_that_failed(tmp_path, monkeypatch, serial_run):
    config = _tiny(objects=[1, 1])
    real = scene_module._simulate

    def failing_click(config, job, *args):
        if job.setting == "click":
            raise FloatingPointError("state is not finite")
        return real(config, job, *args)

    with monkeypatch.context() as m:
        m.setattr(scene_module, "_simulate", failing_click)
        trials.run(config, tmp_path, show_progress=False)
    scenes = {r["setting"]: r for r in trials.read_results(tmp_path / "results.jsonl") if r["type"] == "scene"}
    assert scenes["click"]["error"] == "FloatingPointError: state is not finite" and "error" not in scenes["cluttered"]
    # A plain resume keeps the failed scene as it is; with --retry_errors it runs again (and now succeeds).
    trials.run(config, tmp_path, resume=True, show_progress=False)
    assert "error" in [r for r in trials.read_results(tmp_path / "results.jsonl") if r.get("setting") == "click"][-1]
    with pytest.raises(TrialsConfigError, match="--resume"):
        trials.run(config, tmp_path, retry_errors=True, show_progress=False)
    assert trials.main(["--out", str(tmp_path), "--resume", "--retry_errors", "--no_progress"]) == 0
    assert _strip(trials.read_results(tmp_path / "results.jsonl")) == _strip(serial_run)


@pytest.mark.slow
def test_the_records_are_those_of_the_code_before_the_package(serial_run):
    """The same config and seeds give the records that the single-module trials program (format 1) wrote,
    tests/data/trials_records_format1.jsonl, field for field but the timings and the fields format 2 added."""
    from pathlib import Path

    before = trials.read_results(Path(__file__).parent / "data" / "trials_records_format1.jsonl")
    added = {"format", "detection_reason"}
    after = [{k: v for k, v in r.items() if k not in added} for r in serial_run]
    assert len(before) == len(after) == 4  # an attempt and the scene, in each of the two scenes
    assert _strip(after) == _strip(before)
    assert all(trials.records.from_json(r) for r in before + serial_run)  # both formats read as typed records


@pytest.mark.slow
def test_workers_give_the_serial_results(tmp_path, serial_run):
    trials.run(_tiny(objects=[1, 1]), tmp_path, workers=2, show_progress=False)
    assert _strip(trials.read_results(tmp_path / "results.jsonl")) == _strip(serial_run)


def test_a_fixed_attempt_limit_replaces_the_factor():
    from experiments.trials import attempt_limit

    assert attempt_limit(load_config(), 7) == 11  # ceil(1.5 x 7)
    assert attempt_limit(load_config(text="{max_attempts: 1}"), 7) == 1  # first picks
    assert attempt_limit(load_config(text="{max_attempts: 20, attempts_factor: 2.0}"), 7) == 20
    for bad in ("-1", "1.5", "true"):
        with pytest.raises(TrialsConfigError, match="max_attempts"):
            load_config(text=f"{{max_attempts: {bad}}}")


def test_bad_configs_fail_before_any_simulation(tmp_path):
    with pytest.raises(TrialsConfigError, match="mesh folder not found"):
        load_config(mesh_dir=str(tmp_path / "missing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(TrialsConfigError, match="empty"):
        load_config(mesh_dir=str(tmp_path / "empty"))
    with pytest.raises(TrialsConfigError, match="settings"):
        load_config(settings=["clutterd"])
    with pytest.raises(TrialsConfigError, match="objects"):
        load_config(objects=[5, 3])
    with pytest.raises(TrialsConfigError, match="planner"):
        load_config(planner="NoSuchPlanner")
    with pytest.raises(TrialsConfigError, match="checkpoint not found"):
        load_config(log_checkpoint=str(tmp_path / "nope.pt"))
    with pytest.raises(TrialsConfigError, match="trials config text: unknown key.s. `typo`"):
        load_config(text="{scenes: 2, typo: 1}")
    with pytest.raises(TrialsConfigError, match="config file not found"):
        load_config(file=str(tmp_path / "none.yaml"))
    assert trials.main(["--out", str(tmp_path / "x"), "--settings", "click", "--objects", "4", "2",
                        "--no_progress"]) == 2
    assert not (tmp_path / "x").exists()


def test_scene_jobs_share_seeds_across_detectors():
    config = load_config(detectors=["flexlog", "antipodal"], scenes=3)
    jobs = trials.scene_jobs(config)
    assert len(jobs) == 3 * 3 * 2
    by = {}
    for j in jobs:
        by.setdefault((j.setting, j.index), set()).add((j.seed, j.n_objects))
    assert all(len(v) == 1 for v in by.values())  # the same scene for both detectors
    assert all(7 <= j.n_objects <= 9 for j in jobs) and len({j.seed for j in jobs}) == 9


def _Report(outcome, reason="", grasp=None):
    from planning.pick import AttemptReport

    return AttemptReport(attempt=0, outcome=outcome, reason=reason, grasp=grasp)


def test_judge_outcomes():
    from planning.pick import ExecutedGrasp

    pos = {"a": np.array([0.5, 0.0, 0.02]), "b": np.array([0.6, 0.1, 0.02])}
    X = np.eye(4)
    X[:3, 3] = [0.5, 0.0, 0.02]
    grasp_on_a = ExecutedGrasp(X, width=0.05, height=0.02, depth=0.03, detected_depth=0.02, score=0.9)
    assert grasp_on_a.to_row() == [0.9, 0.05, 0.02, 0.03, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0.5, 0.0, 0.02, -1.0]
    table = {"a": "table", "b": "table"}
    a_in = {"a": "bin", "b": "table"}
    assert judge(_Report("released", grasp=grasp_on_a), table, a_in, pos, None) == ("success", "", "a")
    assert judge(_Report("released", grasp=grasp_on_a), table, a_in, pos, "b") == ("failure", "wrong object", "a")
    assert judge(_Report("released", grasp=grasp_on_a), table, a_in, pos, "a")[0] == "success"
    assert judge(_Report("released", grasp=grasp_on_a), table, table, pos, None) == \
        ("failure", "object dropped outside the bin", "a")
    assert judge(_Report("failed", "no grasp found"), table, table, pos, None) == \
        ("failure", "no grasp found", None)


def test_summary_counts():
    recs = [{"type": "attempt", "detector": "flexlog", "setting": "cluttered", "outcome": o, "reason": r,
             "detection_s": 0.1, "planning_s": 0.2, "execution_s": 8.0}
            for o, r in [("success", ""), ("failure", "no grasp found"), ("success", "")]]
    recs.append({"type": "scene", "detector": "flexlog", "setting": "cluttered", "objects": 2, "cleared": True,
                 "in_bin": 2, "off_table": 0, "wall_s": 30.0, "key": "k"})
    row = summarize(recs, ["cluttered"], ["flexlog"])["flexlog"]["total"]
    assert (row["attempts"], row["successes"], row["cleared"], row["scenes"]) == (3, 2, 1, 1)
    assert row["failure_reasons"] == {"no grasp found": 1} and row["success_rate"] == pytest.approx(2 / 3)
    assert row["success_ci95"] == pytest.approx(list(wilson_interval(2, 3)))
    assert row["cleared_ci95"] == pytest.approx([0.2065, 1.0], abs=1e-4)


def _wilson_by_formula(k, n, z=1.959963985):
    p = k / n
    centre, half = p + z * z / (2 * n), z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / (1 + z * z / n), (centre + half) / (1 + z * z / n)


@pytest.mark.parametrize("k, n, expected", [(0, 10, (0.0, 0.2775)), (10, 10, (0.7225, 1.0)),
                                            (142, 147, (0.9229, 0.9854)), (143, 154, (0.8766, 0.9597)),
                                            (1, 2, (0.0945, 0.9055))])
def test_wilson_interval_known_cases(k, n, expected):
    lo, hi = wilson_interval(k, n)
    assert (lo, hi) == pytest.approx(expected, abs=1e-4)
    assert (lo, hi) == pytest.approx(_wilson_by_formula(k, n), abs=1e-9)


def test_wilson_interval_without_trials_is_nan():
    assert all(np.isnan(wilson_interval(0, 0)))


def test_report_cells_carry_the_wilson_interval(tmp_path):
    recs = [{"type": "attempt", "detector": "flexlog", "setting": "cluttered", "outcome": "success", "reason": ""}
            for _ in range(142)]
    recs += [{"type": "attempt", "detector": "flexlog", "setting": "cluttered", "outcome": "failure",
              "reason": "no grasp found"} for _ in range(5)]
    recs += [{"type": "scene", "detector": "flexlog", "setting": "cluttered", "objects": 2, "cleared": i < 17,
              "in_bin": 2, "off_table": 0, "key": f"k{i}", "seed": i, "attempts": 8, "successes": 8, "stop": "clear"}
             for i in range(18)]
    config = load_config(settings=["cluttered"], detectors=["flexlog"], replay=False)
    summary = write_report(tmp_path, config, recs, wall_s=1.0)
    report = (tmp_path / "report.md").read_text()
    assert "| Cluttered | 142/147 (96.6 %, 92.3–98.5) | 17/18 (94.4 %, 74.2–99.0) |" in report
    saved = json.loads((tmp_path / "summary.json").read_text())["results"]["flexlog"]["total"]
    assert saved["success_ci95"] == pytest.approx([0.9229, 0.9854], abs=1e-4)
    assert saved["cleared_ci95"] == pytest.approx(list(wilson_interval(17, 18)))
    assert summary["results"]["flexlog"]["cluttered"]["cleared_ci95"] == saved["cleared_ci95"]


def test_scripted_user_clicks_only_objects_still_on_the_table():
    from pydrake.math import RigidTransform
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.sensors import ImageLabel16I

    from experiments.trials.clicker import ScriptedClicker
    from station.scenario import UR5E_HOME
    from station.station import X_WBIN

    W, H = 64, 48
    image = ImageLabel16I(W, H)
    labels = np.zeros((H, W), dtype=np.int16)
    labels[5:25, 5:25] = 1  # object 1: in the bin, but in view
    labels[20:40, 35:60] = 2  # object 2: on the table
    np.asarray(image.mutable_data)[:, :, 0] = labels
    poses = [RigidTransform(), RigidTransform(X_WBIN.translation() + [0, 0, 0.03]), RigidTransform([0.5, 0.1, 0.02])]
    home_state = np.r_[UR5E_HOME, np.zeros(6)]
    picks = {}
    for clickable in (None, lambda p_W: trials.classify(p_W) == "table"):
        chosen = set()
        for seed in range(12):
            clicker = ScriptedClicker(W, H, object_labels=[1, 2], q_home=UR5E_HOME, seed=seed, min_pixels=50,
                                      clickable=clickable)
            context = clicker.CreateDefaultContext()
            clicker.GetInputPort("label_image").FixValue(context, image)
            clicker.GetInputPort("attempts").FixValue(context, [])
            clicker.GetInputPort("ur5e.state").FixValue(context, home_state)
            if clickable is not None:
                clicker.GetInputPort("body_poses").FixValue(context, poses)
            Simulator(clicker, context).AdvanceTo(0.1)
            state = clicker.state(context)
            chosen.add(state.label)
            u, v = state.pixel
            assert labels[v, u] == state.label  # the click lies on the chosen object
        picks[clickable is None] = chosen
    assert picks[True] == {1, 2}  # without the test, the object in the bin is clicked too
    assert picks[False] == {2}


def _click_once(labels: np.ndarray, object_labels, seed: int = 0, **kwargs):
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.sensors import ImageLabel16I

    from experiments.trials.clicker import ScriptedClicker
    from station.scenario import UR5E_HOME

    H, W = labels.shape
    image = ImageLabel16I(W, H)
    np.asarray(image.mutable_data)[:, :, 0] = labels
    clicker = ScriptedClicker(W, H, object_labels=object_labels, q_home=UR5E_HOME, seed=seed, **kwargs)
    context = clicker.CreateDefaultContext()
    clicker.GetInputPort("label_image").FixValue(context, image)
    clicker.GetInputPort("attempts").FixValue(context, [])
    clicker.GetInputPort("ur5e.state").FixValue(context, np.r_[UR5E_HOME, np.zeros(6)])
    Simulator(clicker, context).AdvanceTo(0.1)
    return clicker.state(context)


def test_scripted_user_clicks_the_most_visible_object_when_none_is_clearly_visible():
    labels = np.zeros((48, 64), dtype=np.int16)
    labels[2:8, 2:8] = 1  # 36 px
    labels[20:27, 30:37] = 2  # 49 px
    labels[40:43, 50:53] = 3  # 9 px: below min_visible
    for seed in range(4):
        state = _click_once(labels, [1, 2, 3], seed, min_pixels=200, min_visible=20)
        assert state.label == 2 and np.count_nonzero(labels == state.label) == 49
        u, v = state.pixel
        assert labels[v, u] == 2 and (u, v) == (33, 23)  # the mask's centre: farthest from its border
    # Nothing visible enough: no target (label -1), which ends a trial scene instead of a click at (0, 0).
    state = _click_once(labels, [3], min_pixels=200, min_visible=20)
    assert (state.label, state.pixel) == (-1, (0, 0))
    with pytest.raises(ValueError, match="min_visible"):
        _click_once(labels, [1], min_pixels=10, min_visible=20)


def test_a_click_scene_ends_when_nothing_is_left_to_click():
    from experiments.trials.clicker import ClickState

    states = {"00:a": "bin", "01:b": "table", "02:c": "table"}
    assert trials.nothing_to_click(ClickState(attempt=3, label=-1), 3, states) == \
        "nothing left to click (2 objects on the table, none visible inside the workspace)"
    assert trials.nothing_to_click(ClickState(attempt=3, label=7), 3, states) == ""  # a target was clicked
    assert trials.nothing_to_click(ClickState(attempt=2, label=-1), 3, states) == ""  # not yet asked for attempt 3
    assert trials.nothing_to_click(ClickState(), 0, states) == ""  # the first click is not made yet



def test_the_scripted_user_clicks_only_objects_on_the_table_inside_the_workspace():
    from experiments.pipeline import station_workspace
    from station.scenario import load_scenario
    from station.station import X_WBIN

    scenario = load_scenario("demo")
    x0, x1, y0, y1, _, _ = station_workspace(scenario)
    reachable = trials.reachable_in(scenario)
    assert reachable(np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.02]))
    assert not reachable(np.array([(x0 + x1) / 2, y0 - 0.01, 0.02]))  # on the table, beside the bin
    assert trials.classify(np.array([(x0 + x1) / 2, y0 - 0.01, 0.02])) == "table"
    assert not reachable(np.array([x1 + 0.06, 0.0, 0.02]))  # on the table, rolled beyond the camera's view
    assert not reachable(X_WBIN.translation() + np.array([0.0, 0.0, 0.03]))  # in the bin


def test_a_scene_ends_when_the_objects_left_all_lie_outside_the_workspace():
    from experiments.pipeline import station_workspace
    from station.scenario import load_scenario

    scenario = load_scenario("demo")
    reachable = trials.reachable_in(scenario)
    _, x1, y0, _, _, _ = station_workspace(scenario)
    inside, beside_bin, beyond = np.array([0.5, 0.0, 0.02]), np.array([0.4, y0 - 0.05, 0.02]), \
        np.array([x1 + 0.06, -0.15, 0.02])
    positions = {"00:a": inside, "01:b": beside_bin, "02:c": beyond, "03:d": np.zeros(3)}
    states = {"00:a": "table", "01:b": "table", "02:c": "table", "03:d": "bin"}
    assert trials.nothing_in_workspace(states, positions, reachable) == ""  # 00:a is still in play
    states["00:a"] = "bin"
    assert trials.nothing_in_workspace(states, positions, reachable) == \
        "nothing left in the workspace (2 objects on the table outside it)"
    states["01:b"] = "off"
    assert trials.nothing_in_workspace(states, positions, reachable) == \
        "nothing left in the workspace (1 object on the table outside it)"
    states["02:c"] = "bin"
    assert trials.nothing_in_workspace(states, positions, reachable) == ""  # cleared: the other stop


def test_a_worker_whose_run_is_gone_writes_no_more_records(tmp_path):
    import os

    results = tmp_path / "results.jsonl"
    runner._append_while_parent(results, {"type": "attempt", "n": 1}, os.getppid())
    with pytest.raises(runner.OrphanedWorker, match="is gone"):
        runner._append_while_parent(results, {"type": "attempt", "n": 2}, os.getppid() + 100000)
    assert [json.loads(line)["n"] for line in results.read_text().splitlines()] == [1]


def test_the_workspace_is_cut_to_the_table_the_camera_sees():
    from experiments.pipeline import camera_footprint, station_workspace
    from station.scenario import load_scenario

    scenario = load_scenario("demo")
    seen = camera_footprint(scenario)
    # The bottom image row meets the table at x = 0.886 (camera at 0.98 m, 0.62 m up, 52 deg down, 29 deg half
    # field of view: 0.98 - 0.62 / tan(81 deg)); the top row beyond the robot's base.
    assert seen[1] == pytest.approx(0.98 - 0.62 / np.tan(np.arctan2(0.62, 0.48) + np.arctan(239.5 / 430)), abs=1e-3)
    assert seen[0] < 0 and seen[2] < -1 < 1 < seen[3]
    x0, x1, y0, y1, z0, z1 = station_workspace(scenario)
    assert (x0, y0, y1, z0, z1) == pytest.approx((0.15, -0.43, 0.43, -0.05, 0.4))
    assert x1 == pytest.approx(seen[1] - 0.02)  # not the clutter region's 0.9: the camera does not see so far
    level = load_scenario("demo", text="camera: {mount: {position: [1.5, 0.0, 0.3], target: [0.5, 0.0, 0.25]}}")
    assert camera_footprint(level) is None  # the top corners look above the horizon
    assert station_workspace(level)[:4] == pytest.approx([0.15, 0.9, -0.43, 0.43])


NESTED = ("{station: {objects: {mesh_density: 400, mesh_friction: 1.0, mesh_scale: 0.9}, "
          "clutter: {center: [0.45, 0.05], extent: [0.5, 0.6]}}, pick: {grip_force: 60, planner: {time_limit: 2.0}}}")


def test_the_nested_config_reaches_the_scenario_and_the_pick_settings():
    config = load_config(text=NESTED, max_attempts=4)
    job = trials.scene_jobs(config)[0]
    scenario = trials.scenario_for(config, job)
    objects, clutter = scenario.objects, scenario.clutter
    assert (objects.split, objects.mesh_density, objects.mesh_friction, objects.mesh_scale) == ("novel", 400, 1.0, 0.9)
    assert objects.count == job.n_objects and scenario.seed == job.seed
    assert clutter.center == [0.45, 0.05] and clutter.extent == [0.5, 0.6] and clutter.mode == "cluttered"
    assert scenario.camera == trials.scenario_for(load_config(), job).camera  # the rest is the demo station's
    pick = trials.pick_for(config, job)
    assert pick.grip_force == 60 and pick.planner.time_limit == 2.0 and pick.planner.planner == "RRTConnect"
    assert pick.max_attempts == 4 and pick.planner.seed == job.seed % 10000  # set per scene
    # The controller closes with that force.
    from flexlog.geometry import Intrinsics
    from planning.pick import PickAndPlaceController

    cam = scenario.camera
    controller = PickAndPlaceController(scenario, Intrinsics.from_matrix(cam.intrinsics(), cam.width, cam.height),
                                        pick)
    force = controller.GetOutputPort("gripper.force_limit").Eval(controller.CreateDefaultContext())
    assert list(force) == [60.0]
    # The defaults are those of the station and the pick.
    default = load_config()
    assert trials.scenario_for(default, job).clutter.extent == [] and trials.pick_for(default, job).grip_force == 100


def test_bad_nested_keys_are_named_by_their_path(tmp_path):
    with pytest.raises(TrialsConfigError, match=r"unknown key\(s\) `station.objects.mesh_densty`"):
        load_config(text="{station: {objects: {mesh_densty: 400}}}")
    with pytest.raises(TrialsConfigError, match=r"`pick.planner.plannr`"):
        load_config(text="{pick: {planner: {plannr: RRT}}}")
    with pytest.raises(TrialsConfigError, match="pick: PickConfig.grip_force must be in"):
        load_config(text="{pick: {grip_force: 500}}")
    with pytest.raises(TrialsConfigError, match="station.objects.mesh_density must be in"):
        load_config(text="{station: {objects: {mesh_density: 1}}}")
    with pytest.raises(TrialsConfigError, match="station.clutter.extent"):
        load_config(text="{station: {clutter: {extent: [0.5]}}}")
    for key in ("station: {objects: {count: 3}}", "station: {clutter: {mode: arranged}}", "pick: {max_attempts: 2}",
                "pick: {planner: {seed: 5}}"):
        with pytest.raises(TrialsConfigError, match="is set per scene"):
            load_config(text=f"{{{key}}}")
    # The flat keys of earlier configs name where they went, in a file too.
    old = tmp_path / "old.yaml"
    old.write_text("split: seen\nplanner: RRT\n")
    with pytest.raises(TrialsConfigError, match="`split` is now `station.objects.split`; `planner` is now "
                                                "`pick.planner.planner`"):
        load_config(file=str(old))


def test_cli_shortcuts_write_into_the_nested_config(tmp_path, monkeypatch):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    import trimesh

    for i in range(2):
        trimesh.creation.box(extents=[0.04, 0.05, 0.06]).export(meshes / f"box_{i}.obj")
    seen = {}

    def fake_run(config, out, **kwargs):
        seen["config"] = config
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.md").write_text("# Trials\n")
        return {"wall_s": 0.0}

    monkeypatch.setattr(runner, "run", fake_run)
    assert trials.main(["--out", str(tmp_path / "a"), "--split", "seen", "--planner", "RRT", "--objects", "2", "2",
                        "--config_text", "{pick: {grip_force: 80}}", "--no_progress"]) == 0
    config = seen["config"]
    assert config.station.objects.split == "seen" and config.pick.planner.planner == "RRT"
    assert config.pick.grip_force == 80 and config.objects == [2, 2]
    assert trials.main(["--out", str(tmp_path / "b"), "--mesh_dir", str(meshes), "--objects", "1", "2",
                        "--no_progress"]) == 0
    assert seen["config"].station.objects.mesh_dir == str(meshes)
    assert trials.main(["--out", str(tmp_path / "c"), "--split", "nope", "--no_progress"]) == 2


def test_the_report_shows_the_nested_config(tmp_path):
    config = load_config(text=NESTED, settings=["cluttered"], detectors=["antipodal"])
    write_report(tmp_path, config, [])
    report = (tmp_path / "report.md").read_text()
    assert "clutter region 0.50 x 0.60 m around (0.45, 0.05), grip force 60 N" in report
    assert "planner RRTConnect" in report
    block = report.split("```yaml\n")[1].split("```")[0]
    for line in ("station:", "    mesh_density: 400.0", "    extent: [0.5, 0.6]", "pick:", "  grip_force: 60.0"):
        assert line in block.splitlines(), line
    write_report(tmp_path, load_config(), [])
    assert "clutter region sized to the objects around (0.50, 0.00), grip force 100 N" in \
        (tmp_path / "report.md").read_text()


def test_failure_reasons_group_by_kind():
    from experiments.trials.report import reason_kind

    assert reason_kind("empty grasp: the jaws closed on nothing") == "empty grasp: the jaws closed on nothing"
    assert reason_kind("no feasible grasp: approach or lift sweeps the gripper through observed points x16, pad "
                       "contact outside the friction cone x4, planning: timeout x1") == \
        "no feasible grasp (most often: approach or lift sweeps the gripper through observed points)"
    assert reason_kind("no feasible grasp: pad contact too small x1, the held object would turn in the grasp at a "
                       "depth whose approach is clear x3") == \
        "no feasible grasp (most often: the held object would turn in the grasp at a depth whose approach is clear)"
    assert reason_kind("no grasp found") == "no grasp found"


def test_summary_json_is_strict_json_without_attempts(tmp_path):
    """Rates without attempts are NaN in Python and null in summary.json, which strict parsers read."""
    summary = write_report(tmp_path, load_config(settings=["cluttered"], detectors=["antipodal"]), [])
    assert np.isnan(summary["results"]["antipodal"]["total"]["success_rate"])

    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    saved = json.loads((tmp_path / "summary.json").read_text(), parse_constant=refuse)
    assert saved["results"]["antipodal"]["total"]["success_rate"] is None
    assert saved["results"]["antipodal"]["total"]["success_ci95"] == [None, None]


def test_a_run_whose_scenes_failed_exits_non_zero_and_says_so(tmp_path, monkeypatch, capsys):
    def failing(*args, **kwargs):
        raise FloatingPointError("state is not finite")

    monkeypatch.setattr(scene_module, "_simulate", failing)
    argv = ["--out", str(tmp_path / "run"), "--settings", "cluttered", "--scenes", "1", "--objects", "1", "1",
            "--detectors", "antipodal", "--no_replay", "--no_progress"]
    assert trials.main(argv) == 1
    err = capsys.readouterr().err
    assert "1 scene(s) failed to simulate, first antipodal-cluttered-00: FloatingPointError" in err
    assert "--retry_errors" in err


def test_replays_without_meshcat_are_refused_before_anything_is_written(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DRAKE_ALLOW_NETWORK", "none")
    out = tmp_path / "run"
    assert trials.main(["--out", str(out), "--settings", "cluttered", "--scenes", "1", "--detectors", "antipodal",
                        "--no_progress"]) == 2
    assert "pass --no_replay" in capsys.readouterr().err and not out.exists()


def test_run_folders_that_cannot_be_trusted_are_refused(tmp_path, capsys):
    config = _tiny()
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("x")
    with pytest.raises(TrialsConfigError, match="is a file, not a folder"):
        trials.run(config, not_a_folder, show_progress=False)
    other = tmp_path / "other"
    (other / "scenes").mkdir(parents=True)
    (other / "scenes" / "keep.txt").write_text("mine")
    with pytest.raises(TrialsConfigError, match="holds no trials run"):
        trials.run(config, other, overwrite=True, show_progress=False)
    assert (other / "scenes" / "keep.txt").read_text() == "mine"
    with pytest.raises(TrialsConfigError, match="seed must be an integer"):
        load_config(seed=-1)
    assert trials.main(["--out", str(tmp_path / "neg"), "--seed", "-1", "--no_progress"]) == 2
    assert not (tmp_path / "neg").exists()


def test_a_damaged_line_before_the_last_is_refused_and_a_torn_last_line_repaired(tmp_path):
    from experiments.trials.records import RecordsError

    good = json.dumps({"type": "scene", "key": "a"})
    path = tmp_path / "results.jsonl"
    path.write_text(f"{good}\n{{\"type\": \"att\n{good}\n")
    with pytest.raises(RecordsError, match="line 2 of 3 is damaged"):
        trials.read_results(path)
    path.write_text(f"{good}\n{good}\n{{\"type\": \"sce")
    with pytest.warns(UserWarning, match="line 3 is torn"):
        assert len(trials.read_results(path)) == 2


def test_a_second_run_on_a_live_run_folder_is_refused(tmp_path):
    import os
    import socket

    from experiments.trials.runner import RunLock

    out = tmp_path / "run"
    out.mkdir()
    with RunLock(out):
        holder = (out / ".lock").read_text().strip()
        assert holder == f"{os.getpid()}@{socket.gethostname()}"
        with pytest.raises(TrialsConfigError, match=f"in use by the trials run of process {os.getpid()} on"):
            trials.run(_tiny(), out, show_progress=False)
    assert not (out / ".lock").exists()
    # The lock of a process that is gone is taken over, with a warning.
    (out / ".lock").write_text(f"{2**22 + 12345}@{socket.gethostname()}\n")
    with pytest.warns(UserWarning, match="is gone; taking its lock over"), RunLock(out):
        assert (out / ".lock").read_text().startswith(str(os.getpid()))
