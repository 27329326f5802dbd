"""Training (flexlog.train) on a small synthetic data folder made by the real sample code (no rendering)."""

import dataclasses
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from flexlog import train
from flexlog.anchors import initial_anchors
from flexlog.checkpoint import CheckpointError, load_log
from flexlog.data.regional import heatmap_sample, make_samples
from flexlog.geometry import Intrinsics, backproject
from flexlog.grasp import GraspSet, rotation_from_angles
from flexlog.heatmap_net import load_heatmap
from flexlog.loss import LoGLoss
from flexlog.regions import RegionConfig, local_frames

INTR = Intrinsics(848, 480, 430, 430, 423.5, 239.5)
TINY = ("{val_every: 3, checkpoint_every: 3, log: {epochs: 2, batch_size: 16, shift_epochs: 1, "
        "shift_update_every: 200, warmup_steps: 2, model: {n_points: 128, width: 8, stage_points: [32, 8, 2], "
        "k: 8, head_hidden: 32}}, heatmap: {epochs: 2, batch_size: 2}, graspness: {epochs: 2, batch_size: 2}}")


def _scene(seed: int):
    """A flat table at 0.5 m with a few boxes, and labels on the boxes."""
    rng = np.random.default_rng(seed)
    depth = np.full(INTR.shape, 0.6, np.float32)
    pixels = rng.integers([100, 80], [740, 400], (3, 2))
    for u, v in pixels:
        depth[v - 25:v + 25, u - 25:u + 25] = 0.55
    c = backproject(pixels[:, 0], pixels[:, 1], np.full(3, 0.55), INTR)
    n = 60
    centres = c[rng.integers(0, 3, n)] + rng.uniform(-0.01, 0.01, (n, 3))
    theta, gamma, beta = rng.uniform(-1.5, 1.5, n), rng.uniform(-0.8, 0.8, n), rng.uniform(-0.8, 0.8, n)
    R = local_frames(centres) @ rotation_from_angles(theta, gamma, beta)
    labels = GraspSet(R, centres, rng.uniform(0.02, 0.08, n), np.full(n, 0.02), score=rng.uniform(0.1, 1, n))
    return SimpleNamespace(depth=depth, K=INTR.K), labels


def make_data(folder, scenes=6):
    folder.mkdir(parents=True)
    anchors = initial_anchors(7)
    for s in range(scenes):
        view, labels = _scene(s)
        p, t, sets = make_samples(view, labels, anchors, anchors, RegionConfig(n_points=128, max_candidates=128),
                                  k=24, seed=s, with_label_sets=True)
        x, target, valid = heatmap_sample(view, labels)
        arrays = {"points_L": p.astype(np.float16), "scene": np.full(len(p), s), "view": np.zeros(len(p), int),
                  **t._asdict(), "label_R": sets.R_LG.astype(np.float16),
                  "label_offset": sets.offset.astype(np.float16), "label_count": sets.count,
                  "label_theta": sets.theta, "shift_angles": sets.shift_angles.astype(np.float16),
                  "heatmap_x": x[None].astype(np.float16), "heatmap_target": target[None].astype(np.float16),
                  "heatmap_valid": valid[None], "view_scene": np.array([s]), "view_index": np.array([0]),
                  "graspness_target": (0.5 * target)[None].astype(np.float16)}
        np.savez(folder / f"shard_{s:05d}.npz", **arrays)
    return folder


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_data(tmp_path_factory.mktemp("train") / "data")


def _state(path):
    model, extra = load_log(path)
    return model.state_dict(), extra


def test_train_both_and_outputs(data, tmp_path):
    config = train.load_config(text=TINY)
    paths = train.run(config, data, tmp_path / "run", show_progress=False)
    model, extra = load_log(paths["log"])
    assert extra["data"]["regions"] > 0 and extra["val_regions"] > 0 and extra["train_regions"] > 0
    assert extra["anchor_updates"] >= 1
    moved = np.degrees(model.anchors_gamma.numpy())
    assert not np.allclose(moved, np.degrees(initial_anchors(7)))  # the shifter moved the saved anchors
    assert np.all(np.diff(np.sort(moved)) > 0)
    heat, hextra = load_heatmap(paths["heatmap"])
    assert hextra["val_views"] == 2 and hextra["train_views"] == 4  # scenes 0 and 3 validate
    for name in ("loss_log.png", "loss_heatmap.png", "history_log.json", "config.yaml"):
        assert (tmp_path / "run" / name).stat().st_size > 100, name
    assert extra["final_val"]["split"] == "val" and np.isfinite(extra["final_val"]["loss"]["total"])


def test_validation_split_by_scene(data):
    d = train.TrainingData(data)
    tr, va = d.split(3)
    assert set(d.arrays["scene"][va]) == {0, 3} and not set(d.arrays["scene"][tr]) & {0, 3}
    tv, vv = d.split(3, view_level=True)
    assert set(d.arrays["view_scene"][vv]) == {0, 3} and len(tv) == 4


def test_corpus_data_is_split_where_its_validation_shapes_are(data):
    d = train.TrainingData(data)
    d.config_text = "split: corpus\nval_every: 3\n"
    assert set(d.arrays["scene"][d.split(3)[1]]) == {0, 3}
    with pytest.raises(ValueError, match="index % 3 == 0, but val_every is 10"):
        d.split(10)


def test_loss_decreases_on_the_training_set(data, tmp_path):
    config = train.load_config(text=TINY + "")
    config.log.epochs, config.log.shift_epochs, config.log.lr = 8, 0, 3e-3
    config.log.mirror, config.log.rotate_steps = False, 0  # fitting the training set itself, unaugmented
    d = train.TrainingData(data)
    path = train.train_log(config, d, tmp_path, show_progress=False)
    model, _ = load_log(path)
    tr, _ = d.split(3)
    before = train.LocalGraspModel(model.config)
    loss = LoGLoss()
    after_loss = train.evaluate_log(model, d, tr, loss)["loss"]["total"]
    before_loss = train.evaluate_log(before, d, tr, loss)["loss"]["total"]
    assert after_loss < 0.7 * before_loss


def test_resume_after_interrupt_matches_uninterrupted(data, tmp_path, monkeypatch):
    config = train.load_config(text=TINY)
    train.run(config, data, tmp_path / "full", what="log", show_progress=False)
    calls = {"n": 0}
    real = LoGLoss.forward

    def interrupted(self, output, targets):
        calls["n"] += 1
        if calls["n"] == 8:  # after the snapshot at step 6, before step 9's
            raise KeyboardInterrupt
        return real(self, output, targets)

    with monkeypatch.context() as m:
        m.setattr(LoGLoss, "forward", interrupted)
        with pytest.raises(KeyboardInterrupt):
            train.run(config, data, tmp_path / "resumed", what="log", show_progress=False)
    assert (tmp_path / "resumed" / "log_state.pt").exists() and not (tmp_path / "resumed" / "log.pt").exists()
    train.run(config, data, tmp_path / "resumed", what="log", show_progress=False)
    a, ea = _state(tmp_path / "full" / "log.pt")
    b, eb = _state(tmp_path / "resumed" / "log.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    assert ea["anchors_deg"] == eb["anchors_deg"]


def test_a_planted_training_state_is_refused_without_running_it(data, tmp_path):
    """The state a resumed training reads is loaded with weights_only=True: a pickle that would run code when
    unpickled is refused, and its code never runs."""

    marker = tmp_path / "ran"

    class Planted:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    out = tmp_path / "run"
    out.mkdir()
    torch.save({"model": Planted()}, out / "log_state.pt", pickle_protocol=2)
    with pytest.raises(ValueError, match="unreadable training state"):
        train.run(train.load_config(text=TINY), data, out, what="log", show_progress=False)
    assert not marker.exists()


def test_bad_inputs(tmp_path, data):
    with pytest.raises(ValueError, match="val_every"):
        train.load_config(text="{val_every: 1}")
    with pytest.raises(ValueError, match="shift_epochs"):
        train.load_config(text="{log: {epochs: 2, shift_epochs: 3}}")
    with pytest.raises(Exception, match="typo"):
        train.load_config(text="{log: {typo: 1}}")
    with pytest.raises(FileNotFoundError, match="no shard"):
        train.TrainingData(tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    np.savez(bad / "shard_00000.npz", points_L=np.zeros((1, 4, 3)))
    with pytest.raises(ValueError, match="missing arrays"):
        train.TrainingData(bad)
    with pytest.raises(ValueError, match="anchor_sigma_deg"):
        train.load_config(text="{log: {anchor_sigma_deg: -1}}")
    with pytest.raises(ValueError, match="log.init: no checkpoint"):
        train.load_config(text="{log: {init: /no/such/log.pt}}")
    train.run(train.load_config(text=TINY), data, tmp_path / "run", what="heatmap", show_progress=False)
    with pytest.raises(ValueError, match="different training config"):
        train.run(train.load_config(text=TINY.replace("epochs: 2, batch_size: 2", "epochs: 3, batch_size: 2")),
                  data, tmp_path / "run", what="heatmap", show_progress=False)


@pytest.mark.parametrize("mirror,turn", [(True, 0), (False, 1), (False, -1), (True, 1), (True, -2), (False, 6)])
def test_augmentation_matches_targets_of_the_transformed_region(mirror, turn):
    """Mirroring / turning a region in its frame L equals labelling the transformed region from scratch: the
    region_targets of a frame R_CL M Rz^T (M = diag(-1, 1, 1)) with the labels' jaws swapped when mirrored."""
    from flexlog.anchors import anchor_targets
    from flexlog.data.regional import region_targets

    view, labels = _scene(3)
    anchors = torch.as_tensor(initial_anchors(7))  # symmetric, as the targets' anchors
    centres = labels.t[::4] + 0.002
    frames = local_frames(centres)
    regions = SimpleNamespace(centres_C=centres, R_CL=frames)
    t, sets = region_targets(regions, labels, anchors.numpy(), anchors.numpy(), with_label_sets=True)
    assert (t.theta_bin >= 0).sum() >= 10
    batch = {"points_L": np.random.default_rng(0).normal(size=(len(centres), 5, 3)).astype(np.float32),
             "theta_bin": t.theta_bin, "theta_residual": t.theta_residual, "width_log": t.width_log,
             "label_R": sets.R_LG, "label_offset": sets.offset, "label_theta": sets.theta,
             "shift_angles": sets.shift_angles}
    n = len(centres)
    out = train.augment_regions(batch, np.full(n, mirror), np.full(n, turn))

    M = np.diag([-1.0, 1.0, 1.0]) if mirror else np.eye(3)
    phi = turn * np.pi / 6
    Rz = np.array([[np.cos(phi), -np.sin(phi), 0], [np.sin(phi), np.cos(phi), 0], [0, 0, 1]])
    D = np.diag([1.0, -1.0, 1.0]) if mirror else np.eye(3)
    moved = GraspSet(labels.R @ D, labels.t, labels.width, labels.depth, score=labels.score)
    expected, expected_sets = region_targets(SimpleNamespace(centres_C=centres, R_CL=frames @ M @ Rz.T), moved,
                                             anchors.numpy(), anchors.numpy(), with_label_sets=True)
    np.testing.assert_allclose(out["points_L"], np.einsum("ij,bnj->bni", Rz @ M, batch["points_L"]), atol=1e-5)
    near_edge = np.abs(np.abs(expected.theta_residual) - 0.5) < 1e-4  # a bin edge: either side is right
    ok = ~near_edge
    np.testing.assert_array_equal(out["theta_bin"][ok], expected.theta_bin[ok])
    np.testing.assert_allclose(out["theta_residual"][ok], expected.theta_residual[ok], atol=1e-4)
    np.testing.assert_allclose(np.nan_to_num(out["width_log"][ok], nan=9), np.nan_to_num(expected.width_log[ok],
                               nan=9), atol=1e-5)
    soft, offset, mask = anchor_targets(torch.from_numpy(out["label_R"].astype(np.float32)),
                                        torch.from_numpy(out["label_offset"].astype(np.float32)),
                                        torch.from_numpy(sets.count), torch.from_numpy(out["label_theta"]),
                                        anchors, anchors)
    np.testing.assert_allclose(soft.numpy()[ok], expected.anchor_soft[ok], atol=1e-4)
    np.testing.assert_array_equal(mask.numpy()[ok], expected.offset_mask[ok])
    sel = expected.offset_mask & ok[:, None]
    np.testing.assert_allclose(offset.numpy()[sel], expected.offset[sel], atol=1e-4)
    # |gamma| of the shifter's label sample (the sign flips with theta's wrap by pi); the same sample either way
    g_out = np.sort(np.abs(np.nan_to_num(out["shift_angles"][..., 0], nan=9)), axis=1)
    g_exp = np.sort(np.abs(np.nan_to_num(expected_sets.shift_angles[..., 0], nan=9)), axis=1)
    np.testing.assert_allclose(g_out[ok], g_exp[ok], atol=1e-4)


def test_fine_tuning_starts_from_the_checkpoint(data, tmp_path):
    first = train.run(train.load_config(text=TINY), data, tmp_path / "first", what="log", show_progress=False)["log"]
    start, _ = load_log(first)
    tuned_text = TINY.replace("shift_epochs: 1,", f"shift_epochs: 0, init: {first}, anchor_sigma_deg: 12,")
    config = train.load_config(text=tuned_text)
    d = train.TrainingData(data)
    _, val = d.split(3)
    loss = LoGLoss()
    fresh = train.LocalGraspModel(start.config)  # what the run would start from without init
    assert train.evaluate_log(start, d, val, loss)["loss"]["total"] < train.evaluate_log(fresh, d, val,
                                                                                           loss)["loss"]["total"]
    tuned, extra = load_log(train.run(config, data, tmp_path / "tuned", what="log", show_progress=False)["log"])
    torch.testing.assert_close(tuned.anchors_gamma, start.anchors_gamma)  # the anchors came along and stayed
    assert extra["anchor_updates"] == 0
    _, first_extra = load_log(first)
    assert extra["init"]["checkpoint"] == str(first) and extra["init"]["anchor_updates"] == first_extra[
        "anchor_updates"] >= 1  # the provenance of the start
    changed = [k for k, v in tuned.state_dict().items() if not torch.equal(v, start.state_dict()[k])]
    assert changed and "anchors_gamma" not in changed
    # A checkpoint of another architecture cannot start this model.
    other = TINY.replace("width: 8", "width: 16").replace("shift_epochs: 1,", f"shift_epochs: 0, init: {first},")
    with pytest.raises(ValueError, match="differs from log.model"):
        train.run(train.load_config(text=other), data, tmp_path / "other", what="log", show_progress=False)


def test_the_model_learns_the_label_depth_and_decodes_beyond_it(data, tmp_path):
    from flexlog.decode import DecodeConfig, grasp_depth

    d = train.TrainingData(data)
    d.config_text = "annotation:\n  depths: [0.015]\n"
    assert d.label_depth() == 0.015
    d.config_text = "annotation:\n  depths: [0.01, 0.02]\n"
    assert d.label_depth() == 0.0
    one_depth = tmp_path / "data"
    shutil.copytree(data, one_depth)
    (one_depth / "config.yaml").write_text("annotation:\n  depths: [0.015]\n")
    path = train.run(train.load_config(text=TINY), one_depth, tmp_path / "run", what="log", show_progress=False)["log"]
    model, _ = load_log(path)
    assert model.config.grasp_depth == 0.015
    assert grasp_depth(model.config, DecodeConfig()) == pytest.approx(0.02)  # 5 mm beyond the labels' depth
    assert grasp_depth(model.config, DecodeConfig(beyond_learned=0.0)) == 0.015
    assert grasp_depth(model.config, DecodeConfig(depth=0.025)) == 0.025
    with pytest.raises(ValueError, match="beyond_learned"):
        DecodeConfig(beyond_learned=-0.001)
    assert grasp_depth(dataclasses.replace(model.config, grasp_depth=0.0), DecodeConfig()) == 0.01
    with pytest.raises(ValueError, match="depth must be in"):
        DecodeConfig(depth=-0.01)


def test_a_device_torch_cannot_use_is_refused_by_name():
    assert train.resolve_device("cpu").type == "cpu"
    for name, message in (("tpu", "must be 'cpu', 'cuda'"), ("banana", "must be 'cpu', 'cuda'")):
        with pytest.raises(ValueError, match=message):
            train.resolve_device(name)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA GPU"):
            train.resolve_device("cuda")


def test_training_on_an_explicit_device_matches_the_default(data, tmp_path):
    config = train.load_config(text=TINY)
    default = train.run(config, data, tmp_path / "a", what="log", show_progress=False)["log"]
    explicit = train.run(config, data, tmp_path / "b", what="log", show_progress=False, device="cpu")["log"]
    a, b = _state(default)[0], _state(explicit)[0]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_the_graspness_network_trains_on_the_views_graspness(data, tmp_path):
    from flexlog.heatmap_net import GRASPNESS_KIND

    paths = train.run(train.load_config(text=TINY), data, tmp_path / "run", what="graspness", show_progress=False)
    assert set(paths) == {"graspness"} and paths["graspness"].name == "graspness.pt"
    net, extra = load_heatmap(paths["graspness"], GRASPNESS_KIND)
    assert extra["train_views"] == 4 and np.isfinite(extra["final_val"]["loss"]["graspness"])
    assert (tmp_path / "run" / "loss_graspness.png").stat().st_size > 100
    with pytest.raises(CheckpointError, match="expected 'heatmap'"):
        load_heatmap(paths["graspness"])
    old = tmp_path / "old"
    old.mkdir()
    for shard in sorted(data.glob("shard_*.npz")):  # data written before the graspness target
        with np.load(shard) as a:
            np.savez(old / shard.name, **{k: a[k] for k in a.files if k != "graspness_target"})
    with pytest.raises(ValueError, match="missing arrays.*graspness_target"):
        train.run(train.load_config(text=TINY), old, tmp_path / "old_run", what="graspness", show_progress=False)
