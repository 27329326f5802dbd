"""Tests of flexlog/pointops.py: FPS, ball query, k-NN and voxel grid against brute force on hand-built clouds."""

import numpy as np
import pytest
import torch

from flexlog.geometry import Intrinsics, depth_to_points
from flexlog.pointops import (
    _fps_torch,
    ball_query,
    farthest_point_sample,
    hash_uniform,
    knn,
    thin,
    thin_mask,
    voxel_downsample,
)


def _greedy_fps(points: np.ndarray, m: int, start: int = 0) -> list[int]:
    """Textbook FPS in float64, one point at a time."""
    picks = [start]
    dist = np.linalg.norm(points - points[start], axis=1)
    for _ in range(m - 1):
        i = int(np.argmax(dist))
        picks.append(i)
        dist = np.minimum(dist, np.linalg.norm(points - points[i], axis=1))
    return picks


def test_fps_on_a_line_picks_both_ends_then_the_middle():
    x = torch.linspace(0.0, 1.0, 11)
    points = torch.stack([x, torch.zeros(11), torch.zeros(11)], dim=1)[None]
    idx = farthest_point_sample(points, 3)
    assert idx.tolist() == [[0, 10, 5]]
    # Starting in the middle: the ends are equally far, the lower index wins the tie.
    idx = farthest_point_sample(points, 3, start=torch.tensor([5]))
    assert idx.tolist() == [[5, 0, 10]]


def _assert_fps_order(points: np.ndarray, picks: np.ndarray, tol: float = 1e-6) -> None:
    """Each pick is (up to tol metres) the farthest point from the picks before it."""
    points = points.astype(np.float64)
    dist = np.linalg.norm(points - points[picks[0]], axis=1)
    for i in picks[1:]:
        assert dist[i] >= dist.max() - tol
        dist = np.minimum(dist, np.linalg.norm(points - points[i], axis=1))


def test_fps_matches_textbook_greedy_and_the_prefix_property_holds():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.1, 0.1, (4, 300, 3)).astype(np.float32)
    starts = np.array([0, 7, 299, 150])
    idx = farthest_point_sample(torch.from_numpy(points), 64, start=torch.from_numpy(starts)).numpy()
    for b in range(4):
        assert idx[b].tolist() == _greedy_fps(points[b].astype(np.float64), 64, int(starts[b]))
        assert len(set(idx[b].tolist())) == 64
    short = farthest_point_sample(torch.from_numpy(points), 16, start=torch.from_numpy(starts)).numpy()
    np.testing.assert_array_equal(short, idx[:, :16])
    # A full ordering of a flat lattice (many exact ties, as in depth images) is still a farthest-point order.
    g = np.stack(np.meshgrid(np.arange(16), np.arange(16)), -1).reshape(-1, 2) * 0.003
    lattice = np.column_stack([g, np.full(256, 0.7)]).astype(np.float32)[None]
    order = farthest_point_sample(torch.from_numpy(lattice), 256).numpy()[0]
    assert sorted(order.tolist()) == list(range(256))
    _assert_fps_order(lattice[0], order)


def test_fps_torch_kernel_agrees_with_the_cpu_kernel():
    rng = np.random.default_rng(1)
    points = torch.from_numpy(rng.normal(size=(3, 200, 3)).astype(np.float32))
    counts = torch.tensor([200, 120, 7])
    start = torch.tensor([3, 0, 6])
    cpu = farthest_point_sample(points, 50, start=start, counts=counts)
    raw = _fps_torch(points, 50, 50, start, counts)
    np.testing.assert_array_equal(cpu[:2, :20].numpy(), raw[:2, :20].numpy())
    np.testing.assert_array_equal(cpu[2, :7].numpy(), raw[2, :7].numpy())
    for b, n in enumerate((200, 120)):
        _assert_fps_order(points[b, :n].numpy(), raw[b].numpy())
        _assert_fps_order(points[b, :n].numpy(), cpu[b].numpy())


def test_fps_with_counts_never_picks_padding_and_cycles_short_rows():
    rng = np.random.default_rng(2)
    points = torch.from_numpy(rng.normal(size=(3, 40, 3)).astype(np.float32))
    points[1, 5:] = 1e6  # padding far away: FPS would love it if it were allowed
    counts = torch.tensor([40, 5, 0])
    idx = farthest_point_sample(points, 12, counts=counts).numpy()
    assert len(set(idx[0].tolist())) == 12
    assert sorted(idx[1, :5].tolist()) == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(idx[1, 5:10], idx[1, :5])  # cyclic repetition
    np.testing.assert_array_equal(idx[1, 10:], idx[1, :2])
    assert idx[2].tolist() == [0] * 12
    assert idx[1, 1] == _greedy_fps(points[1, :5].double().numpy(), 2)[1]


def test_fps_rejects_bad_arguments():
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        farthest_point_sample(torch.zeros(10, 3), 4)
    with pytest.raises(ValueError, match="m must be"):
        farthest_point_sample(torch.zeros(1, 10, 3), 0)
    with pytest.raises(ValueError, match="start index"):
        farthest_point_sample(torch.zeros(1, 10, 3), 4, start=torch.tensor([10]))


def _brute_ball(points: np.ndarray, centres: np.ndarray, radius: float) -> list[np.ndarray]:
    d = np.linalg.norm(points[None].astype(np.float64) - centres[:, None].astype(np.float64), axis=-1)
    return [np.nonzero(row <= radius)[0] for row in d]


def test_ball_query_returns_exactly_the_points_within_the_radius():
    rng = np.random.default_rng(3)
    points = rng.uniform(0.0, 0.3, (5000, 3)).astype(np.float32)
    centres = rng.uniform(0.05, 0.25, (20, 3)).astype(np.float32)
    # Points just inside and just outside a sphere around centre 0: the float32 fast path must not blur them.
    directions = rng.normal(size=(50, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    shell = np.concatenate([centres[0] + directions * 0.05 * (1 - 1e-5), centres[0] + directions * 0.05 * (1 + 1e-5)])
    points = np.concatenate([points, shell.astype(np.float32)])
    truth = _brute_ball(points, centres, 0.05)
    idx, counts = ball_query(torch.from_numpy(points), torch.from_numpy(centres), 0.05, 2000)
    for k in range(20):
        n = len(truth[k])
        assert counts[k] == n
        np.testing.assert_array_equal(idx[k, :n].numpy(), truth[k])
        assert np.all(idx[k, n:].numpy() == truth[k][0])  # padded with the first index
    assert counts[0] >= 50


def test_ball_query_overflow_first_and_random():
    rng = np.random.default_rng(4)
    points = rng.uniform(-0.05, 0.05, (3000, 3)).astype(np.float32)
    centres = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=np.float32)
    truth = _brute_ball(points, centres, 0.04)
    n = len(truth[0])
    assert n > 400
    idx, counts = ball_query(torch.from_numpy(points), torch.from_numpy(centres), 0.04, 100)
    assert counts.tolist() == [n, 0]
    np.testing.assert_array_equal(idx[0].numpy(), truth[0][:100])
    assert idx[1].tolist() == [0] * 100  # an empty ball: zeros, count 0
    idx_r, counts_r = ball_query(torch.from_numpy(points), torch.from_numpy(centres), 0.04, 100, overflow="random")
    assert counts_r.tolist() == [n, 0]
    row = idx_r[0].numpy()
    assert len(set(row.tolist())) == 100 and np.all(np.diff(row) > 0)
    assert np.isin(row, truth[0]).all()
    assert row.max() > truth[0][n // 2]  # spread over the ball, not its first indices
    again, _ = ball_query(torch.from_numpy(points), torch.from_numpy(centres), 0.04, 100, overflow="random")
    np.testing.assert_array_equal(again.numpy(), idx_r.numpy())
    # The random subset covers the ball evenly in index order (row-major clouds: top to bottom rows).
    big, _ = ball_query(torch.from_numpy(points), torch.from_numpy(centres), 0.04, 300, overflow="random")
    position = np.searchsorted(truth[0], big[0].numpy()) / n
    assert len(np.unique(big[0].numpy())) == 300
    np.testing.assert_allclose(np.histogram(position, bins=5, range=(0, 1))[0] / 300, 0.2, atol=0.06)


def test_ball_query_on_a_depth_image_cloud_uses_row_order_and_stays_exact():
    intr = Intrinsics(160, 120, 100.0, 100.0, 79.5, 59.5)
    v, u = np.mgrid[0:120, 0:160]
    depth = (0.6 + 0.002 * v + 0.05 * np.sin(u / 9.0)).astype(np.float32)
    depth[40:60, 70:100] -= 0.08
    depth[::7, ::5] = 0.0
    points, _ = depth_to_points(depth, intr)
    rng = np.random.default_rng(5)
    centres = points[rng.choice(len(points), 30, replace=False)] + rng.normal(0, 0.01, (30, 3)).astype(np.float32)
    centres = np.concatenate([centres, [[0.0, 0.0, 0.02]]]).astype(np.float32)  # a ball reaching behind the camera
    for radius in (0.02, 0.06):
        truth = _brute_ball(points, centres, radius)
        idx, counts = ball_query(torch.from_numpy(points), torch.from_numpy(centres), radius, len(points))
        for k in range(len(centres)):
            assert counts[k] == len(truth[k])
            np.testing.assert_array_equal(idx[k, :len(truth[k])].numpy(), truth[k])


def test_knn_matches_brute_force():
    rng = np.random.default_rng(6)
    query = rng.normal(size=(2, 300, 3)).astype(np.float32)
    ref = rng.normal(size=(2, 500, 3)).astype(np.float32)
    idx = knn(torch.from_numpy(query), torch.from_numpy(ref), 8).numpy()
    assert idx.shape == (2, 300, 8)
    d = np.linalg.norm(query[:, :, None].astype(np.float64) - ref[:, None].astype(np.float64), axis=-1)
    truth = np.argsort(d, axis=-1)[..., :8]
    np.testing.assert_array_equal(idx, truth)
    self_idx = knn(torch.from_numpy(ref), torch.from_numpy(ref), 1).numpy()[..., 0]
    np.testing.assert_array_equal(self_idx, np.broadcast_to(np.arange(500), (2, 500)))
    with pytest.raises(ValueError, match="k must be"):
        knn(torch.from_numpy(query), torch.from_numpy(ref), 501)


def test_voxel_downsample_keeps_the_lowest_index_of_each_voxel():
    points = np.array([[0.001, 0.001, 0.001], [0.011, 0.0, 0.0], [0.002, 0.003, 0.004], [0.012, 0.001, 0.0],
                       [0.0, 0.0, 0.015]], dtype=np.float32)
    np.testing.assert_array_equal(voxel_downsample(points, 0.01), [0, 1, 4])
    rng = np.random.default_rng(7)
    cloud = rng.uniform(0, 0.2, (20000, 3)).astype(np.float32)
    keep = voxel_downsample(cloud, 0.02)
    cells = np.floor(cloud / 0.02).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    np.testing.assert_array_equal(keep, np.sort(first))


def test_hash_thinning_is_deterministic_and_has_the_requested_rate():
    mask = thin_mask(100000, 25000)
    assert abs(mask.sum() - 25000) < 600
    np.testing.assert_array_equal(mask, thin_mask(100000, 25000))
    assert thin_mask(10, 20).all()
    points = np.random.default_rng(3).normal(size=(100000, 3)).astype(np.float32)
    np.testing.assert_array_equal(thin(points, 25000), points[mask])  # the compiled pass where numba is on
    assert thin(points, 200000) is points
    u = hash_uniform(np.arange(10000))
    assert 0 <= u.min() and u.max() < 1 and abs(u.mean() - 0.5) < 0.02
