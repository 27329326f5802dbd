"""Tests of the GraspNet gripper boxes (flexlog/gripper.py): point collision, closing region, table plane, mesh."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexlog.grasp import GraspSet
from flexlog.gripper import (
    GripperModel,
    check_grasps,
    collides_with_plane,
    gripper_boxes,
    gripper_mesh,
    plane_depth_limit,
)

W, D = 0.04, 0.02  # the reference grasp: width 4 cm, depth 2 cm, height 2 cm, at the origin of G


def _grasp(R=None, t=(0.0, 0.0, 0.0), width=W, depth=D, frame="F"):
    R = np.eye(3) if R is None else np.asarray(R)
    return GraspSet(R[None], np.asarray(t)[None], [width], [depth], frame=frame)


def _check_one(point, gripper=None, grasp=None, **kwargs):
    return check_grasps(np.atleast_2d(point), grasp or _grasp(), gripper or GripperModel(), **kwargs)


@pytest.mark.parametrize("point, collides", [
    ((0.0, 0.025, 0.0), True),  # inside the +y finger
    ((0.0, -0.025, 0.0), True),  # inside the -y finger
    ((0.0199, 0.0201, 0.0099), True),  # just inside a finger's corner
    ((0.0, 0.0301, 0.0), False),  # just outside the finger, beyond its outer face
    ((0.0, 0.025, 0.0101), False),  # just above the finger
    ((0.0201, 0.025, 0.0), False),  # just beyond the fingertip
    ((-0.025, 0.0, 0.0), True),  # palm, behind the closing region
    ((-0.025, 0.029, 0.0), True),  # the palm spans the outer width
    ((-0.025, 0.031, 0.0), False),
    ((-0.05, 0.0, 0.0), True),  # tail
    ((-0.05, 0.006, 0.0), False),  # beside the tail (|y| < 0.005)
    ((-0.0701, 0.0, 0.0), False),  # behind the tail
    ((0.0, 0.0199, 0.0), False),  # between the jaws
])
def test_points_inside_the_boxes_collide_and_only_those(point, collides):
    check = _check_one(point)
    assert check.collides[0] == collides
    assert check.n_colliding[0] == int(collides)


def test_points_between_the_jaws_count_as_between_not_colliding():
    rng = np.random.default_rng(0)
    inside = rng.uniform([-0.0199, -0.0199, -0.0099], [0.0199, 0.0199, 0.0099], size=(15, 3))
    check = _check_one(inside)
    assert not check.collides[0] and not check.empty[0] and check.n_between[0] == 15
    assert _check_one(inside[:9]).empty[0]  # fewer than 10
    assert not _check_one(inside[:9], min_between=9).empty[0]
    # A margin shrinks the closing region away from the fingers.
    assert _check_one([[0.0, 0.018, 0.0]], between_margin=0.003, min_between=1).empty[0]
    assert not _check_one([[0.0, 0.018, 0.0]], between_margin=0.001, min_between=1).empty[0]


def test_the_tail_is_optional_and_widths_are_clipped():
    assert not _check_one((-0.05, 0.0, 0.0), GripperModel(tail_length=0.0)).collides[0]
    assert _check_one((-0.025, 0.0, 0.0), GripperModel(tail_length=0.0)).collides[0]  # the palm stays
    # Width 0.3 is clipped to max_width 0.10: the finger sits at 0.05 <= |y| <= 0.06.
    assert _check_one((0.0, 0.055, 0.0), grasp=_grasp(width=0.3)).collides[0]
    assert _check_one((0.0, 0.055, 0.0), GripperModel(max_width=0.2), grasp=_grasp(width=0.3)).n_between[0] == 1


def test_results_do_not_depend_on_the_frame():
    rng = np.random.default_rng(1)
    points_G = rng.uniform([-0.08, -0.04, -0.015], [0.03, 0.04, 0.015], size=(3000, 3))
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = Rotation.random(random_state=2).as_matrix(), [0.3, -0.2, 0.7]
    local = _check_one(points_G)
    moved = check_grasps(points_G @ X[:3, :3].T + X[:3, 3], _grasp(X[:3, :3], X[:3, 3]))
    assert local.n_colliding[0] > 0 and local.n_between[0] > 0
    np.testing.assert_array_equal(moved.n_colliding, local.n_colliding)
    np.testing.assert_array_equal(moved.n_between, local.n_between)


def _brute_force(points, grasps, g):
    """Reference counts: every point transformed into every grasp frame."""
    n_col, n_bet = [], []
    for R, t, w, d, h in zip(grasps.R, grasps.t, grasps.width, grasps.depth, grasps.height, strict=True):
        x, y, z = ((points - t) @ R).T
        hw, ay, in_z = min(w, g.max_width) / 2, np.abs(y), np.abs(z) < h / 2
        in_x = (x > -g.back) & (x < d)
        finger = in_x & (ay > hw) & (ay < hw + g.finger_width)
        palm = (x <= -g.back) & (x > -g.back - g.palm_depth) & (ay < hw + g.finger_width)
        tail = (x <= -g.back - g.palm_depth) & (x > -g.back - g.palm_depth - g.tail_length) & (ay < g.finger_width / 2)
        n_col.append(np.sum(in_z & (finger | palm | tail)))
        n_bet.append(np.sum(in_z & in_x & (ay <= hw)))
    return np.array(n_col), np.array(n_bet)


@pytest.mark.parametrize("tail", [0.04, 0.0])
def test_counts_match_a_brute_force_reference(tail):
    rng = np.random.default_rng(3)
    points = rng.uniform(-0.15, 0.15, size=(20000, 3))
    k = 60
    grasps = GraspSet(Rotation.random(k, random_state=4).as_matrix(), rng.uniform(-0.1, 0.1, size=(k, 3)),
                      rng.uniform(0.0, 0.12, k), rng.uniform(0.0, 0.04, k), rng.uniform(0.01, 0.03, k))
    g = GripperModel(tail_length=tail)
    check = check_grasps(points, grasps, g, chunk=500)  # small chunks: the blocking is exercised too
    n_col, n_bet = _brute_force(points, grasps, g)
    assert n_col.sum() > 0 and n_bet.sum() > 0
    np.testing.assert_array_equal(check.n_colliding, n_col)
    np.testing.assert_array_equal(check.n_between, n_bet)


def _cube_points(side=0.03, spacing=0.001, centre=(0.0, 0.0, 0.0)):
    """A regular grid on the surface of an axis-aligned cube."""
    u = np.arange(-side / 2, side / 2 + 1e-12, spacing)
    a, b = (m.ravel() for m in np.meshgrid(u, u))
    faces = []
    for axis in range(3):
        for sign in (-1, 1):
            p = np.zeros((len(a), 3))
            p[:, axis] = sign * side / 2
            p[:, [i for i in range(3) if i != axis]] = np.column_stack([a, b])
            faces.append(p)
    return np.unique(np.round(np.concatenate(faces), 9), axis=0) + centre


def test_a_4cm_grasp_around_a_3cm_cube_neither_collides_nor_is_empty_and_empty_space_is_empty():
    cube = _cube_points()
    check = check_grasps(cube, _grasp(width=0.04, depth=0.01))
    assert not check.collides[0] and not check.empty[0]
    # The closing region (x in (-0.02, 0.01), |y| <= 0.02, |z| < 0.01) cuts both y faces and the x = -0.015 face.
    assert check.n_between[0] > 300
    far = check_grasps(cube, _grasp(t=(0.3, 0.0, 0.0)))
    assert not far.collides[0] and far.empty[0] and far.n_between[0] == 0
    assert check_grasps(cube, _grasp(width=0.02)).collides[0]  # fingers inside the cube's faces


def test_empty_inputs():
    none = check_grasps(np.zeros((0, 3)), _grasp())
    assert not none.collides[0] and none.empty[0] and none.n_between[0] == 0
    assert not check_grasps(np.zeros((0, 3)), _grasp(), min_between=0).empty[0]
    nothing = check_grasps(np.zeros((5, 3)), GraspSet.empty())
    assert nothing.collides.shape == nothing.empty.shape == nothing.n_between.shape == (0,)
    assert collides_with_plane(GraspSet.empty(), (0, 0, 0), (0, 0, 1)).shape == (0,)


def _top_down(centre, width=W, depth=D):
    """Approach straight down (-z), jaws along x."""
    x, y = np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])
    R_down = np.column_stack([x, y, np.cross(x, y)])
    return _grasp(R_down, centre, width, depth, frame="W")


def test_a_finger_pushed_through_the_table_plane_collides():
    # Fingertips at z = 0.015 - depth: above the table for depth 0.014, through it for 0.016.
    above = _top_down((0.0, 0.0, 0.015), depth=0.014)
    through = _top_down((0.0, 0.0, 0.015), depth=0.016)
    assert np.linalg.det(above.R[0]) == pytest.approx(1.0)
    np.testing.assert_allclose(above.R[0][:, 0], [0, 0, -1])
    assert not collides_with_plane(above, (0, 0, 0), (0, 0, 1))[0]
    assert collides_with_plane(through, (0, 0, 0), (0, 0, 1))[0]
    assert collides_with_plane(above, (0, 0, 0), (0, 0, 1), clearance=0.002)[0]
    # The same with a dense patch of table points (z in [-0.01, 0], 1 mm grid) through check_grasps.
    u = np.arange(-0.05, 0.05, 0.001)
    a, b, c = (m.ravel() for m in np.meshgrid(u, u, np.arange(-0.01, 0.0001, 0.002)))
    table = np.column_stack([a, b, c])
    assert not check_grasps(table, above).collides[0]
    assert check_grasps(table, _top_down((0.0, 0.0, 0.015), depth=0.02)).collides[0]


def test_the_plane_test_is_exact_for_tilted_grasps():
    # The lowest point of the gripper is its lowest mesh vertex.
    rng = np.random.default_rng(5)
    g = GripperModel()
    for _ in range(50):
        R = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
        w, d, t = rng.uniform(0.0, 0.1), rng.uniform(0.0, 0.04), np.array([0.0, 0.0, rng.uniform(0.0, 0.08)])
        vertices = gripper_mesh(w, d, gripper=g).vertices @ R.T + t
        expected = vertices[:, 2].min() < 0
        assert collides_with_plane(_grasp(R, t, w, d), (0, 0, 0), (0, 0, 1), g)[0] == expected


def test_the_plane_depth_limit_is_where_the_fingertips_meet_the_table():
    # Top down with the grasp point 1.5 cm above the table: fingertips reach it at depth 1.5 cm.
    assert plane_depth_limit(_top_down((0.0, 0.0, 0.015)), (0, 0, 0), (0, 0, 1))[0] == pytest.approx(0.015)
    assert plane_depth_limit(_top_down((0.0, 0.0, 0.015)), (0, 0, 0), (0, 0, 1), clearance=0.005)[0] \
        == pytest.approx(0.01)
    # Approaching upwards never sinks a finger; a palm already in the table leaves no depth at all.
    up = _grasp(Rotation.from_euler("y", -90, degrees=True).as_matrix(), (0.0, 0.0, 0.1))  # tail ends 7 cm below
    np.testing.assert_allclose(up.R[0][:, 0], [0, 0, 1], atol=1e-12)
    assert plane_depth_limit(up, (0, 0, 0), (0, 0, 1))[0] == np.inf
    assert plane_depth_limit(_top_down((0.0, 0.0, -0.001)), (0, 0, 0), (0, 0, 1))[0] == -np.inf
    assert plane_depth_limit(GraspSet.empty(), (0, 0, 0), (0, 0, 1)).shape == (0,)


def test_the_plane_depth_limit_agrees_with_the_plane_test_at_every_depth():
    rng = np.random.default_rng(7)
    k = 500
    R = Rotation.random(k, random_state=3).as_matrix()
    t = np.column_stack([rng.uniform(-0.05, 0.05, (k, 2)), rng.uniform(0.0, 0.12, k)])
    grasps = GraspSet(R, t, rng.uniform(0.01, 0.08, k), np.zeros(k), rng.uniform(0.005, 0.03, k), frame="W")
    limit = plane_depth_limit(grasps, (0, 0, 0.01), (0, 0, 2.0))  # a raised plane, an unnormalised normal
    assert np.isfinite(limit).sum() > 100 and (limit == np.inf).sum() > 100 and (limit == -np.inf).sum() > 100
    for depth in (0.0, 0.005, 0.012, 0.02, 0.04):
        grasps.depth[:] = depth
        collides = collides_with_plane(grasps, (0, 0, 0.01), (0, 0, 1))
        decided = ~np.isclose(limit, depth, atol=1e-9)
        np.testing.assert_array_equal(collides[decided], (limit < depth)[decided])


def test_gripper_mesh_matches_the_boxes():
    g = GripperModel()
    mesh = gripper_mesh(0.04, 0.02)
    # fingers 2 x (0.04 x 0.01 x 0.02), palm 0.06 x 0.01 x 0.02, tail 0.04 x 0.01 x 0.02
    assert mesh.volume == pytest.approx(2 * 0.04 * 0.01 * 0.02 + 0.06 * 0.01 * 0.02 + 0.04 * 0.01 * 0.02)
    np.testing.assert_allclose(mesh.bounds, [[-0.07, -0.03, -0.01], [0.02, 0.03, 0.01]], atol=1e-12)
    no_tail = gripper_mesh(0.04, 0.02, gripper=GripperModel(tail_length=0.0))
    np.testing.assert_allclose(no_tail.bounds[0], [-0.03, -0.03, -0.01], atol=1e-12)
    boxes = gripper_boxes([0.04], [0.02], [0.02], g)
    assert boxes.shape == (1, 4, 2, 3)
    np.testing.assert_allclose(boxes[0, 1], [[-0.02, 0.02, -0.01], [0.02, 0.03, 0.01]])


def test_bad_gripper_dimensions_are_rejected():
    with pytest.raises(ValueError, match="finger_width"):
        GripperModel(finger_width=-0.01)
    with pytest.raises(ValueError, match="max_width"):
        GripperModel(max_width=0.0)
