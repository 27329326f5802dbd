import numpy as np
import pytest

from flexlog.geometry import DepthError, Intrinsics, backproject, depth_to_points, invert, project, transform_points

INTR = Intrinsics(64, 48, 50.0, 52.0, 31.5, 23.5)


def test_depth_to_points_round_trips_through_projection():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 2.0, (48, 64)).astype(np.float32)
    depth[5, 7] = 0.0
    depth[9, 3] = np.nan
    depth[1, 1] = np.inf
    points, pixels = depth_to_points(depth, INTR)
    assert len(points) == 48 * 64 - 3
    np.testing.assert_allclose(project(points, INTR), pixels, atol=1e-3)
    np.testing.assert_allclose(points[:, 2], depth[pixels[:, 1], pixels[:, 0]])
    # The principal point back-projects onto the optical axis.
    np.testing.assert_allclose(backproject(31.5, 23.5, 1.0, INTR), [0, 0, 1])
    # The float32 fast path agrees with the float64 back-projection.
    exact = backproject(pixels[:, 0], pixels[:, 1], points[:, 2], INTR)
    np.testing.assert_allclose(points, exact, rtol=0, atol=1e-6)


def test_bad_depth_is_a_clear_error():
    with pytest.raises(DepthError, match="no valid pixel"):
        depth_to_points(np.zeros((48, 64), np.float32), INTR)
    with pytest.raises(DepthError, match="intrinsics are for 64 x 48"):
        depth_to_points(np.ones((40, 64), np.float32), INTR)
    with pytest.raises(DepthError, match="float"):
        depth_to_points(np.ones((48, 64), np.uint16), INTR)
    with pytest.raises(ValueError, match="fx and fy"):
        Intrinsics(64, 48, 0.0, 50.0, 31.5, 23.5)


def test_transforms_invert():
    X = np.eye(4)
    c, s = np.cos(0.7), np.sin(0.7)
    X[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    X[:3, 3] = [0.3, -0.2, 0.9]
    p = np.random.default_rng(1).normal(size=(10, 3))
    np.testing.assert_allclose(transform_points(invert(X), transform_points(X, p)), p, atol=1e-12)
    np.testing.assert_allclose(invert(X) @ X, np.eye(4), atol=1e-12)


def test_scaled_intrinsics_keep_pixel_centres():
    half = INTR.scaled(0.5)
    assert (half.width, half.height) == (32, 24)
    # The image centre maps to the image centre.
    assert half.cx == pytest.approx((INTR.cx + 0.5) / 2 - 0.5)
