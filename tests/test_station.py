"""Station construction, ports, the gripper holding a box, the camera's depth, clutter settling."""

import numpy as np
import pytest
import trimesh
from pydrake.geometry import QueryObject
from pydrake.math import RigidTransform
from pydrake.multibody.plant import ContactResults
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, PortDataType
from pydrake.systems.sensors import ImageDepth32F, ImageLabel16I, ImageRgba8U
from pydrake.trajectories import PiecewisePolynomial

from station import images
from station.clutter import KEEP_MARGIN, clutter_region, generate_scene, scene_for
from station.drive import drive_station
from station.kinematics import solve_tool_pose
from station.scenario import Scenario, ScenarioError, load_scenario
from station.scene import Scene, SceneObject, load_scene, save_scene
from station.station import make_station, make_station_with_parts

EMPTY = Scene(objects=[], settled=True)


def _vector_port(system, name, direction):
    port = system.GetInputPort(name) if direction == "in" else system.GetOutputPort(name)
    assert port.get_data_type() == PortDataType.kVectorValued, name
    return port.size()


def test_station_ports_have_the_documented_sizes_and_types():
    station = make_station(load_scenario("empty"), scene=EMPTY)
    assert station.get_name() == "station"
    assert _vector_port(station, "ur5e.position", "in") == 6
    assert _vector_port(station, "gripper.position", "in") == 1
    assert _vector_port(station, "gripper.force_limit", "in") == 1
    assert _vector_port(station, "ur5e.state_estimated", "out") == 12
    assert _vector_port(station, "gripper.state_measured", "out") == 2
    context = station.CreateDefaultContext()
    station.GetInputPort("ur5e.position").FixValue(context, Scenario().robot.q0)
    station.GetInputPort("gripper.position").FixValue(context, [0.085])
    station.GetInputPort("gripper.force_limit").FixValue(context, [40.0])
    expected = {"camera0.rgb_image": ImageRgba8U, "camera0.depth_image": ImageDepth32F,
                "camera0.label_image": ImageLabel16I, "camera0.X_WC": RigidTransform,
                "query_object": QueryObject, "contact_results": ContactResults}
    for name, cls in expected.items():
        value = station.GetOutputPort(name).Eval(context)
        assert isinstance(value, cls), (name, type(value))
    depth = station.GetOutputPort("camera0.depth_image").Eval(context)
    assert (depth.width(), depth.height()) == (848, 480)
    X_WC = station.GetOutputPort("camera0.X_WC").Eval(context)
    np.testing.assert_allclose(X_WC.GetAsMatrix4(), Scenario().camera.mount.X_WC().GetAsMatrix4(), atol=1e-12)
    poses = station.GetOutputPort("body_poses").Eval(context)
    assert len(poses) > 10 and isinstance(poses[0], RigidTransform)
    np.testing.assert_allclose(station.GetOutputPort("ur5e.state_estimated").Eval(context)[:6],
                               Scenario().robot.q0)
    np.testing.assert_allclose(station.GetOutputPort("gripper.state_measured").Eval(context), [0.085, 0.0])


def _box_file(tmp_path, size):
    path = tmp_path / "box.obj"
    trimesh.creation.box(extents=size).export(path)
    return path


def _solve_tcp_down(plant, p_WT, q_guess):
    """Arm configuration putting the tool frame at p_WT, approach pointing down, jaw along world y."""
    return solve_tool_pose(plant, p_WT, q_guess)


@pytest.mark.slow
def test_gripper_holds_a_box_while_the_arm_lifts_20_cm(tmp_path):
    box = _box_file(tmp_path, [0.05, 0.05, 0.05])
    # A 5 cm cube of 200 g on the table in front of the robot.
    obj = SceneObject(name="user/box", mesh_file=str(box), mesh_density=1600.0, mesh_friction=0.8,
                      translation=[0.5, 0.0, 0.025])
    scene = Scene(objects=[obj], settled=True)
    scenario = load_scenario("empty")
    ik_station, parts = make_station_with_parts(scenario, scene=scene)  # keep the diagram: it owns the plant
    q_home = np.asarray(scenario.robot.q0)
    # Pads centred on the cube: fingertips 1 cm above the table, grasp 3 cm deep.
    q_grasp = _solve_tcp_down(parts.plant, np.array([0.5, 0.0, 0.01]), q_home)
    q_lift = _solve_tcp_down(parts.plant, np.array([0.5, 0.0, 0.21]), q_grasp)
    scenario.robot.q0 = list(q_grasp)
    del ik_station

    builder = DiagramBuilder()
    station, parts = make_station_with_parts(scenario, scene=scene)
    builder.AddSystem(station)
    times = [0.0, 1.2, 2.7, 3.5]
    arm = PiecewisePolynomial.FirstOrderHold(times, np.column_stack([q_grasp, q_grasp, q_lift, q_lift]))
    width = PiecewisePolynomial.ZeroOrderHold([0.0, 0.2, 3.6, 4.0], np.array([[0.085, 0.0, 0.085, 0.085]]))
    drive_station(builder, station, arm, width, 40.0)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant_context = parts.plant.GetMyContextFromRoot(context)
    body = parts.object_bodies[0]
    z0 = parts.plant.EvalBodyPoseInWorld(plant_context, body).translation()[2]
    simulator.AdvanceTo(1.2)
    station_context = station.GetMyContextFromRoot(context)
    width_closed = station.GetOutputPort("gripper.state_measured").Eval(station_context)[0]
    assert width_closed == pytest.approx(0.05, abs=0.004)  # the jaws stopped on the cube
    simulator.AdvanceTo(3.5)
    z1 = parts.plant.EvalBodyPoseInWorld(plant_context, body).translation()[2]
    p_WT = parts.plant.EvalBodyPoseInWorld(
        plant_context, parts.plant.GetBodyByName("base", parts.gripper)).translation()
    assert z1 - z0 > 0.19, f"box rose only {z1 - z0:.3f} m"
    # Still between the pads: the cube is held, not balanced on a finger.
    width_held = station.GetOutputPort("gripper.state_measured").Eval(station_context)[0]
    assert width_held == pytest.approx(0.05, abs=0.004)
    q_now = station.GetOutputPort("ur5e.state_estimated").Eval(station_context)[:6]
    assert np.max(np.abs(q_now - q_lift)) < 0.01  # the arm tracked its command while carrying the load
    assert p_WT[2] > 0.3
    # Each pad touches the cube along a hydroelastic patch (compliant pad, rigid object), not at a point.
    contacts = station.GetOutputPort("contact_results").Eval(station_context)
    patches = [contacts.hydroelastic_contact_info(i) for i in range(contacts.num_hydroelastic_contacts())]
    assert len(patches) == 2
    assert all(info.contact_surface().num_faces() > 1 for info in patches)
    squeeze = sorted(abs(info.F_Ac_W().translational()[1]) for info in patches)
    assert squeeze[0] > 20.0  # about the 40 N grip force per jaw, along the jaw axis
    # Commanded open at 3.6 s: the jaws open at once (at 0.1 m/s), not after unwinding the squeeze.
    simulator.AdvanceTo(3.8)
    width_opening = station.GetOutputPort("gripper.state_measured").Eval(station_context)[0]
    assert width_opening > width_held + 0.01, width_opening


def _fixed_station_context(station):
    context = station.CreateDefaultContext()
    station.GetInputPort("ur5e.position").FixValue(context, Scenario().robot.q0)
    station.GetInputPort("gripper.position").FixValue(context, [0.085])
    station.GetInputPort("gripper.force_limit").FixValue(context, [40.0])
    return context


def test_camera_sees_a_box_at_the_right_depth(tmp_path):
    scenario = load_scenario("empty", text="camera: {noise: {enabled: false}}")
    mount = scenario.camera.mount
    h = 0.06
    box = _box_file(tmp_path, [0.08, 0.08, h])
    target, p = np.array(mount.target), np.array(mount.position)
    # The optical axis meets the plane z = h at distance `expected`; centre the box's top face there.
    axis = (target - p) / np.linalg.norm(target - p)
    expected = (h - p[2]) / axis[2]  # distance along the optical axis = the z-depth at the principal point
    hit = p + expected * axis
    scene = Scene(objects=[SceneObject(name="user/box", mesh_file=str(box), translation=[*hit[:2], h / 2])],
                  settled=True)
    station = make_station(scenario, scene=scene)
    context = _fixed_station_context(station)
    depth = images.depth_array(station.GetOutputPort("camera0.depth_image").Eval(context))
    cx, cy = scenario.camera.cx, scenario.camera.cy
    # Pixel centres at cy -+ 0.5 straddle the axis; their mean is the depth on it.
    centre = depth[int(cy):int(cy) + 2, int(cx) - 2:int(cx) + 3].mean()
    assert centre == pytest.approx(expected, abs=1e-3)
    # Without the box, the same pixel sees the table at the target.
    empty_station = make_station(scenario, scene=EMPTY)
    table = images.depth_array(empty_station.GetOutputPort("camera0.depth_image").Eval(
        _fixed_station_context(empty_station)))
    assert table[int(cy):int(cy) + 2, int(cx)].mean() == pytest.approx(np.linalg.norm(target - p), abs=1e-3)


def test_what_falls_off_the_table_lands_on_the_floor_unseen_by_the_camera(tmp_path):
    from station.station import FLOOR_Z

    box = _box_file(tmp_path, [0.05, 0.05, 0.05])
    # Beyond the table's far edge (x = 1.05 m), 10 cm above the table top.
    scene = Scene(objects=[SceneObject(name="user/box", mesh_file=str(box), translation=[1.3, 0.0, 0.1])],
                  settled=True)
    station, parts = make_station_with_parts(load_scenario("empty"), scene=scene)
    context = _fixed_station_context(station)
    simulator = Simulator(station, context)
    simulator.AdvanceTo(1.0)  # a 0.85 m fall takes 0.42 s
    plant_context = parts.plant.GetMyContextFromRoot(context)
    z = parts.plant.EvalBodyPoseInWorld(plant_context, parts.object_bodies[0]).translation()[2]
    assert z == pytest.approx(FLOOR_Z + 0.025, abs=0.003)
    inspector = station.GetOutputPort("query_object").Eval(context).inspector()
    (floor,) = [g for g in inspector.GetAllGeometryIds() if inspector.GetName(g) == "floor_visual"]
    assert inspector.GetIllustrationProperties(floor) is not None and inspector.GetPerceptionProperties(floor) is None


def test_noisy_depth_marks_invalid_returns_with_zero():
    scenario = load_scenario("empty")
    station = make_station(scenario, scene=EMPTY)
    context = _fixed_station_context(station)
    depth = images.depth_array(station.GetOutputPort("camera0.depth_image").Eval(context))
    assert np.all(np.isfinite(depth))
    valid = depth > 0
    assert 0.3 < valid.mean() < 0.999  # the table fills much of the view; the far background is no return
    assert depth[valid].min() >= scenario.camera.min_depth and depth[valid].max() <= scenario.camera.max_depth
    label = images.label_array(station.GetOutputPort("camera0.label_image").Eval(context))
    assert label.shape == depth.shape


@pytest.fixture(scope="module")
def settled_pair():
    scenario = load_scenario("demo", text="objects: {count: 6}\nseed: 11")
    return scenario, generate_scene(scenario), generate_scene(scenario)


@pytest.mark.slow
def test_clutter_is_deterministic_for_a_seed(settled_pair):
    _, a, b = settled_pair
    assert [o.name for o in a.objects] == [o.name for o in b.objects]
    for oa, ob in zip(a.objects, b.objects, strict=True):
        assert oa.translation == ob.translation and oa.quaternion_wxyz == ob.quaternion_wxyz


def _check_on_table(scenario, scene):
    station, parts = make_station_with_parts(scenario, scene=scene)
    context = _fixed_station_context(station)
    plant_context = parts.plant.GetMyContextFromRoot(context)
    region = clutter_region(scenario, scene.models())
    c, half = np.asarray(region.center), np.asarray(region.extent) / 2 + KEEP_MARGIN + 0.02
    for body, model in zip(parts.object_bodies, parts.object_models, strict=True):
        X = parts.plant.EvalBodyPoseInWorld(plant_context, body)
        lowest = (X.rotation().matrix() @ model.visual_mesh.vertices.T).T[:, 2].min() + X.translation()[2]
        assert lowest > -0.003, f"{model.name} sinks {lowest:.4f} m into the table"
        assert np.all(np.abs(X.translation()[:2] - c) <= half), f"{model.name} left the region"
        assert X.translation()[2] < 0.25
    query = station.GetOutputPort("query_object").Eval(context)
    depths = [p.depth for p in query.ComputePointPairPenetration()]
    assert max(depths, default=0.0) < 0.004, f"interpenetration {max(depths):.4f} m"


@pytest.mark.slow
def test_cluttered_objects_end_on_the_table(settled_pair):
    scenario, scene, _ = settled_pair
    assert len(scene.objects) == 6 and scene.settled
    _check_on_table(scenario, scene)


@pytest.mark.slow
def test_an_object_that_rolls_away_after_the_pours_is_put_back():
    """A trial scene (novel, 7 objects) whose dumbbell rolled to x = 0.91 after the last pour, beyond the camera's
    view: it is put back on the region by hand, in its rest pose, and the other objects stay where they were."""
    scenario = load_scenario("demo", text="objects: {split: novel, count: 7}\nseed: 88152401")
    scene = generate_scene(scenario)
    names = [o.name for o in scene.objects]
    assert names[4] == "novel/dumbbell_03"
    region = clutter_region(scenario, scene.models())
    assert region.extent == [0.40, 0.46] and region.box_size == 0.22  # auto keeps the procedural sizes
    c, half = np.asarray(region.center), np.asarray(region.extent) / 2
    xy = np.array([o.translation[:2] for o in scene.objects])
    assert np.all(np.abs(xy - c) <= half + KEEP_MARGIN), xy
    assert np.all(np.abs(xy[4] - c) <= half)  # inside the region itself, not just within the margin
    assert xy[0] == pytest.approx([0.434, 0.021], abs=0.005)  # the torus under the pile did not move
    _check_on_table(scenario, scene)


@pytest.mark.slow
def test_arranged_objects_stand_apart_in_rest_poses():
    scenario = load_scenario("arranged_seen", text="objects: {count: 6}")
    scene = generate_scene(scenario)
    _check_on_table(scenario, scene)
    xy = np.array([o.translation[:2] for o in scene.objects])
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy))
    assert gaps.min() > 0.02


def test_settled_scene_round_trips_through_a_file(settled_pair, tmp_path):
    scenario, scene, _ = settled_pair
    path = save_scene(scene, tmp_path / "scene.yaml")
    loaded = load_scene(path)
    assert loaded == scene
    reloaded = scene_for(load_scenario("demo", text=f"clutter: {{scene_file: '{path}'}}"))
    assert reloaded == scene


def test_bad_scene_inputs_give_clear_errors(tmp_path):
    with pytest.raises(ScenarioError, match="scene file not found"):
        load_scene(tmp_path / "missing.yaml")
    with pytest.raises(ScenarioError, match="mesh_dir not found"):
        scene_for(load_scenario("demo", text=f"objects: {{mesh_dir: '{tmp_path / 'nothing'}'}}"))


def test_user_mesh_folder_becomes_scene_objects(tmp_path):
    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.creation.box(extents=[0.04, 0.05, 0.06]).export(folder / "a_box.obj")
    trimesh.creation.cylinder(radius=0.03, height=0.08).export(folder / "b_can.stl")
    scenario = load_scenario("demo", text=f"objects: {{mesh_dir: '{folder}', count: 0}}\nclutter: {{mode: arranged}}")
    scene = generate_scene(scenario)
    assert sorted(o.name for o in scene.objects) == ["user/a_box", "user/b_can"]
    _check_on_table(scenario, scene)

