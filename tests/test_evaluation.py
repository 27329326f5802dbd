"""Tests of the GraspNet AP metric on known scenes (flexlog/evaluation.py), on hand-made cases with known answers."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from flexlog.evaluation import (
    MUS,
    EvalConfig,
    EvaluationError,
    SceneObjects,
    antipodal_min_mu,
    evaluate_physical,
    evaluate_scene,
    evaluate_target,
    precision_at_k,
    scene_point_cloud,
    summarize,
    toap,
)
from flexlog.grasp import GraspSet

CUBE = 0.03  # m, edge of the test cubes, resting on the table (z = 0) so their centres are at z = 0.015


def _top_down(centres, phi=0.0, width=0.04, depth=0.01, score=None):
    """Grasps approaching straight down (-z in W) with the jaw axis at angle phi (about z) from the world x axis."""
    centres = np.atleast_2d(np.asarray(centres, dtype=np.float64))
    phi = np.broadcast_to(np.asarray(phi, dtype=np.float64), (len(centres),))
    R = []
    for p in phi:
        x, y = np.array([0.0, 0.0, -1.0]), np.array([np.cos(p), np.sin(p), 0.0])
        R.append(np.column_stack([x, y, np.cross(x, y)]))
    n = len(centres)
    score = np.linspace(1.0, 0.5, n) if score is None else score
    return GraspSet(np.array(R), centres, np.broadcast_to(width, (n,)), np.broadcast_to(depth, (n,)), score=score,
                    frame="W")


def _cubes(xs, ids=None):
    poses = []
    for x in xs:
        X = np.eye(4)
        X[:3, 3] = [x, 0.0, CUBE / 2]
        poses.append(X)
    return SceneObjects([trimesh.creation.box(extents=[CUBE] * 3) for _ in xs], poses, ids)


def _harmonic(n):
    return sum(1.0 / k for k in range(1, n + 1))


# ----------------------------------------------------------------------------------------------------------------
# Force closure.


def test_antipodal_min_mu_on_hand_made_contacts():
    p1, p2 = np.array([0.0, 0.02, 0.0]), np.array([0.0, -0.02, 0.0])
    up, down = np.array([0.0, 1.0, 0.0]), np.array([0.0, -1.0, 0.0])
    assert antipodal_min_mu(p1, up, p2, down) == 0.2  # normals along the line: the smallest mu

    def tilted(deg):  # both normals at `deg` from the closing line
        a = np.deg2rad(deg)
        return np.array([np.sin(a), np.cos(a), 0.0]), np.array([np.sin(a), -np.cos(a), 0.0])

    for deg, mu in [(10.0, 0.2), (20.0, 0.4), (30.0, 0.6), (35.0, 0.8), (40.0, 1.0), (50.0, 1.2), (55.0, 0.0)]:
        n1, n2 = tilted(deg)
        assert antipodal_min_mu(p1, n1, p2, n2) == mu, deg  # tan 30 = 0.577 < 0.6, tan 50 = 1.19 < 1.2
    # Normal signs: ignored by default (dex-net's |cos|), required outward with oriented=True.
    assert antipodal_min_mu(p1, down, p2, up) == 0.2
    assert antipodal_min_mu(p1, down, p2, up, oriented=True) == 0.0
    assert antipodal_min_mu(p1, up, p2, down, oriented=True) == 0.2
    assert antipodal_min_mu(p1, up, p1, down) == 0.0  # coincident contacts
    # Vectorised, and the swapped contacts give the same answer.
    n1, n2 = np.stack([up, tilted(30)[0]]), np.stack([down, tilted(30)[1]])
    np.testing.assert_array_equal(antipodal_min_mu(np.stack([p1, p1]), n1, np.stack([p2, p2]), n2), [0.2, 0.6])
    np.testing.assert_array_equal(antipodal_min_mu(np.stack([p2, p2]), n2, np.stack([p1, p1]), n1), [0.2, 0.6])


def test_a_centred_antipodal_grasp_on_a_cube_scores_the_smallest_mu():
    result = evaluate_scene(_top_down([0.0, 0.0, CUBE / 2]), _cubes([0.0]))
    assert result.quality.tolist() == [0.2]
    assert not result.collided[0] and not result.empty[0]


def test_a_grasp_closing_at_30_degrees_to_the_faces_needs_mu_0_6():
    # Jaws rotated 30 deg about the approach: the closing line meets both faces at 30 deg from their normals
    # (tan 30 = 0.577 -> 0.6). Width 0.05 clears the rotated cube (half-diagonal reach 0.0205 m).
    result = evaluate_scene(_top_down([0.0, 0.0, CUBE / 2], phi=np.deg2rad(30.0), width=0.05), _cubes([0.0]))
    assert result.quality.tolist() == [0.6]
    # 36 deg: tan 36 = 0.73 -> 0.8.
    result = evaluate_scene(_top_down([0.0, 0.0, CUBE / 2], phi=np.deg2rad(36.0), width=0.05), _cubes([0.0]))
    assert result.quality.tolist() == [0.8]
    # At 44 deg the contacts lie 0.5 mm from the cube's vertical edges. The exact faces need mu 1.0 (tan 44 = 0.97),
    # but the 2 mm SDF's fitted plane leans over the edge, toward the closing line: GraspNet's judge gives 0.4.
    grasp = _top_down([0.0, 0.0, CUBE / 2], phi=np.deg2rad(44.0), width=0.05)
    assert evaluate_physical(grasp, _cubes([0.0])).quality.tolist() == [1.0]
    assert evaluate_scene(grasp, _cubes([0.0])).quality.tolist() == [0.4]


def test_the_jaw_swapped_twin_gets_the_same_quality():
    grasps = _top_down([[0.0, 0.0, CUBE / 2], [0.1, 0.0, CUBE / 2], [0.2, 0.004, CUBE / 2]],
                       phi=[0.0, np.deg2rad(30.0), np.deg2rad(-20.0)], width=0.05)
    scene = _cubes([0.0, 0.1, 0.2])
    a, b = evaluate_scene(grasps, scene), evaluate_scene(grasps.symmetric(), scene)
    assert a.quality.tolist() == [0.2, 0.6, 0.4]
    np.testing.assert_array_equal(a.quality, b.quality)


def test_empty_and_colliding_grasps_score_minus_one():
    scene = _cubes([0.0])
    empty = evaluate_scene(_top_down([0.2, 0.0, CUBE / 2]), scene)  # closing on empty space
    assert empty.quality.tolist() == [-1.0] and empty.empty[0] and not empty.collided[0]
    # Depth 0.03 puts the fingertips 1.5 cm below the table top.
    table = evaluate_scene(_top_down([0.0, 0.0, CUBE / 2], depth=0.03), scene)
    assert table.quality.tolist() == [-1.0] and table.collided[0] and not table.empty[0]
    # Without the table nothing collides, but the jaws close at the fingertips, 1.5 cm below the cube: no contact.
    without_table = SceneObjects(scene.meshes, scene.poses, use_table=False)
    deep = evaluate_scene(_top_down([0.0, 0.0, CUBE / 2], depth=0.03), without_table)
    assert deep.quality.tolist() == [-1.0] and not deep.collided[0] and not deep.empty[0]
    # From 1 cm above the cube's top, depth 0.03 closes 5 mm above the table: on the cube.
    assert evaluate_scene(_top_down([0.0, 0.0, CUBE + 0.01], depth=0.03), scene).quality.tolist() == [0.2]
    # Width 0.02 < 0.03: the fingers are inside the cube.
    inside = evaluate_scene(_top_down([0.0, 0.0, CUBE / 2], width=0.02), scene)
    assert inside.quality.tolist() == [-1.0] and inside.collided[0]
    # An obstacle mesh (a wall through the +x finger) collides too.
    wall = trimesh.creation.box(extents=[0.002, 0.1, 0.1], transform=trimesh.transformations.translation_matrix(
        [0.025, 0.0, 0.05]))
    walled = SceneObjects(scene.meshes, scene.poses, obstacles=[wall])
    assert evaluate_scene(_top_down([0.0, 0.0, CUBE / 2]), walled).quality.tolist() == [-1.0]


def test_a_grasp_whose_closing_line_misses_the_object_fails_every_mu():
    # 1.8 cm off-centre along world y (the finger-height axis z of G here), the closing line passes beside the
    # 3 cm cube while the 2 cm high closing region still holds part of it (not empty, no collision).
    grasps = _top_down([0.0, 0.018, CUBE / 2])
    result = evaluate_scene(grasps, _cubes([0.0]))
    assert not result.collided[0] and not result.empty[0]
    assert result.quality.tolist() == [-1.0]
    assert result.ap == 0.0


# ----------------------------------------------------------------------------------------------------------------
# Ranking and AP arithmetic.


def test_precision_and_ap_arithmetic_on_hand_made_qualities():
    # Qualities in ranked order [0.2, -1, 0.6]. With H_n = 1 + 1/2 + ... + 1/n:
    #   mu = 0.2, 0.4: only the first counts: precision@k = 1/k            -> mean over k = H_50 / 50 = 0.08998
    #   mu >= 0.6: precision@1 = 1, @2 = 1/2, @k = 2/k for k >= 3           -> (2 H_50 - 1.5) / 50 = 0.14997
    #   AP = (2 * 0.08998 + 4 * 0.14997) / 6 = 0.12997
    precision = precision_at_k([0.2, -1.0, 0.6], MUS, 50)
    k = np.arange(1, 51)
    np.testing.assert_allclose(precision[0], 1.0 / k)
    np.testing.assert_allclose(precision[1], 1.0 / k)
    for row in precision[2:]:
        np.testing.assert_allclose(row[:3], [1.0, 0.5, 2.0 / 3.0])
        np.testing.assert_allclose(row, np.minimum(np.r_[1, 1, np.full(48, 2)], 2) / k)
    h = _harmonic(50)
    low, high = h / 50, (2 * h - 1.5) / 50
    assert low == pytest.approx(0.0899841, abs=1e-7) and high == pytest.approx(0.1499682, abs=1e-7)
    assert precision.mean() == pytest.approx((2 * low + 4 * high) / 6)
    assert precision_at_k([], MUS, 50).sum() == 0.0
    assert precision_at_k([0.0, -1.0], MUS, 50).sum() == 0.0  # 0 and -1 never count


def test_scene_ap_from_three_grasps_of_known_quality():
    # Three cubes, one grasp each, ranked 0.2 (centred), -1 (through the table), 0.6 (30 deg): the numbers above.
    grasps = GraspSet.concatenate([
        _top_down([0.0, 0.0, CUBE / 2], score=[0.9]),
        _top_down([0.1, 0.0, CUBE / 2], depth=0.03, score=[0.8]),
        _top_down([0.2, 0.0, CUBE / 2], phi=np.deg2rad(30.0), width=0.05, score=[0.7]),
    ])
    result = evaluate_scene(grasps, _cubes([0.0, 0.1, 0.2], ids=[5, 6, 7]))
    assert result.quality.tolist() == [0.2, -1.0, 0.6]
    assert result.object_of_grasp.tolist() == [5, 6, 7] and result.kept.object_id.tolist() == [5, 6, 7]
    h = _harmonic(50)
    low, high = h / 50, (2 * h - 1.5) / 50
    assert result.ap_mu[0.2] == pytest.approx(low) and result.ap_mu[0.4] == pytest.approx(low)
    assert result.ap_mu[0.8] == pytest.approx(high) and result.ap_mu[1.2] == pytest.approx(high)
    assert result.ap == pytest.approx((2 * low + 4 * high) / 6)
    assert result.precision.shape == (6, 50)
    summary = summarize([result, evaluate_scene(GraspSet.empty("W"), _cubes([0.0]))])
    assert summary["n_scenes"] == 2
    assert summary["AP"] == pytest.approx(result.ap / 2)
    assert summary["AP0.8"] == pytest.approx(high / 2) and summary["AP0.4"] == pytest.approx(low / 2)
    assert np.isnan(summarize([])["AP"])


def test_nms_removes_a_duplicate_grasp():
    grasps = _top_down([[0.0, 0.0, CUBE / 2], [0.002, 0.0, CUBE / 2]], score=[0.8, 0.9])
    result = evaluate_scene(grasps, _cubes([0.0]))
    assert len(result.kept) == 1 and result.kept.score.tolist() == [0.9]
    np.testing.assert_allclose(result.kept.t[0], [0.002, 0.0, CUBE / 2])


def test_at_most_10_per_object_and_top_k_in_all():
    # Two long bars (0.6 x 0.04 x 0.04 m along x), 14 grasps on each, 4 cm apart (NMS keeps them all).
    bar = trimesh.creation.box(extents=[0.6, 0.04, 0.04])
    poses = [np.eye(4), np.eye(4)]
    poses[0][:3, 3], poses[1][:3, 3] = [0.0, 0.0, 0.02], [0.0, 0.2, 0.02]
    scene = SceneObjects([bar, bar], poses, [1, 2])
    xs = -0.26 + 0.04 * np.arange(14)
    centres = np.concatenate([np.column_stack([xs, np.zeros(14), np.full(14, 0.02)]),
                              np.column_stack([xs, np.full(14, 0.2), np.full(14, 0.02)])])
    # Jaws across the bar (along world y), centre 1.5 cm below its top; scores shuffled between the bars.
    centres[:, 2] = 0.025
    score = np.random.default_rng(0).permutation(np.linspace(1.0, 0.1, 28))
    grasps = _top_down(centres, phi=np.pi / 2, width=0.06, depth=0.01, score=score)
    result = evaluate_scene(grasps, scene)
    assert len(result.kept) == 20
    assert np.bincount(result.object_of_grasp).tolist() == [0, 10, 10]
    for obj in (1, 2):  # each bar keeps its 10 best
        mine = np.sort(score[(np.arange(28) // 14) == obj - 1])[::-1][:10]
        np.testing.assert_allclose(np.sort(result.kept.score[result.object_of_grasp == obj])[::-1], mine)
    assert np.all(np.diff(result.kept.score) <= 0) and np.all(result.quality == 0.2)
    capped = evaluate_scene(grasps, scene, EvalConfig(top_k=15))
    assert len(capped.kept) == 15 and capped.precision.shape == (6, 15)
    np.testing.assert_allclose(capped.kept.score, np.sort(result.kept.score)[::-1][:15])


def test_widths_are_clipped_to_10_cm():
    result = evaluate_scene(_top_down([0.0, 0.0, CUBE / 2], width=0.3), _cubes([0.0]))
    assert result.kept.width.tolist() == [0.1] and result.quality.tolist() == [0.2]


def test_toap_counts_only_the_targets_grasps():
    scene = _cubes([0.0, 0.15], ids=[7, 3])
    grasps = GraspSet.concatenate([
        _top_down([0.15, 0.0, CUBE / 2], score=[0.99]),  # on object 3, good
        _top_down([0.15, 0.0, CUBE / 2], phi=np.pi / 2, score=[0.98]),  # on object 3, good (other jaw line)
        _top_down([0.0, 0.0, CUBE / 2], phi=np.deg2rad(30.0), width=0.05, score=[0.5]),  # on 7: 0.6
        _top_down([0.0, 0.0, 0.06], score=[0.6]),  # assigned to 7 but 4.5 cm above it: not "on" the target
    ])
    # Target 7: only the 30-degree grasp, quality 0.6. precision@k = 1/k at mu >= 0.6, 0 below; over k = 1..10.
    result = evaluate_target(grasps, scene, 7)
    assert result.quality.tolist() == [0.6] and result.precision.shape == (6, 10)
    assert toap(grasps, scene, 7) == pytest.approx(4 / 6 * _harmonic(10) / 10)
    # Target 3: its two grasps, both 0.2: precision@k = min(k, 2) / k.
    k = np.arange(1, 11)
    assert toap(grasps, scene, 3) == pytest.approx(np.mean(np.minimum(k, 2) / k))
    with pytest.raises(EvaluationError, match="target object id 4"):
        toap(grasps, scene, 4)


def test_toap_keeps_the_top_10_of_the_target():
    bar = trimesh.creation.box(extents=[0.6, 0.04, 0.04])
    X = np.eye(4)
    X[2, 3] = 0.02
    scene = SceneObjects([bar], [X], [0])
    xs = -0.26 + 0.04 * np.arange(14)
    grasps = _top_down(np.column_stack([xs, np.zeros(14), np.full(14, 0.025)]), phi=np.pi / 2, width=0.06)
    result = evaluate_target(grasps, scene, 0)
    assert len(result.kept) == 10 and result.ap == pytest.approx(1.0)


# ----------------------------------------------------------------------------------------------------------------
# Frames, determinism, inputs.


def test_a_camera_frame_scene_gives_the_same_result():
    grasps = _top_down([[0.0, 0.0, CUBE / 2], [0.1, 0.0, CUBE / 2], [0.2, 0.0, CUBE / 2]],
                       phi=[0.0, np.deg2rad(30.0), 0.0], width=[0.04, 0.05, 0.04], depth=[0.01, 0.01, 0.03])
    scene_W = _cubes([0.0, 0.1, 0.2])
    X_CW = np.eye(4)
    X_CW[:3, :3], X_CW[:3, 3] = Rotation.from_euler("xyz", [2.5, 0.2, -0.4]).as_matrix(), [0.1, -0.05, 0.8]
    result_W = evaluate_scene(grasps, scene_W)
    result_C = evaluate_scene(grasps.transformed(X_CW, "C"), scene_W.transformed(X_CW, "C"))
    assert result_W.quality.tolist() == [0.2, 0.6, -1.0]
    np.testing.assert_array_equal(result_C.quality, result_W.quality)
    assert result_C.ap == pytest.approx(result_W.ap)


def test_inputs_are_checked():
    scene = _cubes([0.0])
    with pytest.raises(EvaluationError, match="frame 'C'"):
        evaluate_scene(_top_down([0.0, 0.0, 0.015]).transformed(np.eye(4), "C"), scene)
    with pytest.raises(EvaluationError, match="table_point"):
        SceneObjects(scene.meshes, scene.poses, frame="C")
    with pytest.raises(EvaluationError, match="poses"):
        SceneObjects(scene.meshes, np.zeros((2, 4, 4)))
    with pytest.raises(EvaluationError, match="distinct object ids"):
        SceneObjects(scene.meshes * 2, np.stack([np.eye(4)] * 2), [1, 1])
    with pytest.raises(ValueError, match="spacing"):
        EvalConfig(spacing=0.0)


def test_the_scene_cloud_is_deterministic_and_uniform():
    scene = _cubes([0.0, 0.1])
    a, b = scene_point_cloud(scene, 0.002, seed=3), scene_point_cloud(scene, 0.002, seed=3)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, scene_point_cloud(scene, 0.002, seed=4).points)
    # One sample per spacing^2: a 3 cm cube has 0.0054 m^2 of surface -> 1350 points, all on its faces.
    assert np.bincount(a.object_index).tolist() == [1350, 1350]
    local = np.abs(a.points[a.object_index == 0] - [0.0, 0.0, CUBE / 2])
    np.testing.assert_allclose(local.max(axis=1), CUBE / 2, atol=1e-12)
    assert EvalConfig().empty_threshold == 160 and EvalConfig(spacing=0.004).empty_threshold == 40
    grasps = _top_down([[0.0, 0.0, CUBE / 2], [0.1, 0.0, CUBE / 2]], phi=[0.3, -0.5], width=0.05)
    first, second = evaluate_physical(grasps, scene), evaluate_physical(grasps, scene, cloud=a)
    np.testing.assert_array_equal(first.quality, evaluate_physical(grasps, scene).quality)
    np.testing.assert_array_equal(first.quality, second.quality)
