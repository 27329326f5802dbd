"""Tests of the scene grasp labels (flexlog/data/labels.py) on a small rendered clutter scene."""

import numpy as np
import pytest
import trimesh

from flexlog.data.annotate import AnnotationConfig
from flexlog.data.labels import LabelConfig, object_grasps_for, scene_labels
from flexlog.geometry import invert
from flexlog.gripper import check_grasps, collides_with_plane
from station.clutter import scene_for
from station.render import render_scene
from station.scenario import load_scenario

SMALL = AnnotationConfig(n_points=40, n_views=20)
CONFIG = LabelConfig()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    scenario = load_scenario("demo", text="seed: 5\nobjects: {count: 3}")
    view = render_scene(scenario, scene_for(scenario))[0]
    grasps = object_grasps_for(view, SMALL, cache_dir=tmp_path_factory.mktemp("grasps"))
    return view, grasps, scene_labels(view, grasps, CONFIG)


def test_labels_exist_in_camera_frame(scene):
    view, grasps, labels = scene
    assert set(grasps) == {o.name for o in view.objects}
    assert len(labels) > 0
    assert labels.frame == "C"
    assert set(labels.object_id.tolist()) <= {o.label for o in view.objects}
    assert np.all(labels.width <= CONFIG.max_width + 1e-12)
    mu = labels.meta["mu"]
    assert mu.shape == (len(labels),) and np.all(mu >= 0)
    np.testing.assert_allclose(labels.score, np.where(mu > 0, 1.1 - mu, -0.5))
    for name, i, oid in zip(np.array(labels.meta["object_names"])[labels.meta["object_index"]],
                            labels.meta["object_index"], labels.object_id, strict=True):
        assert view.objects[i].name == name and view.objects[i].label == oid


def test_approach_from_camera_side(scene):
    _, _, labels = scene
    ray = labels.t / np.linalg.norm(labels.t, axis=1, keepdims=True)
    cos = np.einsum("kj,kj->k", labels.approach, ray)
    assert np.all(cos >= np.cos(np.deg2rad(CONFIG.max_approach_angle_deg)) - 1e-9)
    assert np.all(cos > 0)


def test_no_collision_with_scene_or_table(scene):
    view, _, labels = scene
    X_CW = invert(view.X_WC)
    assert not np.any(collides_with_plane(labels, X_CW[:3, 3], X_CW[:3, 2], CONFIG.gripper))
    # An independent, denser sample (another sampler, another seed, no clearance copy), 0.5 mm inside the
    # surfaces: a finger that meets it reaches into an object rather than grazing it.
    meshes = [o.mesh.copy().apply_transform(o.X_CO) for o in view.objects]
    meshes += [m.copy().apply_transform(X_CW) for m in view.obstacles]
    points = []
    for i, mesh in enumerate(meshes):
        p, face = trimesh.sample.sample_surface(mesh, int(mesh.area / 0.0015**2), seed=123 + i)
        points.append(p - 0.0005 * mesh.face_normals[face])
    check = check_grasps(np.concatenate(points), labels, CONFIG.gripper, min_between=0)
    assert not np.any(check.collides), check.n_colliding[check.collides]


def test_centres_on_own_object_pixels(scene):
    view, _, labels = scene
    K = view.K
    u = np.rint(K[0, 0] * labels.t[:, 0] / labels.t[:, 2] + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * labels.t[:, 1] / labels.t[:, 2] + K[1, 2]).astype(int)
    h, w = view.label.shape
    assert np.all((u >= 0) & (u < w) & (v >= 0) & (v < h))
    assert np.array_equal(view.label[v, u], labels.object_id)
    assert np.all(view.depth_ideal[v, u] <= labels.t[:, 2] + CONFIG.visible_tolerance)


def test_deterministic(scene):
    view, grasps, labels = scene
    again = scene_labels(view, grasps, CONFIG)
    for name in ("R", "t", "width", "depth", "score", "object_id"):
        assert np.array_equal(getattr(labels, name), getattr(again, name))
    assert np.array_equal(labels.meta["mu"], again.meta["mu"])


def test_unknown_objects_are_skipped(scene):
    view, grasps, labels = scene
    partial = {k: v for i, (k, v) in enumerate(grasps.items()) if i > 0}
    fewer = scene_labels(view, partial, CONFIG)
    assert set(fewer.object_id.tolist()) <= set(labels.object_id.tolist())
    assert len(scene_labels(view, {}, CONFIG)) == 0


def test_point_graspness_is_the_share_of_a_points_configurations_that_are_good_labels(scene):
    from flexlog.data.regional import GRASPNESS_MU, point_graspness

    view, grasps, labels = scene
    names = [o.name for o in view.objects]
    per_point = point_graspness(labels, grasps, names)
    assert set(per_point) == set(range(len(names)))
    i = int(np.argmax([g.max() for g in per_point.values()]))
    og = grasps[names[i]]
    p = int(np.argmax(per_point[i]))
    tried = np.count_nonzero(og.point_index == p)
    mine = (labels.meta["object_index"] == i) & (labels.meta["point_index"] == p)
    good = mine & (labels.meta["mu"] > 0) & (labels.meta["mu"] <= GRASPNESS_MU)
    assert 0 < per_point[i][p] <= 1 and per_point[i][p] == pytest.approx(good.sum() / tried)
    assert all(np.all((g >= 0) & (g <= 1)) for g in per_point.values())


def test_the_graspness_image_lies_on_objects_and_peaks_at_one(scene):
    from flexlog.data.regional import graspness_sample, label_graspness

    view, grasps, labels = scene
    image = label_graspness(view, labels, grasps)
    assert image.shape == view.depth.shape and image.dtype == np.float32
    assert image.max() == pytest.approx(1.0)
    on_objects = np.isin(view.label, [o.label for o in view.objects])
    assert not image[~on_objects].any() and image[on_objects].mean() > 0
    target, valid = graspness_sample(view, labels, grasps)
    assert target.shape == valid.shape and 0 < target.max() <= 1
