"""The station's configuration: one `Scenario` dataclass, loaded from YAML (`flexlog.config.load_typed`).

Named scenarios live in `station/scenarios.yaml`; `load_scenario(name=..., file=..., text=...)` resolves a named
scenario and applies YAML overrides on top (unknown keys are errors). Do not add
`from __future__ import annotations` here: the YAML loader reads the real field types.
"""

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import MultibodyPlantConfig

from flexlog.config import load_typed
from station import ur5e
from station.depth_noise import DepthNoiseConfig
from station.environment import REACH, TABLE_CENTRE_XY, TABLE_HALF_XY

# UR5e home: arm raised over the table, tool pointing down, out of the camera's view of the workspace.
UR5E_HOME = [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]

OBJECT_SPLITS = ("seen", "similar", "novel", "ycb", "corpus", "corpus_val")  # ycb: evaluation only; corpus: training
CLUTTER_MODES = ("cluttered", "arranged", "none")
# What an "auto" clutter region and pouring box (`clutter.extent: []`, `clutter.box_size: 0`) are at least: the
# sizes that hold 7-9 procedural objects.
AUTO_EXTENT = (0.40, 0.46)
AUTO_BOX_SIZE = 0.22


class ScenarioError(ValueError):
    """A scenario field is missing, out of range or inconsistent; the message names the field."""


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ScenarioError(message)


def _check_vec(values: list[float], n: int, name: str) -> None:
    _check(len(values) == n, f"{name} must have {n} entries, got {len(values)}")
    _check(all(math.isfinite(v) for v in values), f"{name} must be finite, got {values}")


@dataclass
class CameraMount:
    """Where the camera sits: its optical centre `position` (world, m) looking at `target` (world, m)."""

    position: list[float] = field(default_factory=lambda: [0.98, 0.0, 0.62])
    target: list[float] = field(default_factory=lambda: [0.5, 0.0, 0.0])

    def __post_init__(self):
        _check_vec(self.position, 3, "camera.mount.position")
        _check_vec(self.target, 3, "camera.mount.target")
        d = np.subtract(self.target, self.position)
        _check(np.linalg.norm(d) > 1e-3, "camera.mount.target must differ from camera.mount.position")
        _check(np.linalg.norm(np.cross(d, [0, 0, 1])) > 1e-6 * np.linalg.norm(d),
               "camera.mount: the view direction must not be vertical (the image 'up' is undefined)")

    def X_WC(self) -> RigidTransform:
        """Pose of the camera optical frame C (x right, y down, z forward) in the world."""
        z = np.subtract(self.target, self.position)
        z = z / np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x = x / np.linalg.norm(x)
        y = np.cross(z, x)
        return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), np.asarray(self.position, float))


@dataclass
class CameraSpec:
    """A RealSense D435i-like RGB-D camera.

    Defaults are the D435i depth stream at 848 x 480 (about 88 x 58 degrees field of view). Colour, depth and
    label images share these intrinsics (depth aligned to colour). `min_depth` / `max_depth` bound the valid
    depth range; returns outside it, holes and shadows read 0 in `camera0.depth_image` (see `noise`).
    """

    name: str = "camera0"
    width: int = 848
    height: int = 480
    focal_x: float = 430.0
    focal_y: float = 430.0
    # Principal point in pixels; negative means the image centre.
    center_x: float = -1.0
    center_y: float = -1.0
    min_depth: float = 0.2
    max_depth: float = 3.0
    mount: CameraMount = field(default_factory=CameraMount)
    noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)

    def __post_init__(self):
        _check(self.name.isidentifier(), f"camera.name must be an identifier, got {self.name!r}")
        _check(16 <= self.width <= 4096, f"camera.width must be in [16, 4096], got {self.width}")
        _check(16 <= self.height <= 4096, f"camera.height must be in [16, 4096], got {self.height}")
        _check(self.focal_x > 0 and self.focal_y > 0, "camera.focal_x and camera.focal_y must be > 0")
        _check(0 < self.min_depth < self.max_depth, "camera: need 0 < min_depth < max_depth")

    @property
    def cx(self) -> float:
        return self.width / 2.0 - 0.5 if self.center_x < 0 else self.center_x

    @property
    def cy(self) -> float:
        return self.height / 2.0 - 0.5 if self.center_y < 0 else self.center_y

    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole matrix K (pixels)."""
        return np.array([[self.focal_x, 0.0, self.cx], [0.0, self.focal_y, self.cy], [0.0, 0.0, 1.0]])

    def fov_degrees(self) -> tuple[float, float]:
        return (math.degrees(2 * math.atan(self.width / 2 / self.focal_x)),
                math.degrees(2 * math.atan(self.height / 2 / self.focal_y)))

    def view_on_table(self) -> np.ndarray | None:
        """(4, 2) xy (world, m) where the rays through the image's corners meet the table top z = 0, in the image's
        order (top left, top right, bottom right, bottom left), or None when a corner looks above the horizon."""
        X_WC = self.mount.X_WC()
        corners = np.array([[0, 0, 1], [self.width - 1, 0, 1], [self.width - 1, self.height - 1, 1],
                            [0, self.height - 1, 1]], float)
        rays = (X_WC.rotation().matrix() @ np.linalg.solve(self.intrinsics(), corners.T)).T
        origin = X_WC.translation()
        if origin[2] <= 0 or np.any(rays[:, 2] >= 0):
            return None
        return (origin + rays * (-origin[2] / rays[:, 2])[:, None])[:, :2]


@dataclass
class ObjectsConfig:
    """Which objects go on the table.

    Either `names` (explicit library names such as "novel/torus_02" or "ycb/003_cracker_box"), or `count` objects
    drawn (seeded) from the library `split` (``ycb``: the YCB scans a 2F-85 can grasp), or the user's meshes in
    `mesh_dir` (a folder or a single OBJ/STL/PLY/GLB file; `count` drawn from it, 0 = all of them).

    A user mesh weighs `mesh_density` x its volume unless its real mass is known: `mesh_masses` maps file names
    ("cracker_box.stl", or the stem "cracker_box") to kg, on top of a ``masses.yaml`` (the same mapping) in the
    mesh folder.
    """

    split: str = "seen"
    count: int = 8
    names: list[str] = field(default_factory=list)
    mesh_dir: str = ""
    mesh_scale: float = 1.0
    mesh_density: float = 500.0
    mesh_friction: float = 0.8
    mesh_masses: dict[str, float] = field(default_factory=dict)

    def __post_init__(self):
        _check(self.split in OBJECT_SPLITS, f"objects.split must be one of {OBJECT_SPLITS}, got {self.split!r}")
        _check(0 <= self.count <= 40, f"objects.count must be in [0, 40], got {self.count}")
        _check(self.mesh_scale > 0, f"objects.mesh_scale must be > 0, got {self.mesh_scale}")
        _check(50 <= self.mesh_density <= 20000, f"objects.mesh_density must be in [50, 20000] kg/m^3, "
               f"got {self.mesh_density}")
        _check(0 < self.mesh_friction <= 2, f"objects.mesh_friction must be in (0, 2], got {self.mesh_friction}")
        _check(not (self.names and self.mesh_dir), "objects: give either names or mesh_dir, not both")
        for file, kg in self.mesh_masses.items():
            _check(isinstance(kg, int | float) and math.isfinite(kg) and 0 < kg <= 50,
                   f"objects.mesh_masses[{file!r}] must be a mass in (0, 50] kg, got {kg!r}")


@dataclass
class ClutterConfig:
    """How the objects are laid out before the run starts.

    `cluttered`: poured onto the table from a shaken box (the paper's Cluttered setting); `arranged`: everyday
    stable poses without overlap (Random Arranged); `none`: poses come from `scene_file` only. Either way the
    scene is settled in simulation and is deterministic for the scenario's seed. `scene_file` (a file written by
    `save_scene`) skips generation and loads the saved settled scene.

    The region: `center` and `extent` (x and y sizes, m) of the rectangle the objects are arranged in or poured
    onto (those rolling far beyond it are poured again or put back), and the edge `box_size` of the shaken box
    they are poured from. `extent: []` and `box_size: 0` (the defaults) are "auto": sized to the objects
    (`station.clutter.clutter_region`), never smaller than AUTO_EXTENT and AUTO_BOX_SIZE, the region at most the
    table the camera sees within the robot's reach. Given values are used as they are.
    """

    mode: str = "cluttered"
    center: list[float] = field(default_factory=lambda: [0.5, 0.0])
    extent: list[float] = field(default_factory=list)  # [] = auto
    box_size: float = 0.0  # 0 = auto
    drop_height: float = 0.05
    settle_time: float = 1.5
    scene_file: str = ""

    def __post_init__(self):
        _check(self.mode in CLUTTER_MODES, f"clutter.mode must be one of {CLUTTER_MODES}, got {self.mode!r}")
        _check_vec(self.center, 2, "clutter.center")
        if self.extent:
            _check_vec(self.extent, 2, "clutter.extent ([] for auto)")
            _check(all(0.05 <= e <= 1.0 for e in self.extent), "clutter.extent entries must be in [0.05, 1.0] m")
        _check(self.box_size == 0 or 0.05 <= self.box_size <= 0.5,
               f"clutter.box_size must be 0 (auto) or in [0.05, 0.5] m, got {self.box_size}")
        _check(0.0 <= self.drop_height <= 0.5, "clutter.drop_height must be in [0, 0.5] m")
        _check(0.1 <= self.settle_time <= 20.0, "clutter.settle_time must be in [0.1, 20] s")
        _check(self.mode != "none" or bool(self.scene_file), "clutter.mode 'none' needs clutter.scene_file")


@dataclass
class RobotConfig:
    """Initial state and low-level control of the UR5e and the 2F-85."""

    q0: list[float] = field(default_factory=lambda: list(UR5E_HOME))
    gripper_width0: float = 0.085
    gripper_force0: float = 40.0
    # Closing/opening speed of the jaws (rate of the opening width, m/s); the real 2F-85 does 0.02-0.15.
    gripper_speed: float = 0.1
    # Joint PD gains of the arm's position driver (N m / rad, N m s / rad), with gravity feed-forward.
    arm_kp: list[float] = field(default_factory=lambda: [4000.0, 4000.0, 3000.0, 500.0, 500.0, 300.0])
    arm_kd: list[float] = field(default_factory=lambda: [160.0, 160.0, 120.0, 20.0, 20.0, 12.0])

    def __post_init__(self):
        _check_vec(self.q0, 6, "robot.q0")
        _check_vec(self.arm_kp, 6, "robot.arm_kp")
        _check_vec(self.arm_kd, 6, "robot.arm_kd")
        _check(0.0 <= self.gripper_width0 <= 0.085, "robot.gripper_width0 must be in [0, 0.085] m")
        _check(20.0 <= self.gripper_force0 <= 235.0, "robot.gripper_force0 must be in [20, 235] N")
        _check(0.02 <= self.gripper_speed <= 0.15, "robot.gripper_speed must be in [0.02, 0.15] m/s")
        _check(all(k > 0 for k in self.arm_kp) and all(k >= 0 for k in self.arm_kd),
               "robot.arm_kp must be > 0 and robot.arm_kd >= 0")
        outside = [i for i, q in enumerate(self.q0) if not ur5e.Q_LOWER[i] <= q <= ur5e.Q_UPPER[i]]
        _check(not outside, f"robot.q0 joint(s) {outside} outside the UR5e's limits (rad; the elbow +-pi, the rest "
               f"+-2 pi), got {self.q0}")


def _default_plant_config() -> MultibodyPlantConfig:
    # 2 ms steps. The pads are compliant hydroelastic (rubber, E = 2 MPa) on rigid hydroelastic objects, so a
    # grasp touches along a patch with torsional friction, as real pads do; every other pair falls back to point
    # contact (hydroelastic everywhere costs several times the time). Why "similar": docs/decisions.md,
    # "Contact model".
    return MultibodyPlantConfig(time_step=0.002, discrete_contact_approximation="similar",
                                contact_model="hydroelastic_with_fallback", penetration_allowance=0.001)


@dataclass
class Scenario:
    """Everything that defines one station: objects and clutter, camera, robot, physics and the seed."""

    seed: int = 0
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    clutter: ClutterConfig = field(default_factory=ClutterConfig)
    camera: CameraSpec = field(default_factory=CameraSpec)
    robot: RobotConfig = field(default_factory=RobotConfig)
    plant: MultibodyPlantConfig = field(default_factory=_default_plant_config)

    def __post_init__(self):
        _check(0 <= self.seed < 2**31, f"seed must be in [0, 2^31), got {self.seed}")
        _check(self.plant.time_step > 0, "plant.time_step must be > 0 (the station needs a discrete plant)")
        _check(self.plant.time_step <= 0.005, f"plant.time_step must be <= 0.005 s, got {self.plant.time_step}")
        check_geometry(self)


def check_geometry(scenario: "Scenario") -> None:
    """ScenarioError unless the cell makes physical sense: the camera above the table and within 3 m of it, the
    clutter centre on the table top, within the robot's reach and inside the camera's image and depth range, a
    given clutter extent on the table and within reach."""
    camera, clutter = scenario.camera, scenario.clutter
    position = np.asarray(camera.mount.position, float)
    _check(position[2] > 0.05, f"camera.mount.position {camera.mount.position} is not above the table top (z = 0 m): "
           "z must be > 0.05 m")
    _check(np.linalg.norm(position[:2] - TABLE_CENTRE_XY) <= 3.0 and position[2] <= 3.0,
           f"camera.mount.position {camera.mount.position} is more than 3 m from the table: positions are in metres")
    centre = np.asarray(clutter.center, float)
    lo, hi = np.subtract(TABLE_CENTRE_XY, TABLE_HALF_XY), np.add(TABLE_CENTRE_XY, TABLE_HALF_XY)
    _check(bool(np.all(centre >= lo) and np.all(centre <= hi)),
           f"clutter.center {clutter.center} is off the table top (x in [{lo[0]:g}, {hi[0]:g}], y in [{lo[1]:g}, "
           f"{hi[1]:g}] m)")
    _check(float(np.hypot(*centre)) <= REACH, f"clutter.center {clutter.center} is {np.hypot(*centre):.2f} m from "
           f"the robot's base, beyond its reach ({REACH} m)")
    X_CW = camera.mount.X_WC().inverse()
    p_C = X_CW @ np.array([centre[0], centre[1], 0.0])
    u = camera.focal_x * p_C[0] / p_C[2] + camera.cx if p_C[2] > 0 else -1.0
    v = camera.focal_y * p_C[1] / p_C[2] + camera.cy if p_C[2] > 0 else -1.0
    _check(p_C[2] > 0 and 0 <= u < camera.width and 0 <= v < camera.height,
           f"clutter.center {clutter.center} is outside the camera's image: point camera.mount.target at the objects")
    distance = float(np.linalg.norm(p_C))
    _check(camera.min_depth <= distance <= camera.max_depth,
           f"clutter.center is {distance:.2f} m from the camera, outside its depth range [camera.min_depth, "
           f"camera.max_depth] = [{camera.min_depth}, {camera.max_depth}] m")
    if clutter.extent:
        corners = centre + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.asarray(clutter.extent) / 2
        _check(bool(np.all(corners >= lo) and np.all(corners <= hi)),
               f"clutter.extent {clutter.extent} around {clutter.center} reaches off the table top")
        _check(float(np.hypot(corners[:, 0], corners[:, 1]).max()) <= REACH,
               f"clutter.extent {clutter.extent} around {clutter.center} reaches beyond the robot's reach ({REACH} m "
               "from its base)")


def validate(config) -> None:
    """Re-runs `__post_init__` checks through a config tree, innermost first.

    `yaml_load_typed` fills fields after construction, so `__post_init__` alone never sees YAML values.
    """
    if not dataclasses.is_dataclass(config):
        return
    for f in dataclasses.fields(config):
        validate(getattr(config, f.name))
    try:
        if hasattr(config, "validate"):
            config.validate()
        elif hasattr(config, "__post_init__"):
            config.__post_init__()
    except ScenarioError:
        raise
    except ValueError as e:
        raise ScenarioError(str(e)) from e


def scenarios_file() -> Path:
    return Path(str(resources.files("station") / "scenarios.yaml"))


def scenario_names(file: str | Path | None = None) -> list[str]:
    import yaml  # PyYAML ships with pydrake's dependencies

    data = yaml.safe_load(Path(file or scenarios_file()).read_text())
    return [k for k in data if not k.startswith("_")]


def load_scenario(name: str | None = None, file: str | Path | None = None, text: str | None = None) -> Scenario:
    """Loads a Scenario: the named entry of `file` (default: the shipped scenarios.yaml), then `text`
    (YAML overrides) on top. With neither name nor file, starts from the defaults."""
    scenario = Scenario()
    if name is not None or file is not None:
        path = Path(file) if file is not None else scenarios_file()
        scenario = load_typed(Scenario, file=path, child_name=name, defaults=scenario, error=ScenarioError,
                              what="scenario")
    if text:
        scenario = load_typed(Scenario, text=text, defaults=scenario, error=ScenarioError, what="scenario override")
    validate(scenario)
    return scenario


def dump_scenario(scenario: Scenario) -> str:
    return yaml_dump_typed(scenario)


def replace(scenario: Scenario, **changes) -> Scenario:
    return dataclasses.replace(scenario, **changes)
