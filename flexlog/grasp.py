"""Grasp sets in the GraspNet convention, the (theta, gamma, beta) parametrisation, gripper symmetry and NMS.

Grasp frame G (GraspNet): x = approach, y = closing (jaw) axis, z = finger height; origin midway between the jaws;
fingers span x in [-0.02, depth]. A `GraspSet` holds K grasps as a struct of arrays, expressed in one frame F
(`frame`: "C" camera, "W" world, or any name), sorted by descending score when it comes out of a detector.

Rotation parametrisation (the FlexLoG paper): `R_FG = R0(theta) @ Rz(gamma) @ Ry(beta)` where R0(theta) has columns
x = (0, 0, 1), y = (-cos theta, sin theta, 0), z = (-sin theta, -cos theta, 0) in F. gamma = beta = 0 approaches
along F's z axis (the optical axis for F = C) with the jaw line at image angle theta. Since R0(theta) =
A @ Rx(-theta) with A = R0(0), `A.T @ R = Rx(-theta) Rz(gamma) Ry(beta)`: intrinsic X-Z-Y Euler angles.
The gripper is symmetric: (theta + pi, -gamma, -beta), i.e. `R @ Rx(pi)`, is the same grasp; `angles_from_rotation`
wraps theta into [-pi/2, pi/2) with that symmetry.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from flexlog import compiled

GRASPNET_ROW_SIZE = 17
DEFAULT_HEIGHT = 0.02  # finger height (m), GraspNet's gripper model
MAX_WIDTH = 0.10  # GraspNet clips widths to this in evaluation

_A = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # R0(0): columns (0,0,1), (-1,0,0), (0,-1,0)
FLIP = np.diag([1.0, -1.0, -1.0])  # Rx(pi): swaps the jaws


def _as_angle_arrays(*angles):
    arrays = np.broadcast_arrays(*[np.asarray(a, dtype=np.float64) for a in angles])
    return [a.reshape(-1) for a in arrays], arrays[0].shape


def rotation_from_angles(theta, gamma, beta) -> np.ndarray:
    """(..., 3, 3) rotations R0(theta) @ Rz(gamma) @ Ry(beta) for broadcastable angle arrays (radians)."""
    (t, g, b), shape = _as_angle_arrays(theta, gamma, beta)
    M = Rotation.from_euler("XZY", np.column_stack([-t, g, b])).as_matrix()
    return (_A @ M).reshape(*shape, 3, 3)


def approach_from_angles(theta, gamma, beta) -> np.ndarray:
    """(..., 3) approach vectors (the grasp x axis), in closed form."""
    ct, st, cg, sg, cb, sb = np.cos(theta), np.sin(theta), np.cos(gamma), np.sin(gamma), np.cos(beta), np.sin(beta)
    return np.stack([-cb * sg * ct + sb * st, cb * sg * st + sb * ct, cb * cg], axis=-1)


def wrap_angles(theta, gamma, beta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The symmetric equivalent with theta in [-pi/2, pi/2) (gamma and beta flip sign when theta shifts by pi)."""
    theta, gamma, beta = (np.asarray(a, dtype=np.float64) for a in (theta, gamma, beta))
    shifted = np.mod(theta + np.pi / 2, 2 * np.pi) - np.pi / 2  # in [-pi/2, 3pi/2)
    flip = shifted >= np.pi / 2
    theta = np.where(flip, shifted - np.pi, shifted)
    gamma = np.where(flip, -gamma, gamma)
    beta = np.where(flip, -beta, beta)
    # Euler angles wrap beta into [-pi, pi); keep it there after the sign flip.
    beta = np.mod(beta + np.pi, 2 * np.pi) - np.pi
    return theta, gamma, beta


def angles_from_rotation(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(theta, gamma, beta) of rotations R (..., 3, 3), theta wrapped into [-pi/2, pi/2) by symmetry."""
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    euler = Rotation.from_matrix((_A.T @ R).reshape(-1, 3, 3)).as_euler("XZY")
    theta, gamma, beta = wrap_angles(-euler[:, 0], euler[:, 1], euler[:, 2])
    return theta.reshape(shape), gamma.reshape(shape), beta.reshape(shape)


def rotation_angle_between(R1: np.ndarray, R2: np.ndarray, symmetric: bool = True) -> np.ndarray:
    """Geodesic angle (rad) between rotations (broadcast over leading axes); with `symmetric`, the smaller of the
    angles to R2 and to its jaw-swapped twin R2 @ Rx(pi)."""
    trace = np.einsum("...ij,...ij->...", R1, R2)
    angle = np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))
    if symmetric:
        trace_flip = np.einsum("...ij,...ij->...", R1, R2 @ FLIP)
        angle = np.minimum(angle, np.arccos(np.clip((trace_flip - 1.0) / 2.0, -1.0, 1.0)))
    return angle


class GraspSetError(ValueError):
    """Arrays of a GraspSet have inconsistent shapes or bad values."""


@dataclass
class GraspSet:
    """K grasps in frame `frame`. R: (K, 3, 3) rotations R_FG; t: (K, 3) origins p_FG (m); width, depth, height:
    (K,) metres; score: (K,); object_id, region_id: (K,) int (-1 unknown)."""

    R: np.ndarray
    t: np.ndarray
    width: np.ndarray
    depth: np.ndarray
    height: np.ndarray = None
    score: np.ndarray = None
    object_id: np.ndarray = None
    region_id: np.ndarray = None
    frame: str = "C"
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        self.R = np.asarray(self.R, dtype=np.float64).reshape(-1, 3, 3)
        k = len(self.R)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(k, 3)

        def column(value, default, dtype):
            if value is None:
                return np.full(k, default, dtype=dtype)
            value = np.asarray(value, dtype=dtype).reshape(-1)
            if value.shape != (k,):
                raise GraspSetError(f"GraspSet: expected {k} values, got shape {value.shape}")
            return value

        self.width = column(self.width, 0.0, np.float64)
        self.depth = column(self.depth, 0.02, np.float64)
        self.height = column(self.height, DEFAULT_HEIGHT, np.float64)
        self.score = column(self.score, 0.0, np.float64)
        self.object_id = column(self.object_id, -1, np.int64)
        self.region_id = column(self.region_id, -1, np.int64)
        if not (np.all(np.isfinite(self.R)) and np.all(np.isfinite(self.t))):
            raise GraspSetError("GraspSet: rotations and translations must be finite")

    @staticmethod
    def empty(frame: str = "C") -> "GraspSet":
        return GraspSet(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), frame=frame)

    def __len__(self) -> int:
        return len(self.R)

    @property
    def X(self) -> np.ndarray:
        """(K, 4, 4) homogeneous poses X_FG."""
        X = np.tile(np.eye(4), (len(self), 1, 1))
        X[:, :3, :3] = self.R
        X[:, :3, 3] = self.t
        return X

    @property
    def approach(self) -> np.ndarray:
        return self.R[:, :, 0]

    def take(self, index) -> "GraspSet":
        index = np.asarray(index)
        return GraspSet(self.R[index], self.t[index], self.width[index], self.depth[index], self.height[index],
                        self.score[index], self.object_id[index], self.region_id[index], self.frame, dict(self.meta))

    def sorted(self) -> "GraspSet":
        """By descending score (stable, so ties keep their order)."""
        return self.take(np.argsort(-self.score, kind="stable"))

    def top(self, k: int) -> "GraspSet":
        return self.sorted().take(np.arange(min(k, len(self))))

    def transformed(self, X_AF: np.ndarray, frame: str) -> "GraspSet":
        """The same grasps expressed in frame A, given X_AF (4x4) the pose of the current frame F in A."""
        X_AF = np.asarray(X_AF, dtype=np.float64)
        R_AF, p_AF = X_AF[:3, :3], X_AF[:3, 3]
        out = self.take(np.arange(len(self)))
        out.R = R_AF @ self.R
        out.t = self.t @ R_AF.T + p_AF
        out.frame = frame
        return out

    def symmetric(self) -> "GraspSet":
        """The jaw-swapped twins (the same physical grasps)."""
        out = self.take(np.arange(len(self)))
        out.R = self.R @ FLIP
        return out

    @staticmethod
    def concatenate(sets: list["GraspSet"], frame: str | None = None) -> "GraspSet":
        if not sets:
            return GraspSet.empty(frame or "C")
        frames = {s.frame for s in sets}
        if len(frames) > 1:
            raise GraspSetError(f"cannot concatenate grasps in different frames {sorted(frames)}")
        cat = {name: np.concatenate([getattr(s, name) for s in sets]) for name in
               ("R", "t", "width", "depth", "height", "score", "object_id", "region_id")}
        return GraspSet(**cat, frame=sets[0].frame)

    # GraspNet rows: [score, width, height, depth, R00..R22 (row-major), tx, ty, tz, object_id]
    def to_rows(self) -> np.ndarray:
        rows = np.zeros((len(self), GRASPNET_ROW_SIZE))
        rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3] = self.score, self.width, self.height, self.depth
        rows[:, 4:13] = self.R.reshape(-1, 9)
        rows[:, 13:16] = self.t
        rows[:, 16] = self.object_id
        return rows

    @staticmethod
    def from_rows(rows: np.ndarray, frame: str = "C") -> "GraspSet":
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != GRASPNET_ROW_SIZE:
            raise GraspSetError(f"GraspNet rows must have shape (K, 17), got {rows.shape}")
        return GraspSet(rows[:, 4:13].reshape(-1, 3, 3), rows[:, 13:16], rows[:, 1], rows[:, 3], rows[:, 2],
                        rows[:, 0], rows[:, 16].astype(np.int64), frame=frame)

    def save(self, path: str | Path) -> Path:
        """Writes the 17-float GraspNet rows as .npy (the frame is not stored: GraspNet rows are camera-frame)."""
        path = Path(path)
        np.save(path, self.to_rows())
        return path

    @staticmethod
    def load(path: str | Path, frame: str = "C") -> "GraspSet":
        path = Path(path)
        if not path.is_file():
            raise GraspSetError(f"grasp file not found: {path}")
        try:
            rows = np.load(path, allow_pickle=False)
        except ValueError as e:
            raise GraspSetError(f"not a grasp array (.npy of shape (K, 17)): {path}: {e}") from e
        return GraspSet.from_rows(rows, frame)

    def angles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(theta, gamma, beta) of each grasp relative to this set's frame."""
        return angles_from_rotation(self.R)


def nms(grasps: GraspSet, distance: float = 0.03, angle: float = np.deg2rad(30.0)) -> np.ndarray:
    """Greedy non-maximum suppression: indices (into `grasps`, by descending score) of the grasps kept.

    A grasp is suppressed by a better one when its centre is closer than `distance` AND its rotation differs by
    less than `angle` (gripper symmetry considered), as GraspNet's evaluation does.
    """
    order = np.argsort(-grasps.score, kind="stable")
    t, R = grasps.t[order], grasps.R[order]
    alive = np.ones(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if not alive[i]:
            continue
        keep.append(order[i])
        rest = np.nonzero(alive[i + 1:])[0] + i + 1
        if len(rest) == 0:
            continue
        near = np.linalg.norm(t[rest] - t[i], axis=1) < distance
        if not near.any():
            continue
        candidates = rest[near]
        similar = rotation_angle_between(R[candidates], R[i][None]) < angle
        alive[candidates[similar]] = False
    return np.asarray(keep, dtype=np.int64)


def nms_checked(grasps: GraspSet, distance: float, angle: float, k: int, keep_fn,
                decisions: np.ndarray | None = None) -> GraspSet:
    """The first k grasps of `nms` applied to the grasps that pass `keep_fn(grasps, index, alive) -> bool` (an
    expensive check such as a collision test), sorted by score, computed without running `keep_fn` on every grasp.

    Greedy NMS walks the grasps by descending score and keeps each one that no kept grasp suppresses (centres
    closer than `distance` and rotations, gripper symmetry included, closer than `angle`). A grasp that a kept one
    suppresses is never needed, so `keep_fn` runs only on the grasps still alive at their turn (`grasps` is the
    score-sorted set it is called with); one that fails it is dropped and suppresses nothing, exactly as if it had
    been filtered out first. `alive` ((N,) bool, read only) marks the grasps no kept one suppresses so far: a
    `keep_fn` that checks a block of grasps at once takes its block among them (a suppressed one is never asked
    about), and with `decisions` ((N,) int8 of the sorted grasps, -1 where undecided, filled with -1 when None)
    it writes the block's outcomes there (1 passes, 0 fails): the walk then goes past them without calling it."""
    grasps = grasps.sorted()
    n = len(grasps)
    alive = np.ones(n, dtype=bool)
    if decisions is None:
        decisions = np.full(n, -1, dtype=np.int8)
    elif decisions.shape != (n,) or decisions.dtype != np.int8:
        raise ValueError(f"nms_checked: decisions must be ({n},) int8, got {decisions.shape} {decisions.dtype}")
    if compiled.enabled():
        t, R = np.ascontiguousarray(grasps.t, dtype=np.float64), np.ascontiguousarray(grasps.R, dtype=np.float64)
        kept_at = np.zeros(min(k, n), dtype=np.int64)
        j, count = 0, 0
        while True:
            j, count = compiled.nms_walk(t, R, alive, decisions, kept_at, count, j, k, distance, angle)
            if j >= n or count >= k:
                break
            decisions[j] = 1 if keep_fn(grasps, j, alive) else 0
        return grasps.take(kept_at[:count])
    kept: list[int] = []
    for j in range(n):
        if len(kept) >= k:
            break
        if not alive[j] or decisions[j] == 0:
            continue
        if decisions[j] < 0:
            decisions[j] = 1 if keep_fn(grasps, j, alive) else 0
            if not decisions[j]:
                continue
        kept.append(j)
        rest = np.flatnonzero(alive[j + 1:]) + j + 1
        near = rest[np.linalg.norm(grasps.t[rest] - grasps.t[j], axis=1) < distance]
        if len(near):
            alive[near[rotation_angle_between(grasps.R[near], grasps.R[j][None]) < angle]] = False
    return grasps.take(np.asarray(kept, dtype=np.int64))
