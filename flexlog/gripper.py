"""The GraspNet parallel-jaw gripper as boxes in the grasp frame G: point collision and "empty" checks, a plane
(table) test and a mesh to draw.

Frame G (GraspNet's): x = approach, y = closing (jaw) axis, z = finger height; origin midway between the jaws. For a
grasp of width w (clipped to [0, max_width]), depth d and height h, with a `GripperModel` of finger width f, back b,
palm depth p and tail length l, a point (x, y, z) in G lies in

- a finger when  -b < x < d,                 w/2 < |y| < w/2 + f,  |z| < h/2;
- the palm when  -(b + p) < x <= -b,         |y| < w/2 + f,        |z| < h/2   (graspnetAPI's "bottom");
- the tail when  -(b + p + l) < x <= -(b + p), |y| < f/2,           |z| < h/2   (graspnetAPI's approach "shifting"
  box; absent when l = 0);
- the closing region ("between") when  -b < x < d,  |y| <= w/2 - between_margin,  |z| < h/2.

These are graspnetAPI's inequalities (open/closed ends included), with its numbers as defaults (f = 0.01, b = 0.02,
p = f, l = 0.04). The tail is on by default, as in graspnetAPI's collision check, which suits the detector's
collision filter; GraspNet's metric names only fingers and palm, so `flexlog.evaluation` uses
`GripperModel(tail_length=0.0)` unless told otherwise.

`check_grasps` is exact for these boxes and bounded in time and memory. With the compiled kernels (`flexlog.compiled`)
the points are sorted into a dense grid of 1 cm cells and each grasp tests, in G, the points of the cells inside the
axis-aligned box around its gripper. The plain numpy path bins the points into small cells, a KD-tree over the cell
centroids returns the cells near each grasp (a ball around the gripper's extent), cells that cannot touch the boxes
are dropped in G, and only the points of the remaining cells are transformed into G and tested, in chunks of at most
`chunk` point-grasp pairs. Both count the same points (tests/test_compiled.py); the compiled one is several times
faster (docs/benchmarks.md). `PointChecker` indexes the points once for many grasp sets.
"""

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from flexlog import compiled
from flexlog.grasp import DEFAULT_HEIGHT, MAX_WIDTH, GraspSet

_CELL_SIZE = 0.01  # m, cell edge of the coarse culling grid
_GRASP_BLOCK = 128  # grasps per KD-tree query (bounds the Python lists scipy returns)
_CHUNK = 1 << 20  # point-grasp pairs transformed at once


@dataclass
class GripperModel:
    """Box dimensions (m) of the GraspNet gripper; the width, depth and height come with each grasp.

    finger_width: finger thickness along y (and the palm depth in graspnetAPI); palm_depth: palm thickness along x;
    tail_length: length along -x of the approach "tail" behind the palm (0 = no tail; its cross-section is
    finger_width x height); back: how far behind the grasp origin the fingers start (graspnetAPI's depth_base);
    max_width: widths are clipped to [0, max_width] before checking.
    """

    finger_width: float = 0.01
    palm_depth: float = 0.01
    tail_length: float = 0.04
    back: float = 0.02
    max_width: float = MAX_WIDTH

    def __post_init__(self):
        for name in ("finger_width", "palm_depth", "tail_length", "back"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"GripperModel.{name} must be a finite value >= 0 m, got {value}")
        if not (np.isfinite(self.max_width) and self.max_width > 0):
            raise ValueError(f"GripperModel.max_width must be > 0 m, got {self.max_width}")


@dataclass
class GripperCheck:
    """Per grasp (K,): `collides` (a point inside a finger, the palm or the tail), `empty` (fewer than
    `min_between` points in the closing region), `n_between` and `n_colliding` (point counts)."""

    collides: np.ndarray
    empty: np.ndarray
    n_between: np.ndarray
    n_colliding: np.ndarray


BOX_NAMES = ("finger_left", "finger_right", "palm", "tail")  # finger_left at y < 0


def gripper_boxes(width, depth, height=DEFAULT_HEIGHT, gripper: GripperModel | None = None) -> np.ndarray:
    """(K, 4, 2, 3) boxes in G, (lower corner, upper corner), in the order of `BOX_NAMES`, for broadcastable
    width, depth, height arrays (K,) (width clipped to [0, gripper.max_width]). With tail_length = 0 the tail box
    has zero length (it lies on the palm's back face)."""
    g = gripper or GripperModel()
    w, d, h = (np.asarray(a, dtype=np.float64).reshape(-1) for a in np.broadcast_arrays(width, depth, height))
    hw, hh = np.clip(w, 0.0, g.max_width) / 2, h / 2
    f, b, p, tail = g.finger_width, g.back, g.palm_depth, g.tail_length
    front = np.maximum(d, -b)
    lo = np.zeros((len(w), 4, 3))
    hi = np.zeros((len(w), 4, 3))
    lo[:, :, 2], hi[:, :, 2] = -hh[:, None], hh[:, None]
    lo[:, 0, :2] = np.column_stack([np.full_like(w, -b), -hw - f])
    hi[:, 0, :2] = np.column_stack([front, -hw])
    lo[:, 1, :2] = np.column_stack([np.full_like(w, -b), hw])
    hi[:, 1, :2] = np.column_stack([front, hw + f])
    lo[:, 2, :2] = np.column_stack([np.full_like(w, -b - p), -hw - f])
    hi[:, 2, :2] = np.column_stack([np.full_like(w, -b), hw + f])
    lo[:, 3, :2] = [-b - p - tail, -f / 2]
    hi[:, 3, :2] = [-b - p, f / 2]
    return np.stack([lo, hi], axis=2)


def gripper_mesh(width: float, depth: float, height: float = DEFAULT_HEIGHT,
                 gripper: GripperModel | None = None) -> trimesh.Trimesh:
    """The gripper's boxes (fingers, palm, tail when tail_length > 0) as one mesh in G, for drawing and tests."""
    boxes = gripper_boxes(width, depth, height, gripper)[0]
    parts = []
    for lo, hi in boxes:
        extents = hi - lo
        if np.any(extents <= 0):
            continue
        transform = np.eye(4)
        transform[:3, 3] = (lo + hi) / 2
        parts.append(trimesh.creation.box(extents=extents, transform=transform))
    return trimesh.util.concatenate(parts)


def _unit_normal(plane_normal) -> np.ndarray:
    n = np.asarray(plane_normal, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(n)
    if not norm > 0:
        raise ValueError(f"plane normal must be non-zero, got {plane_normal}")
    return n / norm


def _lowest_corners(grasps: GraspSet, plane_point, n: np.ndarray, depth: np.ndarray, gripper: GripperModel | None):
    """The signed height above the plane (through `plane_point`, unit normal `n`) of each gripper box's lowest
    corner at `depth`, (K, 4); the boxes' half extents in G, (K, 4, 3); and the normal in each grasp frame, (K, 3)."""
    boxes = gripper_boxes(grasps.width, depth, grasps.height, gripper)  # (K, 4, 2, 3)
    centre_G, half = boxes.mean(axis=2), (boxes[:, :, 1] - boxes[:, :, 0]) / 2
    n_G = np.einsum("kij,i->kj", grasps.R, n)
    height_of_origin = (grasps.t - np.asarray(plane_point, dtype=np.float64).reshape(3)) @ n
    lowest = height_of_origin[:, None] + np.einsum("kbj,kj->kb", centre_G, n_G) \
        - np.einsum("kbj,kj->kb", half, np.abs(n_G))
    return lowest, half, n_G


def collides_with_plane(grasps: GraspSet, plane_point, plane_normal, gripper: GripperModel | None = None,
                        clearance: float = 0.0) -> np.ndarray:
    """(K,) bool: some gripper box (fingers, palm, tail) reaches below the plane through `plane_point` with normal
    `plane_normal` (pointing to the free side, e.g. up from a table top), i.e. a box's lowest corner has a signed
    distance < `clearance`. Exact for the boxes (an infinitely thick table); same frame as the grasps."""
    n = _unit_normal(plane_normal)
    if len(grasps) == 0:
        return np.zeros(0, dtype=bool)
    lowest, half, _ = _lowest_corners(grasps, plane_point, n, grasps.depth, gripper)
    real = np.all(half > 0, axis=2)  # skips a zero-length tail (and zero-width fingers or palm)
    return np.any((lowest < clearance) & real, axis=1)


def plane_depth_limit(grasps: GraspSet, plane_point, plane_normal, gripper: GripperModel | None = None,
                      clearance: float = 0.0) -> np.ndarray:
    """(K,) the deepest depth (m) at which no gripper box of each grasp reaches below the plane (as in
    `collides_with_plane`, with the grasp's own width and height): inf where deepening never lowers a finger (the
    approach does not descend), -inf where the palm, the tail or the fingers at depth 0 already reach below it.

    Only the fingers' front faces move with the depth, and for d >= 0 a finger's lowest corner sinks by d times the
    approach's downward component, so the limit is closed-form."""
    n = _unit_normal(plane_normal)
    if len(grasps) == 0:
        return np.zeros(0)
    lowest, half, n_G = _lowest_corners(grasps, plane_point, n, np.zeros(len(grasps)), gripper)  # at depth 0
    # At depth 0 the fingers' front faces lie at x = 0: they count even where their length (back) is zero.
    real = np.all(half[:, :, 1:] > 0, axis=2) & ((half[:, :, 0] > 0) | (np.arange(4) < 2))
    room = np.where(real, lowest - clearance, np.inf)
    descent = np.maximum(-n_G[:, 0], 0.0)  # how fast a fingertip sinks per metre of depth
    with np.errstate(divide="ignore", invalid="ignore"):
        finger_limit = np.where(descent[:, None] > 0, room[:, :2] / descent[:, None], np.inf)
    limit = finger_limit.min(axis=1)
    return np.where(np.any(room < 0, axis=1), -np.inf, limit)


def check_grasps(points: np.ndarray, grasps: GraspSet, gripper: GripperModel | None = None, min_between: int = 10,
                 between_margin: float = 0.0, chunk: int = _CHUNK) -> GripperCheck:
    """Collision and emptiness of K grasps against N points, both in the same frame F.

    points: (N, 3) float, frame F, metres. A grasp collides when a point lies inside a finger, the palm or the tail;
    it is empty when fewer than `min_between` points lie in the closing region (|y| <= w/2 - between_margin, see
    the module docstring). Widths are clipped to [0, gripper.max_width]. Empty K or N are fine. To check several
    grasp sets against the same points, index them once with `PointChecker`.
    """
    return PointChecker(points, gripper, chunk).check(grasps, min_between, between_margin)


class PointChecker:
    """Points indexed once for `check_grasps` on many grasp sets (the detector checks its candidates block by
    block, in score order). With the compiled kernels (`flexlog.compiled`) the points are sorted into a dense grid
    of 1 cm cells and each grasp tests the points of the cells around its gripper; otherwise the plain numpy path
    (cells, a KD-tree over their centroids, chunks of at most `chunk` point-grasp pairs) runs. Same counts."""

    def __init__(self, points: np.ndarray, gripper: GripperModel | None = None, chunk: int = _CHUNK):
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self.gripper = gripper or GripperModel()
        self.chunk = max(int(chunk), 1)
        self._grid = None  # the compiled path's index, built on first use
        self._cells = None  # the plain path's

    def check(self, grasps: GraspSet, min_between: int = 10, between_margin: float = 0.0) -> GripperCheck:
        k = len(grasps)
        n_between = np.zeros(k, dtype=np.int64)
        n_colliding = np.zeros(k, dtype=np.int64)
        if k and len(self.points):
            if compiled.enabled():
                self._count_compiled(grasps, float(between_margin), n_between, n_colliding)
            else:
                if self._cells is None:
                    cells = _Cells(self.points, _CELL_SIZE)
                    self._cells = (cells, cKDTree(cells.centroid))
                _count(*self._cells, grasps, self.gripper, float(between_margin), self.chunk, n_between,
                       n_colliding)
        return GripperCheck(n_colliding > 0, n_between < min_between, n_between, n_colliding)

    def _count_compiled(self, grasps: GraspSet, margin: float, n_between: np.ndarray, n_colliding: np.ndarray):
        if self._grid is None:
            self._grid = _grid(self.points)
        points, start, dims, lo, size = self._grid
        g = self.gripper
        hw = np.clip(grasps.width, 0.0, g.max_width) / 2
        compiled.gripper_counts(points, start, dims, lo, size, np.ascontiguousarray(grasps.R),
                                np.ascontiguousarray(grasps.t), hw, np.ascontiguousarray(grasps.depth),
                                grasps.height / 2, g.finger_width, g.back, g.palm_depth, g.tail_length, margin,
                                n_between, n_colliding)


_MAX_GRID_CELLS = 1 << 23


def _grid(points: np.ndarray):
    """(points sorted by cell, cell starts (n_cells + 1,), dims (3,), lower corner (3,), cell edge) of a dense grid
    of `_CELL_SIZE` cells (coarser when the cloud's extent would need more than `_MAX_GRID_CELLS`)."""
    lo = points.min(axis=0)
    extent = points.max(axis=0) - lo
    size = _CELL_SIZE
    while np.prod(np.floor(extent / size) + 1) > _MAX_GRID_CELLS:
        size *= 2
    ijk = np.floor((points - lo) / size).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(key, kind="stable")
    start = np.zeros(int(np.prod(dims)) + 1, dtype=np.int64)
    np.cumsum(np.bincount(key, minlength=len(start) - 1), out=start[1:])
    return np.ascontiguousarray(points[order]), start, dims.astype(np.int64), lo, float(size)


class _Cells:
    """Points sorted into cubic cells of edge `size`: `order` sorts the points by cell, cell c holds
    order[start[c]:start[c] + count[c]], its points lie within `radius[c]` of `centroid[c]`."""

    def __init__(self, points: np.ndarray, size: float):
        ijk = np.floor(points / size).astype(np.int64)
        ijk -= ijk.min(axis=0)
        dims = ijk.max(axis=0) + 1
        key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        self.order = np.argsort(key, kind="stable")
        key = key[self.order]
        self.start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        self.count = np.diff(np.r_[self.start, len(key)])
        self.sorted_points = points[self.order]
        self.centroid = np.add.reduceat(self.sorted_points, self.start, axis=0) / self.count[:, None]
        spread = np.linalg.norm(self.sorted_points - np.repeat(self.centroid, self.count, axis=0), axis=1)
        self.radius = np.maximum.reduceat(spread, self.start)


def _to_grasp_frames(p: np.ndarray, counts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 3) points p, grouped by grasp (the first counts[0] belong to grasp 0, ...), expressed in their grasp's
    frame: R_k^T (p - t_k). A loop of small matrix products beats a gathered (n, 3, 3) einsum here."""
    out = np.empty_like(p)
    stop = np.cumsum(counts)
    for k in np.flatnonzero(counts):
        a, b = stop[k] - counts[k], stop[k]
        out[a:b] = (p[a:b] - t[k]) @ R[k]
    return out


def _flat_ranges(start: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Concatenation of arange(start[i], start[i] + count[i])."""
    total = int(count.sum())
    offsets = np.repeat(np.cumsum(count) - count, count)
    return np.repeat(start, count) + (np.arange(total) - offsets)


def _blocks(counts: np.ndarray, limit: int):
    """Consecutive slices [a, b) of `counts` whose sums stay <= limit (a single item may exceed it)."""
    cum = np.cumsum(counts)
    a = 0
    while a < len(counts):
        base = cum[a - 1] if a else 0
        b = max(int(np.searchsorted(cum, base + limit, side="right")), a + 1)
        yield a, b
        a = b


def _count(cells: "_Cells", tree: cKDTree, grasps, g: GripperModel, margin: float, chunk: int, n_between,
           n_colliding):
    R, t = grasps.R, grasps.t
    hw = np.clip(grasps.width, 0.0, g.max_width) / 2
    d, hh = grasps.depth, grasps.height / 2
    f, b, p, tail = g.finger_width, g.back, g.palm_depth, g.tail_length
    front = np.maximum(d, -b)
    # Region A = fingers + palm + closing region (one box), region B = the tail; a ball centred on the x axis
    # holds both.
    a_half_y = np.maximum(hw + f, hw - margin)
    x_lo = -b - p - tail
    centre_x = (x_lo + front) / 2
    radius = np.linalg.norm(np.column_stack([(front - x_lo) / 2, a_half_y, hh]), axis=1)
    centres = t + R[:, :, 0] * centre_x[:, None]

    reach = radius + cells.radius.max()
    for g0 in range(0, len(grasps), _GRASP_BLOCK):
        g1 = min(g0 + _GRASP_BLOCK, len(grasps))
        near = tree.query_ball_point(centres[g0:g1], reach[g0:g1], return_sorted=False)
        lengths = np.fromiter((len(c) for c in near), dtype=np.int64, count=g1 - g0)
        if lengths.sum() == 0:
            continue
        cell_of_pair = np.concatenate([np.asarray(c, dtype=np.int64) for c in near if len(c)])
        grasp_of_pair = np.repeat(np.arange(g0, g1), lengths)
        # Cull cells whose ball misses both regions (boxes inflated by the cell radius, in G).
        q = _to_grasp_frames(cells.centroid[cell_of_pair], lengths, R[g0:g1], t[g0:g1])
        r, gi = cells.radius[cell_of_pair], grasp_of_pair
        keep = (np.abs(q[:, 2]) <= hh[gi] + r) & (q[:, 0] >= x_lo - r) & (q[:, 0] <= front[gi] + r)
        in_a = (q[:, 0] >= -b - p - r) & (np.abs(q[:, 1]) <= a_half_y[gi] + r)
        keep &= in_a | ((q[:, 0] <= -b - p + r) & (np.abs(q[:, 1]) <= f / 2 + r)) if tail > 0 else in_a
        grasp_of_pair, cell_of_pair = grasp_of_pair[keep], cell_of_pair[keep]
        counts = cells.count[cell_of_pair]
        points_per_grasp = np.bincount(grasp_of_pair - g0, weights=counts, minlength=g1 - g0).astype(np.int64)
        pairs_per_grasp = np.bincount(grasp_of_pair - g0, minlength=g1 - g0)
        pair_stop = np.cumsum(pairs_per_grasp)
        # Exact test of the points of the kept cells, a few grasps at a time (about `chunk` points).
        for a, e in _blocks(points_per_grasp, chunk):
            pa, pe = (pair_stop[a - 1] if a else 0), pair_stop[e - 1]
            if pe == pa:
                continue
            idx = _flat_ranges(cells.start[cell_of_pair[pa:pe]], counts[pa:pe])
            per_grasp = points_per_grasp[a:e]
            q = _to_grasp_frames(cells.sorted_points[idx], per_grasp, R[g0 + a:g0 + e], t[g0 + a:g0 + e])
            local = np.repeat(np.arange(e - a), per_grasp)
            x, ay = q[:, 0], np.abs(q[:, 1])
            hw_i, d_i = np.repeat(hw[g0 + a:g0 + e], per_grasp), np.repeat(d[g0 + a:g0 + e], per_grasp)
            in_z = np.abs(q[:, 2]) < np.repeat(hh[g0 + a:g0 + e], per_grasp)
            in_x = (x > -b) & (x < d_i)
            hit = (in_x & (ay > hw_i) & (ay < hw_i + f)) | ((x <= -b) & (x > -b - p) & (ay < hw_i + f))
            if tail > 0:
                hit |= (x <= -b - p) & (x > x_lo) & (ay < f / 2)
            between = in_z & in_x & (ay <= hw_i - margin)
            n_colliding[g0 + a:g0 + e] += np.bincount(local[in_z & hit], minlength=e - a)
            n_between[g0 + a:g0 + e] += np.bincount(local[between], minlength=e - a)
