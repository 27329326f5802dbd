"""`make_station(scenario)`: the simulated work cell as one Drake diagram named "station".

UR5e on the table at the world origin, a Robotiq 2F-85-like gripper on its flange, a D435i-like camera on a fixed
mount, a drop bin beside the robot and the scenario's objects settled on the table. Exported ports:

| port | dir | type |
|---|---|---|
| `ur5e.position` | in | 6 commanded joint positions (rad) |
| `ur5e.state_estimated` | out | 12: q (rad), v (rad/s) |
| `gripper.position` | in | 1: commanded opening width (m), 0 closed, 0.085 open |
| `gripper.force_limit` | in | 1: grip force per jaw (N), clamped to [20, 235] |
| `gripper.state_measured` | out | 2: opening width (m) and its rate (m/s) |
| `camera0.rgb_image`, `camera0.depth_image` (32F, noisy), `camera0.label_image` | out | images |
| `camera0.X_WC` | out | abstract RigidTransform of the camera optical frame |
| `body_poses`, `query_object`, `contact_results` | out | simulator-only, for scoring and tests |

The arm is driven by SAP's implicit joint PD (stiff and stable at 2 ms) on a desired state interpolated from
`ur5e.position`, plus gravity feed-forward from a model of the arm carrying the gripper (the driver does not know
what the gripper holds). The gripper is driven by `GripperDriver` (speed and force limited).
"""

from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import (
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Role,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex, PdControllerGains, RigidBody, SpatialInertia
from pydrake.systems.controllers import InverseDynamics
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import MatrixGain, StateInterpolatorWithDiscreteDerivative

from station import gripper_model, ur5e
from station.camera import CameraSystems, add_camera
from station.clutter import scene_for
from station.environment import (  # noqa: F401 (the cell's sizes, also importable from here)
    BIN_INNER,
    BIN_URL,
    FLOOR_Z,
    TABLE_CENTRE_XY,
    TABLE_HALF_XY,
    TABLE_URL,
    X_WBIN,
    add_environment,
    add_floor,
    make_parser,
)
from station.gripper import FINGER_KD, FINGER_KP, GripperDriver
from station.object_bodies import add_object
from station.objects import ObjectModel
from station.scenario import Scenario
from station.scene import Scene


def add_robot(plant: MultibodyPlant, parser: Parser | None = None) -> tuple[ModelInstanceIndex, ModelInstanceIndex]:
    """Adds the UR5e (base welded at the world origin) and the 2F-85 welded to its flange."""
    parser = parser or make_parser(plant)
    (arm,) = parser.AddModels(url=ur5e.model_url())
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link", arm), RigidTransform())
    (gripper,) = parser.AddModels(url=ur5e.gripper_url())
    plant.WeldFrames(plant.GetFrameByName("tool0", arm), plant.GetFrameByName("base", gripper), RigidTransform())
    return arm, gripper


def make_arm_control_plant() -> MultibodyPlant:
    """The arm with the gripper as a rigid payload on the flange: what the gravity feed-forward knows."""
    plant = MultibodyPlant(time_step=0.0)
    parser = make_parser(plant)
    (arm,) = parser.AddModels(url=ur5e.model_url())
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link", arm), RigidTransform())
    payload = plant.AddRigidBody("gripper_payload", arm, SpatialInertia.SolidCylinderWithMass(
        gripper_model.MASS, 0.04, 0.12, [0, 0, 1]))
    plant.WeldFrames(plant.GetFrameByName("tool0", arm), payload.body_frame(), RigidTransform([0, 0, 0.06]))
    plant.Finalize()
    return plant


@dataclass
class StationParts:
    """Handles into a built station, for callers that need more than the exported ports."""

    plant: MultibodyPlant
    scene_graph: SceneGraph
    arm: ModelInstanceIndex
    gripper: ModelInstanceIndex
    object_bodies: list[RigidBody] = field(default_factory=list)
    object_models: list[ObjectModel] = field(default_factory=list)
    camera: CameraSystems | None = None
    visualizer: MeshcatVisualizer | None = None


def make_station(scenario: Scenario, meshcat: Meshcat | None = None, scene: Scene | None = None,
                 ) -> Diagram:
    """Builds the station diagram. `scene` defaults to the scenario's settled scene (loaded or generated)."""
    diagram, _ = make_station_with_parts(scenario, meshcat=meshcat, scene=scene)
    return diagram


def make_station_with_parts(scenario: Scenario, meshcat: Meshcat | None = None, scene: Scene | None = None,
                            ) -> tuple[Diagram, StationParts]:
    if scene is None:
        scene = scene_for(scenario)
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.plant, builder)
    plant.set_name("plant")
    parser = make_parser(plant)
    add_environment(plant, parser)
    arm, gripper = add_robot(plant, parser)
    models = scene.models()
    bodies = [add_object(plant, model, i) for i, model in enumerate(models)]
    _set_actuator_gains(plant, scenario)
    plant.Finalize()

    plant.SetDefaultPositions(arm, np.asarray(scenario.robot.q0, float))
    q_finger = scenario.robot.gripper_width0 / 2.0
    plant.SetDefaultPositions(gripper, [q_finger, q_finger])
    for body, X_WO in zip(bodies, scene.poses(), strict=True):
        plant.SetDefaultFloatingBaseBodyPose(body, X_WO)

    parts = StationParts(plant, scene_graph, arm, gripper, bodies, models)
    _add_arm_driver(builder, plant, arm, scenario)
    _add_gripper_driver(builder, plant, gripper, scenario)
    parts.camera = add_camera(builder, scene_graph, scenario.camera, seed=scenario.seed)
    cam = scenario.camera.name
    builder.ExportOutput(parts.camera.sensor.color_image_output_port(), f"{cam}.rgb_image")
    builder.ExportOutput(parts.camera.noise.get_output_port(0), f"{cam}.depth_image")
    builder.ExportOutput(parts.camera.sensor.label_image_output_port(), f"{cam}.label_image")
    builder.ExportOutput(parts.camera.sensor.body_pose_in_world_output_port(), f"{cam}.X_WC")

    builder.ExportOutput(plant.get_body_poses_output_port(), "body_poses")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    builder.ExportOutput(plant.get_contact_results_output_port(), "contact_results")

    if meshcat is not None:
        parts.visualizer = MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat, MeshcatVisualizerParams(role=Role.kIllustration, prefix="station"))
    diagram = builder.Build()
    diagram.set_name("station")
    return diagram, parts


def _set_actuator_gains(plant: MultibodyPlant, scenario: Scenario) -> None:
    kp, kd = scenario.robot.arm_kp, scenario.robot.arm_kd
    for i, name in enumerate(ur5e.JOINT_NAMES):
        _actuator_of_joint(plant, name).set_controller_gains(PdControllerGains(p=kp[i], d=kd[i]))
    _actuator_of_joint(plant, gripper_model.ACTUATED_JOINT).set_controller_gains(
        PdControllerGains(p=FINGER_KP, d=FINGER_KD))


def _actuator_of_joint(plant: MultibodyPlant, joint_name: str):
    joint = plant.GetJointByName(joint_name)
    for index in plant.GetJointActuatorIndices():
        actuator = plant.get_joint_actuator(index)
        if actuator.joint().index() == joint.index():
            return actuator
    raise RuntimeError(f"joint {joint_name} has no actuator")


def _add_arm_driver(builder: DiagramBuilder, plant: MultibodyPlant, arm: ModelInstanceIndex,
                    scenario: Scenario) -> None:
    dt = scenario.plant.time_step
    interpolator = builder.AddNamedSystem(
        "ur5e_desired_state", StateInterpolatorWithDiscreteDerivative(6, dt, suppress_initial_transient=True))
    builder.ExportInput(interpolator.get_input_port(), "ur5e.position")
    builder.Connect(interpolator.get_output_port(), plant.get_desired_state_input_port(arm))
    control_plant = make_arm_control_plant()
    gravity = builder.AddNamedSystem(
        "ur5e_gravity_feedforward",
        InverseDynamics(control_plant, InverseDynamics.InverseDynamicsMode.kGravityCompensation))
    gravity.control_plant = control_plant  # InverseDynamics keeps a bare pointer: keep the plant alive with it
    builder.Connect(plant.get_state_output_port(arm), gravity.get_input_port_estimated_state())
    builder.Connect(gravity.get_output_port_generalized_force(), plant.get_actuation_input_port(arm))
    builder.ExportOutput(plant.get_state_output_port(arm), "ur5e.state_estimated")


def _add_gripper_driver(builder: DiagramBuilder, plant: MultibodyPlant, gripper: ModelInstanceIndex,
                        scenario: Scenario) -> None:
    # Opening width = q_left + q_right, its rate = v_left + v_right.
    width_of_state = builder.AddNamedSystem(
        "gripper_width", MatrixGain(np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0]])))
    builder.Connect(plant.get_state_output_port(gripper), width_of_state.get_input_port())
    driver = builder.AddNamedSystem(
        "gripper_driver", GripperDriver(scenario.plant.time_step, scenario.robot.gripper_width0,
                                        speed=scenario.robot.gripper_speed))
    builder.Connect(width_of_state.get_output_port(), driver.GetInputPort("state"))
    builder.Connect(driver.GetOutputPort("finger_desired_state"), plant.get_desired_state_input_port(gripper))
    builder.ExportInput(driver.GetInputPort("position"), "gripper.position")
    builder.ExportInput(driver.GetInputPort("force_limit"), "gripper.force_limit")
    builder.ExportOutput(width_of_state.get_output_port(), "gripper.state_measured")
