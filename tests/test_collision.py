"""The planning scene: obstacle voxels from observed points, Drake's SceneGraphCollisionChecker over the cell."""

import time

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from rendered import rendered_view

from flexlog.geometry import Intrinsics
from planning.collision import CollisionConfig, PlanningScene, merge_voxels, obstacle_boxes, points_from_depth
from station import gripper_model, ur5e
from station.kinematics import solve_tool_pose
from station.scenario import UR5E_HOME, Scenario
from station.station import X_WBIN

SCENARIO = Scenario()
HOME = np.array(UR5E_HOME)
NONE = np.zeros((0, 3))


def tool_down(pan: float, lift: float, elbow: float = 1.9) -> np.ndarray:
    """An arm configuration with the tool axis pointing straight down (wrist 1 compensates lift and elbow)."""
    return np.array([pan, lift, elbow, -np.pi / 2 - lift - elbow, -np.pi / 2, 0.0])


def X_WT(q: np.ndarray) -> np.ndarray:
    return ur5e.fk_dh(q) @ gripper_model.X_FT()


def tool_down_at_height(z: float, pan: float = np.pi) -> np.ndarray:
    """A tool-down configuration over the table (pan = pi puts the arm over +x) with the TCP at height z."""
    lifts = np.linspace(-1.9, -1.0, 901)
    heights = np.array([X_WT(tool_down(pan, lift))[2, 3] for lift in lifts])
    return tool_down(pan, lifts[np.argmin(np.abs(heights - z))])


@pytest.fixture(scope="module")
def empty_scene() -> PlanningScene:
    return PlanningScene.build(SCENARIO, NONE, 0.02)


def cube_points(centre, size: float, n: int = 6) -> np.ndarray:
    """A grid of n^3 points filling a cube."""
    g = (np.arange(n) + 0.5) / n * size - size / 2
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3) + np.asarray(centre)


# ---- the scene without obstacles --------------------------------------------------------------------------------


def test_home_is_valid_and_the_configuration_is_the_arm(empty_scene):
    assert empty_scene.plant.num_positions() == 6  # the finger joints are welded at the opening
    assert [empty_scene.plant.GetJointByName(n).position_start() for n in ur5e.JOINT_NAMES] == list(range(6))
    assert empty_scene.num_obstacles == 0 and empty_scene.num_boxes == 0
    assert empty_scene.is_valid(HOME)
    assert empty_scene.collision_info(HOME) == ""
    np.testing.assert_array_equal(empty_scene.full_q(HOME), HOME)


def test_gripper_pushed_into_the_table_is_invalid(empty_scene):
    above = tool_down_at_height(0.03)
    into = tool_down_at_height(-0.03)
    assert abs(X_WT(into)[2, 3] + 0.03) < 0.005
    assert empty_scene.is_valid(above)
    assert not empty_scene.is_valid(into)
    info = empty_scene.collision_info(into)
    assert "table::top" in info and "robotiq_2f85::" in info


def test_padding_makes_near_contact_invalid():
    q = tool_down_at_height(0.0035)  # fingertips 3.5 mm above the table, inside the 5 mm padding
    assert not PlanningScene.build(SCENARIO, NONE, 0.02).is_valid(q)
    assert PlanningScene.build(SCENARIO, NONE, 0.02, config=CollisionConfig(padding=0.0)).is_valid(q)


def test_joint_limits_and_bad_input(empty_scene):
    q = HOME.copy()
    q[2] = 3.5  # the elbow is limited to +-pi
    assert not empty_scene.is_valid(q)
    assert "joint limits: elbow_joint" in empty_scene.collision_info(q)
    with pytest.raises(ValueError, match="6 arm joint positions"):
        empty_scene.is_valid(np.zeros(8))
    with pytest.raises(ValueError, match="finite"):
        empty_scene.edge_valid(HOME, np.full(6, np.nan))


# ---- obstacles --------------------------------------------------------------------------------------------------


def housing_centre(q: np.ndarray) -> np.ndarray:
    """World position of the centre of the gripper's housing (6 cm from the flange along the approach)."""
    return (ur5e.fk_dh(q) @ [0.0, 0.0, 0.06, 1.0])[:3]


def test_voxel_at_the_tool_blocks_that_configuration_only():
    q = tool_down(np.pi, -1.5)  # TCP about 0.18 m above the table at x ~ 0.49
    far = tool_down(np.pi + 1.2, -1.5)
    scene = PlanningScene.build(SCENARIO, housing_centre(q)[None, :], 0.02)
    assert scene.num_obstacles == 1
    assert not scene.is_valid(q)
    assert "obstacle_0" in scene.collision_info(q) and "robotiq_2f85::base" in scene.collision_info(q)
    assert scene.is_valid(far) and scene.is_valid(HOME)
    # A 2 cm voxel at the TCP itself sits between the open jaws (85 mm apart): what a grasp looks like.
    between_jaws = PlanningScene.build(SCENARIO, X_WT(q)[None, :3, 3], 0.02)
    assert between_jaws.is_valid(q)
    assert not PlanningScene.build(SCENARIO, X_WT(q)[None, :3, 3], 0.02, gripper_width=0.0).is_valid(q)


def test_edge_through_an_obstacle_is_invalid_while_its_endpoints_are_valid():
    p = housing_centre(tool_down(np.pi, -1.5))
    q1, q2 = tool_down(np.pi - 0.5, -1.5), tool_down(np.pi + 0.5, -1.5)
    scene = PlanningScene.build(SCENARIO, p[None, :], 0.02)
    assert scene.is_valid(q1) and scene.is_valid(q2)
    assert not scene.edge_valid(q1, q2)
    assert PlanningScene.build(SCENARIO, NONE, 0.02).edge_valid(q1, q2)


def test_table_points_produce_no_obstacles():
    rng = np.random.default_rng(0)
    table = np.column_stack([rng.uniform(0.2, 0.8, 5000), rng.uniform(-0.3, 0.3, 5000), rng.uniform(-0.005, 0.009,
                                                                                                     5000)])
    assert obstacle_boxes(table, CollisionConfig()).shape == (0, 3)
    on_top = np.vstack([table, cube_points([0.5, 0.0, 0.05], 0.04)])
    assert len(obstacle_boxes(on_top, CollisionConfig())) > 0


def test_a_noise_point_alone_produces_no_obstacle():
    config = CollisionConfig(voxel=0.02, min_points_per_voxel=3)
    p = np.array([0.501, 0.001, 0.101])
    assert obstacle_boxes(p[None, :], config).shape == (0, 3)
    assert obstacle_boxes(np.vstack([p, p + 0.001]), config).shape == (0, 3)
    boxes = obstacle_boxes(np.vstack([p, p + 0.001, p + 0.002]), config)
    np.testing.assert_allclose(boxes, [[0.51, 0.01, 0.11]])  # the voxel [0.50, 0.52) x [0, 0.02) x [0.10, 0.12)


def test_crop_bin_nonfinite_and_ignore_near():
    config = CollisionConfig(crop=[[0.0, 1.0], [-0.4, 0.4], [0.0, 0.5]])
    obj = cube_points([0.5, 0.1, 0.05], 0.04)
    outside = cube_points([0.5, 0.6, 0.05], 0.04)
    bin_points = cube_points(X_WBIN.translation() + [0.0, 0.0, 0.05], 0.04)
    nan = np.full((5, 3), np.nan)
    all_points = np.vstack([obj, outside, nan])
    boxes = obstacle_boxes(all_points, config)
    assert len(boxes) > 0 and np.all(np.abs(boxes - [0.5, 0.1, 0.05]).max(axis=1) < 0.04)
    assert obstacle_boxes(bin_points, CollisionConfig()).shape == (0, 3)
    above_bin = cube_points(X_WBIN.translation() + [0.0, 0.0, 0.2], 0.04)
    assert len(obstacle_boxes(above_bin, CollisionConfig())) > 0
    assert obstacle_boxes(all_points, config, ignore_near=[(np.array([0.5, 0.1, 0.05]), 0.05)]).shape == (0, 3)


def test_max_obstacles_keeps_the_densest_voxels():
    dense = cube_points([0.5, 0.0, 0.05], 0.02, n=4)  # 64 points over 4 voxels, 16 each; the noise has 3 each
    rng = np.random.default_rng(1)
    sparse = np.repeat(rng.uniform([0.2, -0.3, 0.2], [0.8, 0.3, 0.4], (20, 3)), 3, axis=0)
    boxes = obstacle_boxes(np.vstack([dense, sparse]), CollisionConfig(max_obstacles=4))
    assert len(boxes) == 4
    assert np.all(np.linalg.norm(boxes - [0.5, 0.0, 0.05], axis=1) < 0.03)


def test_merge_voxels_is_exact_and_merges():
    rng = np.random.default_rng(2)
    voxel = 0.02
    cells = np.unique(rng.integers(0, 8, (300, 3)), axis=0)
    cells = np.vstack([cells, np.stack(np.meshgrid(np.arange(10, 16), np.arange(4), [3], indexing="ij"),
                                       -1).reshape(-1, 3)])
    centres = (cells + 0.5) * voxel
    box_centres, sizes = merge_voxels(centres, voxel)
    assert len(box_centres) < len(cells)
    covered = []
    for c, s in zip(box_centres, sizes, strict=True):
        lo = np.round((c - s / 2) / voxel).astype(int)
        n = np.round(s / voxel).astype(int)
        grid = np.stack(np.meshgrid(*[np.arange(lo[k], lo[k] + n[k]) for k in range(3)], indexing="ij"), -1)
        covered.append(grid.reshape(-1, 3))
    covered = np.vstack(covered)
    assert len(covered) == len(cells)  # no overlap, nothing extra
    np.testing.assert_array_equal(np.unique(covered, axis=0), np.unique(cells, axis=0))


def test_merged_and_unmerged_scenes_agree():
    rng = np.random.default_rng(3)
    cells = np.unique(rng.integers(0, 10, (150, 3)), axis=0)
    centres = (cells + 0.5) * 0.02 + np.array([0.38, -0.1, 0.0])
    merged = PlanningScene.build(SCENARIO, centres, 0.02)
    single = PlanningScene.build(SCENARIO, centres, 0.02, config=CollisionConfig(merge_boxes=False))
    assert merged.num_boxes < single.num_boxes == len(cells)
    qs = tool_down(np.pi, -1.5) + rng.normal(0.0, 0.25, (60, 6))
    assert [merged.is_valid(q) for q in qs] == [single.is_valid(q) for q in qs]
    assert 0 < sum(merged.is_valid(q) for q in qs) < len(qs)


def test_the_robots_own_points_are_not_obstacles():
    # Points on the base/shoulder housings and around the raised wrist at home, as the camera sees them.
    q_seen = HOME
    on_robot = np.array([[0.06, 0.0, 0.05], [0.0, -0.06, 0.12], X_WT(q_seen)[:3, 3] + [0.0, 0.0, 0.06]])
    scene = PlanningScene.build(SCENARIO, on_robot, 0.02, q_observed=q_seen)
    assert scene.num_obstacles == 0 and scene.is_valid(HOME)
    kept = PlanningScene.build(SCENARIO, on_robot, 0.02, q_observed=tool_down(np.pi, -1.5),
                               config=CollisionConfig(robot_margin=0.03))
    assert kept.num_obstacles >= 1 and not kept.is_valid(HOME)


def test_self_collision_is_checked(empty_scene):
    q = HOME.copy()
    q[2] = 2.7  # the elbow folded until the gripper meets the upper arm
    assert not empty_scene.is_valid(q)
    assert "ur5e::upper_arm_link ~ robotiq_2f85::left_finger" in empty_scene.collision_info(q)


def test_rendered_scene_obstacles_leave_the_robot_free_and_cover_the_objects():
    scenario, view, intrinsics = rendered_view()
    points_W = points_from_depth(view.depth, intrinsics, view.X_WC)
    config = CollisionConfig()
    obstacles = obstacle_boxes(points_W, config)
    scene = PlanningScene.build(scenario, obstacles, config.voxel, config=config)
    q0 = np.asarray(scenario.robot.q0)
    assert scene.is_valid(q0), scene.collision_info(q0)
    assert 20 < scene.num_obstacles < len(obstacles)  # the robot's own points were dropped
    # Ground truth only to score the test: every clearly visible object is covered by obstacles.
    for obj in view.visible_objects(min_pixels=500):
        assert np.min(np.linalg.norm(obstacles[:, :2] - obj.X_WO[:2, 3], axis=1)) < 0.05, obj.name
    unfiltered = PlanningScene.build(scenario, obstacles, config.voxel, config=CollisionConfig(robot_margin=0.0))
    assert not unfiltered.is_valid(q0)
    # Lowering the closed gripper onto an object: its fingertips 1 cm into the object's highest voxel.
    closed = PlanningScene.build(scenario, obstacles, config.voxel, config=config, gripper_width=0.0)
    free = PlanningScene.build(scenario, NONE, config.voxel, gripper_width=0.0)
    obj = view.visible_objects(min_pixels=500)[0]
    near = obstacles[np.linalg.norm(obstacles[:, :2] - obj.X_WO[:2, 3], axis=1) < 0.03]
    top = near[np.argmax(near[:, 2])]
    q = solve_tool_pose(closed.plant, top - [0.0, 0.0, 0.01], tool_down(np.pi, -1.5))
    assert free.is_valid(q)
    assert not closed.is_valid(q) and "obstacle_" in closed.collision_info(q)


# ---- an attached object -----------------------------------------------------------------------------------------


def test_attached_object_below_the_gripper_collides_with_the_table():
    # A 5 cm cube held between the fingertips, its lower half sticking out 3 cm beyond them (T.z = approach).
    points_T = cube_points([0.0, 0.0, 0.005], 0.05)
    q = tool_down_at_height(0.02)  # fingertips 2 cm above the table: the object's bottom 1 cm into it
    plain = PlanningScene.build(SCENARIO, NONE, 0.02)
    carrying = PlanningScene.build(SCENARIO, NONE, 0.02, attached=(points_T, 0.01))
    assert carrying.num_attached_boxes > 0
    assert plain.is_valid(q)
    assert not carrying.is_valid(q)
    assert "attached_" in carrying.collision_info(q) and "table::top" in carrying.collision_info(q)
    assert carrying.is_valid(HOME) and carrying.is_valid(tool_down_at_height(0.1))


def test_attached_object_overlapping_the_fingers_is_not_a_self_collision():
    points_T = cube_points([0.0, 0.0, -0.02], 0.1)  # reaches into the pads and the finger links
    carrying = PlanningScene.build(SCENARIO, NONE, 0.02, attached=(points_T, 0.01), gripper_width=0.04)
    assert carrying.is_valid(HOME)


# ---- depth -> points, config, timing ----------------------------------------------------------------------------


def test_points_from_depth_in_the_world():
    intrinsics = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    depth = np.full((48, 64), 0.5, dtype=np.float32)
    depth[0, :] = 0.0  # no return
    # A camera 0.5 m above the table looking straight down.
    X_WC = RigidTransform(RotationMatrix(np.diag([1.0, -1.0, -1.0])), [0.5, 0.0, 0.5])
    points_W = points_from_depth(depth, intrinsics, X_WC)
    assert points_W.shape == (47 * 64, 3)
    np.testing.assert_allclose(points_W[:, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(points_from_depth(depth, intrinsics, X_WC.GetAsMatrix4()), points_W)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="voxel"):
        CollisionConfig(voxel=0.0)
    with pytest.raises(ValueError, match="crop"):
        CollisionConfig(crop=[[0.0, 1.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="min_points_per_voxel"):
        CollisionConfig(min_points_per_voxel=0)


def _surface_voxels(n: int, voxel: float, seed: int) -> np.ndarray:
    """Centres of n voxels on the surfaces of randomly placed and rotated boxes on and above the table: what a
    depth camera over clutter turns into obstacles (surfaces, not volumes, and not aligned with the grid)."""
    rng = np.random.default_rng(seed)
    config = CollisionConfig(voxel=voxel, min_points_per_voxel=1, max_obstacles=10**6)
    points = np.zeros((0, 3))
    while len(obstacle_boxes(points, config)) < n:
        size = rng.uniform(0.04, 0.16, 3)
        u = rng.uniform(-0.5, 0.5, (4000, 3)) * size
        face = rng.integers(0, 3, len(u))
        u[np.arange(len(u)), face] = np.sign(u[np.arange(len(u)), face]) * size[face] / 2
        R = RotationMatrix.MakeZRotation(rng.uniform(0, np.pi)) @ RotationMatrix.MakeXRotation(rng.uniform(0, 0.4))
        centre = [rng.uniform(0.3, 0.75), rng.uniform(-0.3, 0.3), rng.uniform(0.1, 0.2)]
        points = np.vstack([points, u @ R.matrix().T + centre])
    return obstacle_boxes(points, config)[:n]


def test_build_time_with_2000_voxels_is_reported(capsys):
    obstacles = _surface_voxels(2000, 0.02, seed=4)
    start = time.perf_counter()
    scene = PlanningScene.build(SCENARIO, obstacles, 0.02)
    build_time = time.perf_counter() - start
    rng = np.random.default_rng(5)
    qs = tool_down(np.pi, -1.6) + rng.normal(0.0, 0.3, (200, 6))
    start = time.perf_counter()
    valid = [scene.is_valid(q) for q in qs]
    check_time = (time.perf_counter() - start) / len(qs)
    pairs = [(qs[i], qs[i + 1]) for i in range(0, 100, 2) if valid[i] and valid[i + 1]]
    start = time.perf_counter()
    edges = [scene.edge_valid(a, b) for a, b in pairs]
    edge_time = (time.perf_counter() - start) / max(len(pairs), 1)
    with capsys.disabled():
        print(f"\n[collision] 2000 voxels -> {scene.num_obstacles} kept, {scene.num_boxes} boxes: build "
              f"{build_time:.2f} s; is_valid {1e3 * check_time:.3f} ms/call ({np.mean(valid):.0%} valid); "
              f"edge_valid {1e3 * edge_time:.2f} ms/call over {len(pairs)} edges ({np.mean(edges):.0%} free)")
    assert scene.num_obstacles == 2000 and scene.num_boxes < 2000
    assert 0 < sum(valid) < len(valid)
    assert build_time < 30.0
