"""Tests of the per-object grasp annotation (flexlog/data/annotate.py) on boxes with known answers."""

import numpy as np
import pytest
import trimesh

import flexlog.data.annotate as annotate
from flexlog.data.annotate import AnnotationConfig, ObjectGrasps, annotate_mesh, annotate_object, fibonacci_sphere
from flexlog.gripper import GripperModel, check_grasps
from station.objects.library import make_object

SMALL = AnnotationConfig(n_points=30, n_views=20)


@pytest.fixture(scope="module")
def box_model():
    return make_object("seen/box_00")  # about 0.114 x 0.041 x 0.036 m: its long side exceeds the stroke


@pytest.fixture(scope="module")
def box_grasps(box_model):
    return annotate_mesh(box_model.visual_mesh, SMALL, seed=3, name=box_model.name)


def _box_axes(model):
    """Box axes (3, 3) as rows and the extents along them (the library box is axis aligned in O)."""
    vertices = np.asarray(model.visual_mesh.vertices)
    return np.eye(3), vertices.max(axis=0) - vertices.min(axis=0)


def test_fibonacci_sphere_is_unit_and_spread():
    v = fibonacci_sphere(60)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0)
    assert np.linalg.norm(v.mean(axis=0)) < 0.05


def test_shapes_and_valid_grasps_exist(box_grasps):
    g = box_grasps
    m = len(g)
    assert g.R.shape == (m, 3, 3) and g.t.shape == (m, 3) and g.width.shape == g.depth.shape == (m,)
    assert g.point_index.shape == (m,) and g.points.shape == (SMALL.n_points, 3)
    np.testing.assert_allclose(np.einsum("kij,kil->kjl", g.R, g.R), np.broadcast_to(np.eye(3), (m, 3, 3)),
                               atol=1e-9)
    assert np.allclose(np.linalg.det(g.R), 1.0)
    assert g.valid.sum() > 20
    assert set(np.unique(g.score)) <= {-1.0, 0.0, *SMALL.mus}
    # approaches go against the surface at their point, within max_approach_deg
    cos = np.einsum("ki,ki->k", g.R[:, :, 0], g.normals[g.point_index])
    assert np.all(cos <= -np.cos(np.deg2rad(SMALL.max_approach_deg)) + 1e-12)


def test_widths_within_stroke_and_not_below_the_box(box_grasps, box_model):
    g = box_grasps
    v = g.valid
    assert np.all(g.width[v] <= SMALL.max_width)
    _, extents = _box_axes(box_model)
    # grasps in force closure at mu = 0.2 close across two parallel faces: at least the smallest extent apart
    good = v & (g.score == 0.2)
    assert good.any()
    assert np.all(g.width[good] >= extents.min() + SMALL.width_margin - 1e-3)


def test_closing_perpendicular_to_parallel_faces(box_grasps, box_model):
    g = box_grasps
    axes, extents = _box_axes(box_model)
    y = g.R[:, :, 1]
    align = np.abs(y @ axes.T)  # (M, 3)
    axis = np.argmax(align, axis=1)
    perpendicular = g.valid & (align.max(axis=1) > 0.985)  # within 10 deg of a box axis
    assert perpendicular.any()
    # contacts (centred on the closing line t + depth x, half the contact distance along y) both on the two faces
    # normal to that axis
    rows = np.arange(len(g))
    half = (g.width - SMALL.width_margin) / 2
    closing = g.t + g.depth[:, None] * g.R[:, :, 0]
    on_faces = [np.abs(np.abs((closing + sign * half[:, None] * y)[rows, axis]) - extents[axis] / 2) < 1e-6
                for sign in (1.0, -1.0)]
    across = perpendicular & on_faces[0] & on_faces[1]
    assert across.sum() >= 0.5 * perpendicular.sum()  # the others cut an edge (contacts on adjacent faces)
    assert np.all(g.score[across] == 0.2)
    chord = g.width[across] - SMALL.width_margin
    assert np.all(chord >= extents[axis[across]] - 1e-9)
    assert np.all(chord <= extents[axis[across]] / np.cos(np.deg2rad(10.0)) + 1e-9)
    # closing along the long side (> 9 cm) would exceed the stroke: never valid
    assert extents[0] > 0.09
    along_long = align[:, 0] > 0.985
    assert along_long.any() and not np.any(g.valid & along_long)


def test_valid_grasps_do_not_collide_with_the_box(box_grasps, box_model):
    g = box_grasps.to_grasp_set()
    # A dense sample 0.5 mm inside the faces: a finger that meets it reaches into the box, not just grazes it.
    mesh = box_model.visual_mesh
    cloud, face = trimesh.sample.sample_surface_even(mesh, 20_000, seed=7)
    cloud = cloud - 0.0005 * mesh.face_normals[face]
    check = check_grasps(cloud, g, GripperModel(tail_length=SMALL.tail_length, max_width=SMALL.max_width),
                         min_between=0)
    assert not check.collides.any()


def test_closing_lines_centred_between_contacts_inside_box(box_grasps, box_model):
    # GraspNet's convention: t is the grasp point (the surface point, centred between the jaws), the jaws close on
    # the line through t + depth x, inside the object.
    g = box_grasps
    lo, hi = box_model.visual_mesh.bounds
    closing = (g.t + g.depth[:, None] * g.R[:, :, 0])[g.valid]
    assert np.all((closing >= lo - 1e-9) & (closing <= hi + 1e-9))
    assert np.all(g.depth[g.valid] > 0) and set(np.round(g.depth[g.valid], 3)) <= set(SMALL.depths)


def test_wide_box_has_no_grasp_below_mu_1():
    mesh = trimesh.creation.box(extents=(0.12, 0.12, 0.12))  # wider than the stroke on every axis
    g = annotate_mesh(mesh, AnnotationConfig(n_points=12, n_views=12), seed=0)
    # Only chords across a 90-degree edge fit the stroke; their faces stand 45 degrees from the closing line, so
    # they need mu > 1 (tan 45 = 1).
    assert len(g) > 0 and not np.any((g.score > 0) & (g.score <= 1.0))


def test_deterministic(box_model):
    a = annotate_mesh(box_model.visual_mesh, SMALL, seed=3)
    b = annotate_mesh(box_model.visual_mesh, SMALL, seed=3)
    for key in ("R", "t", "width", "depth", "score", "point_index", "points"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))


def test_cache_is_used_on_second_call(box_model, tmp_path, monkeypatch):
    first = annotate_object(box_model, SMALL, cache_dir=tmp_path)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and files[0].name.startswith("seen__box_00-")

    def fail(*args, **kwargs):
        raise AssertionError("annotate_mesh called although the cache holds the result")

    monkeypatch.setattr(annotate, "annotate_mesh", fail)
    second = annotate_object(box_model, SMALL, cache_dir=tmp_path)
    for key in ("R", "t", "width", "depth", "score", "point_index"):
        np.testing.assert_array_equal(getattr(first, key), getattr(second, key))
    assert second.name == "seen/box_00"
    # another config is another key
    monkeypatch.undo()
    annotate_object(box_model, AnnotationConfig(n_points=10, n_views=8), cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("STATION_CACHE_DIR", str(tmp_path))
    assert annotate.default_cache_dir() == tmp_path / "grasps"


def test_to_grasp_set_keeps_valid_in_frame_o(box_grasps):
    g = box_grasps
    gs = g.to_grasp_set()
    assert gs.frame == "O" and len(gs) == g.valid.sum()
    np.testing.assert_array_equal(gs.meta["mu"], g.score[g.valid])
    np.testing.assert_allclose(gs.t, g.t[g.valid])
    mu = gs.meta["mu"]
    closure = mu > 0
    np.testing.assert_allclose(gs.score[closure], 1.1 - mu[closure])
    assert np.all(gs.score[~closure] < gs.score[closure].min())
    assert len(g.to_grasp_set(valid_only=False)) == len(g)


def test_save_load_round_trip(box_grasps, tmp_path):
    path = box_grasps.save(tmp_path / "g.npz")
    back = ObjectGrasps.load(path)
    np.testing.assert_array_equal(back.score, box_grasps.score)
    np.testing.assert_array_equal(back.R, box_grasps.R)


def test_config_validation():
    with pytest.raises(ValueError, match="max_width"):
        AnnotationConfig(max_width=-1.0)
    with pytest.raises(ValueError, match="n_points"):
        AnnotationConfig(n_points=0)
