"""Tests of the D435i-like depth noise model (station/depth_noise.py)."""

import math

import numpy as np
import pytest
from pydrake.common.yaml import yaml_load_typed
from pydrake.systems.sensors import ImageDepth32F

from station.depth_noise import (
    DepthNoiseConfig,
    DepthNoiseSystem,
    apply_depth_noise,
    noise_rng,
    noise_sigma,
)

FX = 425.0  # D435i depth focal length at 848x480, pixels
H, W = 240, 320


def _quiet(**overrides) -> DepthNoiseConfig:
    """A config with every effect off except those named in overrides."""
    fields = dict(subpixel_rms=0.0, depth_unit=0.0, edge_width_px=0, random_dropout=0.0, stereo_shadow=False,
                  lateral_sigma_px=0.0)
    fields.update(overrides)
    return DepthNoiseConfig(**fields)


def _wall_with_box(z_wall=1.0, z_box=0.5, rows=(60, 180), cols=(100, 220)):
    depth = np.full((H, W), z_wall, np.float32)
    box = np.zeros((H, W), bool)
    box[rows[0]:rows[1], cols[0]:cols[1]] = True
    depth[box] = z_box
    return depth, box


def _dilate4(mask):
    out = mask.copy()
    out[1:, :] |= mask[:-1, :]
    out[:-1, :] |= mask[1:, :]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


def test_noise_sigma_formula():
    config = DepthNoiseConfig()
    assert noise_sigma(1.0, FX, config) == pytest.approx(0.08 / (FX * 0.050))
    z = np.array([[0.5, 2.0]], np.float32)
    sigma = noise_sigma(z, FX, config)
    assert sigma.shape == z.shape
    np.testing.assert_allclose(sigma, z**2 * 0.08 / (FX * 0.050), rtol=1e-6)
    # D435i order of magnitude: about 4 mm at 1 m for 0.08 px and a 425 px focal length.
    assert 0.002 < noise_sigma(1.0, FX, config) < 0.006


@pytest.mark.parametrize("z", [0.5, 1.0, 1.5])
def test_flat_wall_noise_matches_sigma(z):
    config = DepthNoiseConfig(depth_unit=0.0, random_dropout=0.0)
    depth = np.full((H, W), z, np.float32)
    out = apply_depth_noise(depth, FX, config, np.random.default_rng(1))
    assert out.dtype == np.float32 and out.shape == (H, W)
    assert np.all(out > 0), "a flat wall in range has no holes (no edges, no shadow, no random dropout)"
    err = out.astype(np.float64) - z
    sigma = noise_sigma(z, FX, config)
    assert np.std(err) == pytest.approx(sigma, rel=0.05)
    assert abs(np.mean(err)) < 0.1 * sigma
    # Gaussian: 68.3 % within one sigma, 95.4 % within two.
    assert np.mean(np.abs(err) < sigma) == pytest.approx(0.6827, abs=0.01)
    assert np.mean(np.abs(err) < 2 * sigma) == pytest.approx(0.9545, abs=0.01)


def test_std_grows_as_z_squared():
    config = DepthNoiseConfig(depth_unit=0.0, random_dropout=0.0)
    stds = []
    for z in (0.6, 1.8):
        out = apply_depth_noise(np.full((H, W), z, np.float32), FX, config, np.random.default_rng(2))
        stds.append(np.std(out.astype(np.float64) - z))
    assert stds[1] / stds[0] == pytest.approx((1.8 / 0.6) ** 2, rel=0.05)


def test_noise_with_quantisation_accounts_for_rounding():
    # With the default 1 mm step the std is that of the noise plus the rounding (Sheppard: + unit^2 / 12).
    config = DepthNoiseConfig(random_dropout=0.0)
    z = 1.2
    out = apply_depth_noise(np.full((H, W), z, np.float32), FX, config, np.random.default_rng(3))
    expected = math.sqrt(noise_sigma(z, FX, config) ** 2 + config.depth_unit**2 / 12)
    assert np.std(out.astype(np.float64) - z) == pytest.approx(expected, rel=0.05)


def test_invalid_inputs_become_exactly_zero():
    depth = np.full((H, W), 1.0, np.float32)
    patches = {
        "zero": 0.0, "nan": np.nan, "inf": np.inf, "-inf": -np.inf, "negative": -1.0,
        "too_close": 0.1, "too_far": 3.5,
    }
    masks = {}
    for i, (name, value) in enumerate(patches.items()):
        mask = np.zeros((H, W), bool)
        mask[20:40, 10 + 40 * i:40 + 40 * i] = True
        depth[mask] = value
        masks[name] = mask
    config = DepthNoiseConfig()
    out = apply_depth_noise(depth, FX, config, np.random.default_rng(4))
    assert np.all(np.isfinite(out))
    for name, mask in masks.items():
        assert np.all(out[mask] == 0.0), name
    valid = out > 0
    assert np.all(out[valid] >= config.min_depth) and np.all(out[valid] <= config.max_depth)
    assert valid.mean() > 0.8  # the rest of the wall is there

    # Disabled: the ideal image passes through; only non-finite and non-positive values become 0.
    passthrough = apply_depth_noise(depth, FX, DepthNoiseConfig(enabled=False), np.random.default_rng(4))
    for name in ("zero", "nan", "inf", "-inf", "negative"):
        assert np.all(passthrough[masks[name]] == 0.0), name
    keep = ~(masks["zero"] | masks["nan"] | masks["inf"] | masks["-inf"] | masks["negative"])
    np.testing.assert_array_equal(passthrough[keep], depth[keep])


def test_edge_holes_and_flying_pixels_only_near_edge():
    depth, box = _wall_with_box()
    # The band of edge_width_px = 1: the pixels on both sides of the box outline (4-neighbours across it).
    band = (box & _dilate4(~box)) | (~box & _dilate4(box))
    far = ~band
    config = _quiet(edge_width_px=1, edge_dropout=0.6, flying_pixel_prob=0.2, random_dropout=0.002)
    n_images = 20
    holes_band = flying_band = holes_far = flying_far = 0
    for seed in range(n_images):
        out = apply_depth_noise(depth, FX, config, np.random.default_rng(seed))
        hole = out == 0.0
        flying = ~hole & (out != depth)
        assert np.all((out[flying] >= 0.5) & (out[flying] <= 1.0)), "flying pixels lie between fg and bg"
        holes_band += np.count_nonzero(hole & band)
        flying_band += np.count_nonzero(flying & band)
        holes_far += np.count_nonzero(hole & far)
        flying_far += np.count_nonzero(flying & far)
    n_band = n_images * np.count_nonzero(band)
    n_far = n_images * np.count_nonzero(far)

    def assert_rate(count, n, p):
        se = math.sqrt(n * p * (1 - p))
        assert abs(count - n * p) < 4 * se + 1, (count, n * p)

    p_drop, p_fly, p_rand = 0.6, 0.2, 0.002
    assert_rate(holes_band, n_band, p_drop + (1 - p_drop) * p_rand)
    assert_rate(flying_band, n_band, (1 - p_drop) * p_fly * (1 - p_rand))
    assert flying_far == 0
    assert_rate(holes_far, n_far, p_rand)


def test_wider_edge_band():
    depth, box = _wall_with_box()
    config = _quiet(edge_width_px=3, edge_dropout=1.0)
    out = apply_depth_noise(depth, FX, config, np.random.default_rng(0))
    # Row 120 crosses the box's left side between columns 99 and 100: 3 pixels on each side are holes.
    row = out[120]
    assert np.all(row[97:103] == 0.0)
    assert row[96] == 1.0 and row[103] == 0.5


@pytest.mark.parametrize("focal_x", [FX, 600.0])
def test_stereo_shadow_band_on_left_of_block(focal_x):
    rows, cols = (80, 160), (150, 230)
    depth, box = _wall_with_box(z_wall=1.0, z_box=0.5, rows=rows, cols=cols)
    config = _quiet(stereo_shadow=True)
    out = apply_depth_noise(depth, focal_x, config, np.random.default_rng(0))
    expected = focal_x * config.baseline * (1 / 0.5 - 1 / 1.0)
    hole = out == 0.0
    for r in range(*rows):
        left = np.flatnonzero(hole[r, :cols[0]])
        assert abs(left.size - expected) <= 1, (r, left.size, expected)
        # one contiguous band, touching the block
        np.testing.assert_array_equal(left, np.arange(cols[0] - left.size, cols[0]))
    # nothing else is shadowed: not the block, not its right side, not the rows above and below it
    left_band = np.zeros_like(hole)
    left_band[rows[0]:rows[1], :cols[0]] = True
    assert not np.any(hole & ~left_band)

    # With every other effect on, the shadow is still there.
    noisy = apply_depth_noise(depth, focal_x, DepthNoiseConfig(), np.random.default_rng(0))
    inner = int(math.floor(expected)) - 1
    assert np.all(noisy[rows[0]:rows[1], cols[0] - inner:cols[0]] == 0.0)


def test_lateral_jitter_only_moves_edges():
    depth, box = _wall_with_box()
    out = apply_depth_noise(depth, FX, _quiet(lateral_sigma_px=1.0), np.random.default_rng(0))
    changed = out != depth
    assert np.count_nonzero(changed) > 100
    # Offsets are rounded N(0, 1) draws, at most 4 px: only pixels within 5 px (4-neighbour steps) of the
    # outline can change.
    near = box.copy()
    for _ in range(5):
        near = _dilate4(near)
    ring = near & ~_erode_box(box, 5)
    assert not np.any(changed & ~ring)
    assert set(np.unique(out)) <= {0.5, 1.0}


def _erode_box(box, n):
    inner = box.copy()
    for _ in range(n):
        inner = ~_dilate4(~inner)
    return inner


def test_determinism():
    depth, _ = _wall_with_box()
    config = DepthNoiseConfig()
    a = apply_depth_noise(depth, FX, config, np.random.default_rng(7))
    b = apply_depth_noise(depth, FX, config, np.random.default_rng(7))
    c = apply_depth_noise(depth, FX, config, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert np.count_nonzero(a != c) > 0.5 * a.size
    np.testing.assert_array_equal(apply_depth_noise(depth, FX, config, noise_rng(config, 0.1)),
                                  apply_depth_noise(depth, FX, config, np.random.default_rng([0, 100000])))


def test_input_not_modified():
    depth, _ = _wall_with_box()
    depth[0, 0] = np.nan
    before = depth.copy()
    apply_depth_noise(depth, FX, DepthNoiseConfig(), np.random.default_rng(0))
    np.testing.assert_array_equal(depth, before)


def test_quantisation_to_depth_unit():
    depth = np.tile(np.linspace(0.3, 2.9, W, dtype=np.float32), (H, 1))
    for unit in (0.001, 0.0025):
        out = apply_depth_noise(depth, FX, DepthNoiseConfig(depth_unit=unit), np.random.default_rng(0))
        valid = out > 0
        assert valid.mean() > 0.9
        steps = out[valid].astype(np.float64) / unit
        assert np.max(np.abs(steps - np.rint(steps))) < 1e-3


def test_bad_arguments():
    with pytest.raises(ValueError, match="depth"):
        apply_depth_noise(np.ones((4, 5, 1), np.float32), FX, DepthNoiseConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="focal_x"):
        apply_depth_noise(np.ones((4, 5), np.float32), 0.0, DepthNoiseConfig(), np.random.default_rng(0))


@pytest.mark.parametrize("field, value", [
    ("baseline", -0.05),
    ("baseline", 0.0),
    ("subpixel_rms", -0.1),
    ("min_depth", 0.0),
    ("max_depth", 0.1),
    ("depth_unit", -0.001),
    ("edge_threshold", 0.0),
    ("edge_dropout", 1.5),
    ("edge_width_px", -1),
    ("flying_pixel_prob", -0.2),
    ("random_dropout", float("nan")),
    ("lateral_sigma_px", -1.0),
    ("seed", -1),
    ("seed", 1.5),
])
def test_config_validation(field, value):
    with pytest.raises(ValueError, match=field):
        DepthNoiseConfig(**{field: value})


def test_yaml_load():
    config = yaml_load_typed(schema=DepthNoiseConfig, data="""
baseline: 0.055
subpixel_rms: 0.1
edge_width_px: 2
stereo_shadow: false
seed: 3
""")
    assert config == DepthNoiseConfig(baseline=0.055, subpixel_rms=0.1, edge_width_px=2, stereo_shadow=False,
                                      seed=3)
    with pytest.raises(RuntimeError, match="basline"):
        yaml_load_typed(schema=DepthNoiseConfig, data="basline: 0.05\n")
    # The loader sets fields after construction; the model re-validates before use.
    bad = yaml_load_typed(schema=DepthNoiseConfig, data="baseline: -1.0\n")
    with pytest.raises(ValueError, match="baseline"):
        apply_depth_noise(np.ones((4, 5), np.float32), FX, bad, np.random.default_rng(0))
    with pytest.raises(ValueError, match="baseline"):
        DepthNoiseSystem(5, 4, FX, bad)


def _fixed_system(config, depth):
    h, w = depth.shape
    system = DepthNoiseSystem(w, h, FX, config)
    context = system.CreateDefaultContext()
    image = ImageDepth32F(w, h)
    image.mutable_data[:, :, 0] = depth
    system.GetInputPort("depth_image_ideal").FixValue(context, image)
    return system, context


def test_system_matches_function_and_varies_with_time():
    depth, _ = _wall_with_box()
    depth[5:10, 5:10] = np.inf
    config = DepthNoiseConfig(seed=5)
    system, context = _fixed_system(config, depth)
    assert system.num_input_ports() == 1 and system.num_output_ports() == 1
    port = system.GetOutputPort("depth_image")

    context.SetTime(0.25)
    out1 = port.Eval(context)
    assert (out1.width(), out1.height()) == (W, H)
    out1 = out1.data[:, :, 0].copy()
    expected = apply_depth_noise(depth, FX, config, np.random.default_rng([5, 250000]))
    np.testing.assert_array_equal(out1, expected)

    # The time is a prerequisite of the cached output: a new time gives new noise.
    context.SetTime(0.5)
    out2 = port.Eval(context).data[:, :, 0].copy()
    assert np.count_nonzero(out1 != out2) > 0.5 * out1.size
    np.testing.assert_array_equal(out2, apply_depth_noise(depth, FX, config, noise_rng(config, 0.5)))

    # Same time in a fresh context: same image.
    system2, context2 = _fixed_system(config, depth)
    context2.SetTime(0.25)
    np.testing.assert_array_equal(system2.GetOutputPort("depth_image").Eval(context2).data[:, :, 0], out1)

    # A new input image is seen (input port ticket).
    image = ImageDepth32F(W, H)
    image.mutable_data[:, :, 0] = 2.0
    system.GetInputPort("depth_image_ideal").FixValue(context, image)
    out3 = port.Eval(context).data[:, :, 0]
    assert abs(np.median(out3[out3 > 0]) - 2.0) < 0.01


def test_system_disabled_passes_through():
    depth, _ = _wall_with_box()
    depth[0, :] = np.nan
    depth[1, :] = np.inf
    system, context = _fixed_system(DepthNoiseConfig(enabled=False), depth)
    out = system.GetOutputPort("depth_image").Eval(context).data[:, :, 0]
    assert np.all(out[:2] == 0.0)
    np.testing.assert_array_equal(out[2:], depth[2:])


def test_system_rejects_wrong_image_size():
    system, context = _fixed_system(DepthNoiseConfig(), np.ones((H, W), np.float32))
    system.GetInputPort("depth_image_ideal").FixValue(context, ImageDepth32F(W // 2, H // 2))
    with pytest.raises(ValueError, match="expects"):
        system.GetOutputPort("depth_image").Eval(context)
