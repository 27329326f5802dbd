"""Point operations on batched clouds: farthest point sampling, ball query, k-nearest neighbours, voxel grid.

Tensors in, tensors out, on the input's own device; nothing here names a device. Every operation is a plain
vectorised torch computation; on CPU tensors `farthest_point_sample` runs the same algorithm as a compiled kernel
(`flexlog.compiled`), or as a numpy kernel where numba is off, because FPS is 511 dependent small steps and
torch's per-call overhead dominates there.

Determinism: no operation draws random numbers. Where a "random" subset is wanted (`ball_query(overflow="random")`,
`thin_mask`) it comes from a fixed integer hash of the point index (murmur3's 32-bit finaliser), so the same
cloud gives the same subset on every run and every device, and overlapping balls agree on which points they keep.
"""

from typing import Literal

import numpy as np
import torch

from flexlog import compiled

_M32 = 0xFFFFFFFF


def _hash32_torch(index: torch.Tensor) -> torch.Tensor:
    """murmur3 fmix32 of int64 indices, as int64 values in [0, 2**32)."""
    h = (index.to(torch.int64) + 0x9E3779B9) & _M32
    h = h ^ (h >> 16)
    h = (h * 0x85EBCA6B) & _M32  # int64 products wrap mod 2**64; the low 32 bits are exact
    h = h ^ (h >> 13)
    h = (h * 0xC2B2AE35) & _M32
    return h ^ (h >> 16)


def hash_uniform(index: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random numbers in [0, 1) of integer indices (float64), the numpy twin of the hash used
    by `ball_query(overflow="random")`."""
    h = (np.asarray(index, dtype=np.uint64) + np.uint64(0x9E3779B9)) & np.uint64(_M32)
    h ^= h >> np.uint64(16)
    h = (h * np.uint64(0x85EBCA6B)) & np.uint64(_M32)
    h ^= h >> np.uint64(13)
    h = (h * np.uint64(0xC2B2AE35)) & np.uint64(_M32)
    h ^= h >> np.uint64(16)
    return h.astype(np.float64) / 2.0**32


_hash_cache = np.zeros(0, dtype=np.float32)


def _hash_values(n: int) -> np.ndarray:
    """(n,) float32 hash_uniform(0..n-1), computed once and cached."""
    global _hash_cache
    if len(_hash_cache) < n:
        _hash_cache = hash_uniform(np.arange(max(n, 2 * len(_hash_cache)))).astype(np.float32)
    return _hash_cache[:n]


def thin_mask(n: int, keep: int) -> np.ndarray:
    """(n,) bool: a deterministic pseudo-random subset of about `keep` of n points (all of them when keep >= n):
    point i is kept when hash_uniform(i) < keep / n (the hash values are computed once and cached)."""
    if keep >= n:
        return np.ones(n, dtype=bool)
    return _hash_values(n) < np.float32(keep / n)


def thin(points: np.ndarray, keep: int) -> np.ndarray:
    """points[thin_mask(len(points), keep)] for points (n, 3) float32, in their order: one compiled pass where the
    kernels are on (no separate mask and boolean index), else the mask."""
    n = len(points)
    if keep >= n:
        return points
    if compiled.enabled() and points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 3:
        out = np.empty_like(points)
        kept = compiled.take_below(np.ascontiguousarray(points), _hash_values(n), np.float32(keep / n), out)
        return out[:kept]
    return points[thin_mask(n, keep)]


def in_box(points: np.ndarray, R: np.ndarray, t: np.ndarray, lo, hi) -> np.ndarray:
    """(N,) bool: the points (N, 3) whose image R p + t (in float64) lies in the box [lo, hi] (`compiled.in_box`
    where the kernels are on)."""
    if compiled.enabled():
        return compiled.in_box(points, R, t, lo, hi)
    p = np.asarray(points, dtype=np.float64) @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64)
    return np.all((p >= np.asarray(lo)) & (p <= np.asarray(hi)), axis=1)


def detection_clouds(depth: np.ndarray, intrinsics, keep: int | None, stride: int, box=None):
    """(thin(cloud, keep) (all of it when keep is None), the cloud of the pixels whose row and column are multiples
    of stride, and with box = (R, t, lo, hi) the (H, W) bool mask of the valid pixels whose point p has R p + t in
    [lo, hi], else None) of depth (H, W), checked, whose cloud is `geometry.depth_to_points`'. One compiled pass
    without the whole cloud where the kernels are on (`compiled.cloud_views`); the same arrays otherwise."""
    from flexlog.geometry import depth_to_points, pixel_factors, valid_depth_mask, valid_row_counts

    if compiled.enabled():
        n = int(valid_row_counts(depth).sum())
        threshold = np.float32(keep / n) if keep is not None and keep < n else np.float32(np.inf)
        return compiled.cloud_views(np.ascontiguousarray(depth), *pixel_factors(intrinsics), _hash_values(n),
                                    threshold, stride, box)
    points, pixels = depth_to_points(depth, intrinsics)
    on_grid = (pixels[:, 0] % stride == 0) & (pixels[:, 1] % stride == 0)
    allowed = None
    if box is not None:
        allowed = valid_depth_mask(depth)
        allowed[allowed] = in_box(points, *box)
    return (points if keep is None else thin(points, keep)), points[on_grid], allowed


# ----------------------------------------------------------------------------------------------------------------
# Farthest point sampling


_FPS_CPU_ENTRIES = 49152  # (rows x points) per numpy FPS pass: 96 rows of 512, small enough to stay in cache


def farthest_point_sample(points: torch.Tensor, m: int, start: str | int | torch.Tensor = "first",
                          counts: torch.Tensor | None = None) -> torch.Tensor:
    """Greedy farthest point sampling of m indices per batch row.

    points: (B, N, 3) float tensor; m >= 1; start: "first" (index 0 of every row), an int, or a (B,) integer
    tensor of start indices; counts: optional (B,) integer tensor, the number of valid points of each row (points
    at index >= counts[b] are padding and are never picked). Returns (B, m) int64 indices on points' device.

    Pick 0 is the start point; pick i is the point farthest (Euclidean) from picks 0..i-1, ties to the lowest index.
    So the first m' < m picks are exactly what FPS to m' returns (the prefix property). A row with fewer than m
    valid points returns all of them in FPS order, then repeats that order cyclically (pick i = pick i mod count);
    a row with no valid point returns zeros. Deterministic.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"farthest_point_sample: points must be (B, N, 3), got {tuple(points.shape)}")
    if m < 1:
        raise ValueError(f"farthest_point_sample: m must be >= 1, got {m}")
    B, N, _ = points.shape
    device = points.device
    if counts is None:
        counts_t = torch.full((B,), N, dtype=torch.int64, device=device)
    else:
        counts_t = torch.as_tensor(counts, device=device).to(torch.int64).reshape(-1).clamp(0, N)
        if counts_t.shape != (B,):
            raise ValueError(f"farthest_point_sample: counts must have shape ({B},), got {tuple(counts_t.shape)}")
    if isinstance(start, str):
        if start != "first":
            raise ValueError(f"farthest_point_sample: start must be 'first', an int or a (B,) tensor, got {start!r}")
        start_t = torch.zeros(B, dtype=torch.int64, device=device)
    else:
        start_t = torch.as_tensor(start, device=device).to(torch.int64).reshape(-1).expand(B).clone()
    if B == 0 or N == 0:
        return torch.zeros((B, m), dtype=torch.int64, device=device)
    has_points = counts_t > 0
    if bool(((start_t < 0) | (has_points & (start_t >= counts_t))).any()):
        raise ValueError("farthest_point_sample: every start index must be in [0, counts[b])")
    start_t = torch.where(has_points, start_t, torch.zeros_like(start_t))
    steps = int(min(m, int(counts_t.max())))
    if device.type == "cpu" and compiled.enabled():
        picks = torch.from_numpy(compiled.fps(points.detach().numpy(), m, steps, start_t.numpy(), counts_t.numpy()))
    elif device.type == "cpu":
        P, st, ct = points.detach().numpy(), start_t.numpy(), counts_t.numpy()
        rows = max(1, _FPS_CPU_ENTRIES // N)  # rows per pass: the working arrays stay in cache
        picks = torch.from_numpy(np.concatenate([_fps_numpy(P[s:s + rows], m, steps, st[s:s + rows], ct[s:s + rows])
                                                 for s in range(0, B, rows)]))
    else:
        picks = _fps_torch(points.detach(), m, steps, start_t, counts_t)
    return _cycle(picks, counts_t)


def _cycle(picks: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Rows with count < m: pick j >= count becomes pick j mod count (count 0: zeros)."""
    B, m = picks.shape
    j = torch.arange(m, device=picks.device).expand(B, m)
    c = counts.clamp(min=1)[:, None]
    src = torch.where(j < c, j, j % c)
    out = picks.gather(1, src)
    return torch.where(counts[:, None] > 0, out, torch.zeros_like(out))


def _fps_numpy(P: np.ndarray, m: int, steps: int, start: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The CPU kernel. Squared distances to the last pick q as one stacked matrix-vector product per step:
    [x, y, z, 1, |p|^2] . [-2 q, |q|^2, 1] = |p - q|^2 (3 numpy calls per step instead of 8), in coordinates
    relative to each row's start point (|p| <= the region's diameter), so the cancellation error stays near
    1e-9 m^2."""
    B, N, _ = P.shape
    ar = np.arange(B)
    X = (P - P[ar, start][:, None, :]).astype(np.float32)
    sq = np.einsum("bnk,bnk->bn", X, X)[..., None]
    one = np.ones((B, N, 1), dtype=np.float32)
    A = np.concatenate([X, one, sq], axis=-1)  # (B, N, 5)
    Q = np.concatenate([-2.0 * X, sq, one], axis=-1).reshape(B * N, 5)
    valid = np.arange(N)[None, :] < counts[:, None]
    dist = np.where(valid, np.float32(np.inf), np.float32(-np.inf)).astype(np.float32)
    out = np.zeros((B, m), dtype=np.int64)
    out[:, 0] = start
    d = np.empty((B, N, 1), dtype=np.float32)
    d2 = d[:, :, 0]
    offset = ar * N
    last = start.astype(np.int64)
    for i in range(1, steps):
        np.matmul(A, Q[offset + last][:, :, None], out=d)
        np.minimum(dist, d2, out=dist)
        last = dist.argmax(axis=1)
        out[:, i] = last
    return out


def _fps_torch(P: torch.Tensor, m: int, steps: int, start: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    B, N, _ = P.shape
    ar = torch.arange(B, device=P.device)
    X = (P - P[ar, start][:, None, :]).float()
    valid = torch.arange(N, device=P.device)[None, :] < counts[:, None]
    dist = torch.where(valid, torch.full((B, N), float("inf"), device=P.device),
                       torch.full((B, N), float("-inf"), device=P.device))
    out = torch.zeros((B, m), dtype=torch.int64, device=P.device)
    out[:, 0] = start
    last = start
    for i in range(1, steps):
        q = X[ar, last]  # (B, 3)
        d = ((X - q[:, None, :]) ** 2).sum(-1)
        torch.minimum(dist, d, out=dist)
        last = dist.argmax(dim=1)
        out[:, i] = last
    return out


# ----------------------------------------------------------------------------------------------------------------
# Ball query

_BALL_BLOCK = 1 << 20  # entries of one (centres x points) distance block
_BAND = 1e-5  # m^2: squared distances this close to r^2 are re-checked exactly in float64


def ball_query(points: torch.Tensor, centres: torch.Tensor, radius: float, n_max: int,
               overflow: Literal["first", "random"] = "first") -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the points within `radius` of each centre.

    points: (N, 3) float tensor; centres: (K, 3) on the same device; radius > 0 (same unit, metres); n_max >= 1.
    Returns idx (K, n_max) int64 and counts (K,) int64, the number of points with |p - c| <= radius (uncapped).
    Row k lists min(counts[k], n_max) indices in ascending order, then repeats its first index as padding
    (PointNet++'s convention); a row with no point is all zeros (check counts). When a ball holds more than n_max
    points, overflow="first" keeps the n_max lowest indices; overflow="random" keeps a deterministic pseudo-random
    subset of n_max (a Bernoulli draw by a hash of the point index with a little headroom, the excess then dropped
    evenly along the run), so it covers the whole ball rather than its first rows and overlapping balls mostly
    agree on which points they keep; still listed in ascending order.

    Method: dense squared distances |p|^2 - 2 p.c (+ |c|^2) by matrix products over blocks of centres, relative
    to the centres' mean, in float32, with an exact float64 decision for the points within 1e-5 m^2 of the sphere.
    When the points are ordered by y/z (a depth image's cloud in row-major order, as `depth_to_points` returns
    it; checked in O(N)), each ball only examines the index range of the image rows it can reach; otherwise every
    point is examined, O(K N); the cost follows the number of pairs found. Not a KD-tree: building one on a depth
    image's cloud costs more than the whole query, and it answers in Python lists. On CPU float32 points the
    compiled kernel (`flexlog.compiled`) gives the same result in one pass per centre over its row range.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"ball_query: points must be (N, 3), got {tuple(points.shape)}")
    if centres.ndim != 2 or centres.shape[1] != 3:
        raise ValueError(f"ball_query: centres must be (K, 3), got {tuple(centres.shape)}")
    if not radius > 0:
        raise ValueError(f"ball_query: radius must be > 0, got {radius}")
    if n_max < 1:
        raise ValueError(f"ball_query: n_max must be >= 1, got {n_max}")
    if overflow not in ("first", "random"):
        raise ValueError(f"ball_query: overflow must be 'first' or 'random', got {overflow!r}")
    device = points.device
    K, N = centres.shape[0], points.shape[0]
    if K == 0 or N == 0:
        return (torch.zeros((K, n_max), dtype=torch.int64, device=device),
                torch.zeros(K, dtype=torch.int64, device=device))
    if device.type == "cpu" and points.dtype == torch.float32 and compiled.enabled():
        return _ball_query_compiled(points, centres, float(radius), n_max, overflow)
    hit_k, hit_j, rank, counts = _ball_hits(points, centres, float(radius))
    # All (centre, point) pairs in the balls; one centre's pairs are contiguous, ascending in the point index, and
    # rank is the position inside that run.
    if overflow == "random":
        big = counts > n_max
        if bool(big.any()):
            # Bernoulli thinning by the point hash at a rate giving about n_max + 4 sqrt(n_max) + 8 survivors ...
            rate = ((n_max + 4.0 * n_max**0.5 + 8.0) / counts.clamp(min=1).double()).clamp(max=1.0)
            limit = (rate * 2.0**32).to(torch.int64)
            thinned = big[hit_k]
            keep = ~thinned
            keep[thinned] = _hash32_torch(hit_j[thinned]) < limit[hit_k[thinned]]
            kept_so_far = torch.cumsum(keep, 0)
            first = torch.arange(len(hit_k), device=device) - rank  # index of the run's first pair
            rank = kept_so_far - 1 - (kept_so_far[first] - keep[first].to(kept_so_far.dtype))
            hit_k, hit_j, rank = hit_k[keep], hit_j[keep], rank[keep]
            # ... then the excess e of a run of s survivors is dropped evenly (rank t goes when floor((t + 1) e / s)
            # steps up), so no part of the ball loses more than its share.
            s = torch.bincount(hit_k, minlength=K)[hit_k]
            e = (s - n_max).clamp(min=0)
            drops_before = rank * e // s.clamp(min=1)
            keep = (rank + 1) * e // s.clamp(min=1) == drops_before
            hit_k, hit_j, rank = hit_k[keep], hit_j[keep], (rank - drops_before)[keep]
    sel = rank < n_max
    idx = torch.zeros((K, n_max), dtype=torch.int64, device=device)
    idx.view(-1)[hit_k[sel] * n_max + rank[sel]] = hit_j[sel]
    n_listed = torch.bincount(hit_k[sel], minlength=K)
    col = torch.arange(n_max, device=device)[None, :]
    idx = torch.where(col < n_listed[:, None], idx, idx[:, :1])
    return idx, counts


def _ball_query_compiled(points: torch.Tensor, centres: torch.Tensor, radius: float, n_max: int, overflow: str):
    """`ball_query` by the compiled kernel (the same result): each centre scans its row range in one pass."""
    K, N = centres.shape[0], points.shape[0]
    ranges = _row_ranges(points, centres, radius)
    if ranges is None:
        lo, hi = np.zeros(K, dtype=np.int64), np.full(K, N, dtype=np.int64)
    else:
        lo, hi = (np.ascontiguousarray(r.numpy(), dtype=np.int64) for r in ranges)
    idx = np.zeros((K, n_max), dtype=np.int64)
    counts = np.zeros(K, dtype=np.int64)
    compiled.ball_query(np.ascontiguousarray(points.detach().numpy()), np.ascontiguousarray(
        centres.detach().numpy(), dtype=np.float64), radius * radius, n_max, overflow == "random",
        n_max + 4.0 * n_max**0.5 + 8.0, lo, hi, idx, counts)
    return torch.from_numpy(idx), torch.from_numpy(counts)


def _row_ranges(points: torch.Tensor, centres: torch.Tensor, radius: float):
    """(lo, hi) index ranges of points that can lie in each ball, when the points are ordered by y/z (a depth
    image's cloud in row-major order is: y/z = (v - cy) / fy); None for any other cloud.

    With z > 0 everywhere and y/z non-decreasing up to eps (no later point more than eps below an earlier one),
    a binary search for t - eps returns an index before which every key is < t. A ball wholly in front of the
    camera (c_z > r) spans y/z in [tan(phi - alpha), tan(phi + alpha)], phi = atan2(c_y, c_z),
    alpha = asin(r / |(c_y, c_z)|): the tangents from the origin to its (y, z) shadow."""
    N = points.shape[0]
    if N < 2:
        return None
    if points.device.type == "cpu" and compiled.enabled():  # one pass instead of five torch calls
        key_np, ahead_of_camera, eps = compiled.row_keys(np.ascontiguousarray(points.detach().numpy()))
        if not ahead_of_camera:
            return None
        key = torch.from_numpy(key_np)
    else:
        z = points[:, 2]
        if not bool((z > 0).all()):
            return None
        key = (points[:, 1] / z).contiguous()
        eps = float((torch.cummax(key, 0).values - key).max())
    if not eps <= 1e-4:
        return None
    c = centres.double()
    rho = torch.hypot(c[:, 1], c[:, 2])
    ahead = c[:, 2] > radius
    phi = torch.atan2(c[:, 1], c[:, 2])
    alpha = torch.asin((radius / rho.clamp(min=radius)).clamp(max=1.0))
    margin = eps + 1e-6 + 1e-6 * key.abs().max().double()
    t_lo = (torch.tan(phi - alpha) - margin).to(key.dtype)
    t_hi = (torch.tan(phi + alpha) + margin).to(key.dtype)
    lo = torch.searchsorted(key, t_lo, right=False)
    hi = torch.searchsorted(key, t_hi, right=True)
    lo = torch.where(ahead, lo, torch.zeros_like(lo))
    hi = torch.where(ahead, hi, torch.full_like(hi, N))
    return lo, hi


def _ball_hits(points: torch.Tensor, centres: torch.Tensor, radius: float):
    """All (centre k, point j) pairs with |p - c| <= radius, the rank of each pair among its centre's pairs, and the
    counts (K,). A centre's pairs are contiguous and ascending in j (centres come in block order)."""
    device = points.device
    K, N = centres.shape[0], points.shape[0]
    work = torch.float64 if points.dtype == torch.float64 else torch.float32
    mu = centres.double().mean(0)
    C = (centres.double() - mu).to(work)
    thr = radius * radius - (C * C).sum(1)  # inside <=> |p|^2 - 2 p.c <= r^2 - |c|^2 (relative to mu)
    ranges = _row_ranges(points, centres, radius)
    if ranges is None:
        order, lo, hi = list(range(K)), [0] * K, [N] * K
    else:
        lo_t, hi_t = ranges
        order_t = torch.argsort(lo_t, stable=True)
        order = order_t.tolist()
        lo, hi = lo_t[order_t].tolist(), hi_t[order_t].tolist()
    # Blocks of consecutive centres (in that order) whose (centres x union range) fits _BALL_BLOCK entries.
    blocks, i = [], 0
    while i < K:
        a, b, j = lo[i], hi[i], i + 1
        while j < K and (j + 1 - i) * (max(b, hi[j]) - min(a, lo[j])) <= _BALL_BLOCK:
            a, b, j = min(a, lo[j]), max(b, hi[j]), j + 1
        blocks.append((i, j, a, b))
        i = j
    mu_w = mu.to(work)
    order_t = torch.tensor(order, dtype=torch.int64, device=device)
    ks, js, ranks = [], [], []
    for i, j, a, b in blocks:
        if b <= a:
            continue
        sel = order_t[i:j]
        P = points[a:b].to(work) - mu_w
        D = torch.addmm((P * P).sum(1)[None], C[sel], P.T, alpha=-2.0)
        D -= thr[sel][:, None]
        k, jj = torch.nonzero(D <= _BAND, as_tuple=True)
        band = D.view(-1)[k * (b - a) + jj] > -_BAND  # flat indices: 2-D advanced indexing is slow on CPU
        if bool(band.any()):  # the few points near the sphere: decide exactly
            d = points[jj[band] + a].double() - centres[sel[k[band]]].double()
            inside = torch.ones_like(band)
            inside[band] = (d * d).sum(1) <= radius * radius
            k, jj = k[inside], jj[inside]
        ks.append(sel[k])
        js.append(jj + a)
        n_rows = torch.bincount(k, minlength=len(sel))
        ranks.append(torch.arange(len(k), device=device) - (torch.cumsum(n_rows, 0) - n_rows)[k])
    if not ks:
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        return empty, empty, empty, torch.zeros(K, dtype=torch.int64, device=device)
    k = torch.cat(ks)
    return k, torch.cat(js), torch.cat(ranks), torch.bincount(k, minlength=K)


# ----------------------------------------------------------------------------------------------------------------
# k nearest neighbours

_KNN_CHUNK = 4096


def knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k nearest reference points of each query point, nearest first.

    query: (B, M, 3), ref: (B, N, 3) on the same device, 1 <= k <= N. Returns (B, M, k) int64 indices into ref's
    rows. Squared distances by a batched matrix product relative to each row's reference centroid.
    """
    if query.ndim != 3 or ref.ndim != 3 or query.shape[-1] != 3 or ref.shape[-1] != 3 \
            or query.shape[0] != ref.shape[0]:
        raise ValueError(f"knn: expected query (B, M, 3) and ref (B, N, 3), got {tuple(query.shape)} and "
                         f"{tuple(ref.shape)}")
    if not 1 <= k <= ref.shape[1]:
        raise ValueError(f"knn: k must be in [1, {ref.shape[1]}], got {k}")
    mu = ref.mean(1, keepdim=True)
    r = ref - mu
    q = query - mu
    sq_r = (r * r).sum(-1)[:, None, :]  # (B, 1, N); |q|^2 does not change the order along a row
    out = []
    for s in range(0, query.shape[1], _KNN_CHUNK):
        d = torch.baddbmm(sq_r, q[:, s:s + _KNN_CHUNK], r.transpose(1, 2), alpha=-2.0)
        out.append(d.topk(k, dim=-1, largest=False, sorted=True).indices)
    if not out:
        return torch.zeros((query.shape[0], 0, k), dtype=torch.int64, device=query.device)
    return torch.cat(out, dim=1)


# ----------------------------------------------------------------------------------------------------------------
# Voxel grid


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices (ascending) of one point per occupied voxel of edge `voxel`: the lowest-index point in each.

    points: (N, 3) array. A sort of packed (voxel key, index) int64 words.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"voxel_downsample: points must be (N, 3), got {points.shape}")
    if not voxel > 0:
        raise ValueError(f"voxel_downsample: voxel must be > 0, got {voxel}")
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    cols = [np.floor(np.ascontiguousarray(points[:, i]) / voxel).astype(np.int64) for i in range(3)]
    for c in cols:
        c -= c.min()
    spans = [int(c.max()) + 1 for c in cols]
    index_bits = max(1, (n - 1).bit_length())
    if sum(s.bit_length() for s in spans) + index_bits <= 62:
        key = (cols[0] * spans[1] + cols[1]) * spans[2] + cols[2]
        packed = np.sort((key << index_bits) | np.arange(n, dtype=np.int64))
        keys = packed >> index_bits
        first = packed[np.r_[True, keys[1:] != keys[:-1]]] & ((1 << index_bits) - 1)
    else:  # a huge extent: the slower general path
        _, first = np.unique(np.stack(cols, 1), axis=0, return_index=True)
    return np.sort(first).astype(np.int64)


def fit_support_plane(points: np.ndarray, threshold: float = 0.006, iterations: int = 100, min_share: float = 0.1,
                      rng: np.random.Generator | None = None, max_sample: int = 8000):
    """The dominant plane of a cloud (the table a camera looks at): (unit normal turned toward the camera at the
    origin, a point on it), or None when no plane holds `min_share` of the points.

    RANSAC: `iterations` planes through three random points of a sample of at most `max_sample` points, inliers
    within `threshold` (m); the best is refitted twice by least squares on its inliers in the whole cloud.
    Deterministic for a seeded `rng` (default: seed 0)."""
    rng = rng if rng is not None else np.random.default_rng(0)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) < 3:
        return None
    sample = points if len(points) <= max_sample else points[rng.choice(len(points), max_sample, replace=False)]
    idx = rng.integers(0, len(sample), (iterations, 3))
    a, b, c = sample[idx[:, 0]], sample[idx[:, 1]], sample[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-12
    if not ok.any():
        return None
    normals, a = normals[ok] / length[ok, None], a[ok]
    counts = (np.abs(sample @ normals.T - np.einsum("hj,hj->h", normals, a)) < threshold).sum(axis=0)
    best = int(np.argmax(counts))
    if counts[best] < min_share * len(sample):
        return None
    normal, point = normals[best], a[best]
    for _ in range(2):  # least squares on the inliers: the scatter matrix's least eigenvector (as the SVD's)
        inliers = points[np.abs((points - point) @ normal) < threshold]
        if len(inliers) < 3:
            return None
        point = inliers.mean(axis=0)
        centred = inliers - point
        normal = np.linalg.eigh(centred.T @ centred)[1][:, 0]
    return (-normal if normal @ point > 0 else normal), point
