"""UR5e closed-form IK (planning.ik): round trips through fk_dh, singularities, limits, choice, grasps, Drake."""

import numpy as np
import pytest

from planning import ik
from station import gripper_model, ur5e

N_RANDOM = 600
POSE_TOL = 1e-6


def wrapped_distance(Q: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Largest joint difference modulo 2 pi between each row of Q and q, (n,)."""
    return np.abs(ik.wrap_angle(np.atleast_2d(Q) - q)).max(axis=1)


def assert_pose_close(X: np.ndarray, Y: np.ndarray, tol: float = POSE_TOL) -> None:
    assert np.linalg.norm(X[:3, 3] - Y[:3, 3]) <= tol
    assert np.linalg.norm(X[:3, :3] - Y[:3, :3]) / np.sqrt(2) <= tol


def assert_all_valid(X_BF: np.ndarray, solutions: np.ndarray) -> None:
    """Every solution reproduces X_BF through the reference fk_dh."""
    assert solutions.ndim == 2 and solutions.shape[1] == 6
    for q in solutions:
        assert_pose_close(ur5e.fk_dh(q), X_BF)


def random_q(rng, n: int) -> np.ndarray:
    return rng.uniform(ur5e.Q_LOWER, ur5e.Q_UPPER, size=(n, 6))


def on_shoulder_singularity(q: np.ndarray, offset: float = 0.0) -> np.ndarray:
    """q with q2 changed so that the wrist point (origin of DH frame 5) lies in the plane of the base and shoulder
    axes (its arm-plane projection on the base axis, r = d4), then q2 moved by `offset`."""
    q = q.copy()

    def along_x1(q2: float) -> float:  # A cos q2 + B sin q2
        qq = q.copy()
        qq[1] = q2
        X = ur5e.dh_frames(qq)
        return float(X[5][:3, 3] @ X[1][:3, 0])

    A, B = along_x1(0.0), along_x1(np.pi / 2)
    q[1] = np.arctan2(-A, B) + offset
    return q


def test_fk_batch_matches_fk_dh():
    Q = random_q(np.random.default_rng(0), 50)
    X = ik.fk_batch(Q)
    for q, X_i in zip(Q, X, strict=True):
        np.testing.assert_allclose(X_i, ur5e.fk_dh(q), atol=1e-12)


def test_round_trip_random_poses():
    rng = np.random.default_rng(1)
    counts = []
    for q in random_q(rng, N_RANDOM):
        X_BF = ur5e.fk_dh(q)
        S = ik.ik_flange(X_BF)
        counts.append(len(S))
        assert 1 <= len(S) <= 8
        assert np.all(S >= -np.pi) and np.all(S < np.pi)
        assert_all_valid(X_BF, S)
        assert wrapped_distance(S, q).min() < 1e-8
        # distinct branches
        if len(S) > 1:
            gaps = np.abs(ik.wrap_angle(S[:, None] - S[None])).max(axis=2) + np.eye(len(S))
            assert gaps.min() > 1e-9
    assert max(counts) == 8 and np.mean(counts) > 6


@pytest.mark.parametrize("case", ["wrist_0", "wrist_pi", "shoulder", "shoulder_and_wrist", "elbow_0", "elbow_pi"])
def test_exact_singularities(case):
    rng = np.random.default_rng(2)
    q6_kept = 0
    for q in random_q(rng, 100):
        if case in ("wrist_0", "shoulder_and_wrist"):
            q[4] = 0.0
        if case == "wrist_pi":
            q[4] = np.pi
        if case == "elbow_0":
            q[2] = 0.0
        if case == "elbow_pi":
            q[2] = np.pi
        if case.startswith("shoulder"):
            q = on_shoulder_singularity(q)
        X_BF = ur5e.fk_dh(q)
        # q6 free at the wrist singularity: given the original one, the original q is a solution.
        S = ik.ik_flange(X_BF, q6_singular=q[5])
        assert len(S) >= 1
        assert_all_valid(X_BF, S)
        assert wrapped_distance(S, q).min() < 1e-6
        # default q6 = 0: still valid solutions; q6 = 0 unless the elbow cannot reach with it (then the
        # nearest q6 that can)
        S0 = ik.ik_flange(X_BF)
        assert len(S0) >= 1
        assert_all_valid(X_BF, S0)
        q6_kept += np.any(np.abs(S0[:, 5]) < 1e-12)
    if case in ("wrist_0", "wrist_pi", "shoulder_and_wrist"):
        assert q6_kept >= 50


@pytest.mark.parametrize("case", ["wrist", "shoulder", "elbow"])
def test_near_singularities(case):
    rng = np.random.default_rng(3)
    for q in random_q(rng, 150):
        offset = 10.0 ** rng.uniform(-12, -3) * rng.choice([-1.0, 1.0])
        if case == "wrist":
            q[4] = offset
        elif case == "elbow":
            q[2] = offset
        else:
            q = on_shoulder_singularity(q, offset)
        X_BF = ur5e.fk_dh(q)
        S = ik.ik_flange(X_BF, q6_singular=q[5])
        assert len(S) >= 1
        assert_all_valid(X_BF, S)
        assert wrapped_distance(S, q).min() < 1e-4  # ill-conditioned: joint error >> pose error


def test_wrist_singularity_uses_the_current_q6():
    q = np.array([0.4, -1.3, 1.6, -1.9, 0.0, 0.7])
    X_WT = ur5e.fk_dh(q) @ gripper_model.X_FT()
    result = ik.solve_tool_pose(X_WT, q_ref=q)
    assert result.ok
    np.testing.assert_allclose(result.q, q, atol=1e-9)


def test_unreachable_far_pose():
    X_WT = np.eye(4)
    X_WT[:3, 3] = [2.0, 0.0, 0.3]
    result = ik.solve_tool_pose(X_WT, np.zeros(6))
    assert not result.ok and result.q is None and len(result.solutions) == 0
    assert "unreachable" in result.reason and "from the shoulder" in result.reason
    assert ik.ik_flange(X_WT).shape == (0, 6)


def test_unreachable_inside_the_shoulder_offset():
    X_BF = np.diag([1.0, -1.0, -1.0, 1.0])  # flange pointing down above the base axis
    X_BF[:3, 3] = [0.0, 0.0, 0.6]
    result = ik.solve_tool_pose(X_BF @ gripper_model.X_FT(), np.zeros(6))
    assert not result.ok and "unreachable" in result.reason and "base axis" in result.reason


def test_unreachable_orientation_within_reach():
    # 0.9 m out along x, the flange's z pointing back at the robot: the wrist point would be beyond the elbow.
    X_BF = np.eye(4)
    X_BF[:3, :3] = [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
    X_BF[:3, 3] = [0.9, 0.0, ur5e.DH_D[0]]
    assert np.linalg.norm(X_BF[:3, 3] - [0, 0, ur5e.DH_D[0]]) < ik.FLANGE_REACH
    result = ik.solve_tool_pose(X_BF, np.zeros(6), X_FT=np.eye(4))
    assert not result.ok and "unreachable" in result.reason and "elbow" in result.reason


def test_bad_input_raises():
    with pytest.raises(ValueError, match="4x4"):
        ik.ik_flange(np.eye(3))
    X = np.eye(4)
    X[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        ik.solve_tool_pose(X, np.zeros(6))
    with pytest.raises(ValueError, match="rotation"):
        ik.ik_flange(np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="q_ref"):
        ik.solve_tool_pose(ur5e.fk_dh(np.zeros(6)), np.zeros(5))


def test_slightly_non_orthonormal_rotation_is_projected():
    q = np.array([0.2, -1.0, 1.2, -1.5, 1.1, 0.3])
    X_BF = ur5e.fk_dh(q)
    X_noisy = X_BF.copy()
    X_noisy[:3, :3] += 1e-7 * np.random.default_rng(4).standard_normal((3, 3))
    S = ik.ik_flange(X_noisy.astype(np.float32))
    assert len(S) >= 1
    assert wrapped_distance(S, q).min() < 1e-5


def test_expand_within_limits():
    rng = np.random.default_rng(5)
    S = ik.wrap_angle(random_q(rng, 8))
    E = ik.expand_within_limits(S, ur5e.Q_LOWER, ur5e.Q_UPPER)
    assert E.shape == (8 * 2**5, 6)  # every joint but the elbow has a +-2 pi twin; no angle exactly 0 here
    assert np.all(E >= ur5e.Q_LOWER) and np.all(E <= ur5e.Q_UPPER)
    assert len(np.unique(np.round(E, 9), axis=0)) == len(E)
    for row in E:  # each variant is congruent to an input row
        assert wrapped_distance(S, row).min() < 1e-12
    # a joint at exactly 0 has three variants (-2 pi, 0, 2 pi)
    q = np.array([[0.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    assert len(ik.expand_within_limits(q)) == 3 * 2**4
    # tight custom limits: only what lies inside
    lo, hi = np.full(6, -0.5), np.full(6, 0.5)
    assert len(ik.expand_within_limits(np.array([[0.1, 0.2, -0.3, 0.4, 0.0, 0.1]]), lo, hi)) == 1
    assert len(ik.expand_within_limits(np.array([[0.1, 0.2, -0.3, 0.4, 0.0, 2.0]]), lo, hi)) == 0


def test_solve_tool_pose_picks_the_closest_solution():
    rng = np.random.default_rng(6)
    for q in random_q(rng, 50):
        X_WT = ur5e.fk_dh(q) @ gripper_model.X_FT()
        q_ref = q + rng.normal(scale=0.05, size=6)
        weights = rng.uniform(0.5, 2.0, size=6)
        result = ik.solve_tool_pose(X_WT, q_ref, weights=weights)
        assert result.ok and result.reason == "" and not result.flipped
        assert_pose_close(ur5e.fk_dh(result.q) @ gripper_model.X_FT(), X_WT)
        np.testing.assert_allclose(result.q, q, atol=1e-7)  # not a +-2 pi twin: the nearest is q itself
        d = np.sqrt((((result.solutions - q_ref) ** 2) * weights).sum(axis=1))
        assert np.all(np.diff(d) >= 0)
        np.testing.assert_array_equal(result.q, result.solutions[0])
        # brute force over every branch and every 2 pi variant
        brute = ik.expand_within_limits(ik.ik_flange(ur5e.fk_dh(q), q6_singular=q_ref[5]))
        assert d[0] == pytest.approx(np.sqrt((((brute - q_ref) ** 2) * weights).sum(axis=1)).min())
        assert np.all(result.solutions >= ur5e.Q_LOWER) and np.all(result.solutions <= ur5e.Q_UPPER)


def test_solve_tool_pose_with_a_base_pose_and_no_solution_in_limits():
    q = np.array([0.5, -1.4, 1.3, -1.4, -1.6, 0.2])
    X_WB = np.eye(4)
    X_WB[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    X_WB[:3, 3] = [0.3, -0.2, 0.1]
    X_WT = X_WB @ ur5e.fk_dh(q) @ gripper_model.X_FT()
    result = ik.solve_tool_pose(X_WT, q, X_WB=X_WB)
    assert result.ok
    np.testing.assert_allclose(result.q, q, atol=1e-9)
    tight = ik.solve_tool_pose(X_WT, q, X_WB=X_WB, q_lower=q + 0.1, q_upper=q + 0.2)
    assert not tight.ok and tight.reason == "no solution within joint limits"


def test_solve_grasp_returns_the_flipped_twin_when_closer():
    q_ref = np.array([0.3, -1.2, 1.5, -1.9, -1.6, 0.5])
    depth = 0.02
    X_WG = ur5e.fk_dh(q_ref) @ gripper_model.X_FG(depth)  # the grasp the arm is at
    direct = ik.solve_grasp(X_WG, depth, q_ref)
    assert direct.ok and not direct.flipped
    np.testing.assert_allclose(direct.q, q_ref, atol=1e-9)
    # the same grasp with G's jaw axis reversed: its twin is the grasp above, reached at q_ref
    flipped = ik.solve_grasp(X_WG @ ik.X_G_FLIP, depth, q_ref)
    assert flipped.ok and flipped.flipped
    np.testing.assert_allclose(flipped.q, q_ref, atol=1e-9)
    # without the twin: wrist 3 turned by pi
    only = ik.solve_grasp(X_WG @ ik.X_G_FLIP, depth, q_ref, try_flipped=False)
    assert only.ok and not only.flipped
    assert abs(abs(only.q[5] - q_ref[5]) - np.pi) < 1e-6
    # the tool then sits at X_WG' @ inv(X_TG(depth))
    X_WT = ur5e.fk_dh(only.q) @ gripper_model.X_FT()
    assert_pose_close(X_WT @ gripper_model.X_TG(depth), X_WG @ ik.X_G_FLIP)


def test_solve_grasp_unreachable():
    X_WG = np.eye(4)
    X_WG[:3, 3] = [2.0, 0.0, 0.0]
    result = ik.solve_grasp(X_WG, 0.02, np.zeros(6))
    assert not result.ok and "unreachable" in result.reason


@pytest.fixture(scope="module")
def robot_plant():
    from pydrake.multibody.plant import MultibodyPlant

    from station.station import add_robot

    plant = MultibodyPlant(time_step=0.0)
    arm, _ = add_robot(plant)
    plant.Finalize()
    return plant, arm


def test_drake_model_agrees(robot_plant):
    plant, arm = robot_plant
    context = plant.CreateDefaultContext()
    tcp = plant.GetFrameByName(gripper_model.TCP_FRAME)
    rng = np.random.default_rng(7)
    checked = 0
    for q in random_q(rng, 4):
        X_WT = ur5e.fk_dh(q) @ gripper_model.X_FT()
        result = ik.solve_tool_pose(X_WT, np.zeros(6))
        assert result.ok
        for q_sol in result.solutions[:: max(1, len(result.solutions) // 6)]:
            plant.SetPositions(context, arm, q_sol)
            assert_pose_close(tcp.CalcPoseInWorld(context).GetAsMatrix4(), X_WT)
            checked += 1
    assert checked >= 20


def test_drake_fallback(robot_plant, monkeypatch):
    plant, arm = robot_plant
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.5, 0.4])
    X_WT = ur5e.fk_dh(q) @ gripper_model.X_FT()
    monkeypatch.setattr(ik, "_closed_form", lambda X_BF, q6: (np.empty((0, 6)), "numerical: forced"))
    without = ik.solve_tool_pose(X_WT, q + 0.05)
    assert not without.ok and "numerical" in without.reason and "no plant" in without.reason
    result = ik.solve_tool_pose(X_WT, q + 0.05, plant=plant)
    assert result.ok and result.method == "drake"
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, arm, result.q)
    assert_pose_close(plant.GetFrameByName(gripper_model.TCP_FRAME).CalcPoseInWorld(context).GetAsMatrix4(), X_WT)
