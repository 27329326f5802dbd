"""The analytic antipodal baseline on hand-built depth images (a camera looking straight down at a table 0.7 m away,
with 4 cm cubes on it, ray-cast analytically, no simulator) and on one small scene rendered by the station (oblique
camera, D435i noise), scored there with the GraspNet metric."""

import numpy as np
import pytest
from rendered import rendered_view
from scipy.spatial import cKDTree

from flexlog.baselines import AntipodalConfig, AntipodalDetector
from flexlog.evaluation import SceneObjects, evaluate_scene, scene_point_cloud
from flexlog.geometry import DepthError, Intrinsics, depth_to_points, project
from flexlog.grasp import GraspSet, nms, nms_checked, rotation_from_angles
from flexlog.gripper import GripperModel, check_grasps
from flexlog.guidance import Box, Click, GuidanceError, Heatmap, Mask, Uniform

K = Intrinsics(848, 480, 430, 430, 423.5, 239.5)
TABLE = 0.7  # m, depth of the table plane (the camera looks along +z, straight down)
SIZE = 0.04
CUBE = ((0.04, -0.03), 0.4)  # centre (x, y) in the camera frame, yaw about the optical axis (rad)
OTHER = ((-0.12, 0.06), -0.25)


def render(cubes=(), table: float = TABLE, intrinsics: Intrinsics = K, size: float = SIZE) -> np.ndarray:
    """(H, W) float32 depth of the table plane z = table with cubes standing on it: ((x, y), yaw) each, edge
    `size`. Each pixel's ray (u - cx) / fx, (v - cy) / fy, 1) has depth = its parameter at the hit."""
    u, v = np.meshgrid(np.arange(intrinsics.width, dtype=np.float64), np.arange(intrinsics.height, dtype=np.float64))
    d = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], -1)
    depth = np.full(u.shape, table)
    half = np.full(3, size / 2)
    for (x, y), yaw in cubes:
        centre = np.array([x, y, table - size / 2])
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # cube frame in the camera frame
        origin, direction = R.T @ -centre, d @ R  # the rays in the cube frame
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - origin) / direction, (half - origin) / direction
        t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (t_near <= t_far) & (t_near > 0)
        depth = np.where(hit, np.minimum(depth, t_near), depth)
    return depth.astype(np.float32)


def add_noise(depth: np.ndarray, seed: int = 0) -> np.ndarray:
    """D435-like: 1.8 mm Gaussian noise, 1 mm quantisation, 1 % holes."""
    rng = np.random.default_rng(seed)
    noisy = np.round((depth + 0.0018 * rng.standard_normal(depth.shape)) / 0.001) * 0.001
    noisy[rng.random(depth.shape) < 0.01] = 0.0
    return noisy.astype(np.float32)


def face_normals(yaw: float) -> np.ndarray:
    """The cube's two horizontal face normals (up to sign) in the camera frame."""
    return np.array([[np.cos(yaw), np.sin(yaw), 0.0], [-np.sin(yaw), np.cos(yaw), 0.0]])


def pixels_of(points_C: np.ndarray) -> np.ndarray:
    return np.round(project(points_C, K)).astype(np.int64)


@pytest.fixture(scope="module")
def detector() -> AntipodalDetector:
    return AntipodalDetector()


@pytest.fixture(scope="module")
def cube_scene(detector):
    depth = render([CUBE])
    return depth, detector.detect(depth, K, seed=0).grasps


def assert_grasps_equal(a: GraspSet, b: GraspSet):
    assert len(a) == len(b)
    for name in ("R", "t", "width", "depth", "height", "score"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-12, err_msg=name)


def assert_best_grasp_on_cube(grasps: GraspSet, cube=CUBE):
    (x, y), yaw = cube
    assert len(grasps) > 0
    assert np.all(np.diff(grasps.score) <= 0), "ranked by descending score"
    best = grasps.take([0])
    assert np.hypot(best.t[0, 0] - x, best.t[0, 1] - y) < 0.015
    assert abs(best.width[0] - SIZE) < 0.01
    closing = best.R[0][:, 1]
    assert np.max(np.abs(face_normals(yaw) @ closing)) > 0.95


def test_best_grasp_is_on_the_cube(cube_scene):
    _, grasps = cube_scene
    assert_best_grasp_on_cube(grasps)
    assert grasps.frame == "C"
    assert np.all((grasps.score > 0) & (grasps.score <= 1))
    assert np.all((grasps.width >= 0.01) & (grasps.width <= 0.085))
    # The top grasps are on the cube (its top is 4 cm above the table), not on the table.
    top = grasps.take(np.arange(min(5, len(grasps))))
    assert np.all(np.hypot(top.t[:, 0] - CUBE[0][0], top.t[:, 1] - CUBE[0][1]) < 0.03)
    assert np.all(top.t[:, 2] < TABLE - 0.02)


def test_no_grasp_collides_with_the_observed_points(cube_scene):
    depth, grasps = cube_scene
    points, _ = depth_to_points(depth, K)  # every pixel, not the voxels the detector used
    check = check_grasps(points, grasps, GripperModel(), min_between=1)
    assert not check.collides.any(), check.n_colliding[check.collides]
    assert not check.empty.any()


def test_cubes_close_together_give_collision_free_grasps(detector):
    depth = render([((0.0, 0.0), 0.0), ((0.055, 0.0), 0.0), ((0.0, 0.058), 0.0)])  # gaps of 1.5 and 1.8 cm
    grasps = detector.detect(depth, K, seed=0).grasps
    assert len(grasps) >= 3
    points, _ = depth_to_points(depth, K)
    check = check_grasps(points, grasps, GripperModel(), min_between=1)
    assert not check.collides.any()
    # Each cube is gripped across its own faces (4 cm), never two cubes together.
    assert np.all(grasps.width < 0.06)


def _clustered_grasps(rng, n: int, clusters: int, angle_noise: float) -> GraspSet:
    """n grasps in clusters of nearby, similar ones, so that NMS has work to do; region_id = index."""
    base = rng.integers(0, clusters, n)
    centres = rng.uniform(-0.1, 0.1, (clusters, 3))[base] + rng.normal(0, 0.01, (n, 3))
    angles = rng.uniform(-1.0, 1.0, (clusters, 3))[base] + rng.normal(0, angle_noise, (n, 3))
    return GraspSet(rotation_from_angles(*angles.T), centres, np.full(n, 0.05), np.full(n, 0.02),
                    score=rng.random(n), region_id=np.arange(n))


def test_lazy_collision_check_matches_filter_then_nms():
    rng = np.random.default_rng(0)
    n = 400
    grasps = _clustered_grasps(rng, n, 25, 0.2)
    passes = rng.random(n) > 0.4
    checked = []

    def keep_fn(g, j, alive):
        assert alive[j] and alive.dtype == bool and len(alive) == len(g)
        checked.append(g.region_id[j])
        return bool(passes[g.region_id[j]])

    for k in (1, 5, 100, 1000):
        checked.clear()
        got = nms_checked(grasps, 0.03, np.deg2rad(30.0), k, keep_fn)
        filtered = grasps.take(np.flatnonzero(passes))
        expected = filtered.take(nms(filtered, 0.03, np.deg2rad(30.0))[:k])
        np.testing.assert_array_equal(got.region_id, expected.region_id)
        assert len(checked) < n  # the suppressed ones were never checked


@pytest.mark.parametrize("compiled_walk", [True, False])
def test_lazy_check_with_block_decisions_matches_the_per_grasp_walk(monkeypatch, compiled_walk):
    from flexlog import compiled

    if compiled_walk and not compiled.enabled():
        pytest.skip("numba is not installed")
    monkeypatch.setattr(compiled, "AVAILABLE", compiled_walk)
    rng = np.random.default_rng(1)
    n = 500
    grasps = _clustered_grasps(rng, n, 30, 0.3)
    passes = rng.random(n) > 0.3
    calls = []

    def block_fn(g, j, alive):  # decides the next 16 alive, undecided grasps at once
        block = j + np.flatnonzero(alive[j:] & (decisions[j:] < 0))[:16]
        decisions[block] = passes[g.region_id[block]]
        calls.append(j)
        return bool(decisions[j])

    filtered = grasps.take(np.flatnonzero(passes))
    for k in (1, 7, 100, 1000):
        decisions = np.full(n, -1, dtype=np.int8)
        calls.clear()
        got = nms_checked(grasps, 0.03, np.deg2rad(30.0), k, block_fn, decisions)
        expected = filtered.take(nms(filtered, 0.03, np.deg2rad(30.0))[:k])
        np.testing.assert_array_equal(got.region_id, expected.region_id)
        assert len(calls) <= -(-n // 16)  # once per block at most
    with pytest.raises(ValueError, match="decisions must be"):
        nms_checked(grasps, 0.03, 0.5, 5, block_fn, np.zeros(n, dtype=bool))


def test_approach_comes_from_the_camera_side(cube_scene):
    _, grasps = cube_scene
    ray = grasps.t / np.linalg.norm(grasps.t, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", grasps.approach, ray)
    assert np.all(cos >= np.cos(np.deg2rad(75.0)) - 1e-9)
    assert cos[0] > np.cos(np.deg2rad(30.0))  # the best one comes nearly head-on
    # Proper rotations with the closing axis perpendicular to the approach.
    np.testing.assert_allclose(np.linalg.det(grasps.R), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.einsum("kij,kil->kjl", grasps.R, grasps.R), np.tile(np.eye(3), (len(grasps), 1, 1)),
                               atol=1e-9)


def test_same_seed_same_grasps(detector, cube_scene):
    depth, grasps = cube_scene
    again = AntipodalDetector().detect(depth.copy(), K, seed=0).grasps
    assert_grasps_equal(grasps, again)
    np.testing.assert_array_equal(grasps.region_id, again.region_id)
    other_seed = detector.detect(depth, K, seed=7).grasps
    assert_best_grasp_on_cube(other_seed)


def test_world_frame_is_the_camera_frame_transformed(detector, cube_scene):
    depth, grasps_C = cube_scene
    X_WC = np.eye(4)
    X_WC[:3, :3] = [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]  # looking down at the world's -z
    X_WC[:3, 3] = [0.5, 0.1, 0.7]
    grasps_W = detector.detect(depth, K, X_WC=X_WC, seed=0).grasps
    assert grasps_W.frame == "W"
    assert_grasps_equal(grasps_W, grasps_C.transformed(X_WC, "W"))
    # The cube's top is 4 cm above the world table plane z = 0; grasps come from above.
    assert np.all(grasps_W.t[:5, 2] > 0.0) and grasps_W.approach[0, 2] < -0.8


def test_heatmap_guidance_behaves_like_uniform(detector, cube_scene):
    depth, grasps = cube_scene
    assert_grasps_equal(detector.detect(depth, K, Heatmap(), seed=0).grasps, grasps)
    assert_grasps_equal(detector.detect(depth, K, Uniform(), seed=0).grasps, grasps)


def test_mask_guidance_keeps_only_grasps_on_the_target(detector):
    depth = render([CUBE, OTHER])
    mask = render([OTHER]) < TABLE - 1e-6  # the pixels of the other cube only
    everything = detector.detect(depth, K, seed=0).grasps
    near_cube = np.hypot(everything.t[:, 0] - CUBE[0][0], everything.t[:, 1] - CUBE[0][1]) < 0.04
    assert near_cube.any() and (~near_cube).any(), "without a target both cubes get grasps"

    grasps = detector.detect(depth, K, Mask(mask), seed=0).grasps
    assert len(grasps) > 0
    uv = pixels_of(grasps.t)
    assert np.all(mask[uv[:, 1], uv[:, 0]])
    assert_best_grasp_on_cube(grasps, OTHER)


def test_box_and_click_guidance_target_one_cube(detector):
    depth = render([CUBE, OTHER])
    (x, y), _ = OTHER
    u, v = pixels_of(np.array([[x, y, TABLE - SIZE]]))[0]
    for request in (Box((u - 25, v - 25, u + 25, v + 25)), Click([(u, v)])):
        grasps = detector.detect(depth, K, request, seed=0).grasps
        assert len(grasps) > 0, type(request).__name__
        assert np.all(np.hypot(grasps.t[:, 0] - x, grasps.t[:, 1] - y) < 0.03), type(request).__name__


def test_noisy_depth_still_finds_the_cube(detector):
    grasps = detector.detect(add_noise(render([CUBE]), seed=3), K, seed=0).grasps
    assert_best_grasp_on_cube(grasps)


@pytest.mark.parametrize("noisy", [False, True])
def test_bare_table_gives_no_good_grasp(detector, noisy):
    depth = render([])
    detection = detector.detect(add_noise(depth) if noisy else depth, K, seed=0)
    grasps = detection.grasps
    assert len(grasps) == 0 or grasps.score.max() < 0.3
    if len(grasps) == 0:
        assert detection.reason


def test_max_grasps_is_a_prefix_of_the_ranking(detector, cube_scene):
    depth, grasps = cube_scene
    top = detector.detect(depth, K, seed=0, max_grasps=3).grasps
    assert_grasps_equal(top, grasps.take(np.arange(min(3, len(grasps)))))
    assert len(detector.detect(depth, K, seed=0, max_grasps=0).grasps) == 0


def test_timings_per_stage(detector, cube_scene):
    depth, _ = cube_scene
    t = detector.detect(depth, K, seed=0).timings
    assert {"cloud", "normals", "sampling", "collision", "nms", "total"} <= set(t)
    assert all(v >= 0 for v in t.values())
    assert t["total"] >= max(v for k, v in t.items() if k != "total")


@pytest.mark.parametrize("depth", [np.zeros((480, 848), np.float32), np.full((480, 848), np.nan, np.float32),
                                   np.full((480, 848), np.inf, np.float32), np.zeros((10, 10), np.float32)])
def test_unusable_depth_raises_depth_error(detector, depth):
    with pytest.raises(DepthError):
        detector.detect(depth, K)


def test_bad_requests_raise(detector, cube_scene):
    depth, _ = cube_scene
    with pytest.raises(GuidanceError):
        detector.detect(depth, K, Mask(np.ones((10, 10), bool)))
    with pytest.raises(GuidanceError):
        detector.detect(depth, K, Click([(5000, 10)]))
    with pytest.raises(ValueError, match="X_WC"):
        detector.detect(depth, K, X_WC=np.eye(3))


def test_empty_target_gives_no_grasp(detector, cube_scene):
    depth, _ = cube_scene
    detection = detector.detect(depth, K, Mask(np.zeros(K.shape, bool)), X_WC=np.eye(4))
    assert len(detection.grasps) == 0 and detection.grasps.frame == "W"
    assert "mask is empty" in detection.reason


@pytest.mark.parametrize("field, value", [("n_samples", 0), ("voxel", 0.0), ("normal_radius", 0.0), ("depths", []),
                                          ("max_width", 0.005), ("max_contact_angle", 2.0), ("approach_weight", 1.5),
                                          ("voxel", float("nan")), ("n_angles", 1.5)])
def test_config_is_validated(field, value):
    with pytest.raises(ValueError, match=field):
        AntipodalConfig(**{field: value})


def test_a_fixture_outside_the_workspace_gets_no_grasp_and_a_large_pile_still_counts():
    """A block 36 cm wide and tall beside the cube (a bin, a robot's base) lies outside the workspace box (here the
    camera frame is the world: X_WC = I): it gets no grasp, the cube still does. Without a workspace the block is
    an object like any other, however large: a pile of real objects is one wide, tall cluster."""
    wall = ((-0.25, 0.05), 0.1)
    depth = np.minimum(render([CUBE]), render([wall], size=0.36))
    inside = AntipodalDetector(AntipodalConfig(workspace=[-0.05, 0.3, -0.3, 0.3, 0.0, TABLE + 0.01]))
    grasps = inside.detect(depth, K, X_WC=np.eye(4), seed=0).grasps
    assert_best_grasp_on_cube(grasps)
    assert np.all(np.hypot(grasps.t[:, 0] - CUBE[0][0], grasps.t[:, 1] - CUBE[0][1]) < 0.04)
    anywhere = AntipodalDetector().detect(depth, K, X_WC=np.eye(4), seed=0).grasps
    assert np.any(anywhere.t[:, 0] < -0.05), "the block's edges are grasped too"
    with pytest.raises(ValueError, match="workspace"):
        AntipodalConfig(workspace=[0.0, 1.0, 0.0])


def test_grasps_on_a_rendered_station_scene_lie_on_the_objects():
    """The station's oblique camera with its noise model on a small pile: grasps come from above onto the objects
    (none on the table, the bin or the robot: they lie outside the workspace FlexLoG gets too) and score AP > 0.
    Ground truth is used for checking only."""
    from experiments.pipeline import station_workspace

    scenario, view, intrinsics = rendered_view()
    detector = AntipodalDetector(AntipodalConfig(workspace=station_workspace(scenario)))
    grasps = detector.detect(view.depth, intrinsics, X_WC=view.X_WC, seed=0).grasps
    assert len(grasps) >= 10 and grasps.frame == "W"
    assert np.all(grasps.approach[:, 2] < -0.4), "from above"
    np.testing.assert_allclose(grasps.R[:, 2, 1], 0.0, atol=0.05)  # closing axes parallel to the table (z = 0)
    truth = SceneObjects(meshes=[o.mesh for o in view.objects], poses=[o.X_WO for o in view.objects],
                         object_ids=[o.label for o in view.objects], frame="W")
    distance, _ = cKDTree(scene_point_cloud(truth).points).query(grasps.t)
    assert np.all(distance < 0.03), "every grasp centre lies at an object"
    result = evaluate_scene(grasps, truth)
    assert result.ap > 0.1
    best = slice(0, 5)
    assert not result.empty[0] and np.count_nonzero(result.empty[best]) <= 1, "an object between the fingers"
    assert result.quality[0] > 0 and np.count_nonzero(result.quality[best] > 0) >= 3
    again = detector.detect(view.depth, intrinsics, X_WC=view.X_WC, seed=0).grasps
    assert_grasps_equal(grasps, again)
