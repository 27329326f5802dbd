"""Scripted real-world-style trials in simulation: the paper's Cluttered, Random Arranged and Click-and-Grasp
settings (Section V-C, Table IV), with the full stack (station, detector block, OMPL + TOPPRA pick-and-place).

    python -m experiments.trials --out runs/trials --settings cluttered arranged click --scenes 6 \\
        --objects 7 9 --split novel [--detectors flexlog antipodal] [--workers 2] [--resume [--retry_errors]]
    flexlog-trials ...   (the same, as a console script)

The config (`TrialsConfig`, YAML through --config_file / --config_text) nests the station's scenario, the
detectors' settings and the pick settings: `station` (a `station.scenario.Scenario`: camera, robot, physics,
`objects` (split or mesh_dir, mesh scale, density, friction), `clutter` (the region: center, extent; [] = sized
to the objects)), `detector` (guidance, checkpoints, `flexlog` and `antipodal` configs) and `pick`
(`planning.pick.PickConfig`: grip force, OMPL planner, ...), e.g. `{station: {objects: {mesh_density: 400},
clutter: {extent: [0.5, 0.6]}}, detector: {flexlog: {max_regions: 64}}, pick: {grip_force: 60}}`. The flags
--split, --mesh_dir, --planner, --guidance, --log_checkpoint and --heatmap_checkpoint are shortcuts for their
nested fields.

Protocol, per scene: `objects` objects (drawn between the two bounds, seeded) of the split (or of the user's mesh
folder) are poured from a shaken box (`cluttered`, and `click`) or laid out in everyday poses (`arranged`). The
robot then perceives, picks and drops into the bin again and again. The scene ends when no object is left on the
table, when those left all lie outside the robot's workspace (pushed beside the bin or beyond the camera's view:
"nothing left in the workspace", not cleared, no attempt charged), after `max_failures_in_a_row` (3) failures in
a row, or after ceil(attempts_factor x objects) attempts (1.5 x). An attempt succeeds when the object it grasped
ends in the bin; in `click`, a scripted user (`experiments.trials.clicker`) clicks the graspable part of a random
visible object on the table inside the robot's workspace before each attempt, the click is the detector's
guidance, and only that object in the bin counts; a `click` scene also ends when objects are left on the table
inside the workspace but the user can see none of them ("nothing left to click": no attempt is charged for it).
Every attempt records why it failed (the controller's reason: no grasp found, IK / planning failed, empty grasp,
slipped; or the referee's: object dropped outside the bin, wrong object) and which objects it knocked off the
table.

Ground truth (object poses, the label image for the scripted user) serves the judge and the user only; the robot
sees the depth image, the camera pose, its joint state and the static environment.

The package: `config` (TrialsConfig, the scenes of a run), `records` (the typed JSON-lines records), `referee`
(pure judging and stopping rules), `clicker` (the scripted user), `scene` (one scene's loop), `runner` (resume,
workers, Ray), `report` (tables and plots) and `__main__` (the command line).

Output (``--out``): results.jsonl (one line per attempt as it is judged, then one per scene), report.md,
summary.json, plots (success per setting, failure reasons, time per stage), and per scene ``scenes/<key>/``
with replay.html (Meshcat recording) and first_view.png (the first camera image with every chosen grasp drawn).
A crash or Ctrl-C loses nothing that was judged; ``--resume`` reruns only unfinished scenes (a scene restarts from
its beginning; everything is seeded, so the results are the same as an uninterrupted run). A scene whose
simulation fails is recorded as an error and the run goes on; ``--resume --retry_errors`` runs such scenes again
(after a fix, say). ``--workers N`` runs scenes in N local processes
(one Meshcat each); ``--ray_address`` sends them to a Ray cluster (``pip install ray``; optional).
"""

from experiments.trials.config import (
    DETECTORS,
    GUIDANCE,
    MOVED_KEYS,
    SETTINGS,
    SceneJob,
    TrialsConfig,
    TrialsConfigError,
    TrialsDetector,
    attempt_limit,
    load_config,
    pick_for,
    scenario_for,
    scene_jobs,
)
from experiments.trials.records import AttemptRecord, SceneRecord, read_records, read_results
from experiments.trials.referee import classify, judge, nothing_in_workspace, nothing_to_click, reachable_in
from experiments.trials.runner import run


def main(argv=None) -> int:
    from experiments.trials.__main__ import main as cli

    return cli(argv)


__all__ = ["DETECTORS", "GUIDANCE", "MOVED_KEYS", "SETTINGS", "AttemptRecord", "SceneJob", "SceneRecord",
           "TrialsConfig", "TrialsConfigError", "TrialsDetector", "attempt_limit", "classify", "judge", "load_config",
           "main", "nothing_in_workspace", "nothing_to_click", "pick_for", "reachable_in", "read_records",
           "read_results", "run", "scenario_for", "scene_jobs"]
