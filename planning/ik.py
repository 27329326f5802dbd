"""UR5e inverse kinematics: the closed-form solution (up to 8 branches) checked against `fk_dh`.

Kinematics are those of `station.ur5e`: standard DH, T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i), with a_1 = 0,
alpha_1 = alpha_4 = pi/2, alpha_5 = -pi/2, d_2 = d_3 = 0. Joints 2, 3 and 4 turn about parallel axes, so:

- q1: the wrist point p5 = p_BF - d6 z_F (origin of DH frame 5) has the component d4 along the shoulder lift
  axis z1 = (sin q1, -cos q1, 0): r sin(q1 - phi) = d4, with (r, phi) the polar coordinates of p5 in the
  base's xy plane. Two branches; they merge at the shoulder singularity r = d4 (the wrist point on the
  cylinder of radius d4 about the base axis, i.e. its projection into the arm plane on the base axis).
- q5, q6: z1 seen from the flange is (sin q5 cos q6, -sin q5 sin q6, cos q5). Two branches (+-q5). At the
  wrist singularity sin q5 = 0 the axes of joints 2, 3, 4 and 6 are parallel and only q4 + q6 is fixed:
  q6 is set to a given value (`q6_singular`, 0 by default, the current q6 in `solve_tool_pose`), or to
  the nearest value with which the elbow can still reach (q6 then moves DH frame 4 on a circle).
- q2, q3, q4: the wrist-1 axis z4 = -(sin q6 x_F + cos q6 y_F) gives q2 + q3 + q4, and the origin of DH
  frame 4, p5 - d5 z4, seen in the arm plane is a planar two-link problem (law of cosines; two elbow
  branches).

Every branch is verified by forward kinematics (1e-6 m, 1e-6 rad) and discarded otherwise. Angles are
wrapped into [-pi, pi); `expand_within_limits` adds the +-2 pi variants that the +-360 deg joints allow.

The module is numpy only; pydrake is imported only by the optional `InverseKinematics` fallback.
"""

import itertools
import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from station import gripper_model
from station.ur5e import DH_A, DH_ALPHA, DH_D, Q_LOWER, Q_UPPER, dh_frames

TWO_PI = 2.0 * math.pi
POSITION_TOLERANCE = 1e-6  # m, FK check of every closed-form solution
ROTATION_TOLERANCE = 1e-6  # rad
WRIST_SINGULAR = 1e-9  # |sin q5| below which q6 is taken as given (wrist singularity)
# Near the shoulder and elbow singularities the two branches differ by sqrt(2 (1 - x)) in the angle for an
# acos / asin argument x, i.e. they amplify rounding: within these margins of 1 they are merged into the
# singular one (q1 = phi + pi/2, q3 = 0 or pi), which misses the pose by < 1e-12 m.
SHOULDER_SNAP = 1e-13  # on d4 / r: merges branches closer than 4.5e-7 rad
ELBOW_SNAP = 1e-14  # on |cos q3|: merges branches closer than 1.5e-7 rad
_REACH_SLACK = 1e-9  # relative slack on the acos / asin arguments before a branch is declared unreachable
_ORTHONORMAL_TOLERANCE = 1e-4  # max |R^T R - I| accepted (and projected onto SO(3)) in a pose

_D1, _D4, _D5, _D6 = float(DH_D[0]), float(DH_D[3]), float(DH_D[4]), float(DH_D[5])
_A2, _A3 = float(DH_A[1]), float(DH_A[2])


def _flange_reach() -> float:
    """Farthest the flange origin gets from the shoulder (origin of DH frame 1), m.

    In the arm plane the flange is P + d5 u + d6 sin(q5) v (|P| <= |a2| + |a3|, u and v orthonormal), across
    it d4 + d6 cos(q5); maximised over q5 on a fine grid (error far below a micrometre).
    """
    t = np.linspace(0.0, math.pi, 100001)
    reach = np.hypot(abs(_A2) + abs(_A3) + np.hypot(_D5, _D6 * np.sin(t)), _D4 + _D6 * np.cos(t))
    return float(reach.max())


FLANGE_REACH = _flange_reach()

_CA, _SA = np.cos(DH_ALPHA), np.sin(DH_ALPHA)


@dataclass
class IkResult:
    """Outcome of a tool-pose or grasp IK solve.

    ok: a solution was found. q: (6,) rad, the chosen solution (closest to q_ref), None unless ok.
    solutions: (n, 6) rad, every solution within the joint limits, sorted by weighted distance to q_ref.
    reason: "" when ok, else why not ("unreachable: ...", "no solution within joint limits", ...).
    flipped: `solve_grasp` only: True when the jaw-swapped twin of the grasp (rotated by pi about the
    approach axis) was used. method: "closed_form" or "drake" (the `InverseKinematics` fallback).
    """

    ok: bool
    q: np.ndarray | None
    solutions: np.ndarray = field(default_factory=lambda: np.empty((0, 6)))
    reason: str = ""
    flipped: bool = False
    method: str = "closed_form"


def wrap_angle(q: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-pi, pi)."""
    return (np.asarray(q, dtype=float) + math.pi) % TWO_PI - math.pi


def _dh_constant_parts() -> np.ndarray:
    """M_i = Tz(d_i) Tx(a_i) Rx(alpha_i), (6, 4, 4), so that the DH row is T_i = Rz(q_i) M_i."""
    M = np.zeros((6, 4, 4))
    M[:, 0, 0] = 1.0
    M[:, 0, 3] = DH_A
    M[:, 1, 1], M[:, 1, 2] = _CA, -_SA
    M[:, 2, 1], M[:, 2, 2] = _SA, _CA
    M[:, 2, 3] = DH_D
    M[:, 3, 3] = 1.0
    return M


_M = _dh_constant_parts()
_RZ_TEMPLATE = np.broadcast_to(np.eye(4), (1, 6, 4, 4))
_INV_SQRT2 = 1.0 / math.sqrt(2.0)


def fk_batch(Q: np.ndarray) -> np.ndarray:
    """Flange poses X_BF (n, 4, 4) for joint vectors Q (n, 6): `fk_dh` vectorised over the rows."""
    Q = np.asarray(Q, dtype=float).reshape(-1, 6)
    c, s = np.cos(Q), np.sin(Q)
    Rz = np.repeat(_RZ_TEMPLATE, len(Q), axis=0)
    Rz[..., 0, 0] = c
    Rz[..., 0, 1] = -s
    Rz[..., 1, 0] = s
    Rz[..., 1, 1] = c
    T = Rz @ _M
    X = T[:, 0]
    for i in range(1, 6):
        X = X @ T[:, i]
    return X


def pose_errors(X_BF: np.ndarray, Q) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation (rad, to first order) errors of fk(Q) against X_BF, (n,) each."""
    X = fk_batch(Q)
    dp = np.linalg.norm(X[:, :3, 3] - X_BF[:3, 3], axis=1)
    # ||R1 - R2||_F = 2 sqrt(2) sin(theta / 2), i.e. sqrt(2) theta for small angles.
    dR = np.linalg.norm((X[:, :3, :3] - X_BF[:3, :3]).reshape(-1, 9), axis=1) * _INV_SQRT2
    return dp, dR


def _check_pose(X, name: str) -> np.ndarray:
    """A finite (4, 4) transform with a rotation block within `_ORTHONORMAL_TOLERANCE` of SO(3), projected onto it."""
    X = np.asarray(X, dtype=float)
    if X.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 homogeneous transform, got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name} must be finite, got {X.tolist()}")
    R = X[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > _ORTHONORMAL_TOLERANCE or det < 0.0:
        raise ValueError(f"{name} has no rotation block (|R^T R - I| = {err:.2g}, det = {det:.3g})")
    if err > 1e-12:
        U, _, Vt = np.linalg.svd(R)
        X = X.copy()
        X[:3, :3] = U @ Vt
    return X


def _inverse(X: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (4, 4)."""
    R, p = X[:3, :3], X[:3, 3]
    X_inv = np.eye(4)
    X_inv[:3, :3] = R.T
    X_inv[:3, 3] = -R.T @ p
    return X_inv


_X_TF_DEFAULT = _inverse(gripper_model.X_FT())


def _check_q(q, name: str) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name} must be 6 finite joint angles (rad), got {q.tolist()}")
    return q


def _closed_form(X_BF: np.ndarray, q6_singular: float) -> tuple[np.ndarray, str]:
    """All verified closed-form solutions (n, 6), wrapped, and why there are none ("" if some).

    The reason starts with "unreachable" when the pose is out of the arm's reach and with "numerical" when
    branches were computed but none passed the FK check. Degenerate branches (shoulder, wrist or elbow
    exactly singular) are produced once, so no two rows are equal.
    """
    (r00, r01, r02, px), (r10, r11, r12, py), (r20, r21, r22, pz), _ = X_BF.tolist()
    # Flange axes in B: x_F = (r00, r10, r20), y_F = (r01, r11, r21), z_F = (r02, r12, r22).
    p5x, p5y, p5z = px - _D6 * r02, py - _D6 * r12, pz - _D6 * r22
    dist = math.sqrt(px * px + py * py + (pz - _D1) ** 2)
    if dist > FLANGE_REACH + 1e-6:
        return _NO_SOLUTION, f"unreachable: flange target {dist:.3f} m from the shoulder, reach {FLANGE_REACH:.3f} m"
    r = math.hypot(p5x, p5y)
    if r < _D4 * (1.0 - _REACH_SLACK):
        return _NO_SOLUTION, (f"unreachable: wrist centre {r:.3f} m from the base axis, inside the shoulder "
                              f"offset {_D4:.4f} m")
    # q1: r sin(q1 - phi) = d4; one branch at the shoulder singularity.
    phi = math.atan2(p5y, p5x)
    ratio = _D4 / r
    if ratio >= 1.0 - SHOULDER_SNAP:
        q1_branches = (phi + 0.5 * math.pi,)
    else:
        psi = math.asin(ratio)
        q1_branches = (phi + psi, phi + math.pi - psi)
    solutions = []
    elbow_spans = []
    for q1 in q1_branches:
        s1, c1 = math.sin(q1), math.cos(q1)
        # Flange axes along z1 = (s1, -c1, 0): (s5 c6, -s5 s6, c5).
        a = r00 * s1 - r10 * c1
        b = r01 * s1 - r11 * c1
        c5 = r02 * s1 - r12 * c1
        h = math.hypot(a, b)
        if h < WRIST_SINGULAR:
            wrist_branches = ((0.0, _singular_q6(q6_singular, s1, c1, p5x, p5y, p5z, r00, r10, r20, r01, r11, r21)),)
        else:
            wrist_branches = ((h, math.atan2(-b, a)), (-h, math.atan2(b, -a)))
        for s5, q6 in wrist_branches:
            q5 = math.atan2(s5, c5)
            s6, c6 = math.sin(q6), math.cos(q6)
            # Wrist-1 axis z4 = -(s6 x_F + c6 y_F) = (sin q234, -cos q234, 0) in frame 1 (x1 = (c1, s1, 0),
            # y1 = (0, 0, 1)); DH frame 4's origin p4 = p5 - d5 z4 is the planar two-link target.
            z4x, z4y, z4z = -(s6 * r00 + c6 * r01), -(s6 * r10 + c6 * r11), -(s6 * r20 + c6 * r21)
            q234 = math.atan2(z4x * c1 + z4y * s1, -z4z)
            x = (p5x - _D5 * z4x) * c1 + (p5y - _D5 * z4y) * s1
            y = p5z - _D5 * z4z - _D1
            c3 = (x * x + y * y - _A2 * _A2 - _A3 * _A3) / (2.0 * _A2 * _A3)
            if abs(c3) > 1.0 + _REACH_SLACK:
                elbow_spans.append(math.hypot(x, y))
                continue
            if c3 >= 1.0 - ELBOW_SNAP:
                q3_branches = (0.0,)
            elif c3 <= -1.0 + ELBOW_SNAP:
                q3_branches = (math.pi,)
            else:
                t = math.acos(c3)
                q3_branches = (t, -t)
            for q3 in q3_branches:
                q2 = math.atan2(y, x) - math.atan2(_A3 * math.sin(q3), _A2 + _A3 * math.cos(q3))
                solutions.append((q1, q2, q3, q234 - q2 - q3, q5, q6))
    if not solutions:
        return _NO_SOLUTION, (f"unreachable: the wrist needs the elbow to span {min(elbow_spans):.3f} m, it spans "
                              f"{abs(abs(_A2) - abs(_A3)):.3f} to {abs(_A2) + abs(_A3):.3f} m")
    Q = wrap_angle(np.array(solutions))
    dp, dR = pose_errors(X_BF, Q)
    Q = Q[(dp <= POSITION_TOLERANCE) & (dR <= ROTATION_TOLERANCE)]
    if len(Q) == 0:
        return Q, "numerical: no closed-form branch passed the forward-kinematics check"
    return Q, ""


def _singular_q6(q6_wanted: float, s1: float, c1: float, p5x: float, p5y: float, p5z: float,
                 r00: float, r10: float, r20: float, r01: float, r11: float, r21: float) -> float:
    """q6 at the wrist singularity: `q6_wanted` if the elbow can then reach, else the nearest q6 that can.

    With sin q5 = 0 joints 2, 3, 4 and 6 are parallel and q6 moves the origin of DH frame 4 on a circle of
    radius d5 about the wrist point in the arm plane: P4 = P5 + d5 u(q6), u = sin q6 e_x + cos q6 e_y, with
    e_x, e_y the flange's x and y axes in the arm plane (x1, y1 coordinates). The elbow reaches
    |P4| in [| |a2| - |a3| |, |a2| + |a3|], i.e. cos(q6 - theta0) in [lo, hi], theta0 the direction of P5.
    """
    P5x, P5y = p5x * c1 + p5y * s1, p5z - _D1
    ex, ey = (r00 * c1 + r10 * s1, r20), (r01 * c1 + r11 * s1, r21)
    dot_x, dot_y = P5x * ex[0] + P5y * ex[1], P5x * ey[0] + P5y * ey[1]
    norm = math.hypot(dot_x, dot_y)  # |P5|
    if norm < 1e-12:
        return q6_wanted
    theta0 = math.atan2(dot_x, dot_y)
    base = norm * norm + _D5 * _D5
    lo = ((abs(_A2) - abs(_A3)) ** 2 - base) / (2.0 * _D5 * norm)
    hi = ((abs(_A2) + abs(_A3)) ** 2 - base) / (2.0 * _D5 * norm)
    if lo > 1.0 or hi < -1.0:
        return q6_wanted  # no q6 works; the elbow check reports it
    beta_min, beta_max = math.acos(min(1.0, hi)), math.acos(max(-1.0, lo))
    beta = math.remainder(q6_wanted - theta0, TWO_PI)
    magnitude = min(max(abs(beta), beta_min), beta_max)
    if magnitude == abs(beta):
        return q6_wanted
    return theta0 + math.copysign(magnitude, beta)


_NO_SOLUTION = np.empty((0, 6))


def ik_flange(X_BF: np.ndarray, q6_singular: float = 0.0) -> np.ndarray:
    """All closed-form solutions (n, 6), n <= 8, rad in [-pi, pi), for the flange pose X_BF (4, 4) in the base frame.

    Each solution reproduces X_BF through `fk_dh` within 1e-6 m and 1e-6 rad. At the wrist singularity
    (sin q5 = 0) q6 = `q6_singular` (or the nearest q6 with which the elbow reaches) and q4 takes up the
    rest. An unreachable pose gives an empty (0, 6) array;
    a malformed one (shape, NaN, no rotation) raises ValueError.
    """
    return _closed_form(_check_pose(X_BF, "X_BF"), float(q6_singular))[0]


@lru_cache(maxsize=64)
def _index_grid(counts: tuple[int, ...]) -> np.ndarray:
    """Every combination of per-joint indices 0 .. counts[j] - 1, (m, 6) int."""
    return np.array(list(itertools.product(*(range(c) for c in counts))), dtype=int).reshape(-1, len(counts))


def expand_within_limits(solutions: np.ndarray, q_lower: np.ndarray = Q_LOWER, q_upper: np.ndarray = Q_UPPER,
                         tol: float = 1e-12) -> np.ndarray:
    """Every variant q + 2 pi k (k integer per joint) of every row of `solutions` (n, 6) within [q_lower, q_upper].

    With the UR5e's limits (+-2 pi, elbow +-pi) a wrapped solution has up to 2^5 variants (3 for a joint at
    exactly 0). Returns (m, 6), grouped by input row; `tol` (rad) of slack at the limits.
    """
    Q = np.asarray(solutions, dtype=float).reshape(-1, 6)
    lo, hi = np.asarray(q_lower, dtype=float), np.asarray(q_upper, dtype=float)
    k_lo = np.ceil((lo - tol - Q) / TWO_PI)
    k_hi = np.floor((hi + tol - Q) / TWO_PI)
    counts = k_hi - k_lo + 1.0
    inside = (counts >= 1.0).all(axis=1)
    if not inside.all():
        Q, k_lo, k_hi, counts = Q[inside], k_lo[inside], k_hi[inside], counts[inside]
    if len(Q) == 0:
        return np.empty((0, 6))
    k = k_lo[:, None, :] + _index_grid(tuple(counts.max(axis=0).astype(int).tolist()))
    valid = (k <= k_hi[:, None, :]).all(axis=2)
    return (Q[:, None, :] + TWO_PI * k)[valid]


def _distances(Q: np.ndarray, q_ref: np.ndarray, weights) -> np.ndarray:
    """Weighted L2 distances sqrt(sum_i w_i (Q_i - q_ref_i)^2) of the rows of Q, (n,)."""
    D2 = (Q - q_ref) ** 2
    return np.sqrt(D2.sum(axis=1) if weights is None else D2 @ np.asarray(weights, dtype=float))


def _sorted(Q: np.ndarray, q_ref: np.ndarray, weights) -> np.ndarray:
    """Rows of Q sorted by weighted distance to q_ref (stable)."""
    return Q[np.argsort(_distances(Q, q_ref, weights), kind="stable")]


def solve_tool_pose(X_WT: np.ndarray, q_ref: np.ndarray, X_WB: np.ndarray | None = None,
                    X_FT: np.ndarray | None = None, q_lower: np.ndarray = Q_LOWER, q_upper: np.ndarray = Q_UPPER,
                    weights: np.ndarray | None = None, plant=None) -> IkResult:
    """Joint angles that put the tool frame T at X_WT (4, 4, world frame), closest to q_ref (6,) rad.

    X_WB: robot base in the world (identity: the station's robot). X_FT: tool frame in the flange frame
    (default `gripper_model.X_FT()`, the 2F-85's fingertip centre). Solutions outside [q_lower, q_upper] are
    dropped; the rest are ranked by sqrt(sum w_i (q_i - q_ref_i)^2), `weights` (6,) defaulting to ones.

    Never raises for an unreachable pose: ok=False and the reason. Should the closed form fail numerically
    (not expected for a reachable pose), `plant` (a finalized MultibodyPlant holding the station's robot
    and gripper, world frame as in X_WT) is handed to Drake's `InverseKinematics`; without it the result
    reports the failure. Malformed input (shapes, NaN) raises ValueError.
    """
    X_WT = _check_pose(X_WT, "X_WT")
    q_ref = _check_q(q_ref, "q_ref")
    if weights is not None and (np.shape(weights) != (6,) or not np.all(np.asarray(weights) >= 0.0)):
        raise ValueError(f"weights must be 6 non-negative numbers, got {weights}")
    X_BF = X_WT
    if X_WB is not None:
        X_BF = _inverse(_check_pose(X_WB, "X_WB")) @ X_BF
    X_BF = X_BF @ (_X_TF_DEFAULT if X_FT is None else _inverse(_check_pose(X_FT, "X_FT")))
    Q, reason = _closed_form(X_BF, float(q_ref[5]))
    if len(Q) == 0:
        if reason.startswith("numerical") and plant is not None:
            return _drake_fallback(plant, X_WT, X_BF, q_ref, q_lower, q_upper, weights, reason)
        if reason.startswith("numerical"):
            reason += " (no plant given for the InverseKinematics fallback)"
        return IkResult(ok=False, q=None, reason=reason)
    Q = expand_within_limits(Q, q_lower, q_upper)
    if len(Q) == 0:
        return IkResult(ok=False, q=None, reason="no solution within joint limits")
    Q = _sorted(Q, q_ref, weights)
    return IkResult(ok=True, q=Q[0].copy(), solutions=Q)


def _drake_fallback(plant, X_WT, X_BF, q_ref, q_lower, q_upper, weights, why: str) -> IkResult:
    """Drake `InverseKinematics` on `plant` from q_ref; accepted only if it passes the same FK check."""
    from pydrake.math import RotationMatrix

    from station.kinematics import IkError
    from station.kinematics import solve_tool_pose as drake_solve

    try:
        q = drake_solve(plant, X_WT[:3, 3], q_ref, RotationMatrix(X_WT[:3, :3]), position_tolerance=1e-7,
                        angle_tolerance=1e-7)
    except IkError as e:
        return IkResult(ok=False, q=None, reason=f"{why}; InverseKinematics fallback: {e}", method="drake")
    q = _newton_polish(X_BF, q)
    dp, dR = pose_errors(X_BF, q[None])
    if dp[0] > POSITION_TOLERANCE or dR[0] > ROTATION_TOLERANCE:
        return IkResult(ok=False, q=None, method="drake",
                        reason=f"{why}; InverseKinematics fallback missed by {dp[0]:.2g} m, {dR[0]:.2g} rad")
    Q = expand_within_limits(wrap_angle(q)[None], q_lower, q_upper)
    if len(Q) == 0:
        return IkResult(ok=False, q=None, reason="no solution within joint limits", method="drake")
    Q = _sorted(Q, q_ref, weights)
    return IkResult(ok=True, q=Q[0].copy(), solutions=Q, method="drake")


def _newton_polish(X_BF: np.ndarray, q: np.ndarray, iterations: int = 10, tol: float = 1e-12) -> np.ndarray:
    """Gauss-Newton steps on the geometric Jacobian of `dh_frames` from q (6,) toward the flange pose X_BF.

    Drake's solvers stop at their own feasibility tolerance (about 1e-6); a few steps from there reach
    rounding. Least squares, so a singular Jacobian does no harm.
    """
    q = np.array(q, dtype=float)
    for _ in range(iterations):
        X = dh_frames(q)
        p_e = X[6][:3, 3]
        Rerr = X_BF[:3, :3] @ X[6][:3, :3].T
        w = 0.5 * np.array([Rerr[2, 1] - Rerr[1, 2], Rerr[0, 2] - Rerr[2, 0], Rerr[1, 0] - Rerr[0, 1]])
        err = np.concatenate([X_BF[:3, 3] - p_e, w])
        if np.abs(err).max() < tol:
            break
        z, o = X[:6, :3, 2], X[:6, :3, 3]
        J = np.vstack([np.cross(z, p_e - o).T, z.T])
        q += np.linalg.lstsq(J, err, rcond=None)[0]
    return q


# Rotation by pi about the grasp's approach axis G.x: swaps the (symmetric) gripper's jaws.
X_G_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def solve_grasp(X_WG: np.ndarray, depth: float, q_ref: np.ndarray, X_WB: np.ndarray | None = None,
                X_FT: np.ndarray | None = None, q_lower: np.ndarray = Q_LOWER, q_upper: np.ndarray = Q_UPPER,
                weights: np.ndarray | None = None, plant=None, try_flipped: bool = True) -> IkResult:
    """IK for a GraspNet grasp X_WG (4, 4, world) of `depth` m: the tool at X_WT = X_WG @ inv(X_TG(depth)).

    The 2F-85 is symmetric, so the jaw-swapped twin X_WG @ X_G_FLIP (pi about the approach axis) is the same
    grasp; with `try_flipped` both are solved and the one whose chosen q is closer to q_ref is returned,
    `flipped` saying whether it was the twin. Arguments after depth as in `solve_tool_pose`.
    """
    X_WG = _check_pose(X_WG, "X_WG")
    X_GT = _inverse(gripper_model.X_TG(depth))
    kwargs = dict(X_WB=X_WB, X_FT=X_FT, q_lower=q_lower, q_upper=q_upper, weights=weights, plant=plant)
    direct = solve_tool_pose(X_WG @ X_GT, q_ref, **kwargs)
    if not try_flipped:
        return direct
    twin = solve_tool_pose(X_WG @ X_G_FLIP @ X_GT, q_ref, **kwargs)
    twin.flipped = True
    if not twin.ok:
        if not direct.ok and twin.reason != direct.reason:
            direct.reason += f" (jaw-swapped twin: {twin.reason})"
        return direct
    if not direct.ok:
        return twin
    q_ref = np.asarray(q_ref, dtype=float)
    d_direct, d_twin = (_distances(r.q[None], q_ref, weights)[0] for r in (direct, twin))
    return twin if d_twin < d_direct else direct
