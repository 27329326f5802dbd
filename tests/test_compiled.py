"""The compiled kernels (flexlog.compiled) give the plain torch / numpy paths' results."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from flexlog import compiled
from flexlog.grasp import GraspSet
from flexlog.gripper import GripperModel, PointChecker, check_grasps
from flexlog.model import LocalGraspModel, LoGConfig

needs_numba = pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not importable or FLEXLOG_COMPILED=0")


@pytest.fixture
def plain(monkeypatch):
    """Call the returned function to run code on the plain path."""
    def run(fn, *args, **kwargs):
        with monkeypatch.context() as m:
            m.setattr(compiled, "AVAILABLE", False)
            return fn(*args, **kwargs)
    return run


@needs_numba
def test_nearest_first_finds_the_k_nearest_of_each_leading_point_lower_index_on_ties():
    from flexlog.model import squared_distances

    rng = np.random.default_rng(0)
    xyz = rng.normal(0.0, 1.0, (4, 60, 3)).astype(np.float32)
    xyz[0, :] = xyz[0, 0]  # all points equal: the first k indices
    for m, n, k in ((20, 60, 8), (7, 20, 5), (3, 8, 8)):
        idx = compiled.nearest_first(xyz, m, n, k)
        assert idx.shape == (4, m, k) and np.all((idx >= 0) & (idx < n))
        assert all(len(set(row.tolist())) == k for row in idx.reshape(-1, k))
        assert sorted(idx[0, 0].tolist()) == list(range(k))
        # The k smallest float64 distances of each row, and the plain path's sets (torch.topk over the distance
        # matrix) wherever the k-th and (k+1)-th distances are not a near-tie.
        d = ((xyz[:, :m, None, :].astype(np.float64) - xyz[:, None, :n, :]) ** 2).sum(-1)
        np.testing.assert_allclose(np.sort(np.take_along_axis(d, idx, axis=-1), axis=-1),
                                   np.sort(d, axis=-1)[..., :k], rtol=1e-5, atol=1e-6)
        t = torch.from_numpy(xyz)
        plain = squared_distances(t[:, :m], t[:, :n]).topk(k, dim=-1, largest=False).indices.numpy()
        ordered = np.sort(d, axis=-1)
        clear = ordered[..., k] - ordered[..., k - 1] > 1e-4 if k < n else np.ones((4, m), dtype=bool)
        clear[0] = False  # the all-equal set: topk's choice among ties is not specified
        for r, i in zip(*np.nonzero(clear), strict=True):
            assert set(idx[r, i].tolist()) == set(plain[r, i].tolist())


@needs_numba
def test_nearest_first_takes_the_lower_index_among_ties_on_rows_long_and_short():
    # Rows of n >= 4k take the bounded selection, shorter ones the plain insertion: both must give the k smallest
    # by (distance, index), ascending, on the sets a region holds: scattered points, a region's cyclic repeats
    # (many equal distances) and a grid (ties everywhere).
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(*(np.arange(8),) * 3), -1).reshape(-1, 3).astype(np.float32)
    sets = np.stack([rng.normal(0.0, 1.0, (512, 3)).astype(np.float32),
                     rng.normal(0.0, 1.0, (40, 3)).astype(np.float32)[np.arange(512) % 40],
                     grid[rng.permutation(512)]])
    for m, n, k in ((128, 512, 16), (32, 128, 16), (8, 32, 16), (16, 70, 16)):
        idx = compiled.nearest_first(sets, m, n, k)
        for r in range(len(sets)):
            x = sets[r, :n]
            for i in range(m):
                d = ((x - x[i]) ** 2).sum(-1, dtype=np.float32)
                expected = np.lexsort((np.arange(n), d))[:k]
                assert idx[r, i].tolist() == expected.tolist(), (m, n, r, i)


@needs_numba
@pytest.mark.parametrize("overflow", ["first", "random"])
def test_ball_query_matches_the_plain_path_on_scattered_and_image_ordered_clouds(plain, overflow):
    from flexlog.geometry import Intrinsics, depth_to_points
    from flexlog.pointops import ball_query

    rng = np.random.default_rng(8)
    scattered = rng.uniform(-0.2, 0.2, (20000, 3)).astype(np.float32)
    # A depth image's cloud (row-major: the row-range path) of a tilted plane with noise.
    intrinsics = Intrinsics(160, 120, 150.0, 150.0, 80.0, 60.0)
    v, u = np.mgrid[0:120, 0:160]
    depth = (0.6 + 0.001 * v + 0.002 * rng.standard_normal((120, 160))).astype(np.float32)
    image_cloud = depth_to_points(depth, intrinsics)[0]
    for points in (scattered, image_cloud):
        centres = points[rng.choice(len(points), 20, replace=False)].astype(np.float64)
        for n_max in (30, 300, 5000):
            args = (torch.from_numpy(points), torch.from_numpy(centres), 0.04, n_max, overflow)
            idx, counts = ball_query(*args)
            idx_plain, counts_plain = plain(ball_query, *args)
            np.testing.assert_array_equal(counts.numpy(), counts_plain.numpy())
            np.testing.assert_array_equal(idx.numpy(), idx_plain.numpy())
        assert counts.min() > 30  # the overflow paths ran


@needs_numba
def test_fps_kernel_gives_the_torch_loops_picks_with_starts_and_padding(plain):
    from flexlog.pointops import _fps_torch, farthest_point_sample

    rng = np.random.default_rng(3)
    points = torch.from_numpy((0.03 * rng.standard_normal((6, 700, 3))).astype(np.float32))
    counts = torch.tensor([700, 512, 300, 37, 1, 0])
    start = torch.tensor([0, 17, 299, 5, 0, 0])
    picks = farthest_point_sample(points, 512, start=start, counts=counts).numpy()
    raw = _fps_torch(points, 512, 512, start, counts).numpy()
    for b, n in enumerate(counts.tolist()):
        steps = min(n, 512)
        np.testing.assert_array_equal(picks[b, :steps], raw[b, :steps])  # the same squared distances in float32
        if n:
            assert picks[b].max() < n and sorted(set(picks[b].tolist())) == sorted(set(picks[b, :steps].tolist()))
    assert (picks[5] == 0).all()
    # The numpy kernel (numba off) orders points the same way up to rounding: both are farthest-point orders.
    np.testing.assert_array_equal(plain(farthest_point_sample, points, 512, start=start, counts=counts)[:, 0],
                                  picks[:, 0])


@needs_numba
def test_heatmap_peaks_match_the_plain_path_with_and_without_allowed_pixels(plain):
    from flexlog.geometry import Intrinsics
    from flexlog.guidance import Heatmap, select_centres

    rng = np.random.default_rng(6)
    intrinsics = Intrinsics(203, 117, 150.0, 150.0, 101.0, 58.0)  # not a whole number of cells either way
    depth = rng.uniform(0.5, 0.9, (117, 203)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    heatmap = rng.random(depth.shape).astype(np.float32)
    heatmap[:40, :60] = 0.0  # flat: ties go to the first pixel of a cell
    allowed = rng.random(depth.shape) < 0.7
    allowed[60:, 100:] = False  # whole cells without an allowed pixel
    for mask in (None, allowed):
        args = (Heatmap(k=60), depth, intrinsics)
        kwargs = dict(heatmap_model=lambda d, i: heatmap, allowed=mask)
        fast, slow = select_centres(*args, **kwargs), plain(select_centres, *args, **kwargs)
        assert len(fast.pixels) == 60
        np.testing.assert_array_equal(fast.pixels, slow.pixels)
        np.testing.assert_array_equal(fast.points_C, slow.points_C)
    arg, best = compiled.cell_argmax(heatmap, None, 8)
    assert arg.shape == best.shape == (15, 26) and best[0, 0] == 0.0 and arg[0, 0] == 0
    assert best[-1, -1] == heatmap[112:, 200:].max()


@needs_numba
def test_row_keys_are_the_torch_keys_and_their_largest_drop():
    rng = np.random.default_rng(4)
    points = rng.uniform(0.1, 1.0, (5000, 3)).astype(np.float32)
    key, ahead, drop = compiled.row_keys(points)
    expected = points[:, 1] / points[:, 2]
    np.testing.assert_array_equal(key, expected)
    assert ahead and drop == pytest.approx(float((np.maximum.accumulate(expected) - expected).max()), rel=1e-6)
    points[2500, 2] = 0.0
    assert compiled.row_keys(points)[1] is False


@needs_numba
def test_depth_to_points_matches_the_plain_path(plain):
    from flexlog.geometry import Intrinsics, depth_to_points

    rng = np.random.default_rng(9)
    depth = rng.uniform(0.3, 1.2, (60, 80)).astype(np.float32)
    depth[rng.random((60, 80)) < 0.2] = 0.0
    depth[3, 4], depth[5, 6], depth[7, 8], depth[20, :] = np.nan, np.inf, -1.0, 0.0
    intrinsics = Intrinsics(80, 60, 70.0, 71.0, 39.5, 30.2)
    points, pixels = depth_to_points(depth, intrinsics)
    points_plain, pixels_plain = plain(depth_to_points, depth, intrinsics)
    np.testing.assert_array_equal(points, points_plain)
    np.testing.assert_array_equal(pixels, pixels_plain)
    assert pixels.dtype == np.int64 and len(points) == np.count_nonzero(np.isfinite(depth) & (depth > 0))


@needs_numba
def test_group_pool_is_the_max_over_the_gathered_rows_and_the_spread_of_the_differences():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(2, 30, 5)).astype(np.float32)
    g = rng.normal(size=(2, 30, 8)).astype(np.float32)
    nb = rng.integers(0, 30, (2, 6, 4))
    g_max, sigma = compiled.group_pool(f, g, nb, 1e-5)
    np.testing.assert_array_equal(g_max, np.stack([g[b][nb[b]].max(axis=1) for b in range(2)]))
    spread = [(f[b][nb[b]] - f[b, :6, None]).reshape(-1).std(ddof=1) + 1e-5 for b in range(2)]
    np.testing.assert_allclose(sigma, spread, rtol=1e-6)
    assert g_max.dtype == sigma.dtype == np.float32


@needs_numba
def test_the_local_grasp_model_gives_the_same_output_compiled_and_plain(plain):
    torch.manual_seed(0)
    model = LocalGraspModel(LoGConfig()).eval()
    points = torch.from_numpy(np.random.default_rng(2).uniform(-0.05, 0.05, (5, 512, 3)).astype(np.float32))
    with torch.inference_mode():
        fast = model(points)
        slow = plain(model, points)
    for a, b in zip(fast, slow, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def _random_grasps(k: int, seed: int) -> GraspSet:
    rng = np.random.default_rng(seed)
    R = Rotation.random(k, random_state=seed).as_matrix()
    return GraspSet(R, rng.uniform(-0.1, 0.1, (k, 3)), rng.uniform(0.0, 0.12, k), rng.uniform(-0.03, 0.04, k),
                    rng.uniform(0.005, 0.03, k))


@needs_numba
@pytest.mark.parametrize("gripper", [GripperModel(), GripperModel(tail_length=0.0)])
@pytest.mark.parametrize("margin", [0.0, 0.004])
def test_point_checker_counts_match_the_plain_path(plain, gripper, margin):
    rng = np.random.default_rng(3)
    points = rng.uniform(-0.15, 0.15, (20000, 3))
    grasps = _random_grasps(300, 4)
    fast = check_grasps(points, grasps, gripper, between_margin=margin)
    slow = plain(check_grasps, points, grasps, gripper, between_margin=margin)
    np.testing.assert_array_equal(fast.n_between, slow.n_between)
    np.testing.assert_array_equal(fast.n_colliding, slow.n_colliding)
    assert fast.n_between.sum() > 1000 and fast.n_colliding.sum() > 1000  # the test has something to compare
    # One index, many grasp sets (the detector's blocks): the same counts as checking them all at once.
    checker = PointChecker(points, gripper)
    parts = [checker.check(grasps.take(np.arange(a, min(a + 64, 300))), between_margin=margin) for a in (0, 64, 128,
                                                                                                         192, 256)]
    np.testing.assert_array_equal(np.concatenate([p.n_colliding for p in parts]), fast.n_colliding)


@needs_numba
def test_point_checker_handles_a_cloud_too_wide_for_a_fine_grid(plain):
    rng = np.random.default_rng(5)
    points = np.vstack([rng.uniform(-0.1, 0.1, (5000, 3)), [[400.0, -300.0, 250.0]]])  # one far outlier
    grasps = _random_grasps(50, 6)
    fast = check_grasps(points, grasps)
    slow = plain(check_grasps, points, grasps)
    np.testing.assert_array_equal(fast.n_between, slow.n_between)
    np.testing.assert_array_equal(fast.n_colliding, slow.n_colliding)


@needs_numba
def test_kernels_can_be_called_from_several_threads_at_once():
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(7)
    points = rng.uniform(-0.15, 0.15, (5000, 3))
    grasps = _random_grasps(100, 8)
    expected = check_grasps(points, grasps).n_colliding
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda _: check_grasps(points, grasps).n_colliding, range(8)))
    for r in results:
        np.testing.assert_array_equal(r, expected)


@needs_numba
def test_in_box_is_the_workspace_mask(monkeypatch):
    from flexlog import detector

    rng = np.random.default_rng(3)
    points = rng.uniform(-1.0, 1.0, (20_000, 3)).astype(np.float32)
    X = np.eye(4)
    X[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    X[:3, 3] = (0.4, -0.1, 0.6)
    box = [0.2, 0.8, -0.3, 0.3, 0.0, 0.9]
    fast = detector._in_workspace(points, X, box)
    monkeypatch.setattr(compiled, "AVAILABLE", False)
    plain = detector._in_workspace(points, X, box)
    assert 500 < plain.sum() < 19_000  # both sides of the box are exercised
    np.testing.assert_array_equal(fast, plain)


def test_flexlog_compiled_0_turns_the_kernels_off():
    import os
    import subprocess
    import sys

    code = "from flexlog import compiled; print(compiled.enabled())"
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "FLEXLOG_COMPILED": "0"},
                         capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


@needs_numba
@pytest.mark.parametrize("keep, stride, boxed", [(5000, 2, True), (None, 3, False), (10**6, 1, True)])
def test_detection_clouds_match_the_plain_path(plain, keep, stride, boxed):
    from flexlog.geometry import Intrinsics, depth_to_points
    from flexlog.pointops import detection_clouds, thin

    rng = np.random.default_rng(5)
    intrinsics = Intrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
    depth = rng.uniform(0.5, 0.9, intrinsics.shape).astype(np.float32)
    depth[rng.random(intrinsics.shape) < 0.2] = 0.0  # holes, as a depth camera has
    depth[5, 7] = np.nan
    depth.flags.writeable = False  # as a camera image often comes
    X = np.eye(4)
    X[:3, :3] = Rotation.from_euler("xyz", [0.3, -0.2, 0.1]).as_matrix()
    X[:3, 3] = [0.1, 0.0, 0.2]
    box = (X[:3, :3], X[:3, 3], np.array([-0.2, -0.1, 0.0]), np.array([0.2, 0.1, 1.0])) if boxed else None
    got = detection_clouds(depth, intrinsics, keep, stride, box)
    expected = plain(detection_clouds, depth, intrinsics, keep, stride, box)
    for a, b in zip(got, expected, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_array_equal(a, b)
    points, pixels = depth_to_points(depth, intrinsics)
    np.testing.assert_array_equal(got[0], points if keep is None else thin(points, keep))
    np.testing.assert_array_equal(got[1], points[(pixels[:, 0] % stride == 0) & (pixels[:, 1] % stride == 0)])
    if boxed:
        assert 0 < got[2].sum() < len(points) and not got[2][depth == 0].any()
