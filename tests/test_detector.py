import numpy as np
import pytest
import torch
from rendered import rendered_view

from flexlog.detection import Detection, GraspDetector
from flexlog.detector import FlexLoG, FlexLoGConfig
from flexlog.geometry import DepthError, depth_to_points, project
from flexlog.grasp import GraspSet
from flexlog.gripper import check_grasps
from flexlog.guidance import Box, Click, GuidanceError, Mask, Uniform
from flexlog.model import LocalGraspModel, LoGConfig

COARSE = Uniform(grid_px=40)  # ~200 regions: the full 12 px grid is a benchmark, not a unit test


@pytest.fixture(scope="module")
def detector():
    torch.manual_seed(0)
    # The exact point check of every pixel, without the support plane and content checks (an untrained model's
    # grasps mostly hold nothing; test_weights covers those checks with the shipped weights).
    return FlexLoG(LocalGraspModel(LoGConfig()), config=FlexLoGConfig(collision_stride=1, support_plane=False,
                                                                       min_between=1))


def test_uniform_detection_is_ranked_collision_free_and_deterministic(detector):
    _, view, intrinsics = rendered_view()
    detection = detector.detect(view.depth, intrinsics, COARSE)
    grasps = detection.grasps
    assert 0 < len(grasps) <= detector.config.max_grasps and grasps.frame == "C"
    assert np.all(np.diff(grasps.score) <= 0)
    assert np.all((grasps.width > 0) & (grasps.width <= 0.085))
    points, _ = depth_to_points(view.depth, intrinsics)
    assert not check_grasps(points, grasps, detector.gripper, min_between=1).collides.any()
    again = detector.detect(view.depth, intrinsics, COARSE).grasps
    np.testing.assert_array_equal(again.to_rows(), grasps.to_rows())
    assert set(detection.timings) >= {"cloud", "guidance", "regions", "network", "decode", "collision", "total"}
    assert detection.reason == "" and detection.n_regions > 0
    heat = detection.heatmap
    assert heat.shape == view.depth.shape and heat.dtype == np.float32
    assert 0 < heat.max() <= 1 and heat.min() >= 0


def test_world_frame_output_is_the_camera_output_moved(detector):
    _, view, intrinsics = rendered_view()
    camera = detector.detect(view.depth, intrinsics, COARSE).grasps
    world = detector.detect(view.depth, intrinsics, COARSE, X_WC=view.X_WC).grasps
    assert world.frame == "W"
    np.testing.assert_allclose(world.X, view.X_WC @ camera.X, atol=1e-9)


def test_mask_guidance_returns_only_grasps_on_the_target(detector):
    _, view, intrinsics = rendered_view()
    target = view.visible_objects()[0]
    mask = view.label == target.label
    detection = detector.detect(view.depth, intrinsics, Mask(mask))
    grasps = detection.grasps
    assert len(grasps) > 0
    uv = np.round(project(grasps.t, intrinsics)).astype(int)
    assert mask[uv[:, 1], uv[:, 0]].all()
    assert detection.n_regions <= detector.config.max_regions


def test_box_and_click_guidance(detector):
    _, view, intrinsics = rendered_view()
    target = view.visible_objects()[0]
    v, u = np.nonzero(view.label == target.label)
    box = (int(u.min()), int(v.min()), int(u.max()) + 1, int(v.max()) + 1)
    grasps = detector.detect(view.depth, intrinsics, Box(box)).grasps
    uv = np.round(project(grasps.t, intrinsics)).astype(int)
    assert len(grasps) > 0
    assert np.all((uv[:, 0] >= box[0]) & (uv[:, 0] < box[2]) & (uv[:, 1] >= box[1]) & (uv[:, 1] < box[3]))
    i = len(u) // 2
    clicked = detector.detect(view.depth, intrinsics, Click(((int(u[i]), int(v[i])),)))
    assert isinstance(clicked, Detection) and isinstance(clicked.grasps, GraspSet)


def test_a_click_segment_uses_the_detectors_support_plane(detector, monkeypatch):
    """The detector fits the support plane once, for its collision filter and for a click's segment: the
    guidance's own fit is not called, and the plane it is given is the table's."""
    import dataclasses

    from flexlog import guidance

    _, view, intrinsics = rendered_view()
    target = view.visible_objects()[0]
    v, u = np.nonzero(view.label == target.label)
    click = Click(((int(u[len(u) // 2]), int(v[len(v) // 2])),))
    with_plane = FlexLoG(detector.model, config=dataclasses.replace(detector.config, support_plane=True))
    calls = []
    fit = guidance._support_plane
    monkeypatch.setattr(guidance, "_support_plane", lambda *a: calls.append(1) or fit(*a))
    with_plane.detect(view.depth, intrinsics, click)
    assert calls == []
    without = FlexLoG(detector.model, config=detector.config)  # support_plane=False: the guidance fits its own
    without.detect(view.depth, intrinsics, click)
    assert calls == [1]
    # The plane it passes is the table top (z = 0 in the world).
    passed = []
    from flexlog import detector as detector_module
    select = detector_module.select_centres
    monkeypatch.setattr(detector_module, "select_centres", lambda *a, **k: passed.append(k["plane"]) or select(*a, **k))
    with_plane.detect(view.depth, intrinsics, click)
    normal, point = passed[0]
    R, p = view.X_WC[:3, :3], view.X_WC[:3, 3]
    assert abs(abs((R @ normal)[2]) - 1.0) < 1e-3 and abs((R @ point + p)[2]) < 0.003
    without.detect(view.depth, intrinsics, click)
    assert passed[1] is None


def test_bad_inputs_are_clear(detector):
    _, view, intrinsics = rendered_view()
    with pytest.raises(GuidanceError, match="outside"):
        detector.detect(view.depth, intrinsics, Click(((5000, 10),)))
    with pytest.raises(DepthError, match="no valid pixel"):
        detector.detect(np.zeros_like(view.depth), intrinsics, COARSE)
    with pytest.raises(DepthError, match="intrinsics"):
        detector.detect(view.depth[:100], intrinsics, COARSE)
    empty = detector.detect(view.depth, intrinsics, Mask(np.zeros_like(view.depth, dtype=bool)))
    assert len(empty.grasps) == 0 and "empty" in empty.reason


def test_heatmap_guidance_with_a_heatmap_network(detector):
    from flexlog.guidance import Heatmap
    from flexlog.heatmap_net import HeatmapConfig, HeatmapNet

    _, view, intrinsics = rendered_view()
    torch.manual_seed(1)
    with_heatmap = FlexLoG(detector.model, HeatmapNet(HeatmapConfig()))
    with_heatmap.config.collision_filter = False  # an untrained model's grasps mostly hold nothing
    detection = with_heatmap.detect(view.depth, intrinsics, Heatmap(k=16))
    grasps = detection.grasps
    assert 0 < detection.n_regions <= 16
    assert len(grasps) > 0 and np.all(np.diff(grasps.score) <= 0)
    assert detection.guidance_heatmap.shape == view.depth.shape
    with pytest.raises(ValueError, match="heatmap"):
        detector.detect(view.depth, intrinsics, Heatmap(k=16))  # no heatmap network loaded


def test_workspace_keeps_the_heatmap_budget_inside_it(detector):
    from flexlog.guidance import Heatmap

    scenario, view, intrinsics = rendered_view()
    points_C, _ = depth_to_points(view.depth, intrinsics)
    p_W = points_C @ view.X_WC[:3, :3].T + view.X_WC[:3, 3]
    x_cut = float(np.median(p_W[p_W[:, 2] > 0.01, 0]))  # half of the objects' points lie beyond this x
    # A heatmap on the objects, brighter on the side outside the workspace (small x in the world).
    side = np.zeros(view.depth.shape, dtype=np.float32)
    _, pixels = depth_to_points(view.depth, intrinsics)
    side[pixels[:, 1], pixels[:, 0]] = np.where(p_W[:, 0] < x_cut, 1.0, 0.5) * (p_W[:, 2] > 0.01)
    det = FlexLoG(detector.model, lambda depth, intr: side,
                  FlexLoGConfig(collision_filter=False, workspace=[x_cut, 2.0, -2.0, 2.0, -0.05, 0.4]))
    detection = det.detect(view.depth, intrinsics, Heatmap(k=16), X_WC=view.X_WC)
    grasps = detection.grasps
    assert detection.n_regions == 16  # all 16 peaks inside the workspace, none spent on the brighter side
    assert len(grasps) > 0 and np.all(grasps.t[:, 0] >= x_cut)


def test_detector_loads_from_checkpoints(detector, tmp_path):
    from flexlog.checkpoint import CheckpointError, save_log
    from flexlog.heatmap_net import HeatmapConfig, HeatmapNet, save_heatmap

    _, view, intrinsics = rendered_view()
    save_log(tmp_path / "log.pt", detector.model)
    save_heatmap(tmp_path / "heatmap.pt", HeatmapNet(HeatmapConfig()))
    loaded = FlexLoG.from_checkpoint(tmp_path / "log.pt", tmp_path / "heatmap.pt", config=detector.config)
    np.testing.assert_array_equal(loaded.detect(view.depth, intrinsics, COARSE).grasps.to_rows(),
                                  detector.detect(view.depth, intrinsics, COARSE).grasps.to_rows())
    with pytest.raises(CheckpointError, match="missing.pt"):
        FlexLoG.from_checkpoint(tmp_path / "missing.pt")


def test_lazy_collision_check_equals_checking_every_grasp_first(detector):
    """The point check inside the NMS walk (a block at a time) keeps exactly what filtering every candidate first
    and then running NMS keeps; the approach limit drops grasps that turn away from the camera."""
    import dataclasses

    _, view, intrinsics = rendered_view()
    box = Box((150, 100, 700, 420))
    results = []
    for block in (1, 7, 100_000):
        d = FlexLoG(detector.model, config=dataclasses.replace(detector.config, check_block=block))
        results.append(d.detect(view.depth, intrinsics, box).grasps.to_rows())
    assert len(results[0]) > 0
    for rows in results[1:]:
        np.testing.assert_array_equal(rows, results[0])
    d = FlexLoG(detector.model, config=dataclasses.replace(detector.config, max_approach_deg=40.0))
    grasps = d.detect(view.depth, intrinsics, box).grasps
    ray = grasps.t / np.linalg.norm(grasps.t, axis=1, keepdims=True)
    assert np.all(np.einsum("ki,ki->k", grasps.approach, ray) >= np.cos(np.deg2rad(40.0)) - 1e-9)
    with pytest.raises(ValueError, match="max_approach_deg"):
        FlexLoGConfig(max_approach_deg=0.0)


def test_heatmap_guidance_without_a_grasp_falls_back_to_the_uniform_grid():
    from flexlog.guidance import Heatmap

    _, view, intrinsics = rendered_view()
    points_C, pixels = depth_to_points(view.depth, intrinsics)
    p_W = points_C @ view.X_WC[:3, :3].T + view.X_WC[:3, 3]
    on_objects = p_W[p_W[:, 2] > 0.01]
    # A heatmap bright only on bare table at least 12 cm from every object point: grasps there hold nothing.
    far = np.full(len(p_W), np.inf)
    for chunk in np.array_split(np.arange(len(p_W)), 20):
        far[chunk] = np.min(np.linalg.norm(p_W[chunk, None, :2] - on_objects[None, ::50, :2], axis=-1), axis=1)
    table = np.zeros(view.depth.shape, dtype=np.float32)
    table[pixels[:, 1], pixels[:, 0]] = (far > 0.12) & (p_W[:, 2] < 0.005)
    shipped = FlexLoG.pretrained()
    only_heatmap = FlexLoG(shipped.model, lambda depth, intr: table, FlexLoGConfig(fallback_uniform=False))
    first = only_heatmap.detect(view.depth, intrinsics, Heatmap(k=8))
    assert len(first.grasps) == 0
    # Balls of bare table: left out before the network.
    assert first.reason.startswith("every region lies on the support plane") and not first.fallback_from
    assert first.n_regions == 0
    det = FlexLoG(shipped.model, lambda depth, intr: table)
    detection = det.detect(view.depth, intrinsics, Heatmap(k=8))
    grasps = detection.grasps
    assert len(grasps) > 0 and detection.fallback_from.startswith("every region lies on the support plane")
    assert detection.n_regions > 100  # the uniform grid's regions
    assert detection.timings["total"] > detection.timings["heatmap_pass"] > 0
    uniform = FlexLoG(shipped.model).detect(view.depth, intrinsics, Uniform()).grasps
    np.testing.assert_array_equal(grasps.to_rows(), uniform.to_rows())


def test_both_detectors_implement_the_detection_contract(detector):
    """FlexLoG and the baseline are GraspDetectors: detect returns a Detection whose reason and timings are the
    call's own, with no state left on the detector."""
    from flexlog.baselines import AntipodalDetector

    _, view, intrinsics = rendered_view()
    empty = Mask(np.zeros_like(view.depth, dtype=bool))
    for d in (detector, AntipodalDetector()):
        assert isinstance(d, GraspDetector)
        none = d.detect(view.depth, intrinsics, empty)
        some = d.detect(view.depth, intrinsics, COARSE)
        assert len(none.grasps) == 0 and "empty" in none.reason and none.timings["total"] > 0
        assert len(some.grasps) > 0 and some.reason == "" and some.timings["total"] > 0
        assert not any(name.startswith("last") for name in vars(d))


def test_graspness_guidance_detects_on_the_graspable_pixels_and_falls_back_without_any():
    from flexlog.guidance import Graspness

    _, view, intrinsics = rendered_view()
    target = view.visible_objects()[0]
    graspness = (view.label == target.label).astype(np.float32)
    shipped = FlexLoG.pretrained()
    det = FlexLoG(shipped.model, graspness_model=lambda depth, intr: graspness)
    detection = det.detect(view.depth, intrinsics, Graspness(k=16))
    assert len(detection.grasps) > 0 and detection.n_regions <= 16 and not detection.fallback_from
    np.testing.assert_array_equal(detection.guidance_heatmap, graspness)
    nothing = FlexLoG(shipped.model, graspness_model=lambda depth, intr: np.zeros_like(graspness))
    fallback = nothing.detect(view.depth, intrinsics, Graspness())
    assert fallback.fallback_from.startswith("no point's graspness reaches") and len(fallback.grasps) > 0
    with pytest.raises(TypeError, match="graspness_model"):
        FlexLoG(shipped.model, graspness_model="graspness.pt")
