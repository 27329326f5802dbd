"""The Local Grasp model, its anchors, loss and checkpoints (flexlog.model, .anchors, .loss, .checkpoint).

The regression lock compares a seeded small model with tests/data/log_golden.npz. After an intended change of the
network, regenerate it with `FLEXLOG_REGEN_GOLDEN=1 python -m pytest tests/test_model.py -k golden` and commit it.
"""

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from flexlog.anchors import (
    AnchorShifter,
    anchor_index,
    initial_anchors,
    lloyd_step,
    soft_anchor_labels,
)
from flexlog.checkpoint import (
    LOG_KIND,
    CheckpointError,
    load_checkpoint,
    load_log,
    load_model_state,
    save_checkpoint,
    save_log,
)
from flexlog.grasp import FLIP, rotation_angle_between, rotation_from_angles
from flexlog.loss import LOSS_TERMS, LoGLoss, LoGTargets, LossWeights
from flexlog.model import (
    LocalGraspModel,
    LoGConfig,
    LoGOutput,
    _grouped_std,
    count_parameters,
    decode_theta,
    encode_theta,
)

GOLDEN = Path(__file__).parent / "data" / "log_golden.npz"
SMALL = dict(n_points=64, stage_points=[32, 16, 8], k=8, width=8, head_hidden=32)
VARIANTS = {
    "default": {},
    "pointnet": {"encoder": "pointnet"},
    "wider": {"width": 64},
    "deeper": {"blocks": 2},
}


def region_points(K: int, N: int, seed: int = 0) -> torch.Tensor:
    """(K, N, 3) float32 points in a ~5 cm blob (frame L, metres), seeded."""
    generator = torch.Generator().manual_seed(seed)
    return 0.03 * torch.randn(K, N, 3, generator=generator)


def small_model(seed: int = 0, **overrides) -> LocalGraspModel:
    torch.manual_seed(seed)
    return LocalGraspModel(LoGConfig(**{**SMALL, **overrides}))


# ---------------------------------------------------------------------------------------------------- config


def test_config_defaults_and_round_trip():
    config = LoGConfig()
    assert (config.n_points, config.encoder, config.width, config.blocks, config.k) == (512, "pointmlp", 32, 1, 16)
    assert config.stage_points == [128, 32, 8] and config.n_anchors == 49
    assert LoGConfig(stage_points=(64, 16)).stage_points == [64, 16]
    wide = LoGConfig(width=64, dropout=0.1)
    assert LoGConfig.from_dict(wide.to_dict()) == wide
    assert LoGConfig.from_dict({"width": 16}).width == 16


@pytest.mark.parametrize("field, value", [
    ("encoder", "pointnet++"), ("width", 0), ("blocks", -1), ("stage_points", [128, 128]),
    ("stage_points", [1024]), ("stage_points", []), ("k", 64), ("dropout", 1.0), ("max_offset", 0.0),
    ("width_ref", float("nan")), ("theta_bins", 2.5), ("n_points", True),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"LoGConfig.{field}"):
        LoGConfig(**{field: value})


def test_config_from_dict_names_unknown_keys():
    with pytest.raises(ValueError, match="widht"):
        LoGConfig.from_dict({"widht": 16, "k": 8})


# ---------------------------------------------------------------------------------------------------- model


@pytest.mark.parametrize("variant", VARIANTS)
def test_output_shapes_and_ranges(variant):
    torch.manual_seed(0)
    model = LocalGraspModel(LoGConfig(**VARIANTS[variant])).eval()
    K = 3
    with torch.inference_mode():
        out = model(region_points(K, 512))
    assert isinstance(out, LoGOutput)
    assert out.theta_logits.shape == (K, 6) and out.theta_residual.shape == (K, 6) and out.width_log.shape == (K, 6)
    assert out.theta_bin.shape == (K,) and out.theta_bin.dtype == torch.long
    assert out.anchor_logits.shape == (K, 49) and out.offset.shape == (K, 49, 3)
    for tensor in out:
        assert torch.isfinite(tensor).all()
    assert out.theta_residual.abs().max() <= 0.5 and out.offset.abs().max() <= 1.0
    assert torch.equal(out.theta_bin, out.theta_logits.argmax(1))
    assert out.theta_logits.dtype == torch.float32


def test_empty_batch():
    model = small_model().eval()
    with torch.inference_mode():
        out = model(torch.zeros(0, 64, 3))
    assert out.anchor_logits.shape == (0, 49) and out.offset.shape == (0, 49, 3) and out.theta_bin.shape == (0,)


def test_variants_differ_in_size_as_the_ablation_says():
    counts = {name: count_parameters(LocalGraspModel(LoGConfig(**o)).encoder) for name, o in VARIANTS.items()}
    assert counts["pointnet"] < counts["default"] < counts["deeper"] < counts["wider"]


def test_anchor_buffers_start_at_bin_centres():
    model = LocalGraspModel(LoGConfig(**SMALL))
    expected = np.array([-77.142857, -51.428571, -25.714286, 0.0, 25.714286, 51.428571, 77.142857])
    for buffer in (model.anchors_gamma, model.anchors_beta):
        assert buffer.shape == (7,) and buffer.dtype == torch.float32
        np.testing.assert_allclose(np.rad2deg(buffer.numpy()), expected, atol=1e-4)
    assert {"anchors_gamma", "anchors_beta"} <= set(model.state_dict())
    np.testing.assert_allclose(initial_anchors(7), np.deg2rad(expected), atol=1e-6)


def test_teacher_forcing_conditions_anchor_and_offset_heads():
    model = small_model().eval()
    points = region_points(4, 64, seed=1)
    with torch.inference_mode():
        free = model(points)
        same = model(points, free.theta_bin.clone())
        forced_bins = (free.theta_bin + 3) % 6
        forced = model(points, forced_bins)
        mixed_bins = forced_bins.clone()
        mixed_bins[1] = -1  # no label: falls back to the prediction
        mixed = model(points, mixed_bins)
    for a, b in zip(free, same, strict=True):
        assert torch.equal(a, b)
    assert torch.equal(forced.theta_bin, forced_bins)
    assert torch.equal(forced.theta_logits, free.theta_logits) and torch.equal(forced.width_log, free.width_log)
    assert (forced.anchor_logits - free.anchor_logits).abs().amax(dim=1).min() > 1e-4
    assert (forced.offset - free.offset).abs().amax(dim=(1, 2)).min() > 1e-5
    assert mixed.theta_bin[1] == free.theta_bin[1]
    assert torch.equal(mixed.anchor_logits[1], free.anchor_logits[1])


def test_bad_inputs_are_rejected():
    model = small_model().eval()
    with pytest.raises(ValueError, match=r"\(K, 64, 3\)"):
        model(torch.zeros(2, 32, 3))
    with pytest.raises(ValueError, match="floating"):
        model(torch.zeros(2, 64, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="theta_bin"):
        model(torch.zeros(2, 64, 3), torch.tensor([0, 6]))
    with pytest.raises(ValueError, match="theta_bin"):
        model(torch.zeros(2, 64, 3), torch.tensor([0.0, 1.0]))


def test_same_seed_same_output():
    points = region_points(3, 64, seed=2)
    outputs = []
    for _ in range(2):
        model = small_model(seed=7).eval()
        with torch.inference_mode():
            outputs.append(model(points))
    for a, b in zip(*outputs, strict=True):
        assert torch.equal(a, b)
    other = small_model(seed=8).eval()
    with torch.inference_mode():
        assert not torch.allclose(other(points).anchor_logits, outputs[0].anchor_logits)


def test_theta_encoding_round_trip():
    theta = torch.linspace(-math.pi / 2, math.pi / 2, 101)[:-1]
    theta_bin, residual = encode_theta(theta)
    assert theta_bin.min() == 0 and theta_bin.max() == 5 and residual.abs().max() <= 0.5
    torch.testing.assert_close(decode_theta(theta_bin, residual), theta, atol=1e-6, rtol=0)
    assert decode_theta(torch.tensor(0), torch.tensor(-0.5)) == pytest.approx(-math.pi / 2)


def test_grouped_std_matches_the_direct_computation():
    generator = torch.Generator().manual_seed(3)
    f = torch.randn(3, 40, 11, generator=generator)
    neighbours = torch.randint(0, 40, (3, 10, 6), generator=generator)
    grouped = f[torch.arange(3)[:, None, None], neighbours]
    expected = (grouped - f[:, :10, None]).reshape(3, -1).std(dim=1)
    torch.testing.assert_close(_grouped_std(f, neighbours), expected, atol=1e-4, rtol=1e-4)


def test_factorised_stage_equals_pointmlp_grouping():
    """The gather-then-max shortcut equals the textbook stage: gather, normalise, concat centre, linear, max."""
    model = small_model(seed=4).eval()
    stage = model.encoder.stages[0]
    with torch.no_grad():
        stage.alpha.uniform_(0.5, 1.5)
        stage.beta.uniform_(-0.2, 0.2)
    generator = torch.Generator().manual_seed(5)
    K, n, m, k = 2, 64, 32, 8
    features, xyz = torch.randn(K, n, 8, generator=generator), torch.randn(K, n, 3, generator=generator)
    neighbours = torch.cdist(xyz[:, :m], xyz).topk(k, dim=-1, largest=False).indices
    with torch.no_grad():
        fast = stage(features, xyz, neighbours)
        f = torch.cat([features, xyz], -1)
        grouped = f[torch.arange(K)[:, None, None], neighbours]  # (K, m, k, c)
        diff = grouped - f[:, :m, None]
        sigma = diff.reshape(K, -1).std(dim=1).view(K, 1, 1, 1) + 1e-5
        normalised = stage.alpha * diff / sigma + stage.beta
        y = stage.neighbour(normalised) + stage.centre(f[:, :m, None]).expand(-1, -1, k, -1)
        y = y.amax(dim=2)
        y = torch.relu(stage.norm(y.reshape(K * m, -1))).view(K, m, -1)
        for block in stage.blocks:
            y = block(y)
    torch.testing.assert_close(fast, y, atol=1e-4, rtol=1e-4)


def _golden_outputs() -> tuple[np.ndarray, dict[str, np.ndarray]]:
    points = region_points(2, 64, seed=0)
    torch.manual_seed(0)
    model = LocalGraspModel(LoGConfig(**SMALL)).eval()
    with torch.inference_mode():
        out = model(points)
    return points.numpy(), {name: value.numpy() for name, value in out._asdict().items()}


def test_golden_regression_lock():
    points, outputs = _golden_outputs()
    if os.environ.get("FLEXLOG_REGEN_GOLDEN") == "1":
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(GOLDEN, points=points, **outputs)
    if not GOLDEN.is_file():
        pytest.fail(f"{GOLDEN} is missing; create it with FLEXLOG_REGEN_GOLDEN=1 and commit it")
    golden = np.load(GOLDEN)
    np.testing.assert_allclose(points, golden["points"], atol=1e-7, rtol=0)
    assert set(golden.files) == {"points", *LoGOutput._fields}
    for name, value in outputs.items():
        np.testing.assert_allclose(value, golden[name], atol=1e-5, rtol=1e-5, err_msg=name)


# ---------------------------------------------------------------------------------------------------- anchors


def _angles_of_flat(index: int, n_gamma: int = 7) -> tuple[int, int]:
    return index % n_gamma, index // n_gamma


def test_anchor_index_is_the_nearest_anchor():
    anchors = initial_anchors(7)
    gamma_idx, beta_idx = anchor_index(np.array([0.01, -1.5, 0.5]), np.array([0.9, 0.0, -0.4]), anchors, anchors)
    assert gamma_idx.tolist() == [3, 0, 4] and beta_idx.tolist() == [5, 3, 2]
    model = LocalGraspModel(LoGConfig(**SMALL))
    g, b = anchor_index(0.45, -0.45, model.anchors_gamma, model.anchors_beta)
    assert (int(g), int(b)) == (4, 2)


def test_soft_labels_are_one_at_the_anchor_and_symmetric():
    anchors = initial_anchors(7)
    theta, gamma_idx, beta_idx = 0.3, 2, 5
    R_gt = rotation_from_angles(theta, anchors[gamma_idx], anchors[beta_idx])[None]
    labels = soft_anchor_labels(R_gt, theta, anchors, anchors)
    assert labels.shape == (49,) and labels.dtype == np.float32
    assert labels[gamma_idx + 7 * beta_idx] == pytest.approx(1.0, abs=1e-6)
    assert np.argmax(labels) == gamma_idx + 7 * beta_idx
    assert np.delete(labels, gamma_idx + 7 * beta_idx).max() < 0.99
    np.testing.assert_allclose(soft_anchor_labels(R_gt @ FLIP, theta, anchors, anchors), labels, atol=1e-6)
    assert np.all(soft_anchor_labels(np.zeros((0, 3, 3)), theta, anchors, anchors) == 0)


def test_soft_label_is_cos_half_angle_to_the_closest_grasp():
    anchors = initial_anchors(7)
    rng = np.random.default_rng(0)
    theta = 0.2
    R_gt = rotation_from_angles(rng.uniform(-1.5, 1.5, 3), rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3))
    labels = soft_anchor_labels(R_gt, theta, anchors, anchors)
    for flat in (0, 17, 24, 48):
        g, b = _angles_of_flat(flat)
        R_a = rotation_from_angles(theta, anchors[g], anchors[b])
        angle = rotation_angle_between(R_a[None], R_gt, symmetric=True).min()
        assert labels[flat] == pytest.approx(math.cos(angle / 2), abs=1e-5)


def test_lloyd_step_moves_toward_the_label_mean_and_keeps_empty_bins():
    anchors = initial_anchors(7)
    labels = np.concatenate([np.full(10, 0.1), np.full(5, 0.5)])  # bins of anchor 3 (0 rad) and 4 (25.7 deg)
    updated = lloyd_step(labels, anchors)
    assert updated[3] == pytest.approx(0.5 * 0.0 + 0.5 * 0.1)
    assert updated[4] == pytest.approx(0.5 * anchors[4] + 0.5 * 0.5)
    np.testing.assert_array_equal(np.delete(updated, [3, 4]), np.delete(anchors, [3, 4]))
    shuffled = anchors[::-1].copy()
    np.testing.assert_allclose(lloyd_step(labels, shuffled), updated[::-1])


def test_anchor_shifter_updates_the_model_buffers_every_n_labels():
    model = small_model()
    before_gamma, before_beta = model.anchors_gamma.clone(), model.anchors_beta.clone()
    shifter = AnchorShifter(model, update_every=100, active_epochs=2)
    gamma, beta = np.full(60, 0.2), np.full(60, -1.2)
    assert not shifter.add(gamma, beta, epoch=0) and shifter.pending == 60
    assert torch.equal(model.anchors_gamma, before_gamma)
    assert shifter.add(gamma, beta, epoch=1) and shifter.pending == 0 and shifter.updates == 1
    assert model.anchors_gamma[3] == pytest.approx(0.1) and model.anchors_beta[0] == pytest.approx(
        0.5 * before_beta[0].item() - 0.6)
    changed = (model.anchors_gamma != before_gamma).nonzero().flatten().tolist()
    assert changed == [3] and (model.anchors_beta != before_beta).nonzero().flatten().tolist() == [0]
    frozen = model.anchors_gamma.clone()
    for _ in range(3):
        assert not shifter.add(gamma, beta, epoch=2)  # past active_epochs: nothing accumulates
    assert shifter.pending == 0 and torch.equal(model.anchors_gamma, frozen)
    with pytest.raises(ValueError, match="differ"):
        shifter.add(np.zeros(3), np.zeros(4), epoch=0)


# ---------------------------------------------------------------------------------------------------- loss


def make_targets(K: int, seed: int = 0, invalid: tuple[int, ...] = ()) -> LoGTargets:
    generator = torch.Generator().manual_seed(seed)
    theta_bin = torch.randint(0, 6, (K,), generator=generator)
    theta_bin[list(invalid)] = -1
    width_log = torch.randn(K, 6, generator=generator) * 0.3
    width_log[torch.rand(K, 6, generator=generator) < 0.5] = float("nan")
    anchor_soft = torch.rand(K, 49, generator=generator) ** 3
    anchor_soft[torch.arange(K), torch.randint(0, 49, (K,), generator=generator)] = 1.0
    anchor_soft[list(invalid)] = 0.0
    offset = torch.rand(K, 49, 3, generator=generator) * 2 - 1
    return LoGTargets(theta_bin, torch.rand(K, generator=generator) - 0.5, width_log, anchor_soft, offset,
                      anchor_soft >= 0.99)


def test_loss_is_finite_with_all_parts():
    model = small_model().train()
    points = region_points(5, 64, seed=3)
    targets = make_targets(5, invalid=(2,))
    total, parts = LoGLoss()(model(points, targets.theta_bin), targets)
    assert total.dim() == 0 and torch.isfinite(total) and total.requires_grad
    assert set(parts) == {*LOSS_TERMS, "total"} and set(LOSS_TERMS) == {
        "theta_cls", "theta_reg", "width", "offset", "anchor"}
    assert all(math.isfinite(v) and v > 0 for v in parts.values())
    w = LossWeights()
    assert (w.cls, w.reg, w.width, w.offset, w.anchor) == (1.0, 5.0, 1.0, 1.0, 1.0)
    expected = sum(getattr(w, name) * parts[key] for name, key in
                   (("cls", "theta_cls"), ("reg", "theta_reg"), ("width", "width"), ("offset", "offset"),
                    ("anchor", "anchor")))
    assert parts["total"] == pytest.approx(expected, rel=1e-5)
    total.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


def test_invalid_regions_contribute_only_the_anchor_term():
    model = small_model().eval()
    points = region_points(4, 64, seed=4)
    loss = LoGLoss()
    garbage = make_targets(4, seed=5)  # labels of every kind, then marked invalid
    invalid = garbage._replace(theta_bin=torch.full((4,), -1))
    with torch.no_grad():
        out = model(points, invalid.theta_bin)
        total, parts = loss(out, invalid)
    assert parts["theta_cls"] == parts["theta_reg"] == parts["width"] == parts["offset"] == 0.0
    assert parts["anchor"] > 0 and parts["total"] == pytest.approx(parts["anchor"])
    zeros = invalid._replace(anchor_soft=torch.zeros(4, 49))
    assert loss(out, zeros)[1]["anchor"] == pytest.approx(parts["anchor"])  # anchor targets of invalid regions: 0
    # Adding invalid regions leaves the masked means of the valid ones unchanged.
    valid = make_targets(2, seed=6)
    both = LoGTargets(*(torch.cat([a, b]) for a, b in zip(valid, invalid, strict=True)))
    with torch.no_grad():
        out_valid = model(points[:2], valid.theta_bin)
        _, parts_valid = loss(out_valid, valid)
        _, parts_both = loss(model(torch.cat([points[:2], points]), both.theta_bin), both)
    for name in ("theta_cls", "theta_reg", "width", "offset"):
        assert parts_both[name] == pytest.approx(parts_valid[name], rel=1e-5)
    # Gradients of an all-invalid batch reach only the anchor head (and what feeds it), not the other heads.
    model.zero_grad()
    total, _ = loss(model(points, invalid.theta_bin), invalid)
    total.backward()
    for head in (model.width_head, model.theta_head, model.offset_head):
        assert all(p.grad is None or p.grad.abs().max() == 0 for p in head.parameters())
    assert any(p.grad is not None and p.grad.abs().max() > 0 for p in model.anchor_head.parameters())


def test_loss_drops_when_overfitting_a_tiny_batch():
    model = small_model(seed=1, dropout=0.0).train()
    points = region_points(6, 64, seed=7)
    targets = make_targets(6, seed=8, invalid=(5,))
    loss = LoGLoss()
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(50):
        optimiser.zero_grad()
        total, parts = loss(model(points, targets.theta_bin), targets)
        total.backward()
        optimiser.step()
        history.append(parts["total"])
    assert history[-1] < 0.5 * history[0], history[::10]


def test_loss_rejects_mis_shaped_targets():
    model = small_model().eval()
    targets = make_targets(3)
    with torch.no_grad():
        out = model(region_points(3, 64))
    with pytest.raises(ValueError, match="anchor_soft"):
        LoGLoss()(out, targets._replace(anchor_soft=torch.zeros(3, 48)))
    with pytest.raises(ValueError, match="LossWeights.reg"):
        LossWeights(reg=-1.0)


# ---------------------------------------------------------------------------------------------------- checkpoints


def test_save_load_round_trip_gives_identical_outputs(tmp_path):
    model = small_model(seed=3).eval()
    with torch.no_grad():
        model.anchors_gamma.add_(0.01)  # shifted anchors travel with the weights
        model.anchors_beta.mul_(0.9)
        model.encoder.embed.norm.running_mean.uniform_(-0.1, 0.1)
    extra = {"data": {"regions": 1000, "source": "sim"}, "metrics": {"loss": np.float32(0.5), "epochs": [1, 2]}}
    path = save_log(tmp_path / "sub" / "log.pt", model, extra=extra)
    loaded, loaded_extra = load_log(path)
    assert not loaded.training and loaded.config == model.config
    assert loaded_extra == {"data": {"regions": 1000, "source": "sim"}, "metrics": {"loss": 0.5, "epochs": [1, 2]}}
    assert torch.equal(loaded.anchors_gamma, model.anchors_gamma)
    assert torch.equal(loaded.anchors_beta, model.anchors_beta)
    points = region_points(3, 64, seed=9)
    with torch.inference_mode():
        for a, b in zip(model(points), loaded(points), strict=True):
            assert torch.equal(a, b)
    payload = torch.load(path, weights_only=True)  # plain data only
    assert payload["kind"] == LOG_KIND and payload["version"] >= 1
    assert not list(tmp_path.glob("sub/.*tmp*"))


def test_missing_corrupt_and_foreign_files_raise_naming_the_file(tmp_path):
    missing = tmp_path / "none.pt"
    with pytest.raises(CheckpointError, match="none.pt"):
        load_log(missing)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all" * 10)
    with pytest.raises(CheckpointError, match="garbage.pt"):
        load_log(garbage)
    good = save_log(tmp_path / "good.pt", small_model())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated.pt"):
        load_log(truncated)
    plain = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(3)}, plain)
    with pytest.raises(CheckpointError, match="plain.pt.*not a FlexLoG checkpoint"):
        load_log(plain)
    other = save_checkpoint(tmp_path / "heatmap.pt", "heatmap", {"channels": 16}, {"w": torch.zeros(2)})
    with pytest.raises(CheckpointError, match="heatmap.pt.*'heatmap'"):
        load_log(other)
    assert load_checkpoint(other, "heatmap").config == {"channels": 16}


def test_mismatched_config_or_state_raise_naming_file_and_keys(tmp_path):
    model = small_model()
    wrong_config = dict(model.config.to_dict(), width=16)
    path = save_checkpoint(tmp_path / "mismatch.pt", LOG_KIND, wrong_config, model.state_dict())
    with pytest.raises(CheckpointError, match=r"mismatch.pt.*mis-shaped.*encoder\.embed\.linear\.weight"):
        load_log(path)
    state = dict(model.state_dict())
    state.pop("anchors_beta")
    state["extra.weight"] = torch.zeros(1)
    path = save_checkpoint(tmp_path / "keys.pt", LOG_KIND, model.config.to_dict(), state)
    with pytest.raises(CheckpointError, match=r"keys.pt.*missing \['anchors_beta'\].*unexpected \['extra.weight'\]"):
        load_log(path)
    path = save_checkpoint(tmp_path / "config.pt", LOG_KIND, {"widht": 8}, model.state_dict())
    with pytest.raises(CheckpointError, match="config.pt.*widht"):
        load_log(path)
    with pytest.raises(CheckpointError, match="state_dict.*missing"):
        load_model_state(small_model(), {})
    with pytest.raises(CheckpointError, match="extra.when"):
        save_log(tmp_path / "bad.pt", model, extra={"when": object()})
