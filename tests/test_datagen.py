"""Training data generation (flexlog.data.generate): camera sampling, sharding, resume, determinism."""

import json
import math

import numpy as np
import pytest

from flexlog.data import generate
from flexlog.data.generate import CameraCap, load_config, run, sample_camera_mounts, shard_path

TINY = "{annotation: {n_points: 20, n_views: 10}}"


def tiny_config(tmp_path, **overrides):
    args = dict(seed=3, scenes=2, shard_size=1, views_per_scene=1, objects=3, regions_per_view=16)
    args.update(overrides)
    return load_config(text=TINY, cache_dir=str(tmp_path / "cache"), **args)


def arrays(path):
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def manifest(out):
    return [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]


def test_camera_mounts_on_the_cap():
    cap = CameraCap()
    mounts = sample_camera_mounts(cap, 200, seed=5)
    centre = np.array(cap.center)
    for m in mounts:
        p, t = np.array(m.position), np.array(m.target)
        d = p - centre
        r = np.linalg.norm(d)
        assert cap.distance[0] - 1e-9 <= r <= cap.distance[1] + 1e-9
        elevation = math.degrees(math.asin(d[2] / r))
        assert cap.elevation_deg[0] - 1e-6 <= elevation <= cap.elevation_deg[1] + 1e-6
        assert abs(math.degrees(math.atan2(d[1], d[0]))) <= cap.azimuth_deg + 1e-6  # never over the robot (-x)
        assert np.all(np.abs(t - centre) <= cap.jitter + 1e-9)
        # the camera's optical axis (z of X_WC) points at the target, i.e. down onto the table
        z = m.X_WC().rotation().matrix()[:, 2]
        np.testing.assert_allclose(z, (t - p) / np.linalg.norm(t - p), atol=1e-9)
        assert z[2] < -0.5
    assert len({tuple(m.position) for m in mounts}) == 200
    again = sample_camera_mounts(cap, 200, seed=5)
    assert [m.position for m in again] == [m.position for m in mounts]
    assert sample_camera_mounts(cap, 1, seed=6)[0].position != mounts[0].position


def test_config_validation():
    with pytest.raises(ValueError, match="split"):
        load_config(text="{split: novel}")
    with pytest.raises(ValueError, match="shard_size"):
        load_config(shard_size=0)
    with pytest.raises(ValueError, match="n_points"):
        load_config(text="{annotation: {n_points: 0}}")
    with pytest.raises(Exception, match="typo"):
        load_config(text="{typo: 1}")


def test_generate_resume_regenerate(tmp_path, monkeypatch):
    out = tmp_path / "data"
    config = tiny_config(tmp_path)
    records = run(config, out, show_progress=False)
    assert [r["shard"] for r in records] == [0, 1]
    assert (out / "config.yaml").exists()
    shards = [arrays(shard_path(out, i)) for i in range(2)]
    for i, a in enumerate(shards):
        r = len(a["points_L"])
        assert r > 0 and a["points_L"].shape == (r, 512, 3) and a["points_L"].dtype == np.float16
        assert np.all(a["scene"] == i) and np.all(a["view"] == 0)
        assert a["anchor_soft"].shape == (r, 49) and a["offset"].shape == (r, 49, 3)
        assert a["offset_mask"].shape == (r, 49) and a["offset_mask"].dtype == bool
        assert a["theta_bin"].shape == a["theta_residual"].shape == (r,)
        for k in ("points_L", "theta_residual", "anchor_soft", "offset"):
            assert np.all(np.isfinite(a[k])), k
        wl = a["width_log"]
        assert wl.shape[0] == r and np.all(np.isfinite(wl) | np.isnan(wl))
        assert manifest(out)[i]["regions"] == r
        assert a["label_R"].shape == (r, 49, 3, 3) and a["label_offset"].shape == (r, 49, 3)
        assert np.array_equal(a["label_count"] > 0, a["theta_bin"] >= 0) and a["shift_angles"].shape == (r, 16, 2)
        v = len(a["heatmap_x"])
        assert v == 1 and a["heatmap_x"].shape[1] == 2 and a["heatmap_target"].shape == a["heatmap_valid"].shape
        assert a["heatmap_target"].shape[0] == v and a["heatmap_valid"].any()
        assert (a["heatmap_target"].max() > 0.5) == bool((a["theta_bin"] >= 0).any())  # labels in view: a peak
        assert np.all(a["view_scene"] == i) and manifest(out)[i]["views"] == v

    def no_render(*args, **kwargs):
        raise AssertionError("a finished shard was generated again")

    with monkeypatch.context() as m:  # everything is done: nothing is generated
        m.setattr(generate, "generate_scene", no_render)
        assert run(config, out, show_progress=False) == []
    assert len(manifest(out)) == 2

    shard_path(out, 1).unlink()
    shard_path(out, 0).write_bytes(b"truncated")  # a partial file counts as missing
    assert [r["shard"] for r in run(config, out, show_progress=False)] == [0, 1]
    for i in range(2):
        again = arrays(shard_path(out, i))
        assert again.keys() == shards[i].keys()
        for k in again:
            assert np.array_equal(again[k], shards[i][k], equal_nan=k != "offset_mask"), k

    with pytest.raises(ValueError, match=r"config.yaml.*regions_per_view"):
        run(tiny_config(tmp_path, regions_per_view=8), out, show_progress=False)

    # A config file from before a field was added resumes when the new field keeps its default.
    text = (out / "config.yaml").read_text()
    assert "val_every: 10\n" in text
    (out / "config.yaml").write_text(text.replace("val_every: 10\n", ""))
    assert run(config, out, show_progress=False) == []


def test_failed_scene_recorded(tmp_path, monkeypatch):
    out = tmp_path / "data"
    config = tiny_config(tmp_path, scenes=3, shard_size=3)
    real = generate.generate_scene

    def flaky(config, scene):
        if scene == 1:
            raise RuntimeError("settling diverged")
        return real(config, scene)

    monkeypatch.setattr(generate, "generate_scene", flaky)
    (record,) = run(config, out, show_progress=False)
    assert record["failed"] == [{"scene": 1, "reason": "RuntimeError: settling diverged"}]
    assert set(np.unique(arrays(shard_path(out, 0))["scene"])) == {0, 2}


@pytest.mark.timeout(120)
def test_workers_match_serial(tmp_path):
    config = tiny_config(tmp_path)
    run(config, tmp_path / "serial", show_progress=False)
    run(config, tmp_path / "parallel", workers=2, show_progress=False)
    for i in range(2):
        a, b = arrays(shard_path(tmp_path / "serial", i)), arrays(shard_path(tmp_path / "parallel", i))
        for k in a:
            assert np.array_equal(a[k], b[k], equal_nan=k != "offset_mask"), k


def test_objects_are_annotated_ahead_over_the_workers(tmp_path):
    from flexlog.data.annotate import cache_file
    from station.objects import make_object

    config = tiny_config(tmp_path)
    names = generate.scene_object_names(config, 0) + generate.scene_object_names(config, 1)
    assert len(names) == 6 and all(n.startswith("seen/") for n in names)
    report = generate.annotate_objects(config, names + ["seen/no_such_object_00"], workers=2, show_progress=False)
    assert report["objects"] == len(set(names)) + 1
    assert [f["name"] for f in report["failed"]] == ["seen/no_such_object_00"]
    assert "no_such_object" in report["failed"][0]["error"]
    for n in set(names):
        assert cache_file(make_object(n), config.annotation, config.cache_dir).is_file()
    again = generate.annotate_objects(config, names, workers=1, show_progress=False)
    assert again["failed"] == [] and again["seconds"] < report["seconds"]  # read from the cache


def test_ray_address_without_ray_says_what_to_install(tmp_path, monkeypatch, capsys):
    import sys

    from flexlog.data.__main__ import main

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails as if not installed
    with pytest.raises(SystemExit) as info:
        main(["--out", str(tmp_path / "d"), "--scenes", "1", "--ray_address", "auto", "--no_progress"])
    assert info.value.code == 2 and "pip install -e '.[ray]'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["--out", str(tmp_path / "d"), "--workers", "0"])
    assert info.value.code == 2 and "--workers must be an integer >= 1" in capsys.readouterr().err
