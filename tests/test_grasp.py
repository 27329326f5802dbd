import numpy as np
import pytest

from flexlog.grasp import (
    FLIP,
    GraspSet,
    GraspSetError,
    angles_from_rotation,
    approach_from_angles,
    nms,
    rotation_angle_between,
    rotation_from_angles,
    wrap_angles,
)


def _random_angles(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi / 2, np.pi / 2, n), rng.uniform(-1.4, 1.4, n), rng.uniform(-1.4, 1.4, n)


def test_zero_angles_approach_along_the_optical_axis_with_the_jaw_at_theta():
    R = rotation_from_angles(0.3, 0.0, 0.0)
    np.testing.assert_allclose(R[:, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(R[:, 1], [-np.cos(0.3), np.sin(0.3), 0], atol=1e-15)
    np.testing.assert_allclose(R[:, 2], [-np.sin(0.3), -np.cos(0.3), 0], atol=1e-15)


def test_rotations_are_proper_and_match_the_closed_form_approach():
    t, g, b = _random_angles(500)
    R = rotation_from_angles(t, g, b)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R[:, :, 0], approach_from_angles(t, g, b), atol=1e-12)


def test_angles_round_trip():
    t, g, b = _random_angles(500, seed=1)
    t2, g2, b2 = angles_from_rotation(rotation_from_angles(t, g, b))
    np.testing.assert_allclose(np.stack([t2, g2, b2]), np.stack([t, g, b]), atol=1e-9)


def test_symmetric_twin_has_the_same_canonical_angles():
    t, g, b = _random_angles(200, seed=2)
    R = rotation_from_angles(t, g, b)
    twin = R @ FLIP
    # (theta + pi, -gamma, -beta) is the twin ...
    np.testing.assert_allclose(rotation_from_angles(t + np.pi, -g, -b), twin, atol=1e-12)
    # ... and both map to the same wrapped angles.
    np.testing.assert_allclose(np.stack(angles_from_rotation(twin)), np.stack([t, g, b]), atol=1e-9)
    tw, gw, bw = wrap_angles(t + np.pi, -g, -b)
    np.testing.assert_allclose(np.stack([tw, gw, bw]), np.stack([t, g, b]), atol=1e-9)
    assert np.all(rotation_angle_between(R, twin) < 1e-6)
    assert np.all(rotation_angle_between(R, twin, symmetric=False) > np.pi - 1e-6)


def _set(n=5, seed=3, frame="C"):
    rng = np.random.default_rng(seed)
    t, g, b = _random_angles(n, seed)
    return GraspSet(rotation_from_angles(t, g, b), rng.normal(size=(n, 3)), rng.uniform(0.01, 0.08, n),
                    rng.uniform(0.01, 0.04, n), score=rng.uniform(size=n), object_id=np.arange(n), frame=frame)


def test_rows_and_file_round_trip(tmp_path):
    g = _set()
    rows = g.to_rows()
    assert rows.shape == (5, 17)
    np.testing.assert_allclose(rows[:, 4:13].reshape(-1, 3, 3), g.R)
    back = GraspSet.from_rows(rows)
    for name in ("R", "t", "width", "depth", "height", "score", "object_id"):
        np.testing.assert_array_equal(getattr(back, name), getattr(g, name))
    loaded = GraspSet.load(g.save(tmp_path / "g.npy"))
    np.testing.assert_array_equal(loaded.to_rows(), rows)
    with pytest.raises(GraspSetError, match="not found"):
        GraspSet.load(tmp_path / "missing.npy")
    with pytest.raises(GraspSetError, match=r"\(K, 17\)"):
        GraspSet.from_rows(np.zeros((3, 16)))


def test_camera_world_round_trip():
    g = _set()
    X_WC = np.eye(4)
    X_WC[:3, :3] = rotation_from_angles(0.4, 0.2, -0.3)
    X_WC[:3, 3] = [0.9, -0.1, 0.6]
    w = g.transformed(X_WC, "W")
    assert w.frame == "W"
    np.testing.assert_allclose(w.X, X_WC @ g.X, atol=1e-12)
    back = w.transformed(np.linalg.inv(X_WC), "C")
    np.testing.assert_allclose(back.X, g.X, atol=1e-12)


def test_sorted_and_top():
    g = _set(8)
    s = g.sorted()
    assert np.all(np.diff(s.score) <= 0)
    assert len(g.top(3)) == 3 and g.top(3).score[0] == g.score.max()


def test_bad_shapes_are_errors():
    with pytest.raises(GraspSetError, match="expected 2 values"):
        GraspSet(np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3)), [0.1, 0.2, 0.3], [0.02, 0.02])
    with pytest.raises(GraspSetError, match="finite"):
        GraspSet(np.tile(np.eye(3), (1, 1, 1)), [[np.nan, 0, 0]], [0.1], [0.02])


def test_nms_suppresses_only_close_and_similar_grasps():
    R = rotation_from_angles(np.array([0.0, 0.1, 0.0, 1.2, 0.0]), 0.0, 0.0)
    R[4] = R[4] @ FLIP  # the twin of grasp 0: the same grasp
    t = np.array([[0, 0, 0], [0.01, 0, 0], [0.05, 0, 0], [0.0, 0.01, 0], [0.0, 0.0, 0.005]])
    g = GraspSet(R, t, np.full(5, 0.05), np.full(5, 0.02), score=[0.9, 0.8, 0.7, 0.6, 0.5])
    # 1: close and 5.7 deg apart -> suppressed; 2: 5 cm away -> kept; 3: rotated 69 deg -> kept; 4: the twin -> gone.
    np.testing.assert_array_equal(nms(g), [0, 2, 3])
    # Reversed storage order: the same grasps survive (indices into the reversed set), ranked by score.
    np.testing.assert_array_equal(nms(g.take([4, 3, 2, 1, 0])), [4, 2, 1])


def test_a_top_down_grasp_on_a_box_is_the_row_graspnet_gives_by_hand():
    # docs/metric.md: a 4 cm box on the table, top at z = 0.04 (world); jaws along world x, 1 cm deep.
    import trimesh

    from flexlog.evaluation import SceneObjects, evaluate_scene

    x_G, y_G = np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])
    R = np.column_stack([x_G, y_G, np.cross(x_G, y_G)])
    grasp = GraspSet(R[None], [[0.0, 0.0, 0.04]], [0.05], [0.01], score=[0.7], frame="W")
    by_hand = [0.7, 0.05, 0.02, 0.01, 0, 1, 0, 0, 0, -1, -1, 0, 0, 0, 0, 0.04, -1]
    np.testing.assert_array_equal(grasp.to_rows(), [by_hand])
    back = GraspSet.from_rows(np.array([by_hand]), frame="W")
    np.testing.assert_array_equal(back.R, grasp.R)
    np.testing.assert_array_equal(back.t, grasp.t)
    # GraspNet closes the jaws at t + depth x, 1 cm below the top: across the box's x faces, normals on the line.
    box = trimesh.creation.box(extents=[0.04, 0.04, 0.04])
    X = np.eye(4)
    X[2, 3] = 0.02
    result = evaluate_scene(back, SceneObjects([box], [X]))
    assert result.quality.tolist() == [0.2]
    assert np.allclose(back.t + back.depth[:, None] * back.R[:, :, 0], [[0.0, 0.0, 0.03]])
