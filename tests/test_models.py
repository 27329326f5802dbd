"""The UR5e URDF, the 2F-85 SDF and the numpy models of them (station.ur5e, station.gripper_model)."""

import logging

import numpy as np
import pytest
from pydrake.geometry import Box
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    DiscreteContactApproximation,
    MultibodyPlant,
    MultibodyPlantConfig,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from station import gripper_model, ur5e
from station.models.ur5e import generate_ur5e

HOME = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
ARM_BODIES = (*ur5e.LINK_NAMES, ur5e.FLANGE_FRAME)
GRIPPER_BODIES = (gripper_model.BASE_BODY, gripper_model.LEFT_FINGER, gripper_model.RIGHT_FINGER)


class Station:
    """A SAP plant with the UR5e welded to the world and the 2F-85 welded to tool0, plus a context."""

    def __init__(self):
        builder = DiagramBuilder()
        config = MultibodyPlantConfig(time_step=0.002, discrete_contact_approximation="sap")
        self.plant, self.scene_graph = AddMultibodyPlant(config, builder)
        parser = ur5e.make_parser(self.plant)
        (self.arm,) = parser.AddModels(url=ur5e.model_url())
        (self.gripper,) = parser.AddModels(url=ur5e.gripper_url())
        self.plant.WeldFrames(self.plant.world_frame(), self.plant.GetFrameByName(ur5e.BASE_FRAME, self.arm))
        self.plant.WeldFrames(self.plant.GetFrameByName(ur5e.FLANGE_FRAME, self.arm),
                              self.plant.GetFrameByName(gripper_model.BASE_BODY, self.gripper))
        self.plant.Finalize()
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self.sg_context = self.scene_graph.GetMyContextFromRoot(self.context)
        self.inspector = self.scene_graph.model_inspector()

    def set(self, q, width=gripper_model.STROKE):
        self.plant.SetPositions(self.plant_context, self.arm, np.asarray(q, dtype=float))
        self.plant.SetPositions(self.plant_context, self.gripper, [width / 2, width / 2])

    def query(self):
        return self.scene_graph.get_query_output_port().Eval(self.sg_context)

    def body_name(self, geometry_id) -> str:
        return self.plant.GetBodyFromFrameId(self.inspector.GetFrameId(geometry_id)).name()

    def X(self, frame_a: str, frame_b: str) -> np.ndarray:
        return self.plant.CalcRelativeTransform(self.plant_context, self.plant.GetFrameByName(frame_a),
                                                self.plant.GetFrameByName(frame_b)).GetAsMatrix4()


@pytest.fixture(scope="module")
def station():
    return Station()


# --- station/ur5e.py: DH forward kinematics ---

# Flange poses worked out by hand from T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i) with d1 0.1625, a2 -0.425,
# a3 -0.3922, d4 0.1333, d5 0.0997, d6 0.0996 (x0, y0, z0 are the base axes):
HAND_FK = [
    # q = 0: the arm lies along -x0. Row 1 lifts to z = d1 and turns z1 to -y0; a2 + a3 = -0.8172 along x0;
    # d4 along z3 = -y0; Rx(pi/2) turns z4 to -z0, d5 goes down to z = d1 - d5 = 0.0628; Rx(-pi/2) turns z5 to
    # -y0 and d6 adds to y = -(d4 + d6) = -0.2329. Flange axes: x = x0, y = z0, z = -y0.
    (np.zeros(6), [-0.8172, -0.2329, 0.0628], [[1, 0, 0], [0, 0, -1], [0, 1, 0]]),
    # Shoulder lift -pi/2: upper arm and forearm point straight up (x2 = -z0), z = d1 - a2 - a3 = 0.9797;
    # then d4 along -y0, d5 along z4 = -x0 (x = -0.0997), d6 along -y0 (y = -0.2329).
    # Flange axes: x = -z0, y = x0, z = -y0.
    (np.array([0, -np.pi / 2, 0, 0, 0, 0]), [-0.0997, -0.2329, 0.9797], [[0, 1, 0], [0, 0, -1], [-1, 0, 0]]),
    # Shoulder pan +pi/2: the q = 0 pose turned 90 deg about z0, (x, y) -> (-y, x).
    (np.array([np.pi / 2, 0, 0, 0, 0, 0]), [0.2329, -0.8172, 0.0628], [[0, 0, 1], [1, 0, 0], [0, 1, 0]]),
    # Home [0, -pi/2, pi/2, -pi/2, -pi/2, 0]: upper arm up to z = d1 - a2 = 0.5875, forearm back along -x0 to
    # x = a3 = -0.3922, d4 along -y0 (y = -0.1333), d5 along z4 = -x0 (x = -0.4919), tool down: d6 along -z0
    # (z = 0.5875 - 0.0996 = 0.4879). Flange axes: x = y0, y = x0, z = -z0.
    (HOME, [-0.4919, -0.1333, 0.4879], [[0, 1, 0], [1, 0, 0], [0, 0, -1]]),
]


@pytest.mark.parametrize("q, p_expected, R_expected", HAND_FK)
def test_fk_dh_matches_hand_derived_poses(q, p_expected, R_expected):
    X = ur5e.fk_dh(q)
    np.testing.assert_allclose(X[:3, 3], p_expected, atol=1e-6)
    np.testing.assert_allclose(X[:3, :3], R_expected, atol=1e-9)
    np.testing.assert_array_equal(X[3], [0, 0, 0, 1])


def test_dh_frames_chain_and_flange():
    q = np.array([0.3, -1.1, 0.7, -0.4, 1.2, -2.0])
    frames = ur5e.dh_frames(q)
    assert frames.shape == (7, 4, 4)
    np.testing.assert_array_equal(frames[0], np.eye(4))
    np.testing.assert_allclose(frames[6], ur5e.fk_dh(q), atol=0)
    # The wrist 1 and wrist 2 axes intersect: frame 4's origin is d4 along z3 from frame 3's.
    np.testing.assert_allclose(frames[4][:3, 3] - frames[3][:3, 3], ur5e.DH_D[3] * frames[3][:3, 2],
                               atol=1e-12)


@pytest.mark.parametrize("q", [np.zeros(5), np.zeros((2, 6)), [0, 0, np.nan, 0, 0, 0]])
def test_fk_dh_rejects_bad_input(q):
    with pytest.raises(ValueError, match="q must"):
        ur5e.fk_dh(q)


def test_limits_tables():
    assert ur5e.JOINT_NAMES[2] == "elbow_joint"
    np.testing.assert_allclose(ur5e.Q_UPPER, [2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi])
    np.testing.assert_allclose(ur5e.Q_LOWER, -ur5e.Q_UPPER)
    np.testing.assert_allclose(ur5e.V_MAX, np.pi)
    np.testing.assert_allclose(ur5e.EFFORT_MAX, [150, 150, 150, 28, 28, 28])
    assert np.all(ur5e.A_MAX > 0)


def test_urls_and_package_map():
    from pydrake.multibody.parsing import PackageMap

    assert ur5e.model_url() == "package://station/models/ur5e/ur5e.urdf"
    assert ur5e.gripper_url() == gripper_model.GRIPPER_URL
    package_map = PackageMap.MakeEmpty()
    ur5e.add_package_paths(package_map)
    ur5e.add_package_paths(package_map)  # idempotent
    root = package_map.GetPath("station")
    assert (ur5e.package_xml_path().parent / "models" / "ur5e" / "ur5e.urdf").is_file()
    assert root.endswith("station")


def test_make_parser_has_no_drake_models_and_restores_env(monkeypatch):
    monkeypatch.setenv("DRAKE_ALLOW_NETWORK", "none")
    parser = ur5e.make_parser(MultibodyPlant(0.0))
    assert not parser.package_map().Contains("drake_models")
    assert parser.package_map().Contains("station")
    import os

    assert os.environ["DRAKE_ALLOW_NETWORK"] == "none"


def test_committed_urdf_is_generated_from_the_tables():
    assert generate_ur5e.OUTPUT.read_text() == generate_ur5e.urdf_text(), (
        "ur5e.urdf is stale: run `python -m station.models.ur5e.generate_ur5e`")


# --- Parsing both models into a SAP plant ---

def test_models_parse_without_warnings(caplog):
    plant = MultibodyPlant(0.002)
    parser = ur5e.make_parser(plant)
    with caplog.at_level(logging.WARNING, logger="drake"):
        parser.AddModels(url=ur5e.model_url())
        parser.AddModels(url=ur5e.gripper_url())
    assert [r.getMessage() for r in caplog.records if r.name.startswith("drake")] == []


def test_plant_structure(station):
    plant = station.plant
    assert plant.GetModelInstanceName(station.arm) == ur5e.MODEL_NAME
    assert plant.GetModelInstanceName(station.gripper) == gripper_model.MODEL_NAME
    assert plant.get_discrete_contact_approximation() == DiscreteContactApproximation.kSap
    assert [plant.get_body(i).name() for i in plant.GetBodyIndices(station.arm)] == list(ARM_BODIES)
    assert [plant.get_body(i).name() for i in plant.GetBodyIndices(station.gripper)] == list(GRIPPER_BODIES)

    arm_joints = [plant.get_joint(i) for i in plant.GetJointIndices(station.arm)]
    revolute = [j for j in arm_joints if j.num_positions() == 1]
    assert [j.name() for j in revolute] == list(ur5e.JOINT_NAMES)
    assert all(j.type_name() == "revolute" for j in revolute)
    for j, joint in enumerate(revolute):
        np.testing.assert_allclose(joint.position_lower_limits(), [ur5e.Q_LOWER[j]])
        np.testing.assert_allclose(joint.position_upper_limits(), [ur5e.Q_UPPER[j]])
        np.testing.assert_allclose(joint.velocity_upper_limits(), [ur5e.V_MAX[j]])
        np.testing.assert_allclose(joint.acceleration_upper_limits(), [ur5e.A_MAX[j]])
        assert 0.0 <= joint.default_damping() <= 1.0
    assert plant.num_positions(station.arm) == 6
    assert plant.num_positions(station.gripper) == 2

    # 6 arm actuators + 1 gripper actuator; names and effort limits.
    actuators = [plant.get_joint_actuator(i) for i in plant.GetJointActuatorIndices()]
    assert len(actuators) == 7
    arm_act = [a for a in actuators if a.model_instance() == station.arm]
    assert [a.joint().name() for a in arm_act] == list(ur5e.JOINT_NAMES)
    assert [a.name() for a in arm_act] == list(ur5e.JOINT_NAMES)
    np.testing.assert_allclose([a.effort_limit() for a in arm_act], ur5e.EFFORT_MAX)
    (grip_act,) = [a for a in actuators if a.model_instance() == station.gripper]
    assert grip_act.joint().name() == gripper_model.ACTUATED_JOINT
    assert grip_act.effort_limit() == pytest.approx(gripper_model.ACTUATOR_EFFORT)
    assert plant.num_actuated_dofs(station.gripper) == 1

    # One coupler: right finger = left finger.
    assert plant.num_constraints() == 1

    # Frames.
    for name in (ur5e.BASE_FRAME, ur5e.FLANGE_FRAME):
        assert plant.HasFrameNamed(name, station.arm)
    assert plant.HasFrameNamed(gripper_model.TCP_FRAME, station.gripper)


def test_finger_joints(station):
    plant = station.plant
    left = plant.GetJointByName(gripper_model.ACTUATED_JOINT, station.gripper)
    right = plant.GetJointByName(gripper_model.MIMIC_JOINT, station.gripper)
    for joint in (left, right):
        assert joint.type_name() == "prismatic"
        np.testing.assert_allclose(joint.position_lower_limits(), [0.0])
        np.testing.assert_allclose(joint.position_upper_limits(), [gripper_model.FINGER_TRAVEL])
        np.testing.assert_allclose(joint.velocity_upper_limits(), [gripper_model.FINGER_VELOCITY_MAX])
    np.testing.assert_allclose(left.translation_axis(), [0, 1, 0])
    np.testing.assert_allclose(right.translation_axis(), [0, -1, 0])


def test_masses(station):
    plant, ctx = station.plant, station.plant_context
    for name, (mass, *_) in zip(ur5e.LINK_NAMES, generate_ur5e.DYNAMICS, strict=True):
        assert plant.GetBodyByName(name, station.arm).get_mass(ctx) == pytest.approx(mass)
    assert plant.CalcTotalMass(ctx, [station.arm]) == pytest.approx(21.7)
    assert plant.CalcTotalMass(ctx, [station.gripper]) == pytest.approx(gripper_model.MASS)
    finger = plant.GetBodyByName(gripper_model.LEFT_FINGER, station.gripper)
    assert finger.get_mass(ctx) == pytest.approx(gripper_model.FINGER_MASS)


def test_centres_of_mass_are_ur_values_in_dh_frames(station):
    """Each link's centre of mass, seen from its DH frame (URDF link frame times the fixed part of its row),
    is UR's published one."""
    plant, ctx = station.plant, station.plant_context
    rng = np.random.default_rng(3)
    q = rng.uniform(-np.pi, np.pi, 6)
    station.set(q)
    X_B = ur5e.dh_frames(q)
    for i, name in enumerate(ur5e.LINK_NAMES):
        body = plant.GetBodyByName(name, station.arm)
        p_BL = station.X(ur5e.BASE_FRAME, name)
        p_Bcm = p_BL[:3, :3] @ body.CalcCenterOfMassInBodyFrame(ctx) + p_BL[:3, 3]
        p_expected = X_B[i][:3, :3] @ np.asarray(generate_ur5e.DYNAMICS[i][1]) + X_B[i][:3, 3]
        np.testing.assert_allclose(p_Bcm, p_expected, atol=1e-9, err_msg=name)


def test_tool0_pose_equals_fk_dh(station):
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(ur5e.Q_LOWER, ur5e.Q_UPPER)
        station.set(q)
        np.testing.assert_allclose(station.X(ur5e.BASE_FRAME, ur5e.FLANGE_FRAME), ur5e.fk_dh(q), atol=1e-9)


# --- Collision geometry ---

@pytest.mark.parametrize("q", [np.zeros(6), HOME, np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0])],
                         ids=["zero", "home", "raised_home"])
@pytest.mark.parametrize("width", [gripper_model.STROKE, 0.04])
def test_no_self_collision_at_rest_poses(station, q, width):
    station.set(q, width)
    query = station.query()
    pairs = [(station.body_name(p.id_A), station.body_name(p.id_B), p.depth)
             for p in query.ComputePointPairPenetration()]
    assert pairs == []
    assert not query.HasCollisions()
    # Non-adjacent shapes keep a margin (the smallest is the 2 cm between the base and the shoulder housing).
    distances = query.ComputeSignedDistancePairwiseClosestPoints(max_distance=0.1)
    assert min(d.distance for d in distances) > 0.004


def test_adjacent_links_are_filtered_and_others_are_not(station):
    inspector = station.inspector
    ids = inspector.GetAllGeometryIds()
    proximity = [g for g in ids if inspector.GetProximityProperties(g) is not None]
    by_body = {}
    for g in proximity:
        by_body.setdefault(station.body_name(g), []).append(g)
    assert set(by_body) == set(ur5e.LINK_NAMES) | set(GRIPPER_BODIES)
    chain = [*ur5e.LINK_NAMES]
    adjacent = [(chain[i], chain[i + 1]) for i in range(6)]
    adjacent += [("wrist_3_link", gripper_model.BASE_BODY),
                 (gripper_model.BASE_BODY, gripper_model.LEFT_FINGER),
                 (gripper_model.BASE_BODY, gripper_model.RIGHT_FINGER)]
    for a, b in adjacent:
        assert all(inspector.CollisionFiltered(ga, gb) for ga in by_body[a] for gb in by_body[b]), (a, b)
    # Pairs that do collide when the arm folds are not filtered.
    for a, b in [("base_link", "forearm_link"), ("upper_arm_link", "wrist_1_link"),
                 ("forearm_link", gripper_model.LEFT_FINGER),
                 (gripper_model.LEFT_FINGER, gripper_model.RIGHT_FINGER)]:
        assert not any(inspector.CollisionFiltered(ga, gb) for ga in by_body[a] for gb in by_body[b]), (a, b)
    # Folding the elbow all the way drives the wrist into the upper arm: collisions are detected.
    station.set([0.0, -np.pi / 2, np.pi, 0.0, 0.0, 0.0])
    assert station.query().HasCollisions()


def test_closed_fingers_touch_at_the_centre_plane(station):
    station.set(HOME, 0.0)
    tips = [g for g in station.inspector.GetAllGeometryIds()
            if station.inspector.GetName(g).endswith("pad_collision")]
    assert len(tips) == 2
    d = station.query().ComputeSignedDistancePairClosestPoints(tips[0], tips[1])
    assert d.distance == pytest.approx(0.0, abs=1e-9)


# --- Gripper frames and geometry ---

def test_tcp_frame_is_X_FT(station):
    station.set(HOME, 0.05)
    np.testing.assert_allclose(station.X(ur5e.FLANGE_FRAME, gripper_model.TCP_FRAME), gripper_model.X_FT(),
                               atol=1e-12)
    np.testing.assert_allclose(gripper_model.X_FT()[:3, 3], [0, 0, gripper_model.FINGERTIP_DISTANCE])


@pytest.mark.parametrize("q", [0.0, 0.01, gripper_model.FINGER_TRAVEL])
def test_pad_inner_faces_at_plus_minus_q_and_tips_at_tcp(station, q):
    inspector = station.inspector
    station.set(HOME, 2 * q)
    X_WT = station.X("world", gripper_model.TCP_FRAME)
    query = station.query()
    for body, sign in ((gripper_model.LEFT_FINGER, 1.0), (gripper_model.RIGHT_FINGER, -1.0)):
        body_index = station.plant.GetBodyByName(body, station.gripper).index()
        geometries = inspector.GetGeometries(station.plant.GetBodyFrameIdOrThrow(body_index))
        (pad,) = [g for g in geometries if inspector.GetName(g).endswith("pad_collision")]
        shape = inspector.GetShape(pad)
        assert isinstance(shape, Box)
        np.testing.assert_allclose(
            [shape.width(), shape.depth(), shape.height()],
            [gripper_model.PAD_WIDTH, gripper_model.PAD_THICKNESS, gripper_model.PAD_LENGTH])
        X_WP = query.GetPoseInWorld(pad).GetAsMatrix4()
        X_TP = np.linalg.inv(X_WT) @ X_WP
        np.testing.assert_allclose(X_TP[:3, :3], np.eye(3), atol=1e-12)
        inner_face_y = X_TP[1, 3] - sign * gripper_model.PAD_THICKNESS / 2
        tip_z = X_TP[2, 3] + gripper_model.PAD_LENGTH / 2
        assert inner_face_y == pytest.approx(sign * q, abs=1e-12)
        assert tip_z == pytest.approx(0.0, abs=1e-12)


def test_pad_contact_properties(station):
    inspector = station.inspector
    pads = [g for g in inspector.GetAllGeometryIds() if inspector.GetName(g).endswith("pad_collision")]
    for pad in pads:
        props = inspector.GetProximityProperties(pad)
        friction = props.GetProperty("material", "coulomb_friction")
        assert friction.static_friction() == pytest.approx(gripper_model.PAD_FRICTION)
        assert friction.dynamic_friction() == pytest.approx(gripper_model.PAD_FRICTION)
        assert props.GetProperty("material", "point_contact_stiffness") == pytest.approx(
            gripper_model.PAD_STIFFNESS)
        assert props.GetProperty("material", "hunt_crossley_dissipation") == pytest.approx(
            gripper_model.PAD_DISSIPATION)
        assert props.GetProperty("hydroelastic", "hydroelastic_modulus") == pytest.approx(
            gripper_model.PAD_HYDROELASTIC_MODULUS)


def test_coupler_moves_both_fingers_together():
    """Push the only actuator open: the right finger follows the left through the coupler."""
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.002, discrete_contact_approximation="sap"),
                                 builder)
    (gripper,) = ur5e.make_parser(plant).AddModels(url=ur5e.gripper_url())
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(gripper_model.BASE_BODY, gripper))
    plant.Finalize()
    diagram = builder.Build()
    simulator = Simulator(diagram)
    ctx = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    plant.SetPositions(ctx, gripper, [0.01, 0.01])
    plant.get_actuation_input_port(gripper).FixValue(ctx, [5.0])
    simulator.AdvanceTo(0.1)
    q_left, q_right = plant.GetPositions(ctx, gripper)
    assert q_left > 0.015
    assert q_right == pytest.approx(q_left, abs=1e-4)


# --- station/gripper_model.py: fixed transforms ---

def test_R_TG_columns_are_G_axes_in_T():
    X = gripper_model.X_TG(0.02)
    R = X[:3, :3]
    np.testing.assert_array_equal(R[:, 0], [0, 0, 1])  # G.x = approach = T.z
    np.testing.assert_array_equal(R[:, 1], [0, 1, 0])  # G.y = jaw = T.y
    np.testing.assert_array_equal(R[:, 2], [-1, 0, 0])  # G.z = G.x cross G.y = -T.x
    np.testing.assert_allclose(np.cross(R[:, 0], R[:, 1]), R[:, 2])
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(X[:3, 3], [0, 0, -0.02])


@pytest.mark.parametrize("depth", [0.0, 0.01, 0.04])
def test_fingertips_at_x_equals_depth_in_G(depth):
    X_GT = np.linalg.inv(gripper_model.X_TG(depth))
    # The tcp (the fingertips' midpoint) is at x = depth in G.
    np.testing.assert_allclose(X_GT @ [0, 0, 0, 1], [depth, 0, 0, 1], atol=1e-15)
    # The jaw axis is shared, the pads' inner faces at +-w/2 along T.y are at +-w/2 along G.y.
    np.testing.assert_allclose(X_GT @ [0, 0.03, 0, 1], [depth, 0.03, 0, 1], atol=1e-15)
    X_FG = gripper_model.X_FG(depth)
    np.testing.assert_allclose(X_FG[:3, 3], [0, 0, gripper_model.FINGERTIP_DISTANCE - depth])
    np.testing.assert_allclose(gripper_model.X_GF(depth) @ X_FG, np.eye(4), atol=1e-15)


def test_gripper_model_helpers():
    with pytest.raises(ValueError, match="depth"):
        gripper_model.X_TG(float("nan"))
    assert gripper_model.finger_position(0.06) == pytest.approx(0.03)
    assert gripper_model.finger_position(1.0) == pytest.approx(gripper_model.FINGER_TRAVEL)
    assert gripper_model.finger_position(-1.0) == 0.0
    X = gripper_model.to_rigid_transform(gripper_model.X_TG(0.01))
    np.testing.assert_allclose(X.GetAsMatrix4(), gripper_model.X_TG(0.01))
    assert gripper_model.STROKE == pytest.approx(0.085)
    assert (gripper_model.FORCE_MIN, gripper_model.FORCE_MAX) == (20.0, 235.0)
    assert (gripper_model.SPEED_MIN, gripper_model.SPEED_MAX) == (0.02, 0.15)
    assert gripper_model.BASE_MASS + 2 * gripper_model.FINGER_MASS == pytest.approx(gripper_model.MASS)
