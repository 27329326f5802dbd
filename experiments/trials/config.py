"""The trials' configuration: `TrialsConfig` nests the station's scenario, the detectors' configs and the pick
settings (as Drake's hardware_sim nests its Scenario), and the scenes of a run follow from it (`scene_jobs`).

    config = load_config(file="trials.yaml", text="{scenes: 2}", split="ycb")
    for job in scene_jobs(config): scenario_for(config, job), pick_for(config, job)
"""

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flexlog.baselines import AntipodalConfig
from flexlog.config import load_typed
from flexlog.detector import FlexLoGConfig
from planning.pick import PickConfig
from station.scenario import ObjectsConfig, Scenario

SETTINGS = ("cluttered", "arranged", "click")
DETECTORS = ("flexlog", "antipodal")
GUIDANCE = ("heatmap", "uniform", "graspness")
# Keys that moved into the nested config; the CLI's shortcuts (--split, --mesh_dir, --planner, --guidance,
# --log_checkpoint, --heatmap_checkpoint) write there.
MOVED_KEYS = {"split": "station.objects.split", "mesh_dir": "station.objects.mesh_dir",
              "planner": "pick.planner.planner", "guidance": "detector.guidance",
              "log_checkpoint": "detector.log_checkpoint", "heatmap_checkpoint": "detector.heatmap_checkpoint",
              "graspness_checkpoint": "detector.graspness_checkpoint"}


class TrialsConfigError(ValueError):
    """A trials config that cannot run; the message names the field."""


def default_station() -> Scenario:
    """The station of every scene unless configured: the shipped `demo` scenario with `novel` objects."""
    from station.scenario import load_scenario

    return dataclasses.replace(load_scenario("demo"), objects=ObjectsConfig(split="novel"))


@dataclass
class TrialsDetector:
    """The detectors' settings. guidance: FlexLoG's scene-level guidance in cluttered / arranged (heatmap or
    uniform or graspness; click uses the clicks); log_checkpoint, heatmap_checkpoint, graspness_checkpoint: FlexLoG's
    weights ("" = the shipped ones);
    flexlog, antipodal: each detector's config (`FlexLoGConfig`, `AntipodalConfig`; their `workspace` follows
    each scene's clutter region, so it stays unset)."""

    guidance: str = "heatmap"
    log_checkpoint: str = ""
    heatmap_checkpoint: str = ""
    graspness_checkpoint: str = ""  # "" = the shipped ones; graspness guidance needs them
    flexlog: FlexLoGConfig = field(default_factory=FlexLoGConfig)
    antipodal: AntipodalConfig = field(default_factory=AntipodalConfig)


@dataclass
class TrialsConfig:
    """One invocation of the trials.

    settings: any of cluttered, arranged, click; scenes: scenes per setting (the paper: 6); objects: [min, max]
    objects per scene, drawn per scene (the paper: 7-9); detectors: flexlog and / or antipodal (the baseline), each
    run on the same scenes; station: the station's `Scenario` (camera, robot, physics, the objects' split or the
    user's meshes, the clutter region); each scene sets its seed, object count and clutter mode, so
    `station.seed`, `station.objects.count`, `station.objects.names`, `station.clutter.mode` and
    `station.clutter.scene_file` stay as they are by default; detector: the detectors' settings
    (`TrialsDetector`); pick: grasp selection and execution, grip force and OMPL planner among them
    (`planning.pick.PickConfig`; each scene sets `max_attempts` and `planner.seed`); seed: base seed of every
    scene; max_failures_in_a_row, attempts_factor (or a fixed max_attempts): the stopping rule; max_scene_time:
    simulated seconds after which a scene is cut off (recorded); replay: write a Meshcat replay per scene; step:
    simulated seconds between checks of the controller."""

    settings: list[str] = field(default_factory=lambda: list(SETTINGS))
    scenes: int = 6
    objects: list[int] = field(default_factory=lambda: [7, 9])
    detectors: list[str] = field(default_factory=lambda: ["flexlog"])
    station: Scenario = field(default_factory=default_station)
    detector: TrialsDetector = field(default_factory=TrialsDetector)
    pick: PickConfig = field(default_factory=PickConfig)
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
        if self.detector.guidance not in GUIDANCE:
            fail(f"detector.guidance must be one of {list(GUIDANCE)}, got {self.detector.guidance!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**31:
            fail(f"seed must be an integer in [0, 2^31), got {self.seed!r}")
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
        self._validate_nested()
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
            for name in ("log_checkpoint", "heatmap_checkpoint", "graspness_checkpoint"):
                path = getattr(self.detector, name)
                if path and not Path(path).is_file():
                    fail(f"detector.{name}: checkpoint not found: {path}")
            if self.detector.guidance == "graspness":
                from experiments.pipeline import graspness_checkpoint

                try:
                    graspness_checkpoint(self.detector.graspness_checkpoint, needed=True)
                except FileNotFoundError as e:
                    fail(f"detector.guidance graspness: {e}")
        return self

    def _validate_nested(self) -> None:
        """The nested configs' own checks, and the fields that each scene sets left as they are by default."""
        from station.scenario import ScenarioError, validate

        for prefix, config in (("station.", self.station), ("pick: ", self.pick)):
            try:
                validate(config)
            except ScenarioError as e:
                raise TrialsConfigError(f"{prefix}{e}") from e
        for name, config in (("flexlog", self.detector.flexlog), ("antipodal", self.detector.antipodal)):
            try:
                config.validate() if hasattr(config, "validate") else config.__post_init__()
            except ValueError as e:
                raise TrialsConfigError(f"detector.{name}: {e}") from e
        station, pick = default_station(), PickConfig()
        per_scene = {
            "station.seed": (self.station.seed, station.seed, "each scene has its own seed"),
            "station.objects.count": (self.station.objects.count, station.objects.count,
                                      "each scene's count is drawn from `objects: [min, max]`"),
            "station.objects.names": (self.station.objects.names, [], "the objects are drawn from the split or "
                                      "station.objects.mesh_dir"),
            "station.clutter.mode": (self.station.clutter.mode, station.clutter.mode, "it follows the setting"),
            "station.clutter.scene_file": (self.station.clutter.scene_file, "", "every scene is generated"),
            "pick.max_attempts": (self.pick.max_attempts, pick.max_attempts,
                                  "the attempt limit is `max_attempts` (or `attempts_factor`)"),
            "pick.planner.seed": (self.pick.planner.seed, 0, "each scene seeds its planner"),
            "detector.flexlog.workspace": (self.detector.flexlog.workspace, [], "it follows the clutter region"),
            "detector.antipodal.workspace": (self.detector.antipodal.workspace, [], "it follows the clutter region"),
        }
        for name, (value, default, why) in per_scene.items():
            if value != default:
                raise TrialsConfigError(f"{name} is set per scene ({why}); leave it out, got {value!r}")


def load_config(file: str | None = None, text: str | None = None, **overrides) -> TrialsConfig:
    """TrialsConfig from defaults, then `file`, then `text` (YAML), then the non-None `overrides`; validated.
    `overrides` are top-level fields, or the shortcuts of `MOVED_KEYS` (split, mesh_dir, planner, guidance,
    log_checkpoint, heatmap_checkpoint), which set their nested fields."""
    config = load_typed(TrialsConfig, file=file or None, text=text, error=TrialsConfigError, what="trials config",
                        moved=MOVED_KEYS)
    changes = {k: v for k, v in overrides.items() if v is not None}
    for key in sorted(set(changes) & set(MOVED_KEYS)):
        try:
            config = _replace_nested(config, MOVED_KEYS[key].split("."), changes.pop(key))
        except ValueError as e:  # the nested config's own check
            raise TrialsConfigError(f"{MOVED_KEYS[key]}: {e}") from e
    return dataclasses.replace(config, **changes).validate()


def config_from_text(text: str) -> TrialsConfig:
    """The config a run folder's config.yaml (or a worker's copy) holds, as it was written."""
    return load_typed(TrialsConfig, text=text, error=TrialsConfigError, what="trials config")


def _replace_nested(config, path: list[str], value):
    """`config` with the field at `path` (names from the top) set to `value`."""
    if len(path) == 1:
        return dataclasses.replace(config, **{path[0]: value})
    return dataclasses.replace(config, **{path[0]: _replace_nested(getattr(config, path[0]), path[1:], value)})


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


def scenario_for(config: TrialsConfig, job: SceneJob) -> Scenario:
    """The station Scenario of one scene: `config.station` with the job's seed, object count and clutter mode."""
    from station.scenario import validate

    objects = dataclasses.replace(config.station.objects, count=job.n_objects, names=[])
    mode = "arranged" if job.setting == "arranged" else "cluttered"
    scenario = dataclasses.replace(config.station, seed=job.seed, objects=objects,
                                   clutter=dataclasses.replace(config.station.clutter, mode=mode))
    validate(scenario)
    return scenario


def pick_for(config: TrialsConfig, job: SceneJob) -> PickConfig:
    """The controller's pick settings in one scene: `config.pick` with the scene's attempt limit and planner seed."""
    return dataclasses.replace(config.pick, max_attempts=attempt_limit(config, job.n_objects),
                               planner=dataclasses.replace(config.pick.planner, seed=job.seed % 10000))
