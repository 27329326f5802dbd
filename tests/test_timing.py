"""planning.timing: TOPPRA retiming checked on the returned Drake trajectory itself."""

import numpy as np
import pytest
import toppra
import toppra.algorithm
import toppra.constraint
from pydrake.common.yaml import yaml_load_typed

from planning.timing import TimingConfig, _evaluate_const_accel, _geometric_path, hold, retime
from station.ur5e import A_MAX, V_MAX

TOLERANCE = 1e-3


def random_path(seed: int, n: int = 10) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.uniform(-0.5, 0.5, (n, 6)), axis=0)


def sample(trajectory, rate: float = 20000.0):
    """Times, positions, velocities, accelerations at `rate` Hz plus just before/after every break."""
    breaks = np.asarray(trajectory.get_segment_times())
    eps = 1e-9
    t = np.concatenate([
        np.linspace(trajectory.start_time(), trajectory.end_time(), int(trajectory.end_time() * rate) + 2),
        np.clip(breaks - eps, breaks[0], breaks[-1]),
        np.clip(breaks + eps, breaks[0], breaks[-1]),
    ])
    t.sort()
    q = trajectory.vector_values(t).T
    v = trajectory.derivative(1).vector_values(t).T
    a = trajectory.derivative(2).vector_values(t).T
    return t, q, v, a


def assert_within_limits(trajectory, speed_factor):
    _, _, v, a = sample(trajectory)
    assert np.max(np.abs(v) / (speed_factor * V_MAX)) <= 1 + TOLERANCE
    assert np.max(np.abs(a) / (speed_factor * A_MAX)) <= 1 + TOLERANCE


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_multi_waypoint_path_respects_limits(seed):
    path = random_path(seed)
    result = retime(path, TimingConfig(speed_factor=0.5))
    assert result.ok, result.reason
    traj = result.trajectory
    assert traj.start_time() == 0.0
    assert traj.end_time() == pytest.approx(result.duration)
    assert_within_limits(traj, 0.5)

    # At rest at both ends, exactly through the first and last waypoints.
    assert np.max(np.abs(traj.EvalDerivative(0.0, 1))) < 1e-6
    assert np.max(np.abs(traj.EvalDerivative(traj.end_time(), 1))) < 1e-6
    np.testing.assert_array_equal(traj.value(0.0).ravel(), path[0])
    np.testing.assert_allclose(traj.value(traj.end_time()).ravel(), path[-1], rtol=0, atol=1e-12)

    # Through (near) every intermediate waypoint too: the spline interpolates them.
    _, q, v, _ = sample(traj)
    for waypoint in path:
        assert np.min(np.linalg.norm(q - waypoint, axis=1)) < 1e-3

    # The reported ratios are the maxima of the trajectory, and one of them is (nearly) saturated:
    # time-optimal, not merely feasible.
    _, _, v, a = sample(traj)
    assert result.max_velocity_ratio == pytest.approx(np.max(np.abs(v) / (0.5 * V_MAX)), abs=1e-4)
    assert result.max_acceleration_ratio == pytest.approx(np.max(np.abs(a) / (0.5 * A_MAX)), abs=1e-4)
    assert max(result.max_velocity_ratio, result.max_acceleration_ratio) > 0.99


def test_duration_shrinks_as_speed_factor_grows():
    path = random_path(3)
    durations = []
    for speed_factor in (0.25, 0.5, 1.0):
        result = retime(path, TimingConfig(speed_factor=speed_factor))
        assert result.ok, result.reason
        assert_within_limits(result.trajectory, speed_factor)
        durations.append(result.duration)
    assert durations[0] > durations[1] > durations[2] > 0


def test_straight_two_point_move_stays_on_the_line():
    q0, q1 = np.zeros(6), np.array([1.0, -0.5, 0.3, 0.0, 0.2, -1.0])
    result = retime(np.stack([q0, q1]))
    assert result.ok, result.reason
    _, q, _, _ = sample(result.trajectory, rate=2000.0)
    direction = (q1 - q0) / np.linalg.norm(q1 - q0)
    offsets = q - q0
    off_line = offsets - np.outer(offsets @ direction, direction)
    assert np.max(np.linalg.norm(off_line, axis=1)) < 1e-9
    # The slowest joint bound: a 2-point move at 0.5 x limits takes at least the bang-bang time of the longest joint.
    j = np.argmax(np.abs(q1 - q0))
    dist, v, a = abs(q1[j] - q0[j]), 0.5 * V_MAX[j], 0.5 * A_MAX[j]
    lower_bound = 2 * np.sqrt(dist / a) if dist < v**2 / a else dist / v + v / a
    assert result.duration >= lower_bound * (1 - 1e-3)
    assert result.duration < 1.2 * lower_bound


def test_single_point_gives_a_zero_length_hold():
    q = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    for path in (q[None, :], np.stack([q, q, q])):
        result = retime(path)
        assert result.ok
        assert result.duration == 0.0
        assert result.trajectory.end_time() <= 1e-6
        np.testing.assert_array_equal(result.trajectory.value(0.0).ravel(), q)
        np.testing.assert_array_equal(result.trajectory.EvalDerivative(0.0, 1).ravel(), np.zeros(6))


def test_duplicate_waypoints_are_ignored():
    path = random_path(4, n=5)
    doubled = np.repeat(path, 2, axis=0)
    a, b = retime(path), retime(doubled)
    assert a.ok and b.ok
    assert b.duration == pytest.approx(a.duration, rel=1e-9)


def test_zero_velocity_limit_is_infeasible():
    path = random_path(5, n=4)
    v_max = V_MAX.copy()
    v_max[2] = 0.0
    result = retime(path, TimingConfig(v_max=v_max.tolist()))
    assert not result.ok
    assert result.trajectory is None
    assert result.reason.startswith("infeasible")
    assert "joint(s) [2]" in result.reason

    # A locked joint that the path does not move is no obstacle.
    path[:, 2] = 0.7
    result = retime(path, TimingConfig(v_max=v_max.tolist()))
    assert result.ok, result.reason
    assert np.max(np.abs(sample(result.trajectory)[2][:, 2])) == 0.0


def test_retry_lands_on_the_limits_with_zero_tolerance():
    """toppra overshoots between grid points; the retry scales the limits so that even tolerance 0 passes."""
    result = retime(random_path(0), TimingConfig(check_tolerance=0.0))
    assert result.ok, result.reason
    assert max(result.max_velocity_ratio, result.max_acceleration_ratio) <= 1.0


def test_persistent_violation_fails_with_its_size(monkeypatch):
    """A violation that the retry cannot remove (simulated: every ratio measured 0.5 too high) is a typed failure."""
    import planning.timing as timing

    real = timing._ratio
    monkeypatch.setattr(timing, "_ratio", lambda measured, limit: real(measured, limit) + 0.5)
    result = retime(random_path(0))
    assert not result.ok
    assert result.trajectory is None
    worst = max(result.max_velocity_ratio, result.max_acceleration_ratio)
    assert worst > 1.1
    assert result.reason.startswith(f"limits violated by {100 * (worst - 1):.3g} %")


def test_planned_path_retimes():
    from planning.ompl_planner import plan

    def valid(q):
        return not (-0.3 < q[0] < 0.3 and -0.5 < q[1] < 0.5)

    def edge_valid(q1, q2):
        n = max(1, int(np.ceil(np.linalg.norm(q2 - q1) / 0.05)))
        return all(valid(q1 + t * (q2 - q1)) for t in np.linspace(0, 1, n + 1))

    start, goal = np.array([-1.0, 0, 0, 0, 0, 0]), np.array([1.0, 0, 0, 0, 0, 0])
    planned = plan(start, [goal], valid, edge_valid, np.full(6, -np.pi), np.full(6, np.pi))
    assert planned.ok
    result = retime(planned.path)
    assert result.ok, result.reason
    assert_within_limits(result.trajectory, 0.5)
    np.testing.assert_allclose(result.trajectory.value(result.duration).ravel(), goal, atol=1e-12)


def test_vectorized_evaluation_matches_toppra():
    path_q = random_path(6)
    config = TimingConfig()
    path, gridpoints = _geometric_path(path_q, config)
    v, a = 0.5 * V_MAX, 0.5 * A_MAX
    instance = toppra.algorithm.TOPPRA(
        [
            toppra.constraint.JointVelocityConstraint(np.stack([-v, v], axis=1)),
            toppra.constraint.JointAccelerationConstraint(np.stack([-a, a], axis=1)),
        ],
        path,
        gridpoints=gridpoints,
        parametrizer="ParametrizeConstAccel",
    )
    result = instance.compute_trajectory(0.0, 0.0)
    grid_s, grid_sd = instance.problem_data.gridpoints, instance.problem_data.sd_vec
    grid_t = np.concatenate([[0.0], np.cumsum(2.0 * np.diff(grid_s) / (grid_sd[:-1] + grid_sd[1:]))])
    assert grid_t[-1] == pytest.approx(result.duration, rel=1e-12)
    t = np.random.default_rng(0).uniform(0, result.duration, 200)
    ours = _evaluate_const_accel(path, grid_s, grid_sd, grid_t, t)
    for order in range(3):
        np.testing.assert_allclose(ours[order], result(t, order), rtol=1e-9, atol=1e-9)


def test_hold():
    q = np.arange(6.0)
    traj = hold(q, 2.0)
    assert traj.start_time() == 0.0 and traj.end_time() == 2.0
    for t in (0.0, 1.3, 2.0):
        np.testing.assert_array_equal(traj.value(t).ravel(), q)
        np.testing.assert_array_equal(traj.EvalDerivative(t, 1).ravel(), np.zeros(6))
    assert hold(q, 0.0).end_time() <= 1e-6
    with pytest.raises(ValueError):
        hold(q, -1.0)
    with pytest.raises(ValueError):
        hold(np.array([np.nan]), 1.0)


def test_config_validation_and_yaml():
    with pytest.raises(ValueError, match="speed_factor"):
        TimingConfig(speed_factor=0.0)
    with pytest.raises(ValueError, match="speed_factor"):
        TimingConfig(speed_factor=1.5)
    with pytest.raises(ValueError, match="v_max"):
        TimingConfig(v_max=[-1.0] * 6)
    with pytest.raises(ValueError, match="same length"):
        TimingConfig(a_max=[1.0] * 5)
    config = yaml_load_typed(schema=TimingConfig, data="speed_factor: 0.8\ncheck_tolerance: 0.002\n")
    assert config.speed_factor == 0.8 and config.v_max == V_MAX.tolist()
    config = yaml_load_typed(schema=TimingConfig, data="speed_factor: 2.0\n")
    with pytest.raises(ValueError, match="speed_factor"):  # the loader skips __post_init__; retime checks again
        retime(random_path(0), config)


def test_bad_path_raises():
    with pytest.raises(ValueError, match="path"):
        retime(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="path"):
        retime(np.zeros((0, 6)))
    with pytest.raises(ValueError, match="path"):
        retime(np.full((2, 6), np.nan))
