"""Regional training data (flexlog.data.regional) on synthetic labels and a flat depth image."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from flexlog.anchors import initial_anchors
from flexlog.data.regional import grid_centres, label_heatmap, make_samples, region_targets
from flexlog.geometry import Intrinsics, backproject, depth_to_points
from flexlog.grasp import GraspSet, rotation_from_angles
from flexlog.regions import RegionConfig, local_frames, make_regions

INTR = Intrinsics(848, 480, 430, 430, 423.5, 239.5)
Z = 0.5
AG = initial_anchors(7)
AB = initial_anchors(7)
PIXELS = np.array([[300, 200], [600, 300]])


def flat_depth():
    return np.full(INTR.shape, Z, dtype=np.float32)


def label_centres():
    return backproject(PIXELS[:, 0], PIXELS[:, 1], np.full(len(PIXELS), Z), INTR)


def labels_on_anchor(centres, theta, gi, bi, width=0.05, score=0.9, shift=None):
    """Labels at centres (+ shift) whose rotation in each centre's frame L is the anchor (gi, bi) at theta."""
    R_CL = local_frames(centres)
    R = R_CL @ rotation_from_angles(theta, AG[gi], AB[bi])
    t = centres + (0.0 if shift is None else shift)
    n = len(centres)
    return GraspSet(R, t, np.full(n, width), np.full(n, 0.02), score=np.full(n, score))


def test_heatmap_peaks_at_label_centres():
    hm = label_heatmap(labels_on_anchor(label_centres(), 0.3, 2, 5), INTR)
    assert hm.shape == INTR.shape and hm.dtype == np.float32
    for u, v in PIXELS:
        assert hm[v, u] == pytest.approx(1.0, abs=1e-3)
    assert hm[50, 50] == 0.0 and hm.max() <= 1.0


def test_grid_centres_valid_depth_and_low_cells():
    depth = flat_depth()
    depth[:, :100] = 0.0  # a stripe without depth
    hm = label_heatmap(labels_on_anchor(label_centres(), 0.3, 2, 5), INTR)
    c = grid_centres(hm, depth, INTR, k=32, invalid_share=0.3, seed=1)
    assert 0 < len(c) <= 32
    u, v = c.pixels[:, 0], c.pixels[:, 1]
    assert np.all(depth[v, u] > 0)
    np.testing.assert_allclose(c.points_C[:, 2], Z, atol=1e-6)
    values = hm[v, u]
    n_lo = int(np.sum(values < 0.5))
    assert n_lo >= 2 and n_lo == round((len(c) - n_lo) * 0.3 / 0.7)  # low-heatmap cells on purpose, 30 %
    assert np.all(values[: len(c) - n_lo] >= 0.5)  # high cells first
    assert values.max() == pytest.approx(1.0, abs=1e-3)  # the label peaks are taken
    for pu, pv in PIXELS:  # a centre near each label
        assert np.min(np.hypot(u - pu, v - pv)) <= 8
    c2 = grid_centres(hm, depth, INTR, k=32, invalid_share=0.3, seed=1)
    np.testing.assert_array_equal(c.pixels, c2.pixels)
    none = grid_centres(np.zeros(INTR.shape, np.float32), depth, INTR, k=32, invalid_share=0.1)
    assert len(none) == 3  # no label in view: the low share only


def _regions(centres):
    points, _ = depth_to_points(flat_depth(), INTR)
    return make_regions(points, centres, RegionConfig())


def test_region_on_label_recovers_targets():
    centres = label_centres()
    theta, gi, bi, w = 0.3, 2, 5, 0.05
    shift = np.array([0.005, -0.003, 0.004])
    labels = labels_on_anchor(centres, theta, gi, bi, width=w, shift=shift)
    far = centres[:1] + np.array([0.1, 0.0, 0.0])
    regions = _regions(np.concatenate([centres, far]))
    tg = region_targets(regions, labels, AG, AB)
    assert tg.theta_bin.tolist()[:2] == [int((theta + math.pi / 2) // (math.pi / 6))] * 2
    for r in range(2):
        b = tg.theta_bin[r]
        decoded = (math.pi / 6) * (b + tg.theta_residual[r] + 0.5) - math.pi / 2
        assert decoded == pytest.approx(theta, abs=1e-6)
        assert tg.width_log[r, b] == pytest.approx(math.log(w / 0.06), abs=1e-6)
        assert np.isnan(np.delete(tg.width_log[r], b)).all()
        a = gi + len(AG) * bi
        assert tg.anchor_soft[r, a] == pytest.approx(1.0, abs=1e-5)
        assert tg.anchor_soft[r].argmax() == a
        assert tg.offset_mask[r, a] and tg.offset_mask[r].sum() < len(AG) * len(AB)
        expected = regions.R_CL[r].T @ shift / 0.02
        np.testing.assert_allclose(tg.offset[r, a], expected, atol=1e-5)
    # the far region has no label
    assert tg.theta_bin[2] == -1 and tg.theta_residual[2] == 0
    assert np.isnan(tg.width_log[2]).all() and not tg.anchor_soft[2].any() and not tg.offset_mask[2].any()
    assert not tg.offset[2].any()


def test_best_label_defines_theta_and_widths_per_bin():
    c = label_centres()[:1]
    a = labels_on_anchor(c, 0.3, 2, 5, width=0.04, score=0.5)
    b = labels_on_anchor(c, -1.0, 3, 3, width=0.07, score=0.9, shift=np.array([0.0, 0.004, 0.0]))
    tg = region_targets(_regions(c), GraspSet.concatenate([a, b]), AG, AB)
    bin_b = int((-1.0 + math.pi / 2) // (math.pi / 6))
    bin_a = int((0.3 + math.pi / 2) // (math.pi / 6))
    assert tg.theta_bin[0] == bin_b
    assert tg.width_log[0, bin_b] == pytest.approx(math.log(0.07 / 0.06), abs=1e-6)
    assert tg.width_log[0, bin_a] == pytest.approx(math.log(0.04 / 0.06), abs=1e-6)
    assert tg.anchor_soft[0, 3 + 7 * 3] == pytest.approx(1.0, abs=1e-5)


def test_make_samples_deterministic():
    view = SimpleNamespace(depth=flat_depth(), K=INTR.K)
    labels = labels_on_anchor(label_centres(), 0.3, 2, 5)
    p1, t1 = make_samples(view, labels, AG, AB, RegionConfig(n_points=256, max_candidates=256), k=24, seed=3)
    p2, t2 = make_samples(view, labels, AG, AB, RegionConfig(n_points=256, max_candidates=256), k=24, seed=3)
    assert p1.shape[1:] == (256, 3) and p1.dtype == np.float32 and 0 < len(p1) <= 24
    np.testing.assert_array_equal(p1, p2)
    for x, y in zip(t1, t2, strict=True):
        np.testing.assert_array_equal(x, y)
    assert (t1.theta_bin >= 0).any() and (t1.theta_bin == -1).any()
    assert t1.width_log.shape == (len(p1), 6) and t1.anchor_soft.shape == (len(p1), 49)
    assert t1.offset.shape == (len(p1), 49, 3) and t1.offset_mask.dtype == bool


def test_samples_feed_the_loss():
    import torch

    from flexlog.loss import LoGLoss, LoGTargets
    from flexlog.model import LocalGraspModel, LoGConfig

    view = SimpleNamespace(depth=flat_depth(), K=INTR.K)
    labels = labels_on_anchor(label_centres(), 0.3, 2, 5)
    points, tg = make_samples(view, labels, AG, AB, RegionConfig(n_points=256, max_candidates=256), k=16, seed=0)
    torch.manual_seed(0)
    model = LocalGraspModel(LoGConfig(n_points=256, width=8, stage_points=[64, 16, 4], head_hidden=32))
    targets = LoGTargets(*(torch.from_numpy(a) for a in tg))
    output = model(torch.from_numpy(points), targets.theta_bin)
    loss, terms = LoGLoss()(output, targets)
    assert torch.isfinite(loss) and all(np.isfinite(v) for v in terms.values())
    loss.backward()


def _mixed_labels(n=40, seed=0):
    """Labels scattered around the two centres, random rotations in front of the camera, random widths/scores."""
    rng = np.random.default_rng(seed)
    centres = label_centres()
    c = centres[rng.integers(0, len(centres), n)] + rng.uniform(-0.012, 0.012, (n, 3))
    theta, gamma, beta = rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(-1.2, 1.2, n)
    R = local_frames(c) @ rotation_from_angles(theta, gamma, beta)
    return GraspSet(R, c, rng.uniform(0.02, 0.08, n), np.full(n, 0.02), score=rng.uniform(0.1, 1.0, n))


def test_label_sets_rederive_the_targets():
    import torch

    from flexlog.anchors import anchor_targets

    view = SimpleNamespace(depth=flat_depth(), K=INTR.K)
    config = RegionConfig(n_points=256, max_candidates=256)
    points, tg, sets = make_samples(view, _mixed_labels(), AG, AB, config, k=24, seed=1, with_label_sets=True)
    valid = tg.theta_bin >= 0
    assert valid.sum() >= 2 and (sets.count[valid] >= 1).all() and (sets.count[~valid] == 0).all()
    assert (sets.count <= 49).all() and np.isfinite(sets.shift_angles[valid, 0]).all()
    assert np.isnan(sets.shift_angles[~valid]).all()
    soft, offset, mask = anchor_targets(*(torch.from_numpy(np.asarray(a)) for a in
                                          (sets.R_LG, sets.offset, sets.count, sets.theta)),
                                        torch.from_numpy(AG), torch.from_numpy(AB))
    np.testing.assert_allclose(soft.numpy(), tg.anchor_soft, atol=1e-5)
    np.testing.assert_allclose(offset.numpy(), tg.offset, atol=1e-6)
    agree = mask.numpy() == tg.offset_mask
    assert agree.mean() > 0.999  # only soft labels within 1e-5 of the 0.99 threshold may disagree
    # Moved anchors give different, still valid targets.
    soft2, _, _ = anchor_targets(*(torch.from_numpy(np.asarray(a)) for a in
                                   (sets.R_LG, sets.offset, sets.count, sets.theta)),
                                 torch.from_numpy(AG * 0.8), torch.from_numpy(AB * 0.9))
    assert not np.allclose(soft2.numpy()[valid], tg.anchor_soft[valid]) and (soft2 <= 1).all()


def test_heatmap_sample_geometry():
    from flexlog.data.regional import heatmap_sample
    from flexlog.heatmap_net import HeatmapConfig, HeatmapGrid

    depth = flat_depth()
    depth[:, :100] = 0.0  # a strip without depth
    view = SimpleNamespace(depth=depth, K=INTR.K)
    x, target, valid = heatmap_sample(view, labels_on_anchor(label_centres(), 0.3, 2, 5))
    grid = HeatmapGrid.for_image(INTR.shape, HeatmapConfig())
    assert x.shape == (2, *grid.padded_shape) and target.shape == valid.shape == grid.output_shape
    peaks = np.round(grid.to_output(PIXELS)).astype(int)
    for u, v in peaks:
        assert target[v, u] > 0.8
    assert target.max() <= 1.0 and (target > 0.1).sum() < 40
    assert not valid[:, :5].any() and valid[5:40, 20:70].all()


def test_gaussian_soft_anchor_labels():
    import torch

    from flexlog.anchors import anchor_targets

    # One region, one label at gamma = anchor 3 (0 deg) + 10 deg, beta on anchor 3; theta 0; a second region with none.
    ag = np.deg2rad([-60.0, -40.0, -20.0, 0.0, 20.0, 40.0, 60.0])
    ab = ag.copy()
    R = np.zeros((2, 2, 3, 3))
    R[0, 0] = rotation_from_angles(0.0, np.deg2rad(10.0), 0.0)
    R[:, 1] = np.eye(3)  # padding beyond the counts
    args = [torch.from_numpy(a) for a in (R, np.zeros((2, 2, 3)), np.array([1, 0]), np.zeros(2))]
    plain, _, mask = anchor_targets(*args, torch.from_numpy(ag), torch.from_numpy(ab))
    sharp, _, mask12 = anchor_targets(*args, torch.from_numpy(ag), torch.from_numpy(ab), sigma_deg=12.0)
    on, next_on, far = 3 + 7 * 3, 4 + 7 * 3, 6 + 7 * 3  # gamma 0, 20 and 60 deg at beta 0: 10, 10 and 50 deg away
    assert plain[0, on] == pytest.approx(np.cos(np.deg2rad(5.0)), abs=1e-6)  # cos(angle / 2)
    for a, angle in ((on, 10.0), (next_on, 10.0), (far, 50.0)):
        assert sharp[0, a] == pytest.approx(np.exp(-0.5 * (angle / 12.0) ** 2), abs=1e-5)
    assert sharp[0, far] < 1e-3 < plain[0, far] - 0.9  # the plain label hardly falls off; the Gaussian does
    assert torch.equal(mask, mask12) and bool(mask[0, on]) and not bool(mask[0, far])  # positives: the similarity's
    assert float(sharp[1].abs().max()) == 0.0 and float(plain[1].abs().max()) == 0.0  # no label: all 0
