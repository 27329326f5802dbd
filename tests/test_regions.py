"""Tests of flexlog/regions.py: the local region frame, the exact camera <-> local round trip and make_regions."""

import numpy as np
import pytest

from flexlog.geometry import Intrinsics, depth_to_points
from flexlog.guidance import Box, select_centres
from flexlog.regions import RegionConfig, Regions, local_frames, make_regions, to_camera, to_local

INTR = Intrinsics(848, 480, 430.0, 430.0, 423.5, 239.5)


def _scene() -> np.ndarray:
    """A table plane 0.8 m away, tilted (farther at the top of the image), with two boxes 8 and 12 cm tall."""
    v, u = np.mgrid[0:480, 0:848]
    depth = (0.8 + 0.0004 * (239.5 - v)).astype(np.float32)
    depth[200:280, 300:400] -= 0.08
    depth[100:160, 600:700] -= 0.12
    return depth


def test_local_frames_follow_the_viewing_ray_convention():
    rng = np.random.default_rng(0)
    centres = np.column_stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-0.3, 0.3, 50), rng.uniform(0.3, 1.5, 50)])
    R = local_frames(centres)
    assert R.shape == (50, 3, 3)
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R[:, :, 2], centres / np.linalg.norm(centres, axis=1, keepdims=True), atol=1e-12)
    # x_L lies in the plane of the camera x axis and the ray, so y_L has no camera-x component; x_L points along +x.
    np.testing.assert_allclose(R[:, 0, 1], 0.0, atol=1e-12)
    assert np.all(R[:, 0, 0] > 0)
    np.testing.assert_allclose(local_frames(np.array([[0.0, 0.0, 0.7]]))[0], np.eye(3), atol=1e-15)
    degenerate = local_frames(np.array([[1.0, 0.0, 0.0]]))[0]
    np.testing.assert_allclose(degenerate.T @ degenerate, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="away from the camera origin"):
        local_frames(np.zeros((1, 3)))


def test_local_camera_round_trip_is_exact():
    rng = np.random.default_rng(1)
    centres = np.column_stack([rng.uniform(-0.3, 0.3, 8), rng.uniform(-0.2, 0.2, 8), rng.uniform(0.4, 1.2, 8)])
    R = local_frames(centres)
    points_C = centres[:, None, :] + rng.normal(0, 0.05, (8, 100, 3))
    points_L = to_local(points_C, centres, R)
    np.testing.assert_allclose(to_camera(points_L, centres, R), points_C, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(points_L, axis=-1), np.linalg.norm(points_C - centres[:, None], axis=-1),
                               atol=1e-12)
    # The centre's own ray maps onto the local z axis.
    ray = centres * 1.1
    ray_L = to_local(ray[:, None, :], centres, R)[:, 0]
    np.testing.assert_allclose(ray_L[:, :2], 0.0, atol=1e-12)
    assert np.all(ray_L[:, 2] > 0)
    single = to_local(points_C[0], centres[0], R[0])
    np.testing.assert_allclose(single, points_L[0], atol=1e-12)


def test_make_regions_points_lie_within_the_radius_and_come_from_the_cloud():
    depth = _scene()
    points_C, _ = depth_to_points(depth, INTR)
    centres = select_centres(Box((250, 150, 750, 330)), depth, INTR, max_centres=12)
    config = RegionConfig(radius=0.05, n_points=256, max_candidates=512)
    regions = make_regions(points_C, centres, config)
    assert regions.points_L.shape == (12, 256, 3) and regions.points_L.dtype == np.float32
    assert regions.R_CL.shape == (12, 3, 3) and regions.centres_C.shape == (12, 3)
    np.testing.assert_array_equal(regions.index, np.arange(12))
    np.testing.assert_allclose(regions.centres_C, centres.points_C, atol=1e-7)
    assert np.all(np.linalg.norm(regions.points_L, axis=-1) <= 0.05 + 1e-5)
    assert np.all(regions.keep)
    # Back in the camera frame, every region point is a point of the cloud.
    cloud = {tuple(p) for p in np.round(points_C.astype(np.float64), 5)}
    back = regions.points_C().reshape(-1, 3)
    assert all(tuple(p) in cloud for p in np.round(back.astype(np.float64), 5)[::37])
    # counts: the ball query on the full cloud (smaller than cloud_points, so not thinned).
    d = np.linalg.norm(points_C[None, ::1].astype(np.float64) - regions.centres_C[:3, None], axis=-1)
    full = make_regions(points_C, centres, RegionConfig(radius=0.05, n_points=256, max_candidates=512,
                                                        cloud_points=None))
    np.testing.assert_array_equal(full.counts[:3], (d <= 0.05).sum(1))


def test_make_regions_orders_points_by_fps_from_the_point_nearest_the_centre():
    depth = _scene()
    points_C, _ = depth_to_points(depth, INTR)
    centres = select_centres(Box((320, 210, 380, 270)), depth, INTR, max_centres=4)
    regions = make_regions(points_C, centres, RegionConfig(radius=0.04, n_points=128, max_candidates=512))
    for k in range(len(regions)):
        p = regions.points_L[k].astype(np.float64)
        # FPS order: each pick is at least as far from the earlier picks as any later pick is.
        for i in (1, 2, 5, 17, 64, 127):
            d_prefix = np.min(np.linalg.norm(p[:, None] - p[None, :i], axis=-1), axis=1)
            assert d_prefix[i] >= d_prefix[i:].max() - 1e-6
        assert np.linalg.norm(p[0]) <= np.linalg.norm(p, axis=1).min() + 1e-7


def test_small_regions_are_padded_cyclically_and_flagged():
    rng = np.random.default_rng(2)
    cluster = np.array([0.0, 0.0, 0.8]) + rng.normal(0, 0.01, (20, 3))
    far = np.array([0.3, 0.0, 0.8]) + rng.normal(0, 0.01, (200, 3))
    points = np.concatenate([cluster, far]).astype(np.float32)
    centres = np.array([[0.0, 0.0, 0.8], [0.3, 0.0, 0.8], [0.0, 0.3, 0.8]])
    regions = make_regions(points, centres, radius=0.06, n_points=64, min_points=32)
    assert regions.counts.tolist() == [20, 200, 0]
    assert regions.keep.tolist() == [False, True, False]
    p = regions.points_L[0]
    assert len(np.unique(p[:20], axis=0)) == 20
    np.testing.assert_array_equal(p[20:40], p[:20])
    np.testing.assert_array_equal(p[60:], p[:4])
    assert np.all(regions.points_L[2] == 0)
    kept = regions.kept()
    assert isinstance(kept, Regions) and len(kept) == 1 and kept.index.tolist() == [1]


def test_make_regions_edge_cases_and_config_validation():
    empty = make_regions(np.zeros((10, 3), np.float32) + [0, 0, 1], np.zeros((0, 3)))
    assert len(empty) == 0 and empty.points_L.shape == (0, 512, 3)
    none_found = make_regions(np.zeros((0, 3), np.float32), np.array([[0.0, 0.0, 1.0]]), n_points=8)
    assert none_found.counts.tolist() == [0] and not none_found.keep[0]
    with pytest.raises(ValueError, match="radius"):
        RegionConfig(radius=0.0)
    with pytest.raises(ValueError, match="max_candidates"):
        RegionConfig(n_points=512, max_candidates=100)
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        make_regions(np.zeros((10, 2)), np.array([[0.0, 0.0, 1.0]]))


def test_balls_of_bare_table_are_left_out_and_the_others_are_unchanged():
    from flexlog.guidance import Uniform
    from flexlog.pointops import fit_support_plane

    depth = _scene()
    points, _ = depth_to_points(depth, INTR)
    centres = select_centres(Uniform(grid_px=24), depth, INTR)
    plane = fit_support_plane(points[::16], 0.006, rng=np.random.default_rng(0))
    assert plane is not None
    every = make_regions(points, centres)
    some = make_regions(points, centres, plane=plane, min_off_plane=8)
    left_out = every.keep & ~some.keep
    assert every.keep.all() and 0.5 * len(centres) < left_out.sum() < len(centres)  # most of the grid is table
    # The balls left out hold no point of the boxes (the boxes stand 8 and 12 cm above the plane).
    normal, point = plane
    for k in np.flatnonzero(left_out)[::25]:
        near = points[np.linalg.norm(points - centres.points_C[k], axis=1) <= 0.06]
        assert np.sum(np.abs((near - point) @ normal) > 0.006) < 8
    assert not some.points_L[left_out].any() and not some.counts[left_out].any()
    # The balls kept are cut exactly as without the plane.
    np.testing.assert_array_equal(some.points_L[some.keep], every.points_L[some.keep])
    np.testing.assert_array_equal(some.counts[some.keep], every.counts[some.keep])
    assert some.keep.sum() > 20
