"""planning.ompl_planner on toy 6-D worlds with box obstacles in joint space (no Drake)."""

import numpy as np
import pytest

from planning.ompl_planner import (
    GOAL_IN_COLLISION,
    GOAL_OUT_OF_BOUNDS,
    INVALID_PATH,
    START_IN_COLLISION,
    START_OUT_OF_BOUNDS,
    STRAIGHT_LINE,
    TIMEOUT,
    PlannerConfig,
    available_planners,
    interpolate_path,
    plan,
)

LOWER = np.full(6, -np.pi)
UPPER = np.full(6, np.pi)
START = np.array([-1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
GOAL = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
STEP = 0.05


def box_valid(q) -> bool:
    """Free except the slab q[0] in (-0.3, 0.3) and q[1] in (-0.5, 0.5), which lies between START and GOAL."""
    return not (-0.3 < q[0] < 0.3 and -0.5 < q[1] < 0.5)


def make_edge_valid(is_valid, step=STEP):
    """Discretized edge check at `step` rad, as the collision module does with Drake."""

    def edge_valid(q1, q2) -> bool:
        q1, q2 = np.asarray(q1), np.asarray(q2)
        n = max(1, int(np.ceil(np.linalg.norm(q2 - q1) / step)))
        return all(is_valid(q1 + t * (q2 - q1)) for t in np.linspace(0.0, 1.0, n + 1))

    return edge_valid


box_edge_valid = make_edge_valid(box_valid)


def assert_valid_path(path, start, goal, is_valid):
    assert path.ndim == 2 and path.shape[1] == 6
    np.testing.assert_array_equal(path[0], start)
    np.testing.assert_array_equal(path[-1], goal)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= STEP + 1e-9
    assert all(is_valid(q) for q in path)
    # Not asserted: validity between the states. An edge checked at 0.05 rad steps can clip an obstacle's corner
    # between two samples (it does here, by up to ~0.01 rad); the collision module's padding has to cover that.


def test_available_planners():
    names = available_planners()
    assert names[0] == "RRTConnect"
    for name in ("RRT", "RRTstar", "BITstar", "PRM", "KPIECE1", "BKPIECE1", "LBKPIECE1", "InformedRRTstar", "FMT"):
        assert name in names


def test_plans_around_a_box_obstacle():
    assert not box_edge_valid(START, GOAL)  # the straight line is blocked
    result = plan(START, [GOAL], box_valid, box_edge_valid, LOWER, UPPER)
    assert result.ok, result.reason
    assert result.reason == ""
    assert result.planner == "RRTConnect"
    assert result.goal_index == 0
    assert len(result.path) > 2
    assert_valid_path(result.path, START, GOAL, box_valid)
    assert 0 < result.planning_time < 1.0 + 0.2 + 0.5


def test_goal_in_collision():
    result = plan(START, np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]), box_valid, box_edge_valid, LOWER, UPPER)
    assert not result.ok
    assert result.reason == GOAL_IN_COLLISION
    assert result.path.shape == (0, 6)
    assert result.goal_index == -1


def test_invalid_goals_are_dropped():
    inside = np.zeros(6)
    outside = np.full(6, 4.0)
    result = plan(START, [inside, outside, GOAL], box_valid, box_edge_valid, LOWER, UPPER)
    assert result.ok, result.reason
    assert result.goal_index == 2
    np.testing.assert_array_equal(result.path[-1], GOAL)


def test_goal_out_of_bounds():
    result = plan(START, [np.full(6, 4.0)], box_valid, box_edge_valid, LOWER, UPPER)
    assert not result.ok and result.reason == GOAL_OUT_OF_BOUNDS


def test_start_in_collision():
    result = plan(np.zeros(6), [GOAL], box_valid, box_edge_valid, LOWER, UPPER)
    assert not result.ok and result.reason == START_IN_COLLISION


def test_start_out_of_bounds():
    start = START.copy()
    start[3] = 3.5
    result = plan(start, [GOAL], box_valid, box_edge_valid, LOWER, UPPER)
    assert not result.ok and result.reason == START_OUT_OF_BOUNDS


def test_start_on_the_bound_is_accepted():
    start = START.copy()
    start[3] = np.pi + 1e-12  # rounding noise outside the bound is clipped, not rejected
    result = plan(start, [GOAL], box_valid, box_edge_valid, LOWER, UPPER)
    assert result.ok, result.reason
    assert result.path[0, 3] == np.pi


def test_enclosed_goal_times_out():
    """The goal is free but walled in by a shell of invalid states: no path exists."""

    def enclosed_valid(q):
        d = np.max(np.abs(np.asarray(q) - GOAL))
        return box_valid(q) and not (0.2 < d < 0.4)

    config = PlannerConfig(time_limit=0.3)
    result = plan(START, [GOAL], enclosed_valid, make_edge_valid(enclosed_valid), LOWER, UPPER, config)
    assert not result.ok
    assert result.reason == TIMEOUT
    assert config.time_limit <= result.planning_time < config.time_limit + 0.5


def test_straight_line_shortcut():
    goal = np.array([-1.0, 0.5, 0.2, -0.3, 0.1, 0.0])
    calls = []

    def counting_valid(q):
        calls.append(1)
        return box_valid(q)

    result = plan(START, [goal], counting_valid, box_edge_valid, LOWER, UPPER)
    assert result.ok
    assert result.planner == STRAIGHT_LINE
    assert result.path.shape == (2, 6)
    np.testing.assert_array_equal(result.path, np.stack([START, goal]))
    assert len(calls) == 2  # start and goal only: OMPL never ran
    assert result.planning_time < 0.05


def test_straight_line_picks_the_nearest_free_goal():
    far = np.array([-1.0, 2.0, 0.0, 0.0, 0.0, 0.0])
    near = np.array([-1.0, 0.3, 0.0, 0.0, 0.0, 0.0])
    result = plan(START, [GOAL, far, near], box_valid, box_edge_valid, LOWER, UPPER)
    assert result.ok and result.planner == STRAIGHT_LINE
    assert result.goal_index == 2


@pytest.mark.parametrize("name", ["RRTConnect", "RRT", "KPIECE1", "LBKPIECE1", "BITstar"])
def test_planners_by_name(name):
    config = PlannerConfig(planner=name, time_limit=0.3)
    result = plan(START, [GOAL], box_valid, box_edge_valid, LOWER, UPPER, config)
    assert result.ok, result.reason
    assert result.planner == name
    assert_valid_path(result.path, START, GOAL, box_valid)


def test_range_and_no_simplification():
    config = PlannerConfig(range=0.3, simplify=False)
    result = plan(START, [GOAL], box_valid, box_edge_valid, LOWER, UPPER, config)
    assert result.ok, result.reason
    assert_valid_path(result.path, START, GOAL, box_valid)


def test_unknown_planner_lists_the_valid_names():
    with pytest.raises(ValueError) as error:
        PlannerConfig(planner="RRTConect")
    for name in available_planners():
        assert name in str(error.value)


def test_bad_config_values():
    with pytest.raises(ValueError, match="time_limit"):
        PlannerConfig(time_limit=0.0)
    with pytest.raises(ValueError, match="range"):
        PlannerConfig(planner="PRM", range=0.5)  # PRM has no range
    with pytest.raises(ValueError, match="seed"):
        PlannerConfig(seed=-1)
    with pytest.raises(ValueError, match="interpolate_step"):
        PlannerConfig(interpolate_step=0.0)
    config = PlannerConfig()
    config.planner = "nope"  # as a YAML loader would, after construction
    with pytest.raises(ValueError, match="unknown planner"):
        plan(START, [GOAL], box_valid, box_edge_valid, LOWER, UPPER, config)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="q_start"):
        plan(START[:5], [GOAL], box_valid, box_edge_valid, LOWER, UPPER)
    with pytest.raises(ValueError, match="q_goals"):
        plan(START, np.zeros((0, 6)), box_valid, box_edge_valid, LOWER, UPPER)
    with pytest.raises(ValueError, match="q_goals"):
        plan(START, [np.full(6, np.nan)], box_valid, box_edge_valid, LOWER, UPPER)
    with pytest.raises(ValueError, match="bounds"):
        plan(START, [GOAL], box_valid, box_edge_valid, UPPER, LOWER)


def test_same_seed_same_path():
    """OMPL 2.0.1's RNG.setSeed reseeds the generator of all later RNGs, so RRTConnect is deterministic."""
    configs = [PlannerConfig(seed=s) for s in (7, 7, 8)]
    paths = [plan(START, [GOAL], box_valid, box_edge_valid, LOWER, UPPER, c).path for c in configs]
    np.testing.assert_array_equal(paths[0], paths[1])
    assert paths[0].shape != paths[2].shape or not np.allclose(paths[0], paths[2])


def test_final_edge_check_catches_an_invalid_path():
    """An edge check that fails only on the last edge of the final re-check gives "invalid path"."""
    config = PlannerConfig(seed=3)
    calls = []

    def counting_edge_valid(q1, q2):
        calls.append(1)
        return box_edge_valid(q1, q2)

    assert plan(START, [GOAL], box_valid, counting_edge_valid, LOWER, UPPER, config).ok
    total = len(calls)  # deterministic for a seed: the same run makes the same calls
    calls.clear()

    def failing_last_edge_valid(q1, q2):
        calls.append(1)
        return len(calls) < total and box_edge_valid(q1, q2)

    result = plan(START, [GOAL], box_valid, failing_last_edge_valid, LOWER, UPPER, config)
    assert not result.ok and result.reason == INVALID_PATH


def test_callback_errors_propagate_out_of_ompl():
    """An exception inside a callback that OMPL calls (not only the checks plan makes itself) reaches the caller."""

    def edge_valid_broken_in_ompl(q1, q2):
        if np.array_equal(q1, START) and np.array_equal(q2, GOAL):
            return False  # the straight-line test, before OMPL
        raise RuntimeError("edge checker broke")

    with pytest.raises(RuntimeError, match="edge checker broke"):
        plan(START, [GOAL], box_valid, edge_valid_broken_in_ompl, LOWER, UPPER)

    def is_valid_broken_in_ompl(q):
        if np.array_equal(q, START) or np.array_equal(q, GOAL):
            return True
        raise RuntimeError("state checker broke")

    with pytest.raises(RuntimeError, match="state checker broke"):
        plan(START, [GOAL], is_valid_broken_in_ompl, box_edge_valid, LOWER, UPPER)


def test_interpolate_path():
    path = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.0], [0.1, 0.23]])
    dense = interpolate_path(path, 0.05)
    np.testing.assert_array_equal(dense[0], path[0])
    np.testing.assert_array_equal(dense[-1], path[-1])
    assert np.linalg.norm(np.diff(dense, axis=0), axis=1).max() <= 0.05 + 1e-12
    assert len(dense) == 1 + 2 + 1 + 5  # 0.1 -> 2 steps, the duplicate -> 1, 0.23 -> 5
    for vertex in path:
        assert np.any(np.all(dense == vertex, axis=1))
