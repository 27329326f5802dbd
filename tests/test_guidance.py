"""Tests of flexlog/guidance.py (the six guidance modes) and flexlog/heatmap_net.py (the learned heatmap)."""

import numpy as np
import pytest
import torch

from flexlog.checkpoint import CheckpointError, save_checkpoint
from flexlog.geometry import DepthError, Intrinsics
from flexlog.guidance import Box, Centres, Click, GuidanceError, Heatmap, Mask, Uniform, select_centres
from flexlog.heatmap_net import (
    HeatmapConfig,
    HeatmapGrid,
    HeatmapNet,
    gaussian_heatmap,
    heatmap_input,
    heatmap_loss,
    load_heatmap,
    predict_heatmap,
    save_heatmap,
)

INTR = Intrinsics(848, 480, 430.0, 430.0, 423.5, 239.5)
TABLE = 0.8
BOX = (300, 200, 400, 280)  # (u0, v0, u1, v1) pixels of a box whose top is 0.1 m above the table, facing the camera
BOX_TOP = 0.7


def _scene() -> np.ndarray:
    depth = np.full((480, 848), TABLE, dtype=np.float32)
    u0, v0, u1, v1 = BOX
    depth[v0:v1, u0:u1] = BOX_TOP
    return depth


def _box_pixels(pixels: np.ndarray) -> np.ndarray:
    u0, v0, u1, v1 = BOX
    return (pixels[:, 0] >= u0) & (pixels[:, 0] < u1) & (pixels[:, 1] >= v0) & (pixels[:, 1] < v1)


# ---------------------------------------------------------------------------------------------------- uniform


def test_uniform_grid_count_spacing_and_depth_fallback():
    depth = _scene()
    depth[6, 6] = 0.0  # a grid pixel without depth: the median of its neighbours stands in
    depth[10:40, 10:40] = np.nan  # a hole around the grid pixels u, v in {18, 30}: those 4 are skipped
    centres = select_centres(Uniform(grid_px=12), depth, INTR)
    us, vs = np.arange(6, 848, 12), np.arange(6, 480, 12)
    assert len(us) == 71 and len(vs) == 40
    assert len(centres) == 71 * 40 - 4
    assert centres.reason == "" and centres.target_mask is None and centres.heatmap is None
    assert set(np.unique(centres.pixels[:, 0])) == set(us)
    assert set(np.unique(np.diff(np.unique(centres.pixels[:, 1])))) == {12}
    first = centres.pixels[0].tolist()
    assert first == [6, 6]
    np.testing.assert_allclose(centres.points_C[0, 2], TABLE, atol=1e-6)
    on_box = _box_pixels(centres.pixels)
    np.testing.assert_allclose(centres.points_C[on_box, 2], BOX_TOP, atol=1e-6)
    np.testing.assert_allclose(centres.points_C[~on_box, 2], TABLE, atol=1e-6)
    assert centres.points_C.dtype == np.float32 and centres.pixels.dtype == np.int64


def test_uniform_with_max_centres_is_a_seeded_subset():
    depth = _scene()
    full = select_centres(Uniform(grid_px=24), depth, INTR)
    a = select_centres(Uniform(grid_px=24), depth, INTR, max_centres=50, seed=3)
    b = select_centres(Uniform(grid_px=24), depth, INTR, max_centres=50, seed=3)
    c = select_centres(Uniform(grid_px=24), depth, INTR, max_centres=50, seed=4)
    assert len(a) == 50
    np.testing.assert_array_equal(a.pixels, b.pixels)
    assert not np.array_equal(a.pixels, c.pixels)
    grid = {tuple(p) for p in full.pixels}
    assert all(tuple(p) in grid for p in a.pixels)


# ---------------------------------------------------------------------------------------------------- click


def test_click_on_the_box_gives_centres_on_the_box():
    depth = _scene()
    centres = select_centres(Click(((350, 240),), radius_px=24, per_click=8), depth, INTR)
    assert len(centres) == 8 and centres.reason == ""
    assert centres.pixels[0].tolist() == [350, 240]
    assert np.all(_box_pixels(centres.pixels))
    np.testing.assert_allclose(centres.points_C[:, 2], BOX_TOP, atol=1e-6)
    # 3-D points inside the box top's extent.
    u0, v0, u1, v1 = BOX
    x_lo, x_hi = (u0 - INTR.cx) * BOX_TOP / INTR.fx, (u1 - 1 - INTR.cx) * BOX_TOP / INTR.fx
    y_lo, y_hi = (v0 - INTR.cy) * BOX_TOP / INTR.fy, (v1 - 1 - INTR.cy) * BOX_TOP / INTR.fy
    p = centres.points_C
    assert np.all((p[:, 0] >= x_lo - 1e-6) & (p[:, 0] <= x_hi + 1e-6) & (p[:, 1] >= y_lo - 1e-6)
                  & (p[:, 1] <= y_hi + 1e-6))
    assert np.all(np.hypot(*(centres.pixels - [350, 240]).T) <= 24)
    assert len(np.unique(centres.pixels, axis=0)) == 8
    # The target is the disc cut to the box's depth segment.
    mask = centres.target_mask
    assert mask.shape == (480, 848) and mask.sum() > 1000
    vv, uu = np.nonzero(mask)
    assert np.all(_box_pixels(np.column_stack([uu, vv])))
    assert np.all((uu - 350) ** 2 + (vv - 240) ** 2 <= 24**2)


def test_click_near_the_edge_stays_on_the_clicked_surface_and_is_deterministic():
    depth = _scene()
    request = Click(((303, 240), (500, 400)), radius_px=24, per_click=6)
    a = select_centres(request, depth, INTR, seed=1)
    b = select_centres(request, depth, INTR, seed=1)
    np.testing.assert_array_equal(a.pixels, b.pixels)
    assert len(a) == 12
    assert a.pixels[:2].tolist() == [[303, 240], [500, 400]]  # the clicks themselves first, interleaved
    first_click = a.pixels[0::2]
    assert np.all(_box_pixels(first_click))  # the disc also covers table pixels; the segment excludes them
    np.testing.assert_allclose(a.points_C[0::2, 2], BOX_TOP, atol=1e-6)
    np.testing.assert_allclose(a.points_C[1::2, 2], TABLE, atol=1e-6)
    trimmed = select_centres(request, depth, INTR, max_centres=3, seed=1)
    np.testing.assert_array_equal(trimmed.pixels, a.pixels[:3])


def test_click_without_depth_under_it_starts_at_the_nearest_valid_pixel():
    depth = _scene()
    depth[235:246, 345:356] = 0.0
    centres = select_centres(Click(((350, 240),), per_click=3), depth, INTR)
    assert centres.pixels[0].tolist() == [350, 234]  # 6 px away, the first such pixel in row-major order
    assert len(centres) == 3 and np.all(_box_pixels(centres.pixels))
    nothing = np.zeros_like(depth)
    nothing[0, 0] = 1.0
    empty = select_centres(Click(((400, 300),)), nothing, INTR)
    assert len(empty) == 0 and "no valid depth within 40 px" in empty.reason


def _two_boxes_of_one_height():
    """Boxes A (u 300-349) and B (u 350-399), v 200-279, both with their top at BOX_TOP and touching; A red, B blue,
    on a brown table."""
    depth = _scene()
    rgb = np.empty((480, 848, 3), dtype=np.uint8)
    rgb[:] = (145, 125, 101)
    rgb[200:280, 300:350] = (200, 40, 40)
    rgb[200:280, 350:400] = (40, 60, 200)
    return depth, rgb


CLICK_DEFAULTS = Click(((0, 0),))


def _disc(u, v, r=CLICK_DEFAULTS.radius_px):
    vv, uu = np.mgrid[0:480, 0:848]
    return (uu - u) ** 2 + (vv - v) ** 2 <= r * r


def test_click_segment_stops_at_a_colour_edge_between_touching_objects_of_one_depth():
    depth, rgb = _two_boxes_of_one_height()
    in_a = np.zeros((480, 848), dtype=bool)
    in_a[200:280, 300:350] = True
    disc = _disc(340, 240)
    coloured = select_centres(Click(((340, 240),)), depth, INTR, rgb=rgb)
    np.testing.assert_array_equal(coloured.target_mask, disc & in_a)  # all of A in the disc, nothing of B
    assert np.all(in_a[coloured.pixels[:, 1], coloured.pixels[:, 0]]) and len(coloured) == CLICK_DEFAULTS.per_click
    # Depth alone (no image, or colour_step None) cannot tell the two apart.
    in_boxes = np.zeros((480, 848), dtype=bool)
    in_boxes[200:280, 300:400] = True
    for kwargs, request in (({}, Click(((340, 240),))), ({"rgb": rgb}, Click(((340, 240),), colour_step=None))):
        np.testing.assert_array_equal(select_centres(request, depth, INTR, **kwargs).target_mask, disc & in_boxes)
    # Shading (lightness) across one object is no edge: A darkened smoothly to 45 % across its width and with a
    # sharp step to 80 % (a shaded face) stays one segment.
    shaded = rgb.copy()
    factor = np.linspace(0.45, 1.0, 50)[None, :, None] * np.where(np.arange(80) < 40, 1.0, 0.8)[:, None, None]
    shaded[200:280, 300:350] = np.round(np.array([200, 40, 40]) * factor).astype(np.uint8)
    np.testing.assert_array_equal(select_centres(Click(((340, 240),)), depth, INTR, rgb=shaded).target_mask,
                                  disc & in_a)


def test_click_segment_does_not_run_over_the_table_into_a_neighbour():
    """Two smooth 3 cm bumps 5 cm apart whose skirts meet the table: every depth step between them is small, so a
    depth flood fill runs down the clicked one and over the table into the other; the support plane stops it."""
    vv, uu = np.mgrid[0:480, 0:848]
    x, y = (uu - INTR.cx) * TABLE / INTR.fx, (vv - INTR.cy) * TABLE / INTR.fy
    heights = [0.03 * np.exp(-((x - cx) ** 2 + y**2) / (2 * 0.01**2)) for cx in (-0.025, 0.025)]
    depth = (TABLE - heights[0] - heights[1]).astype(np.float32)
    first, second = heights[0] > 0.006, heights[1] > 0.006
    u, v = int(round(INTR.cx - 0.025 * INTR.fx / TABLE)), int(round(INTR.cy))
    from flexlog.guidance import _click_segment

    segment, (u0, v0), _ = _click_segment(depth, np.isfinite(depth), u, v, 24)  # depth alone, the plane kept
    depth_only = np.zeros((480, 848), dtype=bool)
    depth_only[v0:v0 + segment.shape[0], u0:u0 + segment.shape[1]] = segment
    assert (depth_only & second).sum() > 50, (depth_only & second).sum()
    centres = select_centres(Click(((u, v),)), depth, INTR)
    mask = centres.target_mask
    assert not (mask & (x > 0)).any() and not (mask & (heights[0] < 0.005)).any()  # bump 1's, off the table
    assert mask.sum() > 0.9 * (first & _disc(u, v)).sum()
    # A click on the table itself keeps the table (nothing else is there).
    on_table = select_centres(Click(((700, 100),)), depth, INTR)
    np.testing.assert_array_equal(on_table.target_mask, _disc(700, 100))


def test_a_given_support_plane_stands_for_the_fitted_one():
    """The detector passes the plane it fitted for its collision filter: a Click then uses it (the same segment as
    with its own fit of the same table), and a plane that misses the table keeps the table in the segment."""
    vv, uu = np.mgrid[0:480, 0:848]
    x, y = (uu - INTR.cx) * TABLE / INTR.fx, (vv - INTR.cy) * TABLE / INTR.fy
    heights = [0.03 * np.exp(-((x - cx) ** 2 + y**2) / (2 * 0.01**2)) for cx in (-0.025, 0.025)]
    depth = (TABLE - heights[0] - heights[1]).astype(np.float32)
    u, v = int(round(INTR.cx - 0.025 * INTR.fx / TABLE)), int(round(INTR.cy))
    own = select_centres(Click(((u, v),)), depth, INTR).target_mask
    table = (np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, TABLE]))  # the camera looks straight down at it
    given = select_centres(Click(((u, v),)), depth, INTR, plane=table).target_mask
    np.testing.assert_array_equal(given, own)
    far = (np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, TABLE + 0.5]))  # half a metre below the table
    kept = select_centres(Click(((u, v),)), depth, INTR, plane=far).target_mask
    assert kept.sum() > own.sum() + 500 and (kept & (x > 0.0)).any()  # table and the other bump, as depth alone
    for bad, match in (((np.zeros(3), np.zeros(3)), "unit vector"), ((np.ones(2), np.zeros(3)), "3-vectors"),
                       ((np.array([0.0, 0.0, np.nan]), np.zeros(3)), "finite"), (5, "pair")):
        with pytest.raises(GuidanceError, match=match):
            select_centres(Click(((u, v),)), depth, INTR, plane=bad)


def test_click_outside_the_image_raises_naming_the_pixel():
    depth = _scene()
    with pytest.raises(GuidanceError, match=r"\(u=900, v=10\).*848 x 480"):
        select_centres(Click(((100, 100), (900, 10))), depth, INTR)
    with pytest.raises(GuidanceError, match=r"\(u=5, v=-1\)"):
        select_centres(Click(((5, -1),)), depth, INTR)
    with pytest.raises(GuidanceError, match="empty"):
        Click(())
    with pytest.raises(GuidanceError, match="per_click"):
        Click(((1, 1),), per_click=0)
    for bad in (0, -3.0, float("nan"), "8", True):
        with pytest.raises(GuidanceError, match="colour_step"):
            Click(((1, 1),), colour_step=bad)
    with pytest.raises(GuidanceError, match=r"rgb must be a uint8 array.*\(480, 848, 3\)"):
        select_centres(Click(((100, 100),)), depth, INTR, rgb=np.zeros((480, 848, 3), dtype=np.float32))


# ---------------------------------------------------------------------------------------------------- box, mask


def test_box_centres_lie_in_the_box_and_on_valid_depth():
    depth = _scene()
    centres = select_centres(Box(BOX), depth, INTR)
    assert 30 <= len(centres) <= 48
    assert np.all(_box_pixels(centres.pixels))
    np.testing.assert_allclose(centres.points_C[:, 2], BOX_TOP, atol=1e-6)
    assert centres.target_mask.sum() == 100 * 80
    capped = select_centres(Box(BOX), depth, INTR, max_centres=10)
    assert 1 <= len(capped) <= 10
    clipped = select_centres(Box((800, 400, 900, 500)), depth, INTR)  # partly outside: clipped to the image
    assert clipped.target_mask.sum() == 48 * 80 and len(clipped) > 0


def test_box_without_valid_depth_gives_empty_centres_with_a_reason():
    depth = _scene()
    depth[200:280, 300:400] = np.nan
    centres = select_centres(Box(BOX), depth, INTR)
    assert isinstance(centres, Centres) and len(centres) == 0
    assert "no valid depth" in centres.reason
    assert centres.points_C.shape == (0, 3) and centres.pixels.shape == (0, 2)


def test_bad_boxes_raise():
    with pytest.raises(GuidanceError, match="inverted or empty"):
        Box((100, 100, 50, 200))
    with pytest.raises(GuidanceError, match="inverted or empty"):
        Box((100, 100, 100, 200))
    with pytest.raises(GuidanceError, match="four integers"):
        Box((1, 2, 3))
    with pytest.raises(GuidanceError, match="outside the 848 x 480 image"):
        select_centres(Box((900, 10, 950, 40)), _scene(), INTR)


def test_mask_centres_lie_inside_the_mask():
    depth = _scene()
    v, u = np.mgrid[0:480, 0:848]
    mask = (u - 600) ** 2 + (v - 120) ** 2 <= 40**2
    mask[120, :] = False  # a gap through the middle: the grid must still respect it
    centres = select_centres(Mask(mask), depth, INTR)
    assert 20 <= len(centres) <= 48
    assert np.all(mask[centres.pixels[:, 1], centres.pixels[:, 0]])
    np.testing.assert_array_equal(centres.target_mask, mask)
    few = select_centres(Mask(mask.astype(np.uint8)), depth, INTR, max_centres=5)
    assert 1 <= len(few) <= 5 and np.all(mask[few.pixels[:, 1], few.pixels[:, 0]])


def test_mask_errors_and_empty_results():
    depth = _scene()
    with pytest.raises(GuidanceError, match=r"mask has shape \(480, 847\)"):
        select_centres(Mask(np.ones((480, 847), bool)), depth, INTR)
    blank = select_centres(Mask(np.zeros((480, 848), bool)), depth, INTR)
    assert len(blank) == 0 and blank.reason == "mask is empty"
    depth[:100] = 0.0
    no_depth = np.zeros((480, 848), bool)
    no_depth[10:50, 10:50] = True
    result = select_centres(Mask(no_depth), depth, INTR)
    assert len(result) == 0 and result.reason == "mask covers no valid depth"


def test_all_invalid_depth_raises_depth_error():
    with pytest.raises(DepthError, match="no valid pixel"):
        select_centres(Uniform(), np.zeros((480, 848), np.float32), INTR)
    with pytest.raises(DepthError):
        select_centres(Uniform(), np.zeros((100, 100), np.float32), INTR)


# ---------------------------------------------------------------------------------------------------- heatmap


def _blobs(peaks, shape=(480, 848), sigma=6.0):
    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    out = np.zeros(shape, np.float32)
    for (pu, pv), a in peaks:
        out = np.maximum(out, a * np.exp(-((u - pu) ** 2 + (v - pv) ** 2) / (2 * sigma**2)))
    return out.astype(np.float32)


def test_heatmap_mode_picks_the_blob_peaks_best_first():
    depth = _scene()
    peaks = [((350, 240), 1.0), ((123, 77), 0.8), ((700, 400), 0.6)]
    fake = _blobs(peaks)
    calls = []

    def model(d, intrinsics):
        calls.append(d.shape)
        return fake

    centres = select_centres(Heatmap(k=10, cell_px=8), depth, INTR, heatmap_model=model)
    assert calls == [(480, 848)]
    assert len(centres) == 10
    assert centres.pixels[:3].tolist() == [[350, 240], [123, 77], [700, 400]]
    np.testing.assert_allclose(centres.points_C[0, 2], BOX_TOP, atol=1e-6)
    np.testing.assert_array_equal(centres.heatmap, fake)
    d = np.hypot(*(centres.pixels[:, None] - centres.pixels[None]).transpose(2, 0, 1))
    assert d[~np.eye(10, dtype=bool)].min() >= 8  # suppression of centres closer than 8 px
    capped = select_centres(Heatmap(k=10), depth, INTR, heatmap_model=model, max_centres=2)
    assert capped.pixels.tolist() == [[350, 240], [123, 77]]


def test_heatmap_peak_without_depth_uses_the_neighbourhood_or_moves_on():
    depth = _scene()
    depth[240, 350] = 0.0  # the best peak has no depth: its 3x3 neighbourhood gives it one
    depth[70:85, 115:131] = 0.0  # the second peak's cell has no depth at all nearby: the next candidate is used
    fake = _blobs([((350, 240), 1.0), ((123, 77), 0.8)])
    centres = select_centres(Heatmap(k=3), depth, INTR, heatmap_model=lambda d, i: fake)
    assert centres.pixels[0].tolist() == [350, 240]
    np.testing.assert_allclose(centres.points_C[0, 2], BOX_TOP, atol=1e-6)
    assert [123, 77] not in centres.pixels.tolist()


def test_allowed_pixels_keep_heatmap_peaks_and_target_samples_to_them():
    depth = _scene()
    fake = _blobs([((350, 240), 1.0), ((123, 77), 0.8), ((700, 400), 0.6)])
    allowed = np.ones((480, 848), dtype=bool)
    allowed[:, :300] = False  # the second peak lies outside
    centres = select_centres(Heatmap(k=2), depth, INTR, heatmap_model=lambda d, i: fake, allowed=allowed)
    assert centres.pixels.tolist() == [[350, 240], [700, 400]]  # the budget of 2 goes to allowed peaks
    assert np.all(centres.pixels[:, 0] >= 300)
    np.testing.assert_array_equal(centres.heatmap, fake)  # the heatmap itself is the model's, unmasked
    full = select_centres(Heatmap(k=48), depth, INTR, heatmap_model=lambda d, i: fake, allowed=allowed)
    assert len(full) == 48 and np.all(allowed[full.pixels[:, 1], full.pixels[:, 0]])
    box = select_centres(Box((200, 100, 500, 400)), depth, INTR, max_centres=12, allowed=allowed)
    assert 6 <= len(box) <= 12 and np.all(box.pixels[:, 0] >= 300)
    assert box.target_mask[200, 250]  # the target itself is the user's box; only the samples avoid the rest
    # Uniform and Click ignore it (the detector drops their centres outside its workspace afterwards).
    grid = select_centres(Uniform(grid_px=48), depth, INTR, allowed=allowed)
    assert np.any(grid.pixels[:, 0] < 300)
    nowhere = np.zeros_like(allowed)
    empty = select_centres(Heatmap(k=4), depth, INTR, heatmap_model=lambda d, i: fake, allowed=nowhere)
    assert len(empty) == 0 and empty.reason == "no allowed pixel has depth"
    assert "allowed" in select_centres(Mask(np.ones_like(allowed)), depth, INTR, allowed=nowhere).reason
    with pytest.raises(GuidanceError, match="allowed must be a bool array"):
        select_centres(Heatmap(k=4), depth, INTR, heatmap_model=lambda d, i: fake, allowed=allowed[:10])


def test_heatmap_mode_needs_a_model_returning_the_image_shape():
    depth = _scene()
    with pytest.raises(GuidanceError, match="needs a heatmap_model"):
        select_centres(Heatmap(), depth, INTR)
    with pytest.raises(GuidanceError, match="shape"):
        select_centres(Heatmap(), depth, INTR, heatmap_model=lambda d, i: np.zeros((10, 10)))


def test_heatmap_mode_runs_a_heatmap_net():
    torch.manual_seed(0)
    net = HeatmapNet(HeatmapConfig(base_channels=8))
    centres = select_centres(Heatmap(k=20), _scene(), INTR, heatmap_model=net)
    assert len(centres) == 20 and centres.heatmap.shape == (480, 848)
    assert 0.0 <= centres.heatmap.min() and centres.heatmap.max() <= 1.0


# ---------------------------------------------------------------------------------------------------- heatmap net


def test_heatmap_net_shapes():
    cases = [(HeatmapConfig(), (2, 2, 184, 320), (2, 1, 46, 80)),
             (HeatmapConfig(levels=4, output_stride=8), (1, 2, 192, 320), (1, 1, 24, 40)),
             (HeatmapConfig(in_channels=4, output_stride=2), (1, 5, 64, 96), (1, 1, 32, 48))]
    for config, shape_in, shape_out in cases:
        net = HeatmapNet(config).eval()
        with torch.no_grad():
            assert net(torch.zeros(shape_in)).shape == shape_out
    with pytest.raises(ValueError, match="multiples of 8"):
        HeatmapNet()(torch.zeros(1, 2, 100, 100))
    with pytest.raises(ValueError, match="output_stride"):
        HeatmapConfig(levels=2, output_stride=8)


def test_heatmap_input_normalises_depth_and_marks_validity():
    depth = _scene()
    depth[:, :100] = 0.0
    x, grid = heatmap_input(depth, INTR, HeatmapConfig())
    assert grid.resized_shape == (181, 320) and grid.padded_shape == (184, 320) and grid.output_shape == (46, 80)
    assert x.shape == (2, 184, 320)
    valid = x[1].numpy()
    assert valid[:181, 60:].min() == 1.0 and valid[:, :30].max() == 0.0 and valid[181:].max() == 0.0
    d = x[0].numpy()
    np.testing.assert_allclose(d[10, 200], 0.0, atol=1e-5)  # the table is the median depth
    np.testing.assert_allclose(d[90, 131], (BOX_TOP - TABLE) / 0.1, atol=1e-4)  # box top: 10 cm closer
    assert np.all(d[~(valid > 0)] == 0)


def test_predict_heatmap_full_size_in_unit_range_and_rgbd():
    torch.manual_seed(0)
    depth = _scene()
    h = predict_heatmap(HeatmapNet().eval(), depth, INTR)
    assert h.shape == (480, 848) and h.dtype == np.float32 and 0 <= h.min() and h.max() <= 1
    net4 = HeatmapNet(HeatmapConfig(in_channels=4, base_channels=8))
    rgb = np.zeros((480, 848, 3), np.uint8)
    assert predict_heatmap(net4, depth, INTR, rgb=rgb).shape == (480, 848)
    assert net4.training  # restored
    with pytest.raises(ValueError, match="no rgb"):
        predict_heatmap(net4, depth, INTR)


def test_heatmap_grid_maps_pixels_and_maps_back():
    grid = HeatmapGrid.for_image((480, 848), HeatmapConfig())
    out = np.zeros(grid.output_shape, np.float32)
    centre = grid.to_output(np.array([[424.0, 240.0]]))[0]
    out[int(round(centre[1])), int(round(centre[0]))] = 1.0
    image = grid.to_image(out)
    v, u = np.unravel_index(np.argmax(image), image.shape)
    assert abs(u - 424) <= 6 and abs(v - 240) <= 6
    # An output pixel centre maps to the centre of the image block it covers.
    s = grid.stride * 848 / 320
    np.testing.assert_allclose(grid.to_output(np.array([[s / 2 - 0.5, 0.0]]))[0, 0], 0.0, atol=1e-9)
    mask = grid.output_mask(np.ones((480, 848), bool))
    assert mask.shape == (46, 80) and mask[:45].all() and not mask[45:].any()


def test_gaussian_heatmap_peaks_at_one_on_the_centres():
    pixels = np.array([[20, 30], [60, 30], [63, 33]])
    h = gaussian_heatmap(pixels, (80, 100), sigma_px=3.5)
    assert h.shape == (80, 100) and h.dtype == np.float32
    assert h[30, 20] == pytest.approx(1.0, abs=1e-6)  # isolated centre
    assert h[30, 60] == pytest.approx(1.0, abs=1e-6) and h[33, 63] == pytest.approx(1.0, abs=1e-6)
    assert h.max() <= 1.0 and h.min() >= 0.0
    assert h[30, 25] < h[30, 22] < 1.0
    assert h[70, 90] == 0.0
    v, u = np.unravel_index(np.argmax(h[:, :40]), (80, 40))
    assert (u, v) == (20, 30)
    plain = gaussian_heatmap(np.array([[10.0, 10.0]]), (20, 20), sigma_px=2.0, blur_sigma_px=0)
    assert plain[10, 10] == 1.0 and plain[10, 12] == pytest.approx(np.exp(-4 / 8), abs=1e-6)
    assert gaussian_heatmap(np.zeros((0, 2)), (5, 5)).sum() == 0


def test_heatmap_loss_prefers_the_target_and_respects_valid():
    target = torch.from_numpy(gaussian_heatmap(np.array([[10, 10]]), (24, 24), sigma_px=2.0))[None, None]
    good = torch.logit(target.clamp(1e-4, 1 - 1e-4))
    bad = torch.full_like(good, -2.0)
    loss_good, parts = heatmap_loss(good, target)
    loss_bad, _ = heatmap_loss(bad, target)
    assert float(loss_good) < 1e-3 < float(loss_bad)
    assert parts["heatmap"] == pytest.approx(float(loss_good))
    bce, _ = heatmap_loss(bad, target, gamma=0.0)
    expected = torch.nn.functional.binary_cross_entropy_with_logits(bad, target, reduction="sum") / target.sum()
    assert float(bce) == pytest.approx(float(expected), rel=1e-5)
    nothing_valid, _ = heatmap_loss(bad, target, valid=torch.zeros_like(target, dtype=torch.bool))
    assert float(nothing_valid) == 0.0


def test_heatmap_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    net = HeatmapNet(HeatmapConfig(base_channels=8, levels=3))
    path = save_heatmap(tmp_path / "heatmap.pt", net, extra={"epochs": 3})
    loaded, extra = load_heatmap(path)
    assert extra == {"epochs": 3} and loaded.config == net.config and not loaded.training
    x = torch.randn(1, 2, 64, 96)
    net.eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), net(x))
    save_checkpoint(tmp_path / "other.pt", "log", {}, {})
    with pytest.raises(CheckpointError, match="expected 'heatmap'"):
        load_heatmap(tmp_path / "other.pt")
    save_checkpoint(tmp_path / "wrong.pt", "heatmap", {"base_channels": 16}, net.state_dict())
    with pytest.raises(CheckpointError, match="does not match"):
        load_heatmap(tmp_path / "wrong.pt")


def test_graspness_mode_spreads_k_centres_over_the_graspable_pixels():
    from flexlog.guidance import Graspness

    depth = _scene()
    graspness = np.zeros(depth.shape, np.float32)
    u0, v0, u1, v1 = BOX
    graspness[v0:v1, u0:u1] = 0.5
    graspness[240, 350] = 0.9  # the most graspable pixel starts the sampling
    centres = select_centres(Graspness(k=12), depth, INTR, graspness_model=lambda d, i: graspness)
    assert len(centres) == 12
    np.testing.assert_array_equal(centres.heatmap, graspness)
    u, v = centres.pixels[:, 0], centres.pixels[:, 1]
    assert np.all((u >= u0) & (u < u1) & (v >= v0) & (v < v1))
    assert tuple(centres.pixels[0]) == (350, 240)
    np.testing.assert_allclose(centres.points_C[:, 2], BOX_TOP, atol=1e-6)
    # Farthest point sampling: the picks spread over the box top, no two close together.
    d = np.linalg.norm(centres.points_C[:, None] - centres.points_C[None], axis=-1) + np.eye(12)
    assert d.min() > 0.02
    assert len(select_centres(Graspness(k=12), depth, INTR, graspness_model=lambda d, i: graspness,
                              max_centres=5)) == 5
    # The allowed mask and the threshold bound the candidates.
    allowed = np.zeros(depth.shape, bool)
    allowed[v0:v1, u0:(u0 + u1) // 2] = True
    left = select_centres(Graspness(k=12), depth, INTR, graspness_model=lambda d, i: graspness, allowed=allowed)
    assert np.all(left.pixels[:, 0] < (u0 + u1) // 2)
    none = select_centres(Graspness(threshold=0.95), depth, INTR, graspness_model=lambda d, i: graspness)
    assert len(none) == 0 and "0.95" in none.reason


def test_graspness_mode_needs_a_model_and_a_sane_threshold():
    from flexlog.guidance import Graspness

    with pytest.raises(GuidanceError, match="graspness_model"):
        select_centres(Graspness(), _scene(), INTR)
    for bad in (-0.1, 1.0, "high", True):
        with pytest.raises(GuidanceError, match="Graspness.threshold"):
            Graspness(threshold=bad)
    with pytest.raises(GuidanceError, match="Graspness.k"):
        Graspness(k=0)


def test_a_graspness_checkpoint_is_not_a_heatmap_checkpoint(tmp_path):
    from flexlog.heatmap_net import GRASPNESS_KIND

    net = HeatmapNet(HeatmapConfig(base_channels=4, levels=2, input_long_side=64, output_stride=2))
    path = save_heatmap(tmp_path / "graspness.pt", net, kind=GRASPNESS_KIND)
    loaded, _ = load_heatmap(path, GRASPNESS_KIND)
    assert loaded.config == net.config
    with pytest.raises(CheckpointError, match="'graspness' checkpoint, expected 'heatmap'"):
        load_heatmap(path)
