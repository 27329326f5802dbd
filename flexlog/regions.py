"""Regional point sets for the Local Grasp model: ball query around each centre, FPS, local region frames.

Local region frame L (a fixed convention: the LoG decoder and the training labels rely on it)
-------------------------------------------------------------------------------------------
For a region centre c (camera frame C, metres):
  origin  = c;
  z_L     = c / |c|, the unit viewing ray through the centre (pointing away from the camera);
  x_L     = the camera x axis with its z_L component removed, normalised: (e_x - (e_x . z_L) z_L) / |...|;
  y_L     = z_L x x_L (right-handed).
R_CL = [x_L y_L z_L] (columns expressed in C), so p_C = R_CL p_L + c and p_L = R_CL^T (p_C - c). A centre on
the optical axis gives R_CL = I (L has the camera's axes). Only when c is parallel to the camera x axis (a point
90 degrees off-axis, which no camera sees) is x_L taken from the camera y axis instead (x_L = z_L x e_y normalised).
x_L stays in the plane spanned by the camera x axis and the viewing ray, so L is the camera frame tilted onto
the ray with as little in-plane turn as that allows.

Region construction (`make_regions`)
-----------------------------------
1. Optional cloud reduction (`RegionConfig`): a voxel grid (`voxel`, metres; the lowest-index point of each
   voxel) and then a deterministic pseudo-random thinning to about `cloud_points` points (a hash of the point
   index, `pointops.thin`; the order of the points is kept). A depth image's cloud is several times denser
   than 512 points per region need, and the ball query's cost follows the number of points it finds.
2. Ball query of radius `radius` around each centre (`pointops.ball_query`); `counts` is the number of points of
   the reduced cloud inside the ball. A ball holding more than `max_candidates` points keeps a deterministic
   pseudo-random subset of that many (`ball_query(overflow="random")`), spread over the whole ball.
3. The candidates move to the region's frame L; FPS orders `n_points` of them, starting at the candidate nearest
   the centre, so `points_L[k, :m]` is itself a farthest-point subset for every m (the encoder's inner stages take
   prefixes).
4. A region with fewer than `n_points` candidates lists all of them in FPS order and then repeats that order
   cyclically (point j = point j mod count); a region with no point is all zeros. `keep = counts > min_points`.
5. Optionally (a support plane given), a ball with too few points off that plane skips steps 2-4: a ball of
   table holds nothing to grasp.
"""

from dataclasses import dataclass, replace

import numpy as np
import torch

from flexlog.pointops import ball_query, farthest_point_sample, thin, voxel_downsample


@dataclass
class RegionConfig:
    """How regions are cut. radius: ball query radius (m; the paper's training data uses 0.06-0.12, matched to the
    gripper's opening; 0.06 suits the 2F-85's 85 mm stroke); n_points: points per region; min_points: regions
    with counts <= this are dropped (keep=False; counts are taken in the reduced cloud); voxel: optional voxel-grid
    edge (m) applied to the cloud first (None: off); cloud_points: thin the cloud to
    about this many points before the ball query (None: never); max_candidates: at most this many ball points per
    region enter FPS. Their cost: docs/benchmarks.md, "Detection speed"."""

    radius: float = 0.06
    n_points: int = 512
    min_points: int = 32
    voxel: float | None = None
    cloud_points: int | None = 131072
    max_candidates: int = 768

    def __post_init__(self):
        if not (0.005 <= self.radius <= 0.5):
            raise ValueError(f"RegionConfig.radius must be in [0.005, 0.5] m, got {self.radius}")
        if self.n_points < 1:
            raise ValueError(f"RegionConfig.n_points must be >= 1, got {self.n_points}")
        if self.min_points < 0:
            raise ValueError(f"RegionConfig.min_points must be >= 0, got {self.min_points}")
        if self.voxel is not None and not (0 < self.voxel < self.radius):
            raise ValueError(f"RegionConfig.voxel must be None or in (0, radius), got {self.voxel}")
        if self.cloud_points is not None and self.cloud_points < 1:
            raise ValueError(f"RegionConfig.cloud_points must be None or >= 1, got {self.cloud_points}")
        if self.max_candidates < self.n_points:
            raise ValueError(f"RegionConfig.max_candidates must be >= n_points ({self.n_points}), got "
                             f"{self.max_candidates}")


@dataclass
class Regions:
    """K regions. points_L: (K, N, 3) float32, local frames L, metres, FPS-ordered; centres_C: (K, 3) float64,
    camera frame; R_CL: (K, 3, 3) float64; counts: (K,) int64 points found by the ball query; keep: (K,) bool,
    counts > min_points; index: (K,) int64 index into the Centres (or centre array) that produced each region."""

    points_L: np.ndarray
    centres_C: np.ndarray
    R_CL: np.ndarray
    counts: np.ndarray
    keep: np.ndarray
    index: np.ndarray

    def __len__(self) -> int:
        return len(self.points_L)

    def take(self, index) -> "Regions":
        """The regions at `index` (integer indices or a (K,) bool mask); `index` keeps pointing into the Centres."""
        index = np.asarray(index)
        return Regions(self.points_L[index], self.centres_C[index], self.R_CL[index], self.counts[index],
                       self.keep[index], self.index[index])

    def kept(self) -> "Regions":
        return self.take(np.nonzero(self.keep)[0])

    def points_C(self) -> np.ndarray:
        """(K, N, 3) float32: the region points back in the camera frame."""
        return to_camera(self.points_L, self.centres_C, self.R_CL).astype(np.float32)


def local_frames(centres_C: np.ndarray) -> np.ndarray:
    """(K, 3, 3) float64 rotations R_CL of the local frames of centres (K, 3) (camera frame, z > 0 expected)."""
    c = np.asarray(centres_C, dtype=np.float64).reshape(-1, 3)
    norm = np.linalg.norm(c, axis=1)
    if np.any(~np.isfinite(norm)) or np.any(norm <= 0):
        raise ValueError("local_frames: centres must be finite and away from the camera origin")
    z = c / norm[:, None]
    x = np.zeros_like(z)
    x[:, 0] = 1.0
    x -= z[:, :1] * z  # e_x - (e_x . z) z
    x_norm = np.linalg.norm(x, axis=1)
    degenerate = x_norm < 1e-9
    if np.any(degenerate):
        alt = np.cross(z[degenerate], np.array([0.0, 1.0, 0.0]))
        x[degenerate] = alt
        x_norm[degenerate] = np.linalg.norm(alt, axis=1)
    x /= x_norm[:, None]
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def to_local(points_C: np.ndarray, centre: np.ndarray, R_CL: np.ndarray) -> np.ndarray:
    """p_L = R_CL^T (p_C - c). points_C: (..., N, 3), centre: (..., 3), R_CL: (..., 3, 3); float64 result."""
    p = np.asarray(points_C, dtype=np.float64) - np.asarray(centre, dtype=np.float64)[..., None, :]
    return np.einsum("...ni,...ij->...nj", p, np.asarray(R_CL, dtype=np.float64))


def to_camera(points_L: np.ndarray, centre: np.ndarray, R_CL: np.ndarray) -> np.ndarray:
    """p_C = R_CL p_L + c, the exact inverse of `to_local`; float64 result."""
    p = np.einsum("...nj,...ij->...ni", np.asarray(points_L, dtype=np.float64), np.asarray(R_CL, dtype=np.float64))
    return p + np.asarray(centre, dtype=np.float64)[..., None, :]


def make_regions(points_C: np.ndarray, centres, config: RegionConfig | None = None, *, radius: float | None = None,
                 n_points: int | None = None, min_points: int | None = None, plane=None, min_off_plane: int = 0,
                 plane_threshold: float = 0.006) -> Regions:
    """Regions around `centres` (a `guidance.Centres`, or an (K, 3) array of camera-frame centres) cut from the
    cloud points_C: (M, 3) camera frame, metres. `config` (default RegionConfig()) says how; radius, n_points and
    min_points, when given, override its fields. With a support plane (unit normal, point) and min_off_plane > 0,
    a ball holding fewer than min_off_plane points farther than plane_threshold from the plane is left out before
    FPS (keep False, counts 0, points zero): it holds only table. See the module docstring for the steps."""
    cfg = config if config is not None else RegionConfig()
    overrides = {k: v for k, v in (("radius", radius), ("n_points", n_points), ("min_points", min_points))
                 if v is not None}
    if overrides:
        cfg = replace(cfg, **overrides)
    centres_C = np.asarray(getattr(centres, "points_C", centres), dtype=np.float64).reshape(-1, 3)
    points = np.asarray(points_C, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"make_regions: points_C must be (M, 3), got {points.shape}")
    K, n = len(centres_C), cfg.n_points
    if K == 0:
        return Regions(np.zeros((0, n, 3), np.float32), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                       np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0, np.int64))
    R_CL = local_frames(centres_C)
    if cfg.voxel is not None and len(points):
        points = points[voxel_downsample(points, cfg.voxel)]
    if cfg.cloud_points is not None and len(points) > cfg.cloud_points:
        points = thin(points, cfg.cloud_points)
    if plane is not None and min_off_plane > 0:
        # One cheap ball query among the off-plane points only (a fraction of a table scene's cloud), then the
        # full query and FPS for the balls that hold enough of them.
        normal, point = (np.asarray(a, dtype=np.float64) for a in plane)
        off = np.abs(points @ normal.astype(np.float32) - np.float32(point @ normal)) > plane_threshold
        off_counts = ball_query(torch.from_numpy(np.ascontiguousarray(points[off])), torch.from_numpy(centres_C),
                                cfg.radius, min_off_plane)[1].numpy() if off.any() else np.zeros(K, np.int64)
        some = np.flatnonzero(off_counts >= min_off_plane)
        if len(some) < K:
            inner = make_regions(points, centres_C[some], replace(cfg, voxel=None, cloud_points=None))
            out = Regions(np.zeros((K, n, 3), np.float32), centres_C, R_CL, np.zeros(K, np.int64),
                          np.zeros(K, bool), np.arange(K, dtype=np.int64))
            out.points_L[some], out.counts[some], out.keep[some] = inner.points_L, inner.counts, inner.keep
            return out
    idx, counts = ball_query(torch.from_numpy(np.ascontiguousarray(points)), torch.from_numpy(centres_C),
                             cfg.radius, cfg.max_candidates, overflow="random")
    idx, counts = idx.numpy(), counts.numpy()
    found = np.minimum(counts, cfg.max_candidates)
    width = max(1, int(found.max()))
    cand_C = points[idx[:, :width]] if len(points) else np.zeros((K, width, 3), np.float32)
    # to_local in float32: offsets within a ball are small, so this matches the float64 version to ~1e-8 m.
    cand_L = np.matmul(cand_C - centres_C[:, None, :].astype(np.float32), R_CL.astype(np.float32))
    col = np.arange(width)[None, :]
    r2 = np.where(col < found[:, None], np.einsum("knj,knj->kn", cand_L, cand_L), np.inf)
    start = np.where(found > 0, r2.argmin(axis=1), 0)
    order = farthest_point_sample(torch.from_numpy(cand_L), n, torch.from_numpy(start),
                                  torch.from_numpy(found)).numpy()
    points_L = np.take_along_axis(cand_L, order[:, :, None], axis=1)
    points_L[found == 0] = 0.0
    return Regions(points_L=np.ascontiguousarray(points_L, dtype=np.float32), centres_C=centres_C, R_CL=R_CL,
                   counts=counts.astype(np.int64), keep=counts > cfg.min_points, index=np.arange(K, dtype=np.int64))
