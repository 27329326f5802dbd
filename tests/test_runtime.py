"""The ONNX Runtime path against torch: the shipped networks' outputs on real regions and a rendered image, the
whole detection, the segments of both encoders, the cache and the runtime choice."""

import numpy as np
import pytest
import torch
from rendered import rendered_view

from flexlog import runtime
from flexlog.detector import FlexLoG, FlexLoGConfig
from flexlog.geometry import depth_to_points
from flexlog.guidance import Heatmap, Uniform, select_centres
from flexlog.heatmap_net import predict_heatmap
from flexlog.model import LocalGraspModel, LoGConfig
from flexlog.regions import make_regions

pytestmark = pytest.mark.skipif(not runtime.ONNX_AVAILABLE, reason="onnxruntime is not installed")

# float32 through a few dozen layers, fused and reordered by ONNX Runtime: logits agree to ~1e-5.
ATOL, RTOL = 2e-4, 1e-4


@pytest.fixture(scope="module")
def shipped():
    return FlexLoG.pretrained()


@pytest.fixture(scope="module")
def real_regions(shipped):
    """The regions of a rendered station scene at its uniform grid's centres (a few hundred)."""
    _, view, intrinsics = rendered_view()
    points, _ = depth_to_points(view.depth, intrinsics)
    centres = select_centres(Uniform(grid_px=24), view.depth, intrinsics)
    regions = make_regions(points, centres, shipped.config.region)
    return torch.from_numpy(np.ascontiguousarray(regions.points_L[regions.keep], dtype=np.float32))


def test_the_exported_local_grasp_model_gives_torchs_outputs_on_real_regions(shipped, real_regions):
    assert len(real_regions) > 100
    runner = runtime.OnnxLoG(shipped.model, threads=2)
    with torch.inference_mode():
        expected = shipped.model(real_regions)
    got = runner(real_regions)
    assert torch.equal(got.theta_bin, expected.theta_bin)
    for name in ("theta_logits", "theta_residual", "width_log", "anchor_logits", "offset"):
        torch.testing.assert_close(getattr(got, name), getattr(expected, name), atol=ATOL, rtol=RTOL, msg=name)
    # The ranking the detector takes from the anchor scores is the same.
    assert torch.equal(got.anchor_logits.argmax(dim=1), expected.anchor_logits.argmax(dim=1))


def test_the_exported_heatmap_network_gives_torchs_heatmap(shipped):
    _, view, intrinsics = rendered_view()
    expected = predict_heatmap(shipped.heatmap_model, view.depth, intrinsics)
    got = runtime.OnnxHeatmap(shipped.heatmap_model)(view.depth, intrinsics)
    assert got.shape == expected.shape == view.depth.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=1e-5)
    assert expected.max() > 0.5  # a real heatmap, not an empty one


def test_a_detection_under_onnx_equals_the_one_under_torch(shipped):
    _, view, intrinsics = rendered_view()
    onnx = FlexLoG(shipped.model, shipped.heatmap_model, FlexLoGConfig(runtime="onnx"))
    plain = FlexLoG(shipped.model, shipped.heatmap_model, FlexLoGConfig(runtime="torch"))
    assert onnx.runtime == "onnx" and plain.runtime == "torch"
    a = onnx.detect(view.depth, intrinsics, Heatmap(), X_WC=view.X_WC)
    b = plain.detect(view.depth, intrinsics, Heatmap(), X_WC=view.X_WC)
    assert len(a.grasps) > 10 and len(a.grasps) == len(b.grasps)
    np.testing.assert_allclose(a.grasps.to_rows(), b.grasps.to_rows(), atol=1e-4)


def test_the_pointnet_encoder_exports_as_one_graph():
    torch.manual_seed(1)
    model = LocalGraspModel(LoGConfig(encoder="pointnet", width=8, head_hidden=32)).eval()
    runner = runtime.OnnxLoG(model, threads=1)
    assert len(runner.sessions) == 1
    points = torch.from_numpy(np.random.default_rng(0).uniform(-0.05, 0.05, (7, 512, 3)).astype(np.float32))
    with torch.inference_mode():
        expected = model(points)
    for a, b in zip(runner(points), expected, strict=True):
        torch.testing.assert_close(a, b, atol=ATOL, rtol=RTOL)


def test_a_pointmlp_model_runs_in_one_segment_per_stage_plus_one():
    torch.manual_seed(2)
    model = LocalGraspModel(LoGConfig(width=8, stage_points=[64, 16], head_hidden=32)).eval()
    runner = runtime.OnnxLoG(model, threads=1)
    assert len(runner.sessions) == 3
    points = torch.from_numpy(np.random.default_rng(1).uniform(-0.05, 0.05, (5, 512, 3)).astype(np.float32))
    with torch.inference_mode():
        expected = model(points)
    for a, b in zip(runner(points), expected, strict=True):
        torch.testing.assert_close(a, b, atol=ATOL, rtol=RTOL)
    with pytest.raises(ValueError, match="points_L"):
        runner(points[:, :100])


def test_exports_of_weights_from_a_file_are_cached_on_disk_and_others_are_not(tmp_path, monkeypatch):
    monkeypatch.setenv("STATION_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(runtime, "_MEMORY", {})
    torch.manual_seed(3)
    model = LocalGraspModel(LoGConfig(width=8, head_hidden=32)).eval()
    runtime.OnnxLoG(model, threads=1)
    assert not (tmp_path / "onnx").exists()
    runtime.OnnxLoG(model, threads=1, persist=True)
    files = sorted((tmp_path / "onnx").glob("log-*.onnx"))
    assert len(files) == 4
    # A second process finds them: the export is not called again.
    monkeypatch.setattr(runtime, "_MEMORY", {})
    monkeypatch.setattr(runtime, "export_log", lambda *a, **k: pytest.fail("exported again"))
    runtime.OnnxLoG(model, threads=1, persist=True)
    # Other weights, another key.
    with torch.no_grad():
        model.width_head[0].weight.add_(1.0)
    assert runtime.weights_digest(model, "log", model.config) not in {f.stem.split("-")[1] for f in files}


def test_the_runtime_is_chosen_by_config_or_environment(monkeypatch):
    monkeypatch.setenv("FLEXLOG_RUNTIME", "torch")
    assert runtime.default_runtime() == "torch"
    monkeypatch.setenv("FLEXLOG_RUNTIME", "tensorrt")
    with pytest.raises(ValueError, match="runtime must be one of"):
        runtime.default_runtime()
    monkeypatch.delenv("FLEXLOG_RUNTIME")
    assert runtime.default_runtime() == "onnx"
    with pytest.raises(ValueError, match="FlexLoGConfig.runtime"):
        FlexLoGConfig(runtime="tensorrt")
    with pytest.raises(ValueError, match="FlexLoGConfig.threads"):
        FlexLoGConfig(threads=-1)


def test_detect_leaves_the_callers_torch_threads_as_they_were(shipped):
    _, view, intrinsics = rendered_view()
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        FlexLoG(shipped.model, shipped.heatmap_model, FlexLoGConfig(runtime="torch")).detect(
            view.depth, intrinsics, Heatmap())
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
