"""The shipped FlexLoG weights (flexlog/weights): they load, describe how they were made, and detect real grasps."""

import json
import re

import numpy as np
import pytest
import torch

from experiments.benchmark_detection import check_held_out, scene_objects
from experiments.pipeline import station_workspace
from flexlog.anchors import initial_anchors
from flexlog.checkpoint import load_checkpoint
from flexlog.decode import grasp_depth
from flexlog.detector import SHIPPED_HEATMAP, SHIPPED_LOG, FlexLoG
from flexlog.evaluation import evaluate_scene, summarize
from flexlog.geometry import Intrinsics
from flexlog.gripper import collides_with_plane
from flexlog.guidance import Heatmap, Mask, Uniform
from flexlog.heatmap_net import predict_heatmap
from tests.rendered import rendered_view


def test_shipped_files_are_small_and_describe_their_training():
    for path in (SHIPPED_LOG, SHIPPED_HEATMAP):
        assert path.is_file() and path.stat().st_size < 8e6, path
    extra = load_checkpoint(SHIPPED_LOG, "log").extra
    data = extra["data"]
    assert "split: corpus" in data["datagen_config"] and data["regions"] > 300_000
    assert extra["train_regions"] + extra["val_regions"] == data["regions"]
    assert "epochs: 5" in extra["train_config"]
    # Labelled at one finger depth, which the model records (the decoder closes 5 mm beyond it).
    assert load_checkpoint(SHIPPED_LOG, "log").config["grasp_depth"] == pytest.approx(0.015)
    # One stage from scratch: Gaussian soft anchor labels, anchors shifted during the first epochs.
    assert "anchor_sigma_deg: 12" in extra["train_config"] and extra["anchor_updates"] >= 1
    assert not extra.get("init")
    assert check_held_out(SHIPPED_LOG, range(1_000_000, 1_000_030)).startswith("none")


def test_the_weights_readme_names_every_corpus_source_and_its_licence():
    from station.objects import corpus

    text = (SHIPPED_LOG.parent / "README.md").read_text()
    for source in corpus.SOURCES:
        name = {"urdf": "random_urdfs", "superquadric": "superquadrics", "revolved": "revolved"}.get(source, source)
        assert name in text, source
    assert corpus.PYBULLET in text and "zlib" in text and "BSD-3-Clause" in text


def test_pretrained_detector_finds_good_grasps_on_a_rendered_scene():
    torch.set_num_threads(2)
    detector = FlexLoG.pretrained()
    anchors = np.degrees(detector.model.anchors_gamma.numpy())
    assert not np.allclose(anchors, np.degrees(initial_anchors(7)), atol=0.5)  # shifted during training
    scenario, view, intrinsics = rendered_view()
    detector.config.workspace = station_workspace(scenario)
    grasps = detector.detect(view.depth, intrinsics, Heatmap(k=48), X_WC=view.X_WC, seed=0).grasps
    assert len(grasps) >= 10 and np.all(np.diff(grasps.score) <= 1e-9)
    result = summarize([evaluate_scene(grasps, scene_objects(view))])
    assert result["AP"] > 0.25, result  # an untrained network scores 0
    # Support plane and content: no gripper reaches below the table (z = 0), every grasp holds observed points.
    assert not collides_with_plane(grasps, [0, 0, 0], [0, 0, 1], clearance=-0.003).any()
    assert np.all((grasps.t[:, 0] >= 0.15) & (grasps.t[:, 1] >= detector.config.workspace[2]))
    # The heatmap network puts its mass on the objects rather than on the table.
    heat = predict_heatmap(detector.heatmap_model, view.depth, intrinsics)
    on_objects = np.isin(view.label, [o.label for o in view.objects])
    assert heat[on_objects].mean() > 3 * heat[~on_objects].mean()
    # Mask guidance keeps to the target.
    target = view.visible_objects()[0]
    target_grasps = detector.detect(view.depth, intrinsics, Mask(view.label == target.label), X_WC=view.X_WC).grasps
    assert len(target_grasps) >= 1


def test_a_flat_part_thinner_than_the_decoded_depth_gets_shallower_grasps_that_clear_the_table():
    """A bar 12 mm thick lying flat, seen from above: at the decoded depth (2 cm) every grasp on it would put its
    fingertips into the table; the detector closes them as deep as keeps them 1 mm above the fitted plane."""
    intrinsics = Intrinsics(424, 240, 300.0, 300.0, 211.5, 119.5)
    depth = np.full(intrinsics.shape, 0.8, dtype=np.float32)
    top = 0.8 - 0.012
    half_width, half_length = 0.0125 * 300 / top, 0.06 * 300 / top  # 25 x 120 mm, in pixels at its top
    depth[int(119.5 - half_width):int(119.5 + half_width) + 1, int(211.5 - half_length):int(211.5 + half_length) + 1] \
        = top
    X_WC = np.diag([1.0, -1.0, -1.0, 1.0])  # straight down from 0.8 m onto the table at z = 0
    X_WC[:3, 3] = [0.5, 0.0, 0.8]
    detector = FlexLoG.pretrained()
    grasps = detector.detect(depth, intrinsics, Uniform(grid_px=12), X_WC=X_WC).grasps
    assert len(grasps) >= 3
    decoded = grasp_depth(detector.model.config, detector.config.decode)
    assert np.all(grasps.depth >= detector.config.plane_min_depth - 1e-9) and np.all(grasps.depth < decoded)
    assert not collides_with_plane(grasps, [0, 0, 0], [0, 0, 1], clearance=0.0005).any()
    assert np.all(np.abs(grasps.t[:, 1]) < 0.07) and np.all(grasps.t[:, 2] < 0.02)  # on the bar
    # Without the shallower depth (a minimum beyond the decoded depth) nothing on the bar clears the table.
    detector.config.plane_min_depth = 0.05
    assert len(detector.detect(depth, intrinsics, Uniform(grid_px=12), X_WC=X_WC).grasps) == 0


def test_benchmark_cli_rejects_a_bad_ablation_and_an_empty_run(capsys):
    from experiments.benchmark_detection import main

    for argv, message in ((["--ablation", "no_equals_sign"], "LABEL=LOG.pt"),
                          (["--ablation", "x=/no/such/log.pt"], "checkpoint not found"),
                          (["--decode_depths", "2"], "from 0 to 0.04"),
                          (["--detectors"], "nothing to run")):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


def test_decode_depth_variants_differ_only_in_their_depth():
    from experiments.benchmark_detection import make_detectors

    entries, _ = make_detectors(None, None, 8, detectors=(), decode_depths=[0.01, 0.025])
    assert [e.name for e in entries] == ["FlexLoG-heatmap [depth 1 cm]", "FlexLoG-heatmap [depth 2.5 cm]"]
    assert [e.config.decode.depth for e in entries] == [0.01, 0.025]
    assert entries[0].config.decode.width_margin == entries[1].config.decode.width_margin
    # The records' settings hold each detector's config, so a resumed run cannot mix decode settings.
    from experiments.benchmark_detection import detector_configs

    configs = detector_configs(entries)
    assert [c["decode"]["depth"] for c in configs.values()] == [0.01, 0.025] and "workspace" not in configs[
        entries[0].name]


def _record(split, seed, heatmap_ap, baseline_ap):
    entry = lambda ap: {"ap": ap, "ap_mu": {"0.8": ap, "0.4": ap / 2}, "physical": ap, "toap": None,  # noqa: E731
                        "seconds": 0.1, "stages": {"total": 0.1}, "count": 5}
    return {"split": split, "seed": seed,
            "detectors": {"FlexLoG-heatmap": entry(heatmap_ap), "antipodal": entry(baseline_ap)}}


def test_benchmark_records_resume_and_refuse_other_settings(tmp_path, capsys):
    from experiments.benchmark_detection import main, open_records

    path, settings = tmp_path / "scenes.jsonl", {"weights": "w", "detectors": ["a"]}
    assert open_records(path, settings, resume=False, overwrite=False) == {}
    with path.open("a") as f:
        f.write(json.dumps(_record("seen", 7, 0.5, 0.4)) + "\n" + '{"split": "seen", "se')  # torn last line
    done = open_records(path, settings, resume=True, overwrite=False)
    assert list(done) == [("seen", 7)] and len(path.read_text().splitlines()) == 2
    with pytest.raises(ValueError, match="pass --resume"):
        open_records(path, settings, resume=False, overwrite=False)
    with pytest.raises(ValueError, match=r"differing: \['weights'\]"):
        open_records(path, {**settings, "weights": "other"}, resume=True, overwrite=False)
    with path.open("a") as f:
        f.write("not json\n" + json.dumps(_record("seen", 8, 0.5, 0.4)) + "\n")
    with pytest.raises(ValueError, match="line 3 is not valid JSON"):
        open_records(path, settings, resume=True, overwrite=False)
    assert open_records(path, settings, resume=False, overwrite=True) == {}
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path), "--detectors", "antipodal"])
    assert "pass --resume, --overwrite or another --out" in capsys.readouterr().err


def test_benchmark_summary_gives_intervals_and_paired_differences():
    from experiments.benchmark_detection import summarize_records

    records = [_record("ycb", 1, 0.50, 0.30), _record("ycb", 2, 0.40, 0.30), _record("ycb", 3, 0.60, 0.40),
               {"split": "ycb", "seed": 4, "error": "scene: broken mesh"}]
    rows, paired = summarize_records(records, ["FlexLoG-heatmap", "antipodal"], ["ycb"])
    heat = rows[0]
    assert heat["scenes"] == 3 and heat["AP"] == pytest.approx(50.0) and heat["AP0.4"] == pytest.approx(25.0)
    assert heat["AP_ci95"] == pytest.approx(1.96 * 10.0 / np.sqrt(3))
    assert heat["errors"] == ["seed 4: scene: broken mesh"] and heat["TOAP"] is None
    assert paired[0]["difference"] == pytest.approx(50 / 3) and paired[0]["scenes"] == 3
    assert paired[0]["ci95"] == pytest.approx(1.96 * np.std([20, 10, 20], ddof=1) / np.sqrt(3))


def test_benchmark_names_weights_by_content(tmp_path):
    from experiments.benchmark_detection import file_digest
    from flexlog.detector import SHIPPED_LOG

    copy = tmp_path / "elsewhere.pt"
    copy.write_bytes(SHIPPED_LOG.read_bytes())
    assert file_digest(copy) == file_digest(SHIPPED_LOG)
    assert re.fullmatch(r"sha256:[0-9a-f]{12}", file_digest(copy))
    data = SHIPPED_LOG.read_bytes()
    copy.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    assert file_digest(copy) != file_digest(SHIPPED_LOG)
