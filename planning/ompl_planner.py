"""Joint-space motion planning with OMPL (the `ompl` 2.x nanobind bindings).

`plan(...)` is a plain function over plain callables, independent of Drake: the collision module supplies
`is_valid(q) -> bool` and `edge_valid(q1, q2) -> bool` (Drake's `SceneGraphCollisionChecker`, edge step 0.05
rad), the tests supply toy obstacles. OMPL types never leave this module: inputs and outputs are numpy arrays
and dataclasses.

What `plan` does, in order:

1. checks the inputs (shapes, finite values) and raises `ValueError` on bad ones;
2. rejects a start outside the joint bounds or in collision, drops goals outside the bounds or in collision;
3. tries the straight line from the start to each remaining goal, nearest first (`edge_valid`); the first free
   one is returned as a 2-point path without calling OMPL (`planner == "straight_line"`);
4. otherwise runs the chosen OMPL geometric planner on a `RealVectorStateSpace` bounded by the joint limits, with
   `is_valid` as the state validity checker, a `MotionValidator` subclass calling `edge_valid`, and every valid
   goal in one `GoalStates`;
5. simplifies the solution (`PathSimplifier.simplify(path, simplify_time)`), re-checks every edge of the result
   with `edge_valid`, and interpolates it so that consecutive states are at most `interpolate_step` apart
   (Euclidean norm in joint space, so no joint moves more than that either).

Notes on these bindings (ompl 2.0.1), measured:

- The bindings expose only `MotionValidator.checkMotion(s1, s2)`. Planners that call the overload with a
  `lastValid` output (KPIECE1, BKPIECE1, LBKPIECE1, ...) reach the Python override too, but `lastValid` is not
  filled in, so a failed motion counts as 0 % valid: correct (no unchecked motion is ever accepted), only less
  greedy than OMPL's discrete validator for those planners.
- Exceptions raised inside `is_valid` / `edge_valid` propagate out of `solve` and out of `plan`.
- Determinism: `ompl.util.RNG.setSeed` reseeds OMPL's global seed generator; every RNG created afterwards (the
  state samplers, the planner's and the simplifier's RNGs, all created anew by each `plan` call) gets a seed drawn
  from it. So the same `seed` gives the same path, in one process and across processes, for planners that stop
  on their first solution (RRTConnect, RRT, KPIECE1, BKPIECE1, LBKPIECE1, FMT, BFMT), as long as the planner and
  the simplifier finish before their time limits. Not deterministic: anytime planners that use the whole time
  limit (RRTstar, InformedRRTstar, SORRTstar, BITstar, AORRTC, PRMstar: the result depends on how many iterations
  fit in the time), PRM (it grows its roadmap in a second thread), and any run cut short by `time_limit` or
  `simplify_time` (slow collision checks). OMPL rejects seed 0, so OMPL's seed is `seed + 1`. The seed generator
  is process-global: do not plan from several threads at once.
"""

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

# OMPL geometric planners offered by name. Names missing from a given build of the bindings are left out.
_PLANNER_NAMES = (
    "RRTConnect",
    "RRT",
    "RRTstar",
    "InformedRRTstar",
    "SORRTstar",
    "BITstar",
    "AORRTC",
    "PRM",
    "PRMstar",
    "FMT",
    "BFMT",
    "KPIECE1",
    "BKPIECE1",
    "LBKPIECE1",
)
_PLANNERS = {name: getattr(og, name) for name in _PLANNER_NAMES if hasattr(og, name)}

# Result reasons (PlanResult.reason); "" on success.
START_OUT_OF_BOUNDS = "start out of bounds"
START_IN_COLLISION = "start in collision"
GOAL_OUT_OF_BOUNDS = "goal out of bounds"
GOAL_IN_COLLISION = "goal in collision"
TIMEOUT = "timeout"
INVALID_PATH = "invalid path"
STRAIGHT_LINE = "straight_line"

# Joint values within this distance (rad) outside the bounds are clipped onto them rather than rejected.
_BOUNDS_TOLERANCE = 1e-9
_MAX_SEED = 2**31 - 2


def available_planners() -> list[str]:
    """Names accepted by `PlannerConfig.planner`, in a fixed order (RRTConnect first)."""
    return list(_PLANNERS)


@dataclass
class PlannerConfig:
    """Settings of `plan`.

    planner: an OMPL geometric planner by name, one of `available_planners()`.
    time_limit: seconds given to OMPL's `solve` (the straight-line test, the simplification and the final edge
        checks come on top).
    simplify: whether to run OMPL's `PathSimplifier` on the solution.
    simplify_time: seconds given to `PathSimplifier.simplify` (at least one pass runs regardless).
    range: the planner's maximum extension length in rad (`setRange`); 0 keeps OMPL's default (a fraction of
        the space's extent). Only for planners that have a range (the RRT and KPIECE families, AORRTC).
    seed: seed for OMPL's random numbers (see the module docstring for what is deterministic).
    interpolate_step: the returned path has consecutive states at most this far apart (rad, Euclidean).
    """

    planner: str = "RRTConnect"
    time_limit: float = 1.0
    simplify: bool = True
    simplify_time: float = 0.2
    range: float = 0.0
    seed: int = 0
    interpolate_step: float = 0.05
    # Try the direct joint-space move before calling OMPL (off: always plan, e.g. to benchmark a planner).
    straight_line_first: bool = True

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming the bad field. `plan` calls it again, since a YAML loader sets fields after
        construction."""
        if self.planner not in _PLANNERS:
            raise ValueError(
                f"PlannerConfig.planner: unknown planner {self.planner!r}; valid names: {', '.join(_PLANNERS)}"
            )
        if not (math.isfinite(self.time_limit) and self.time_limit > 0):
            raise ValueError(f"PlannerConfig.time_limit must be a positive number of seconds, got {self.time_limit}")
        if not (math.isfinite(self.simplify_time) and self.simplify_time >= 0):
            raise ValueError(f"PlannerConfig.simplify_time must be >= 0 seconds, got {self.simplify_time}")
        if not (math.isfinite(self.range) and self.range >= 0):
            raise ValueError(f"PlannerConfig.range must be >= 0 (0 = OMPL default), got {self.range}")
        if self.range > 0 and not hasattr(_PLANNERS[self.planner], "setRange"):
            raise ValueError(f"PlannerConfig.range: planner {self.planner} has no range parameter; use 0")
        if not (isinstance(self.seed, int) and 0 <= self.seed <= _MAX_SEED):
            raise ValueError(f"PlannerConfig.seed must be an integer in [0, {_MAX_SEED}], got {self.seed!r}")
        if not (math.isfinite(self.interpolate_step) and self.interpolate_step > 0):
            raise ValueError(f"PlannerConfig.interpolate_step must be > 0 rad, got {self.interpolate_step}")


@dataclass
class PlanResult:
    """Outcome of `plan`.

    ok: a collision-free path was found.
    path: (n, dof) joint positions, rad; the start first and the reached goal last, consecutive states at most
        `interpolate_step` apart (a straight-line result is its two endpoints). Shape (0, dof) when not ok.
    reason: "" when ok; otherwise "start out of bounds", "start in collision", "goal out of bounds" (every goal),
        "goal in collision" (every goal out of bounds or in collision, at least one in collision), "timeout" (no
        exact solution within the time limit), "invalid path" (the re-check of the result failed) or
        "planner failed: <OMPL status>".
    planning_time: wall-clock seconds spent in `plan`.
    goal_index: row of `q_goals` that the path reaches; -1 when not ok.
    planner: "straight_line" when the direct move was free, else the OMPL planner's name.
    """

    ok: bool
    path: np.ndarray
    reason: str
    planning_time: float
    goal_index: int
    planner: str


class _EdgeValidator(ob.MotionValidator):
    """OMPL motion validator delegating to a Python `edge_valid(q1, q2)`."""

    def __init__(self, si: ob.SpaceInformation, edge_valid: Callable[[np.ndarray, np.ndarray], bool], dof: int):
        super().__init__(si)
        self._edge_valid = edge_valid
        self._dof = dof

    def checkMotion(self, s1, s2) -> bool:
        return bool(self._edge_valid(_to_numpy(s1, self._dof), _to_numpy(s2, self._dof)))


def _to_numpy(state, dof: int) -> np.ndarray:
    return np.array([state[i] for i in range(dof)], dtype=float)


def _to_state(space: ob.RealVectorStateSpace, q: np.ndarray):
    state = space.allocState()
    for i, value in enumerate(q):
        state[i] = float(value)
    return state


def _in_bounds(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    return bool(np.all(q >= lower - _BOUNDS_TOLERANCE) and np.all(q <= upper + _BOUNDS_TOLERANCE))


def interpolate_path(path: np.ndarray, step: float) -> np.ndarray:
    """Inserts states along each segment of `path` (n, dof) so that consecutive states are at most `step` apart
    (Euclidean). The original vertices are kept exactly."""
    path = np.asarray(path, dtype=float)
    if len(path) < 2:
        return path.copy()
    pieces = []
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, math.ceil(np.linalg.norm(b - a) / step - 1e-12))
        t = np.arange(n)[:, None] / n
        pieces.append(a + t * (b - a))
    pieces.append(path[-1:])
    return np.concatenate(pieces)


def _failure(reason: str, dof: int, t0: float, planner: str) -> PlanResult:
    return PlanResult(
        ok=False,
        path=np.zeros((0, dof)),
        reason=reason,
        planning_time=time.perf_counter() - t0,
        goal_index=-1,
        planner=planner,
    )


def _check_inputs(q_start, q_goals, lower, upper) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    if lower.ndim != 1 or lower.shape != upper.shape or lower.size == 0:
        raise ValueError(f"lower and upper must be 1-D of the same length, got {lower.shape} and {upper.shape}")
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(lower < upper)):
        raise ValueError(f"joint bounds must be finite with lower < upper, got lower={lower}, upper={upper}")
    dof = lower.size
    q_start = np.asarray(q_start, dtype=float)
    if q_start.shape != (dof,) or not np.all(np.isfinite(q_start)):
        raise ValueError(f"q_start must be a finite array of shape ({dof},), got {q_start!r}")
    q_goals = np.asarray(q_goals, dtype=float)
    if q_goals.ndim == 1:
        q_goals = q_goals[None, :]
    if q_goals.ndim != 2 or q_goals.shape[1] != dof or q_goals.shape[0] == 0 or not np.all(np.isfinite(q_goals)):
        raise ValueError(f"q_goals must be a finite array of shape (m >= 1, {dof}), got shape {q_goals.shape}")
    return q_start, q_goals, lower, upper


def plan(
    q_start: np.ndarray,
    q_goals: np.ndarray | Sequence[np.ndarray],
    is_valid: Callable[[np.ndarray], bool],
    edge_valid: Callable[[np.ndarray, np.ndarray], bool],
    lower: np.ndarray,
    upper: np.ndarray,
    config: PlannerConfig | None = None,
) -> PlanResult:
    """Plans a collision-free joint-space path from `q_start` to any of `q_goals`.

    q_start: (dof,) rad. q_goals: (m, dof) rad, or a list of (dof,) arrays, or one (dof,) array.
    is_valid(q): True when configuration q (dof,) is collision free.
    edge_valid(q1, q2): True when the straight joint-space segment q1 -> q2 is collision free (endpoints
        included).
    lower, upper: (dof,) joint bounds, rad; values within 1e-9 outside them are clipped onto them.
    config: `PlannerConfig()` when None.

    Bad inputs (shapes, NaN, bounds, config) raise ValueError; planning failures come back as `ok=False` with a
    reason. See the module docstring for the steps and for what is deterministic.
    """
    t0 = time.perf_counter()
    config = PlannerConfig() if config is None else config
    config.validate()
    q_start, q_goals, lower, upper = _check_inputs(q_start, q_goals, lower, upper)
    dof = lower.size

    if not _in_bounds(q_start, lower, upper):
        return _failure(START_OUT_OF_BOUNDS, dof, t0, config.planner)
    q_start = np.clip(q_start, lower, upper)
    if not is_valid(q_start):
        return _failure(START_IN_COLLISION, dof, t0, config.planner)

    in_bounds = [i for i in range(len(q_goals)) if _in_bounds(q_goals[i], lower, upper)]
    if not in_bounds:
        return _failure(GOAL_OUT_OF_BOUNDS, dof, t0, config.planner)
    goals = {i: np.clip(q_goals[i], lower, upper) for i in in_bounds}
    goals = {i: q for i, q in goals.items() if is_valid(q)}
    if not goals:
        return _failure(GOAL_IN_COLLISION, dof, t0, config.planner)

    # The direct move, nearest goal first: most moves between free configurations need no planner at all.
    for i in sorted(goals, key=lambda i: float(np.linalg.norm(goals[i] - q_start))):
        if config.straight_line_first and edge_valid(q_start, goals[i]):
            return PlanResult(
                ok=True,
                path=np.stack([q_start, goals[i]]),
                reason="",
                planning_time=time.perf_counter() - t0,
                goal_index=i,
                planner=STRAIGHT_LINE,
            )

    vertices = _solve_with_ompl(q_start, goals, is_valid, edge_valid, lower, upper, config)
    if isinstance(vertices, str):
        return _failure(vertices, dof, t0, config.planner)

    # Snap the ends onto the exact start and goal (OMPL copies them; this only removes any doubt), then re-check.
    goal_index = min(goals, key=lambda i: float(np.linalg.norm(goals[i] - vertices[-1])))
    if np.linalg.norm(goals[goal_index] - vertices[-1]) > 1e-6 or np.linalg.norm(vertices[0] - q_start) > 1e-6:
        return _failure(INVALID_PATH, dof, t0, config.planner)
    vertices[0] = q_start
    vertices[-1] = goals[goal_index]
    for a, b in zip(vertices[:-1], vertices[1:], strict=True):
        if not edge_valid(a, b):
            return _failure(INVALID_PATH, dof, t0, config.planner)

    return PlanResult(
        ok=True,
        path=interpolate_path(vertices, config.interpolate_step),
        reason="",
        planning_time=time.perf_counter() - t0,
        goal_index=goal_index,
        planner=config.planner,
    )


def _solve_with_ompl(
    q_start: np.ndarray,
    goals: dict[int, np.ndarray],
    is_valid: Callable[[np.ndarray], bool],
    edge_valid: Callable[[np.ndarray, np.ndarray], bool],
    lower: np.ndarray,
    upper: np.ndarray,
    config: PlannerConfig,
) -> np.ndarray | str:
    """Runs OMPL; returns the (simplified) solution's vertices (k, dof), or a failure reason."""
    dof = lower.size
    previous_level = ou.getLogLevel()
    try:
        # setSeed logs an error when OMPL has already made random numbers in this process; the reseeding still
        # takes effect for every RNG created from now on, which is all that this function uses.
        ou.setLogLevel(ou.LOG_NONE)
        ou.RNG.setSeed(config.seed + 1)
        ou.setLogLevel(ou.LOG_WARN)

        space = ob.RealVectorStateSpace(dof)
        bounds = ob.RealVectorBounds(dof)
        for j in range(dof):
            bounds.setLow(j, float(lower[j]))
            bounds.setHigh(j, float(upper[j]))
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)
        si.setStateValidityChecker(lambda state: bool(is_valid(_to_numpy(state, dof))))
        motion_validator = _EdgeValidator(si, edge_valid, dof)
        si.setMotionValidator(motion_validator)
        si.setup()

        pdef = ob.ProblemDefinition(si)
        pdef.addStartState(_to_state(space, q_start))
        goal_states = ob.GoalStates(si)
        for q in goals.values():
            goal_states.addState(_to_state(space, q))
        pdef.setGoal(goal_states)

        planner = _PLANNERS[config.planner](si)
        if config.range > 0:
            planner.setRange(config.range)
        planner.setProblemDefinition(pdef)
        planner.setup()
        status = planner.solve(config.time_limit)
        status_type = status.getStatus()
        if status_type != ob.PlannerStatus.PlannerStatusType.EXACT_SOLUTION or not pdef.hasExactSolution():
            if status_type in (
                ob.PlannerStatus.PlannerStatusType.TIMEOUT,
                ob.PlannerStatus.PlannerStatusType.APPROXIMATE_SOLUTION,
            ):
                return TIMEOUT
            return f"planner failed: {status.asString()}"

        path = pdef.getSolutionPath()
        if config.simplify:
            og.PathSimplifier(si, goal_states).simplify(path, config.simplify_time)
        return np.array([_to_numpy(s, dof) for s in path.getStates()])
    finally:
        ou.setLogLevel(previous_level)
