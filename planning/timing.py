"""Time-optimal retiming of a joint-space path with TOPPRA (the `toppra` package), returned as a Drake trajectory.

`retime(path)` fits toppra's `SplineInterpolator` through the waypoints (parameter: cumulative chord length,
clamped ends, so the geometric path itself starts and ends with zero slope), computes the time-optimal
parametrization under the joint velocity and acceleration limits (`algorithm.TOPPRA` with
`parametrizer="ParametrizeConstAccel"`, starting and ending at rest), and converts it to a Drake
`PiecewisePolynomial.CubicHermite` through toppra's positions and velocities at every toppra grid time (where its
acceleration jumps) and at `sample_rate` in between, with exactly zero velocity at both ends.

The limits are checked on the Drake trajectory itself, exactly: a cubic Hermite segment has a linear acceleration
(extremes at the segment ends) and a quadratic velocity (extremes at the ends or where the acceleration crosses
zero), so every extreme is evaluated, not a sample of them.

toppra enforces its constraints at grid points only and overshoots between them (by tens of per cent on planner
paths with its default grid, docs/decisions.md); `retime` adds the waypoints to the grid (the spline's third
derivative jumps there) and uses a 10x finer `gridpt_max_err_threshold` (1e-4), which brings the worst overshoot
down to about 1 %. When the result still exceeds a limit by more than `check_tolerance`, `retime`
retries once with the limits scaled down by the measured ratio: velocity limits by k and acceleration limits by
k^2, k = max(velocity ratio, sqrt(acceleration ratio)) (1 + check_tolerance / 2). It does so by slowing the
trajectory down uniformly by k (knot times x k, velocities / k), which is what toppra's discretized problem
yields for the scaled limits, rather than by running toppra again: toppra's overshoot is not scale-invariant (it
moves with the discretization), so a rerun can miss the limits again, while the slowed-down Hermite meets them by
construction (typical k: 1.0002 to 1.005, i.e. that much longer than toppra's duration). The check runs again on
the result; a failure (possible only with non-finite values) is reported with the violation as its reason.

The spline through the waypoints is not the polyline between them: it rounds the corners. A dense path (the
planner's output at 0.05 rad) keeps that deviation small (about 0.004 rad at the corners of a planned path around
a box); callers that need a guarantee re-check the trajectory's samples for collisions or pad the geometry.
"""

import math
from dataclasses import dataclass, field

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint
from pydrake.trajectories import PiecewisePolynomial
from toppra.exceptions import ToppraError
from toppra.interpolator import propose_gridpoints

from station.ur5e import A_MAX, V_MAX

# Consecutive waypoints closer than this (rad, Euclidean) are duplicates.
_DUPLICATE_TOLERANCE = 1e-9
# Length of the "zero-duration" hold: Drake trajectories need strictly increasing breaks.
_ZERO_HOLD_DURATION = 1e-9
# Extra slow-down on a retry, as a fraction of check_tolerance (so the retry lands strictly inside the bound).
_RETRY_MARGIN = 0.5


@dataclass
class TimingConfig:
    """Settings of `retime`.

    speed_factor: fraction of `v_max` and `a_max` actually used, in (0, 1].
    v_max: per-joint velocity limits, rad/s (default: the UR5e's).
    a_max: per-joint acceleration limits, rad/s^2 (default: the UR5e's). A zero limit locks a joint: a path that
        moves that joint is infeasible.
    gridpt_min_nb_points, gridpt_max_err_threshold: toppra's grid (`propose_gridpoints`; toppra's defaults are 100
        and 1e-3, the finer 1e-4 here keeps the overshoot between grid points small, see the module docstring);
        the waypoints are always added to the grid.
    check_tolerance: allowed relative excess over a limit in the result.
    sample_rate: Hz, knots of the Drake trajectory between toppra's grid times.
    """

    speed_factor: float = 0.5
    v_max: list[float] = field(default_factory=lambda: V_MAX.tolist())
    a_max: list[float] = field(default_factory=lambda: A_MAX.tolist())
    gridpt_min_nb_points: int = 100
    gridpt_max_err_threshold: float = 1e-4
    check_tolerance: float = 1e-3
    sample_rate: float = 200.0

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming the bad field. `retime` calls it again, since a YAML loader sets fields after
        construction."""
        if not (math.isfinite(self.speed_factor) and 0 < self.speed_factor <= 1):
            raise ValueError(f"TimingConfig.speed_factor must be in (0, 1], got {self.speed_factor}")
        for name in ("v_max", "a_max"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.ndim != 1 or value.size == 0 or not np.all(np.isfinite(value)) or np.any(value < 0):
                raise ValueError(f"TimingConfig.{name} must be a non-empty list of finite values >= 0, got {value}")
        if len(self.v_max) != len(self.a_max):
            raise ValueError(
                f"TimingConfig.v_max and a_max must have the same length, got {len(self.v_max)} and {len(self.a_max)}"
            )
        if not (isinstance(self.gridpt_min_nb_points, int) and self.gridpt_min_nb_points >= 2):
            raise ValueError(
                f"TimingConfig.gridpt_min_nb_points must be an integer >= 2, got {self.gridpt_min_nb_points}"
            )
        if not (math.isfinite(self.gridpt_max_err_threshold) and self.gridpt_max_err_threshold > 0):
            raise ValueError(f"TimingConfig.gridpt_max_err_threshold must be > 0, got {self.gridpt_max_err_threshold}")
        if not (math.isfinite(self.check_tolerance) and self.check_tolerance >= 0):
            raise ValueError(f"TimingConfig.check_tolerance must be >= 0, got {self.check_tolerance}")
        if not (math.isfinite(self.sample_rate) and self.sample_rate > 0):
            raise ValueError(f"TimingConfig.sample_rate must be > 0 Hz, got {self.sample_rate}")


@dataclass
class TimingResult:
    """Outcome of `retime`.

    ok: the trajectory exists and respects the limits (within check_tolerance).
    trajectory: joint positions over t in [0, duration], at rest at both ends; None when not ok.
    duration: seconds (0.0 for a path that does not move).
    reason: "" when ok; otherwise "infeasible: ..." or "limits violated by x % ...".
    max_velocity_ratio, max_acceleration_ratio: max over joints and time of |qdot| / (speed_factor v_max) and
        |qddot| / (speed_factor a_max) on the returned trajectory (computed exactly, see the module docstring); for
        a failed check they describe the rejected trajectory; nan when there was none.
    """

    ok: bool
    trajectory: PiecewisePolynomial | None
    duration: float
    reason: str
    max_velocity_ratio: float
    max_acceleration_ratio: float


def hold(q: np.ndarray, duration: float) -> PiecewisePolynomial:
    """A trajectory that stays at `q` (dof,) for t in [0, duration], zero velocity throughout.

    duration = 0 gives a hold over [0, 1e-9] (Drake needs strictly increasing breaks); like every Drake
    trajectory it returns `q` when evaluated outside its time span too.
    """
    q = np.asarray(q, dtype=float).reshape(-1)
    if q.size == 0 or not np.all(np.isfinite(q)):
        raise ValueError(f"hold: q must be a non-empty finite vector, got {q}")
    if not (math.isfinite(duration) and duration >= 0):
        raise ValueError(f"hold: duration must be >= 0 seconds, got {duration}")
    end = max(float(duration), _ZERO_HOLD_DURATION)
    return PiecewisePolynomial.FirstOrderHold([0.0, end], np.stack([q, q], axis=1))


def _remove_duplicates(path: np.ndarray) -> np.ndarray:
    keep = [path[0]]
    for q in path[1:]:
        if np.linalg.norm(q - keep[-1]) > _DUPLICATE_TOLERANCE:
            keep.append(q)
    if len(keep) > 1:
        keep[-1] = path[-1]  # end exactly on the last waypoint even if a near-duplicate of it was dropped
    return np.array(keep)


def _hermite_extremes(times: np.ndarray, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint max |velocity| and max |acceleration| of the cubic Hermite through (times, q, qd), exactly.

    times (k,), q and qd (k, dof). Each segment's acceleration is linear, its velocity quadratic.
    """
    h = np.diff(times)[:, None]
    dq = np.diff(q, axis=0)
    v0, v1 = qd[:-1], qd[1:]
    a0 = (6.0 * dq - h * (4.0 * v0 + 2.0 * v1)) / h**2
    a1 = (-6.0 * dq + h * (2.0 * v0 + 4.0 * v1)) / h**2
    acc = np.maximum(np.abs(a0), np.abs(a1)).max(axis=0)
    vel = np.abs(qd).max(axis=0)
    crossing = (a0 * a1) < 0  # the acceleration changes sign inside the segment: a velocity extreme there
    if np.any(crossing):
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = -a0 * h / (a1 - a0)
            v_inner = v0 + 0.5 * a0 * tau
        vel = np.maximum(vel, np.where(crossing, np.abs(v_inner), 0.0).max(axis=0))
    return vel, acc


def _ratio(measured: np.ndarray, limit: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(limit > 0, measured / np.where(limit > 0, limit, 1.0), np.where(measured > 0, np.inf, 0.0))


def _geometric_path(waypoints: np.ndarray, config: TimingConfig) -> tuple[toppra.SplineInterpolator, np.ndarray]:
    """toppra's spline through `waypoints` (parameter: cumulative chord length) and its grid of path parameters."""
    ss = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
    path = toppra.SplineInterpolator(ss, waypoints, bc_type="clamped")
    # toppra's own grid plus the waypoints: the spline's third derivative jumps at the waypoints, and an
    # acceleration peak there, between two grid points, is where toppra's result overshoots its limits most.
    gridpoints = np.union1d(
        propose_gridpoints(
            path, max_err_threshold=config.gridpt_max_err_threshold, min_nb_points=config.gridpt_min_nb_points
        ),
        ss,
    )
    return path, gridpoints


def _evaluate_const_accel(
    path: toppra.SplineInterpolator, grid_s: np.ndarray, grid_sd: np.ndarray, grid_t: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, velocities and accelerations (len(t), dof) of toppra's `ParametrizeConstAccel` result at times t.

    The same formulas as `ParametrizeConstAccel.__call__` (constant path acceleration between grid points),
    vectorized: toppra's own evaluation loops over the times in Python.
    """
    sd_dot = 0.5 * np.diff(grid_sd**2) / np.diff(grid_s)
    idx = (np.searchsorted(grid_t, t, side="right") - 1).clip(0, len(grid_s) - 2)
    dt = t - grid_t[idx]
    u = sd_dot[idx]
    sd = grid_sd[idx] + dt * u
    s = grid_s[idx] + dt * grid_sd[idx] + 0.5 * dt**2 * u
    p_s = path(s, 1)
    return path(s, 0), p_s * sd[:, None], path(s, 2) * (sd**2)[:, None] + p_s * u[:, None]


def _time_with_toppra(
    path: toppra.SplineInterpolator,
    gridpoints: np.ndarray,
    waypoints: np.ndarray,
    v_lim: np.ndarray,
    a_lim: np.ndarray,
    config: TimingConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | str:
    """One toppra run, sampled as Hermite knots: (times (k,), positions (k, dof), velocities (k, dof)), or a
    failure reason."""
    constraints = [
        toppra.constraint.JointVelocityConstraint(np.stack([-v_lim, v_lim], axis=1)),
        toppra.constraint.JointAccelerationConstraint(np.stack([-a_lim, a_lim], axis=1)),
    ]
    try:
        instance = toppra.algorithm.TOPPRA(
            constraints, path, gridpoints=gridpoints, parametrizer="ParametrizeConstAccel"
        )
        result = instance.compute_trajectory(0.0, 0.0)
    except (ToppraError, ValueError) as e:
        return f"infeasible: toppra failed ({e})"
    if result is None:
        return "infeasible: toppra found no parametrization"

    # toppra's grid times, computed as ParametrizeConstAccel does; its acceleration jumps there.
    grid_s = np.asarray(instance.problem_data.gridpoints, dtype=float)
    grid_sd = np.asarray(instance.problem_data.sd_vec, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        grid_t = np.concatenate([[0.0], np.cumsum(2.0 * np.diff(grid_s) / (grid_sd[:-1] + grid_sd[1:]))])
    duration = float(grid_t[-1])
    if not (np.all(np.isfinite(grid_t)) and duration > 0):
        return "infeasible: toppra's parametrization does not reach the end of the path"

    # Knots: every grid time, and uniform times at sample_rate that are not too close to one.
    n_uniform = max(2, math.ceil(duration * config.sample_rate) + 1)
    uniform = np.linspace(0.0, duration, n_uniform)
    nearest = np.searchsorted(grid_t, uniform).clip(1, len(grid_t) - 1)
    distance = np.minimum(np.abs(uniform - grid_t[nearest - 1]), np.abs(grid_t[nearest] - uniform))
    times = np.union1d(grid_t, uniform[distance > 0.1 / config.sample_rate])
    times = times[np.concatenate([[True], np.diff(times) > 1e-9])]
    times[-1] = duration

    q, qd, _ = _evaluate_const_accel(path, grid_s, grid_sd, grid_t, times)
    q[0], q[-1] = waypoints[0], waypoints[-1]
    qd[0], qd[-1] = 0.0, 0.0
    return times, q, qd


def retime(path: np.ndarray, config: TimingConfig | None = None) -> TimingResult:
    """Time-optimal trajectory along `path` (n, dof) rad, at rest at both ends, within the scaled limits.

    Consecutive duplicate waypoints are removed; a path that does not move gives `hold(path[0], 0.0)` (ok,
    duration 0). The trajectory passes through the first and the last waypoint exactly and through the others
    up to the spline (it interpolates them). Bad input (shape, NaN, a dof that does not match the limits)
    raises ValueError; an infeasible problem or a failed limit check comes back as ok=False with a reason.
    """
    config = TimingConfig() if config is None else config
    config.validate()
    v_lim = config.speed_factor * np.asarray(config.v_max, dtype=float)
    a_lim = config.speed_factor * np.asarray(config.a_max, dtype=float)
    dof = v_lim.size
    path = np.asarray(path, dtype=float)
    if path.ndim != 2 or path.shape[0] == 0 or path.shape[1] != dof or not np.all(np.isfinite(path)):
        raise ValueError(f"retime: path must be a finite array of shape (n >= 1, {dof}), got shape {path.shape}")

    waypoints = _remove_duplicates(path)
    if len(waypoints) == 1:
        return TimingResult(True, hold(waypoints[0], 0.0), 0.0, "", 0.0, 0.0)

    moving = np.ptp(waypoints, axis=0) > 0
    for name, lim in (("velocity", v_lim), ("acceleration", a_lim)):
        locked = np.flatnonzero(moving & (lim <= 0))
        if locked.size:
            return TimingResult(
                False, None, 0.0, f"infeasible: zero {name} limit on joint(s) {locked.tolist()} that the path moves",
                math.nan, math.nan,
            )
    # Joints that do not move have a zero path derivative: their limits do not matter, but toppra wants them > 0.
    v_run = np.where(v_lim > 0, v_lim, 1.0)
    a_run = np.where(a_lim > 0, a_lim, 1.0)

    path, gridpoints = _geometric_path(waypoints, config)
    out = _time_with_toppra(path, gridpoints, waypoints, v_run, a_run, config)
    if isinstance(out, str):
        return TimingResult(False, None, 0.0, out, math.nan, math.nan)
    times, q, qd = out

    def ratios(times: np.ndarray, qd: np.ndarray) -> tuple[float, float]:
        vel, acc = _hermite_extremes(times, q, qd)
        return float(_ratio(vel, v_lim).max()), float(_ratio(acc, a_lim).max())

    bound = 1.0 + config.check_tolerance
    v_ratio, a_ratio = ratios(times, qd)
    if not (v_ratio <= bound and a_ratio <= bound):
        # The retry: limits scaled by k and k^2, i.e. the same trajectory slowed down uniformly by k.
        k = max(1.0, v_ratio, math.sqrt(a_ratio)) * (1.0 + max(_RETRY_MARGIN * config.check_tolerance, 1e-9))
        times, qd = times * k, qd / k
        v_ratio, a_ratio = ratios(times, qd)
    if not (v_ratio <= bound and a_ratio <= bound):
        worst = max(v_ratio, a_ratio)
        return TimingResult(
            False, None, float(times[-1]),
            f"limits violated by {100.0 * (worst - 1.0):.3g} % (velocity ratio {v_ratio:.4f}, acceleration ratio "
            f"{a_ratio:.4f}, tolerance {config.check_tolerance})",
            v_ratio, a_ratio,
        )
    trajectory = PiecewisePolynomial.CubicHermite(times, q.T, qd.T)
    return TimingResult(True, trajectory, float(times[-1]), "", v_ratio, a_ratio)
