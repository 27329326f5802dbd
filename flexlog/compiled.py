"""Compiled CPU kernels (numba) for the hot loops: the depth image's back-projection and workspace mask, the
detection's clouds in one pass, the heatmap guidance's per-cell peaks, the thinning of the cloud, the ball query
of the regions and its row ranges, the farthest point sampling of the regions, the k nearest neighbours and the
neighbour max-pool and spread of the Local Grasp model, the gripper-box point counts of
`flexlog.gripper.check_grasps`, and the greedy NMS walk.

The optional fast backend of `flexlog.pointops` and `flexlog.gripper` (every point op keeps its plain
torch / numpy path, and these kernels give the same results). `AVAILABLE` is False when numba cannot be imported
or when the environment variable FLEXLOG_COMPILED=0 turns the kernels off; callers then take the plain path.
Kernels compile on first use and cache the machine code next to this file (`cache=True`: `warm_up()` took 6.3 s
the first time on this machine, then 0.45-0.48 s per process, numba's import included).

Each kernel states what it returns in the terms of its plain twin; the tests compare the two on random inputs.
"""

import functools
import os
import threading

import numpy as np

try:
    if os.environ.get("FLEXLOG_COMPILED", "1") == "0":
        raise ImportError("turned off by FLEXLOG_COMPILED=0")
    import numba
    from numba import njit, prange

    if "NUMBA_THREADING_LAYER" not in os.environ:
        # numba's own thread pool: no second OpenMP runtime beside torch's, and safe in forked workers. It must
        # not be entered from two threads at once, so every kernel runs behind one lock (`_serialised`).
        numba.config.THREADING_LAYER = "workqueue"
    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised by FLEXLOG_COMPILED=0
    AVAILABLE = False

    def njit(*args, **kwargs):  # noqa: D103 - a stand-in so the module still imports
        return (lambda f: f) if not args or not callable(args[0]) else args[0]

    prange = range


_LOCK = threading.Lock()  # numba's workqueue pool must not be entered from two threads at once


def enabled() -> bool:
    """Whether the compiled kernels are used (numba importable and FLEXLOG_COMPILED is not 0)."""
    return AVAILABLE


# ----------------------------------------------------------------------------------------------------------------
# k nearest neighbours on a distance matrix


@njit(cache=True, boundscheck=False, inline="always")
def _select_k(row, k, vals, idx):
    """idx[:k] = the indices of the k smallest entries of row (N >= k) float32, ascending; vals[:k] their values.
    Among equal values the lower index wins."""
    filled = 0  # vals[:filled]: the smallest so far, ascending
    for j in range(row.shape[0]):
        v = row[j]
        if filled < k:
            t = filled
            filled += 1
        elif v < vals[k - 1]:  # strictly smaller: on a tie the earlier (lower) index stays
            t = k - 1
        else:
            continue
        while t > 0 and vals[t - 1] > v:
            vals[t] = vals[t - 1]
            idx[t] = idx[t - 1]
            t -= 1
        vals[t] = v
        idx[t] = j


@njit(cache=True, fastmath=True, boundscheck=False, inline="always")
def _row_distances(x, y, z, qx, qy, qz, out):
    for j in range(out.shape[0]):
        dx = x[j] - qx
        dy = y[j] - qy
        dz = z[j] - qz
        out[j] = dx * dx + dy * dy + dz * dz


@njit(cache=True, fastmath=True, boundscheck=False, inline="always")
def _select_k_bounded(row, k, vals, idx, mins, cand_v, cand_i):
    """`_select_k` (the same indices in the same order) for a row of n >= 4k entries with fewer branches: the
    largest of the minima of k interleaved groups (entries j = g mod k) bounds the k-th smallest entry from above
    (each group holds an entry at most that large), so the insertion runs over the entries within that bound
    only, a few times k of them, which a branch-free pass gathers. mins: (k,), cand_v, cand_i: (n,) scratch."""
    n = row.shape[0]
    rows = n // k
    mins[:] = row[:k]
    for q in range(1, rows):  # column minima of the (rows, k) view: vectorised
        base = q * k
        for g in range(k):
            mins[g] = min(mins[g], row[base + g])
    for j in range(rows * k, n):
        mins[j - rows * k] = min(mins[j - rows * k], row[j])
    bound = mins.max()
    c = 0
    for j in range(n):  # the candidates in index order, so that ties resolve as in `_select_k`
        cand_v[c] = row[j]
        cand_i[c] = j
        c += row[j] <= bound
    _select_k(cand_v[:c], k, vals, idx)
    for q in range(k):
        idx[q] = cand_i[idx[q]]


@njit(cache=True, parallel=True, boundscheck=False)
def _nearest_first(x, y, z, m, n, k):
    """(R, m, k) int64: for each of the first m points of each set, the indices (in no particular order) of its k
    nearest among the set's first n points, itself included. x, y, z: (R, >= n) float32 coordinates."""
    R = x.shape[0]
    out = np.empty((R, m, k), dtype=np.int64)
    bounded = n >= 4 * k  # the branch-light selection pays where the row is several times longer than k
    for r in prange(R):
        d = np.empty(n, dtype=np.float32)
        vals = np.empty(k, dtype=np.float32)
        idx = np.empty(k, dtype=np.int64)
        mins = np.empty(k, dtype=np.float32)
        cand_v = np.empty(n, dtype=np.float32)
        cand_i = np.empty(n, dtype=np.int64)
        xr, yr, zr = x[r, :n], y[r, :n], z[r, :n]
        for i in range(m):
            _row_distances(xr, yr, zr, xr[i], yr[i], zr[i], d)
            if bounded:
                _select_k_bounded(d, k, vals, idx, mins, cand_v, cand_i)
            else:
                _select_k(d, k, vals, idx)
            out[r, i, :] = idx
    return out


def nearest_first(xyz: np.ndarray, m: int, n: int, k: int) -> np.ndarray:
    """(R, m, k) int64: the k nearest neighbours among points 0..n-1 of each of points 0..m-1 of every set of xyz
    (R, >= n, 3) float32, by squared distance from float32 coordinate differences; among equal distances the lower
    index wins. The plain path's twin: torch.topk over `flexlog.model.squared_distances` (the same sets up to
    rounding in near-ties), without its (R, m, n) matrix."""
    x, y, z = (np.ascontiguousarray(xyz[:, :n, i], dtype=np.float32) for i in range(3))
    with _LOCK:
        return _nearest_first(x, y, z, int(m), int(n), int(k))


def group_pool(f: np.ndarray, g: np.ndarray, neighbours: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """(g_max (K, m, C) float32, sigma (K,) float32) for f (K, n, c), g (K, n, C) float32 and neighbours (K, m, k)
    int64: g_max[b, i] = the max over j of g[b, neighbours[b, i, j]] (PointMLP's max-pool over the grouped
    neighbours, without the (K, m, k, C) copy), and sigma[b] = the unbiased std over all (i, j, channel) of
    f[b, neighbours[b, i, j]] - f[b, i], plus eps (`flexlog.model._grouped_std`'s identity, here in float64)."""
    with _LOCK:
        return _group_pool(f, g, neighbours, np.float64(eps))


@njit(cache=True, parallel=True, boundscheck=False)
def _group_pool(f, g, neighbours, eps):
    K, m, k = neighbours.shape
    n, c, C = f.shape[1], f.shape[2], g.shape[2]
    g_max = np.empty((K, m, C), dtype=np.float32)
    sigma = np.empty(K, dtype=np.float32)
    for b in prange(K):
        # The spread from sum |f_j - f_i|^2 = sum (|f_j|^2 + |f_i|^2) - 2 <f_i, sum_j f_j> and the plain sums
        # of the entries: per neighbour one vectorised addition of its row instead of a difference, a square and
        # two sums per entry. All in float64.
        fb = f[b]
        squares = np.empty(n, dtype=np.float64)
        totals = np.empty(n, dtype=np.float64)
        for p in range(n):
            sq = 0.0
            tot = 0.0
            for q in range(c):
                v = np.float64(fb[p, q])
                sq += v * v
                tot += v
            squares[p] = sq
            totals[p] = tot
        neighbour_sum = np.empty(c, dtype=np.float64)
        sum_sq = 0.0
        sum_d = 0.0
        for i in range(m):
            row = g_max[b, i]
            row[:] = g[b, neighbours[b, i, 0]]
            for j in range(1, k):
                src = g[b, neighbours[b, i, j]]
                for q in range(C):
                    if src[q] > row[q]:
                        row[q] = src[q]
            neighbour_sum[:] = 0.0
            for j in range(k):
                p = neighbours[b, i, j]
                other = fb[p]
                for q in range(c):
                    neighbour_sum[q] += other[q]
                sum_sq += squares[p]
                sum_d += totals[p]
            dot = 0.0
            for q in range(c):
                dot += neighbour_sum[q] * fb[i, q]
            sum_sq += k * squares[i] - 2.0 * dot
            sum_d -= k * totals[i]
        count = m * k * c
        var = (sum_sq - sum_d * sum_d / count) / max(count - 1, 1)
        sigma[b] = np.sqrt(max(var, 0.0) + 1e-12) + eps
    return g_max, sigma


# ----------------------------------------------------------------------------------------------------------------
# Farthest point sampling


@njit(cache=True, fastmath=True, boundscheck=False, inline="always")
def _squared_distances_to(x, y, z, qx, qy, qz, out):
    for j in range(x.shape[0]):
        dx = x[j] - qx
        dy = y[j] - qy
        dz = z[j] - qz
        out[j] = dx * dx + dy * dy + dz * dz


@njit(cache=True, boundscheck=False, inline="always")
def _lower_and_max(new, dist):
    """dist = min(dist, new) elementwise and its max, on int32 bit patterns (the order of non-negative float32
    values): integer min / max vectorise where numba's float ones do not."""
    best = np.int32(-2147483647)
    for j in range(new.shape[0]):
        a = new[j]
        b = dist[j]
        v = a if a < b else b
        dist[j] = v
        best = v if v > best else best
    return best


@njit(cache=True, boundscheck=False, inline="always")
def _first_equal(values, target):
    """The lowest j with values[j] == target (-1 if none), 16 entries per test."""
    N = values.shape[0]
    for c in range(0, N - N % 16, 16):
        hit = False
        for j in range(c, c + 16):
            hit |= values[j] == target
        if hit:
            for j in range(c, c + 16):
                if values[j] == target:
                    return j
    for j in range(N - N % 16, N):
        if values[j] == target:
            return j
    return -1


@njit(cache=True, parallel=True, boundscheck=False)
def _fps(P, m, steps, start, counts, out):
    """`pointops.farthest_point_sample`'s picks 0..steps-1 of each row b (before its cycling of short rows): pick 0
    = start[b], pick i = the valid point (index < counts[b]) farthest from picks 0..i-1, ties to the lowest index.
    Squared distances in float32, in coordinates relative to the start point (exact differences, no expansion);
    the running minimum as int32 bit patterns, -1 for padding (below every distance), +inf's bits for unvisited."""
    B, N, _ = P.shape
    for b in prange(B):
        n = counts[b]
        s = start[b]
        x = np.empty(N, np.float32)
        y = np.empty(N, np.float32)
        z = np.empty(N, np.float32)
        d = np.empty(N, np.float32)
        bits = d.view(np.int32)
        dist = np.empty(N, np.int32)
        for j in range(N):
            x[j] = P[b, j, 0] - P[b, s, 0]
            y[j] = P[b, j, 1] - P[b, s, 1]
            z[j] = P[b, j, 2] - P[b, s, 2]
            dist[j] = 2139095040 if j < n else -1  # the bits of +inf; -1: never picked
        last = s
        out[b, 0] = last
        for i in range(1, steps):
            _squared_distances_to(x, y, z, x[last], y[last], z[last], d)
            last = max(_first_equal(dist, _lower_and_max(bits, dist)), 0)
            out[b, i] = last


def fps(points: np.ndarray, m: int, steps: int, start: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(B, m) int64: picks 0..steps-1 of the farthest point sampling of points (B, N, 3) float32 from start (B,)
    among the first counts (B,) points of each row (counts > 0 where start must be valid); columns >= steps are
    zero (`pointops.farthest_point_sample` cycles them)."""
    out = np.zeros((points.shape[0], m), dtype=np.int64)
    with _LOCK:
        _fps(np.ascontiguousarray(points, dtype=np.float32), m, steps, np.ascontiguousarray(start, dtype=np.int64),
             np.ascontiguousarray(counts, dtype=np.int64), out)
    return out


# ----------------------------------------------------------------------------------------------------------------
# The gripper's boxes against points


@njit(cache=True, parallel=True)
def _gripper_counts(points, cell_start, dims, lo, size, R, t, hw, d, hh, f, b, p, tail, margin, n_between,
                   n_colliding):
    """Per grasp k, the points inside a finger, the palm or the tail (n_colliding) and in the closing region
    (n_between), with `flexlog.gripper`'s inequalities (its module docstring); hw = half the clipped width.

    points: (N, 3) float64 sorted by cell, cell c = (i * dims[1] + j) * dims[2] + l of edge `size` from corner lo
    holding points[cell_start[c]:cell_start[c + 1]]. Each grasp visits the cells of the axis-aligned box around
    its gripper (fingers, palm, tail and closing region); the cells of one (i, j) column are one run."""
    K = R.shape[0]
    nx, ny, nz = dims[0], dims[1], dims[2]
    x_lo = -b - p - tail
    for k in prange(K):
        front = max(d[k], -b)
        half_y = max(hw[k] + f, hw[k] - margin)
        mn = np.full(3, np.inf)
        mx = np.full(3, -np.inf)
        for sx in (x_lo, front):
            for sy in (-half_y, half_y):
                for sz in (-hh[k], hh[k]):
                    for a in range(3):
                        v = t[k, a] + R[k, a, 0] * sx + R[k, a, 1] * sy + R[k, a, 2] * sz
                        mn[a] = min(mn[a], v)
                        mx[a] = max(mx[a], v)
        i0 = max(int(np.floor((mn[0] - 1e-9 - lo[0]) / size)), 0)
        i1 = min(int(np.floor((mx[0] + 1e-9 - lo[0]) / size)), nx - 1)
        j0 = max(int(np.floor((mn[1] - 1e-9 - lo[1]) / size)), 0)
        j1 = min(int(np.floor((mx[1] + 1e-9 - lo[1]) / size)), ny - 1)
        l0 = max(int(np.floor((mn[2] - 1e-9 - lo[2]) / size)), 0)
        l1 = min(int(np.floor((mx[2] + 1e-9 - lo[2]) / size)), nz - 1)
        between = 0
        colliding = 0
        if l1 < l0:
            i1 = i0 - 1  # the box misses the grid
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                column = (i * ny + j) * nz
                for q in range(cell_start[column + l0], cell_start[column + l1 + 1]):
                    dx = points[q, 0] - t[k, 0]
                    dy = points[q, 1] - t[k, 1]
                    dz = points[q, 2] - t[k, 2]
                    z = dx * R[k, 0, 2] + dy * R[k, 1, 2] + dz * R[k, 2, 2]
                    if not abs(z) < hh[k]:
                        continue
                    x = dx * R[k, 0, 0] + dy * R[k, 1, 0] + dz * R[k, 2, 0]
                    ay = abs(dx * R[k, 0, 1] + dy * R[k, 1, 1] + dz * R[k, 2, 1])
                    in_x = x > -b and x < d[k]
                    if in_x and ay <= hw[k] - margin:
                        between += 1
                    if (in_x and ay > hw[k] and ay < hw[k] + f) or (x <= -b and x > -b - p and ay < hw[k] + f) \
                            or (tail > 0 and x <= -b - p and x > x_lo and ay < f / 2):
                        colliding += 1
        n_between[k] = between
        n_colliding[k] = colliding


# ----------------------------------------------------------------------------------------------------------------
# Depth image to points


@njit(cache=True, parallel=True)
def _backproject_valid(depth, x_factor, y_factor, offsets, points, pixels):
    """Row v's valid pixels (finite depth > 0), left to right, go to points[offsets[v]:offsets[v + 1]] as
    (x_factor[u] z, y_factor[v] z, z) float32 and to pixels as (u, v): `geometry.depth_to_points`' order."""
    H, W = depth.shape
    for v in prange(H):
        at = offsets[v]
        for u in range(W):
            z = depth[v, u]
            if np.isfinite(z) and z > 0:
                points[at, 0] = x_factor[u] * z
                points[at, 1] = y_factor[v] * z
                points[at, 2] = z
                pixels[at, 0] = u
                pixels[at, 1] = v
                at += 1


@njit(cache=True, boundscheck=False)
def _cloud_views(depth, x_factor, y_factor, hash_values, threshold, stride, R, t, lo, hi, boxed, thinned, sparse,
                 allowed):
    H, W = depth.shape
    i = 0
    n_thin = 0
    n_sparse = 0
    for v in range(H):
        on_row = v % stride == 0
        for u in range(W):
            z = depth[v, u]
            if not (np.isfinite(z) and z > 0):
                continue
            x = x_factor[u] * z
            y = y_factor[v] * z
            if hash_values[i] < threshold:
                thinned[n_thin, 0] = x
                thinned[n_thin, 1] = y
                thinned[n_thin, 2] = z
                n_thin += 1
            if on_row and u % stride == 0:
                sparse[n_sparse, 0] = x
                sparse[n_sparse, 1] = y
                sparse[n_sparse, 2] = z
                n_sparse += 1
            if boxed:
                ok = True
                for a in range(3):
                    c = R[a, 0] * np.float64(x) + R[a, 1] * np.float64(y) + R[a, 2] * np.float64(z) + t[a]
                    if c < lo[a] or c > hi[a]:
                        ok = False
                        break
                allowed[v, u] = ok
            i += 1
    return n_thin, n_sparse


def cloud_views(depth: np.ndarray, x_factor: np.ndarray, y_factor: np.ndarray, hash_values: np.ndarray,
                threshold: float, stride: int, box=None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """What a detection takes from the cloud of depth (H, W) float32, in one pass without the whole cloud: (the
    valid pixels' points whose hash_values (one per valid pixel, row-major) are below threshold, the points of
    the valid pixels whose row and column are multiples of stride, and with box = (R, t, lo, hi) the (H, W) bool
    mask of the valid pixels whose point p has R p + t in [lo, hi], else None). Points as `backproject_valid`
    makes them, each list in row-major order: `backproject_valid`'s cloud masked by `hash_values < threshold`, by
    the stride test on its pixels and by `in_box`."""
    count = len(hash_values)
    thinned = np.empty((count, 3), dtype=np.float32)
    sparse = np.empty((count, 3), dtype=np.float32)
    boxed = box is not None
    R, t, lo, hi = (np.asarray(a, dtype=np.float64) for a in box) if boxed else (np.eye(3), np.zeros(3),
                                                                                np.zeros(3), np.zeros(3))
    allowed = np.zeros(depth.shape if boxed else (1, 1), dtype=np.bool_)
    with _LOCK:
        n_thin, n_sparse = _cloud_views(depth, x_factor, y_factor, hash_values, np.float32(threshold), int(stride),
                                        np.ascontiguousarray(R), np.ascontiguousarray(t), lo, hi, boxed, thinned,
                                        sparse, allowed)
    return thinned[:n_thin], sparse[:n_sparse], allowed if boxed else None


def backproject_valid(depth: np.ndarray, x_factor: np.ndarray, y_factor: np.ndarray, row_counts: np.ndarray):
    """(points (N, 3) float32, pixels (N, 2) int64) of the valid pixels of depth (H, W) float32, row-major;
    row_counts: (H,) valid pixels per row; x_factor (W,), y_factor (H,) float32 (u - cx) / fx, (v - cy) / fy."""
    offsets = np.zeros(len(row_counts) + 1, dtype=np.int64)
    np.cumsum(row_counts, out=offsets[1:])
    points = np.empty((int(offsets[-1]), 3), dtype=np.float32)
    pixels = np.empty((int(offsets[-1]), 2), dtype=np.int64)
    with _LOCK:
        _backproject_valid(depth, x_factor, y_factor, offsets, points, pixels)
    return points, pixels


@njit(cache=True, parallel=True)
def _in_box(points, R, t, lo, hi, out):
    """out[i] = lo <= R points[i] + t <= hi on every axis (in float64): `pointops.in_box`."""
    for i in prange(len(points)):
        ok = True
        for a in range(3):
            c = R[a, 0] * np.float64(points[i, 0]) + R[a, 1] * np.float64(points[i, 1]) \
                + R[a, 2] * np.float64(points[i, 2]) + t[a]
            if c < lo[a] or c > hi[a]:
                ok = False
                break
        out[i] = ok


def in_box(points: np.ndarray, R: np.ndarray, t: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) bool: the points (N, 3) whose image R p + t (R (3, 3), t (3,) float64) lies in the box [lo, hi]."""
    out = np.empty(len(points), dtype=np.bool_)
    with _LOCK:
        _in_box(np.ascontiguousarray(points), np.ascontiguousarray(R, dtype=np.float64),
                np.ascontiguousarray(t, dtype=np.float64), np.asarray(lo, dtype=np.float64),
                np.asarray(hi, dtype=np.float64), out)
    return out


# ----------------------------------------------------------------------------------------------------------------
# The greedy NMS walk


@njit(cache=True, boundscheck=False)
def _nms_walk(t, R, alive, decision, kept, n_kept, j, k, d2, trace_min):
    N = t.shape[0]
    while j < N and n_kept < k:
        if not alive[j] or decision[j] == 0:
            j += 1
            continue
        if decision[j] < 0:
            break
        kept[n_kept] = j
        n_kept += 1
        for q in range(j + 1, N):
            if not alive[q]:
                continue
            dx, dy, dz = t[q, 0] - t[j, 0], t[q, 1] - t[j, 1], t[q, 2] - t[j, 2]
            if dx * dx + dy * dy + dz * dz >= d2:
                continue
            # trace(R_j^T R_q) and the same with R_q's jaws swapped (R_q Rx(pi): its y and z columns negated)
            first = R[q, 0, 0] * R[j, 0, 0] + R[q, 1, 0] * R[j, 1, 0] + R[q, 2, 0] * R[j, 2, 0]
            rest = 0.0
            for a in range(3):
                rest += R[q, a, 1] * R[j, a, 1] + R[q, a, 2] * R[j, a, 2]
            if first + rest > trace_min or first - rest > trace_min:
                alive[q] = False
        j += 1
    return j, n_kept


def nms_walk(t: np.ndarray, R: np.ndarray, alive: np.ndarray, decision: np.ndarray, kept: np.ndarray, n_kept: int,
             j: int, k: int, distance: float, angle: float) -> tuple[int, int]:
    """Greedy NMS over grasps sorted by score (t (N, 3), R (N, 3, 3) float64) from grasp j on, until k are kept or
    the walk meets a grasp still alive whose check is undecided (decision[j] -1; 0 fails, 1 passes). A kept grasp
    is appended to kept[n_kept:] and turns `alive` off for the later ones within `distance` whose rotation, the
    jaw swap included, is within `angle` (rad): the angle test of `grasp.rotation_angle_between` as a trace bound.
    Returns (the grasp it stopped at, or N; the number kept). alive and kept change in place."""
    with _LOCK:
        j, n = _nms_walk(t, R, alive, decision, kept, int(n_kept), int(j), int(k), float(distance) ** 2,
                         2.0 * np.cos(float(angle)) + 1.0)
    return int(j), int(n)


# ----------------------------------------------------------------------------------------------------------------
# Heatmap peaks


@njit(cache=True, parallel=True)
def _cell_argmax(image, allowed, restricted, c, arg, best):
    """For each c x c cell (ci, cj) of image (H, W) float32 padded with -inf to whole cells: best[ci, cj] = its max
    over the pixels that are allowed (all when not restricted; -inf elsewhere), arg = the row-major index within the
    cell of the first pixel holding it (0 when the cell has only -inf), as numpy's argmax over the cell."""
    H, W = image.shape
    Hc, Wc = best.shape
    for cell in prange(Hc * Wc):
        ci, cj = cell // Wc, cell % Wc
        top = -np.inf
        at = 0
        for r in range(c):
            y = ci * c + r
            if y >= H:
                break
            for q in range(c):
                x = cj * c + q
                if x >= W:
                    break
                if restricted and not allowed[y, x]:
                    continue
                v = image[y, x]
                if v > top:
                    top = v
                    at = r * c + q
        best[ci, cj] = top
        arg[ci, cj] = at


def cell_argmax(image: np.ndarray, allowed: np.ndarray | None, c: int) -> tuple[np.ndarray, np.ndarray]:
    """(arg, best), each (ceil(H / c), ceil(W / c)): the per-cell arg-max (row-major index within the cell) and max
    of image (H, W) float32 over the allowed pixels ((H, W) bool; None: all), -inf padding beyond the image."""
    H, W = image.shape
    shape = (-(-H // c), -(-W // c))
    arg = np.zeros(shape, dtype=np.int64)
    best = np.empty(shape, dtype=np.float32)
    restricted = allowed is not None
    with _LOCK:
        _cell_argmax(np.ascontiguousarray(image, dtype=np.float32),
                     np.ascontiguousarray(allowed) if restricted else np.zeros((1, 1), np.bool_), restricted, int(c),
                     arg, best)
    return arg, best


# ----------------------------------------------------------------------------------------------------------------
# Ball query


@njit(cache=True)
def _row_keys(points, key):
    """key[j] = y_j / z_j; returns (every z > 0, the largest drop max_j (max_{i <= j} key[i] - key[j])), as
    `pointops._row_ranges` computes them (nothing is written past the first z <= 0)."""
    top = -np.inf
    drop = 0.0
    for j in range(points.shape[0]):
        z = points[j, 2]
        if not z > 0:
            return False, np.inf
        k = points[j, 1] / z
        key[j] = k
        top = max(top, np.float64(k))
        drop = max(drop, top - np.float64(k))
    return True, drop


def row_keys(points: np.ndarray) -> tuple[np.ndarray, bool, float]:
    """(key (N,) y/z in points' dtype, whether every z > 0, the largest drop of key below its running maximum)."""
    key = np.empty(len(points), dtype=points.dtype)
    ok, drop = _row_keys(points, key)
    return key, bool(ok), float(drop)


@njit(cache=True)
def _hash32(j):
    """murmur3 fmix32 of a point index (as `pointops._hash32_torch`)."""
    m = np.uint64(0xFFFFFFFF)
    h = (np.uint64(j) + np.uint64(0x9E3779B9)) & m
    h ^= h >> np.uint64(16)
    h = (h * np.uint64(0x85EBCA6B)) & m
    h ^= h >> np.uint64(13)
    h = (h * np.uint64(0xC2B2AE35)) & m
    h ^= h >> np.uint64(16)
    return h


@njit(cache=True, inline="always")
def _in_ball(points, j, cx, cy, cz, r2):
    """|p_j - c|^2 <= r2, in float64."""
    dx = np.float64(points[j, 0]) - cx
    dy = np.float64(points[j, 1]) - cy
    dz = np.float64(points[j, 2]) - cz
    return dx * dx + dy * dy + dz * dz <= r2


@njit(cache=True, parallel=True)
def _ball_query(points, centres, r2, n_max, random, head, lo, hi, idx, counts):
    """`pointops.ball_query` for centre k over the points lo[k]:hi[k] (the rest cannot be in its ball): counts[k]
    = #{j : |p_j - c_k|^2 <= r2} (float64), idx[k] the listed indices (ascending, padded with the first; zeros
    when none). random: overflow="random" (head = n_max + 4 sqrt(n_max) + 8, the Bernoulli headroom)."""
    K = centres.shape[0]
    for k in prange(K):
        cx, cy, cz = centres[k, 0], centres[k, 1], centres[k, 2]
        count = 0
        for j in range(lo[k], hi[k]):
            if _in_ball(points, j, cx, cy, cz, r2):
                count += 1
        counts[k] = count
        if count == 0:
            continue
        inside = np.empty(count, dtype=np.int64)
        at = 0
        for j in range(lo[k], hi[k]):
            if _in_ball(points, j, cx, cy, cz, r2):
                inside[at] = j
                at += 1
        listed = count
        if random and count > n_max:
            limit = np.uint64(np.int64(min(head / count, 1.0) * 4294967296.0))
            s = 0
            for t in range(count):  # Bernoulli thinning by the point hash ...
                if _hash32(inside[t]) < limit:
                    inside[s] = inside[t]
                    s += 1
            e = max(s - n_max, 0)
            listed = 0
            for t in range(s):  # ... then the excess dropped evenly along the run
                if (t + 1) * e // s == t * e // s:
                    inside[listed] = inside[t]
                    listed += 1
        listed = min(listed, n_max)
        for t in range(listed):
            idx[k, t] = inside[t]
        for t in range(listed, n_max):
            idx[k, t] = inside[0]


@njit(cache=True, boundscheck=False)
def _take_below(points, values, threshold, out):
    """Writes the rows i of points (n, 3) with values[i] < threshold into out, in order; returns how many."""
    kept = 0
    for i in range(points.shape[0]):
        if values[i] < threshold:
            out[kept, 0] = points[i, 0]
            out[kept, 1] = points[i, 1]
            out[kept, 2] = points[i, 2]
            kept += 1
    return kept


def take_below(points: np.ndarray, values: np.ndarray, threshold, out: np.ndarray) -> int:
    """The rows of points (n, 3) float32 whose values (n,) float32 are below threshold, written in order into out
    (n, 3) float32; returns their number: out[:count] == points[values < threshold]."""
    return int(_take_below(points, values, np.float32(threshold), out))


def _serialised(kernel):
    """The kernel behind a lock: numba's workqueue pool must not be entered from two threads at once."""
    @functools.wraps(kernel)
    def call(*args):
        with _LOCK:
            return kernel(*args)
    return call


gripper_counts = _serialised(_gripper_counts)
ball_query = _serialised(_ball_query)


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, on tiny inputs, so the first detection is not slow."""
    if not AVAILABLE:
        return
    nearest_first(np.zeros((1, 4, 3), dtype=np.float32), 2, 4, 2)
    fps(np.zeros((1, 2, 3), np.float32), 2, 2, np.zeros(1, np.int64), np.full(1, 2, np.int64))
    row_keys(np.ones((2, 3), np.float32))
    cell_argmax(np.zeros((3, 3), np.float32), np.ones((3, 3), np.bool_), 2)
    for writeable in (True, False):  # a camera's image often comes read-only: numba types it apart
        depth = np.ones((1, 1), np.float32)
        depth.flags.writeable = writeable
        backproject_valid(depth, np.zeros(1, np.float32), np.zeros(1, np.float32), np.ones(1, np.int64))
    in_box(np.zeros((1, 3), np.float32), np.eye(3), np.zeros(3), -np.ones(3), np.ones(3))
    nms_walk(np.zeros((1, 3)), np.eye(3)[None], np.ones(1, np.bool_), np.ones(1, np.int8), np.zeros(1, np.int64), 0,
             0, 1, 0.03, 0.5)
    take_below(np.zeros((1, 3), np.float32), np.zeros(1, np.float32), 1.0, np.zeros((1, 3), np.float32))
    for writeable in (True, False):  # with or without a box, the kernel's argument types are the same
        depth = np.ones((1, 1), np.float32)
        depth.flags.writeable = writeable
        cloud_views(depth, np.zeros(1, np.float32), np.zeros(1, np.float32), np.zeros(1, np.float32), 1.0, 2)
    one_index = np.zeros(1, np.int64)
    ball_query(np.zeros((1, 3), np.float32), np.zeros((1, 3)), 1.0, 1, True, 13.0, one_index, one_index + 1,
               np.zeros((1, 1), np.int64), np.zeros(1, np.int64))
    group_pool(np.zeros((1, 4, 2), np.float32), np.zeros((1, 4, 2), np.float32), np.zeros((1, 2, 2), np.int64), 1e-5)
    one = np.ones(1)
    gripper_counts(np.zeros((1, 3)), np.array([0, 1], np.int64), np.ones(3, np.int64), np.zeros(3), 0.01,
                   np.eye(3)[None], np.zeros((1, 3)), one, one, one, 0.01, 0.02, 0.01, 0.04, 0.0,
                   np.zeros(1, np.int64), np.zeros(1, np.int64))

