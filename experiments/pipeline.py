"""One function that builds the whole system into one Drake diagram: station + grasp detector block + pick-and-place
controller. It is also the documented example of composing the blocks in your own diagram:

    guidance source (a constant request, or a scripted user) guidance --> detector, controller
    station  camera0.depth_image, camera0.X_WC, camera0.rgb_image --> detector (GraspDetectorSystem) --> detection
    detection, camera0.depth_image, camera0.X_WC, ur5e.state_estimated, gripper.state_measured --> controller
    controller ur5e.position, gripper.position, gripper.force_limit --> station
"""

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource

from flexlog.baselines.antipodal import AntipodalConfig, AntipodalDetector
from flexlog.detector import SHIPPED_GRASPNESS, SHIPPED_HEATMAP, SHIPPED_LOG, FlexLoG, FlexLoGConfig
from flexlog.geometry import Intrinsics
from flexlog.guidance import Graspness, GuidanceRequest, Heatmap, Uniform
from flexlog.system import GraspDetectorSystem
from planning.pick import PickAndPlaceController, PickConfig
from station.clutter import resolve_clutter, scene_for
from station.scenario import Scenario
from station.scene import Scene
from station.station import StationParts, make_station_with_parts

DETECTORS = ("flexlog", "antipodal")
SCENE_GUIDANCE = ("heatmap", "uniform", "graspness")


@dataclass
class PipelineConfig:
    """What to build: the station's scenario, which grasp detector and guidance, and the pick settings."""

    scenario: Scenario = field(default_factory=Scenario)
    detector: str = "flexlog"
    log_checkpoint: str = ""  # "" = the shipped weights (flexlog/weights)
    heatmap_checkpoint: str = ""  # "" = the shipped weights
    graspness_checkpoint: str = ""  # "" = the shipped weights, where the package has them
    guidance: str = "heatmap"  # uniform | heatmap | graspness (scene-level); target guidance comes through the port
    # The detectors' settings; their workspace is set from the scenario (`station_workspace`).
    flexlog: FlexLoGConfig = field(default_factory=FlexLoGConfig)
    antipodal: AntipodalConfig = field(default_factory=AntipodalConfig)
    pick: PickConfig = field(default_factory=PickConfig)
    seed: int = 0

    def __post_init__(self):
        if self.detector not in DETECTORS:
            raise ValueError(f"PipelineConfig.detector must be one of {DETECTORS}, got {self.detector!r}")
        if self.guidance not in SCENE_GUIDANCE:
            raise ValueError(f"PipelineConfig.guidance must be one of {list(SCENE_GUIDANCE)}, got {self.guidance!r}")


@dataclass
class PipelineParts:
    station: Diagram
    station_parts: StationParts
    detector: GraspDetectorSystem
    controller: PickAndPlaceController


def station_workspace(scenario: Scenario, margin: float = 0.2, view_margin: float = 0.02) -> list[float]:
    """The detector's workspace box in the world (FlexLoGConfig.workspace), from the static environment only: the
    clutter region grown by `margin`, up to 0.4 m above the table, from x = 0.15 on (clear of the robot's base and
    of the drop bin, whose walls end at x = 0.14, so the box needs no cut in y beside the bin), and cut to the
    table the camera sees, less `view_margin` (an object whose centre lies closer to the image's edge shows less
    than half of itself).

    With the default scenario the box is x 0.15-0.866, |y| <= 0.43 (the bottom image row meets the table at x =
    0.886). IK reaches each point of it, on the table, upright (beyond x = 0.8 only near y = 0) or tilted 30 deg
    away from the base (beyond x = 0.25 everywhere). An auto clutter region not yet sized to the scene's objects
    (`station.clutter.resolve_clutter`, which `build_pipeline` applies) counts at its smallest, AUTO_EXTENT."""
    from station.scenario import AUTO_EXTENT
    from station.station import BIN_INNER, X_WBIN

    (cx, cy), (ex, ey) = scenario.clutter.center, scenario.clutter.extent or AUTO_EXTENT
    bin_x = X_WBIN.translation()[0] + BIN_INNER[0] / 2 + 0.02  # past the bin's +x wall
    box = np.array([max(cx - ex / 2 - margin, bin_x), cx + ex / 2 + margin, cy - ey / 2 - margin,
                    cy + ey / 2 + margin])
    seen = camera_footprint(scenario)
    if seen is not None:  # every image corner's ray meets the table: cut the box to the footprint's bounds
        box[0::2] = np.maximum(box[0::2], seen[0::2] + view_margin)
        box[1::2] = np.minimum(box[1::2], seen[1::2] - view_margin)
    return [float(v) for v in box] + [-0.05, 0.4]


def camera_footprint(scenario: Scenario) -> np.ndarray | None:
    """[x_min, x_max, y_min, y_max] (m) of where the rays through the image's four corners meet the table plane z =
    0, or None when one of them points above the horizon (the view is then unbounded on that side)."""
    hits = scenario.camera.view_on_table()
    if hits is None:
        return None
    return np.array([hits[:, 0].min(), hits[:, 0].max(), hits[:, 1].min(), hits[:, 1].max()])


def make_detector(config: PipelineConfig):
    """The configured detector, its workspace that of the scenario (the bin and the robot lie outside it)."""
    workspace = station_workspace(config.scenario)
    if config.detector == "antipodal":
        return AntipodalDetector(dataclasses.replace(config.antipodal, workspace=workspace))
    log = Path(config.log_checkpoint) if config.log_checkpoint else SHIPPED_LOG
    heatmap = Path(config.heatmap_checkpoint) if config.heatmap_checkpoint else SHIPPED_HEATMAP
    graspness = graspness_checkpoint(config.graspness_checkpoint, config.guidance == "graspness")
    for path in (log, heatmap, graspness):
        if path is not None and not path.is_file():
            raise FileNotFoundError(f"checkpoint not found: {path}")
    return FlexLoG.from_checkpoint(log, heatmap, dataclasses.replace(config.flexlog, workspace=workspace), graspness)


def graspness_checkpoint(path: str, needed: bool) -> Path | None:
    """The graspness weights: `path`, else the shipped ones where the package has them, else None; an error when
    graspness guidance needs them and there are none."""
    if path:
        return Path(path)
    if SHIPPED_GRASPNESS.is_file():
        return SHIPPED_GRASPNESS
    if needed:
        raise FileNotFoundError(f"graspness guidance needs graspness weights: the package has none at "
                                f"{SHIPPED_GRASPNESS}; train them (python -m flexlog.train --what graspness) and pass "
                                f"the checkpoint")
    return None


def default_guidance(config: PipelineConfig, detector) -> GuidanceRequest:
    if config.guidance == "heatmap" and isinstance(detector, FlexLoG) and detector.heatmap_model is not None:
        return Heatmap()
    if config.guidance == "graspness" and isinstance(detector, FlexLoG) and detector.graspness_model is not None:
        return Graspness()
    return Uniform()


def build_pipeline(config: PipelineConfig, meshcat: Meshcat | None = None, scene: Scene | None = None,
                   guidance: GuidanceRequest | None = None, guidance_system: LeafSystem | None = None
                   ) -> tuple[Diagram, PipelineParts]:
    """The whole pick-and-place system as one diagram (no free input ports).

    Guidance: a constant `guidance` request, or `guidance_system`, a block with an output port "guidance" whose
    input ports, any of "label_image", "attempts", "ur5e.state" and "body_poses", are wired to the camera's label
    image, the controller's attempt reports, the arm state and the simulator's body poses (for a scripted user,
    e.g. `experiments.trials.clicker.ScriptedClicker`; the robot's own blocks never see them)."""
    if scene is None:
        scene = scene_for(config.scenario)
    # The detector's workspace follows the region the objects were laid out in.
    config = dataclasses.replace(config, scenario=resolve_clutter(config.scenario, scene.models()))
    scenario = config.scenario
    builder = DiagramBuilder()
    station, station_parts = make_station_with_parts(scenario, meshcat=meshcat, scene=scene)
    builder.AddNamedSystem("station", station)
    intrinsics = Intrinsics.from_matrix(scenario.camera.intrinsics(), scenario.camera.width, scenario.camera.height)
    detector = make_detector(config)
    flexlog = builder.AddNamedSystem("grasp_detector", GraspDetectorSystem(detector, intrinsics, seed=config.seed))
    cam = scenario.camera.name
    builder.Connect(station.GetOutputPort(f"{cam}.depth_image"), flexlog.GetInputPort("depth_image"))
    builder.Connect(station.GetOutputPort(f"{cam}.X_WC"), flexlog.GetInputPort("X_WC"))
    builder.Connect(station.GetOutputPort(f"{cam}.rgb_image"), flexlog.GetInputPort("rgb_image"))
    controller = builder.AddNamedSystem("controller", PickAndPlaceController(scenario, intrinsics, config.pick))
    if guidance_system is not None:
        source = builder.AddNamedSystem("guidance", guidance_system)
        sources = {"label_image": station.GetOutputPort(f"{cam}.label_image"),
                   "attempts": controller.GetOutputPort("attempts"),
                   "ur5e.state": station.GetOutputPort("ur5e.state_estimated"),
                   "body_poses": station.GetOutputPort("body_poses")}
        for i in range(source.num_input_ports()):
            port = source.get_input_port(i)
            if port.get_name() not in sources:
                raise ValueError(f"guidance_system input port {port.get_name()!r} is not one of {list(sources)}")
            builder.Connect(sources[port.get_name()], port)
        guidance_port = source.GetOutputPort("guidance")
    else:
        request = guidance if guidance is not None else default_guidance(config, detector)
        source = builder.AddNamedSystem("guidance", ConstantValueSource(AbstractValue.Make(request)))
        guidance_port = source.get_output_port()
    builder.Connect(guidance_port, flexlog.GetInputPort("guidance"))
    builder.Connect(guidance_port, controller.GetInputPort("guidance"))
    builder.Connect(flexlog.GetOutputPort("detection"), controller.GetInputPort("detection"))
    builder.Connect(station.GetOutputPort(f"{cam}.depth_image"), controller.GetInputPort("depth_image"))
    builder.Connect(station.GetOutputPort(f"{cam}.X_WC"), controller.GetInputPort("X_WC"))
    builder.Connect(station.GetOutputPort("ur5e.state_estimated"), controller.GetInputPort("ur5e.state"))
    builder.Connect(station.GetOutputPort("gripper.state_measured"), controller.GetInputPort("gripper.state"))
    for name in ("ur5e.position", "gripper.position", "gripper.force_limit"):
        builder.Connect(controller.GetOutputPort(name), station.GetInputPort(name))
    builder.ExportOutput(controller.GetOutputPort("attempts"), "attempts")
    builder.ExportOutput(controller.GetOutputPort("done"), "done")
    builder.ExportOutput(station.GetOutputPort("body_poses"), "body_poses")
    diagram = builder.Build()
    diagram.set_name("pipeline")
    return diagram, PipelineParts(station, station_parts, flexlog, controller)
