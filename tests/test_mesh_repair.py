"""Scanned meshes as users bring them (station.objects.mesh_repair, user_mesh), the ycb split, and the checks made
before a run: broken files stop it with their reason, YCB never feeds training."""

import numpy as np
import pytest
import trimesh

from station.objects import MeshLoadError, load_mesh_object, user_mesh, ycb
from station.objects.mesh_repair import repair_mesh
from station.scenario import ObjectsConfig, ScenarioError
from station.scene import choose_objects, preload_objects


@pytest.fixture(autouse=True)
def _forget_user_meshes():
    user_mesh.clear_memory_cache()
    yield
    user_mesh.clear_memory_cache()


def _write_obj(path, vertices, faces):
    text = "".join(f"v {x:.12g} {y:.12g} {z:.12g}\n" for x, y, z in vertices)
    text += "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)
    path.write_text(text)
    return path


def _open_edges(vertices, faces) -> int:
    raw = trimesh.Trimesh(vertices, faces, process=False)
    _, counts = np.unique(raw.edges_sorted, axis=0, return_counts=True)
    return int(np.sum(counts != 2))


def test_a_scan_with_a_near_duplicate_vertex_and_a_sliver_loads(tmp_path):
    # The defect of the YCB scans: a sliver whose corners nearly coincide, which leaves a zero-area face and a
    # back-to-back pair on one edge (shared by four faces), and a seam vertex stored twice, 1e-7 m apart.
    box = trimesh.creation.box((0.04, 0.05, 0.06))
    v = np.vstack([box.vertices, box.vertices[0] + 1e-7, 0.5 * (box.vertices[0] + box.vertices[1])])
    f = box.faces.copy()
    f[f[:, 0] == 0, 0] = 8  # one face uses the copy of vertex 0
    a, b = box.faces[0, 0], box.faces[0, 1]
    f = np.vstack([f, [[a, b, 9], [b, a, 9], [a, a, b]]])
    assert _open_edges(v, f) > 0  # broken as written
    o = load_mesh_object(_write_obj(tmp_path / "sliver.obj", v, f), cache_dir=tmp_path / "cache")
    assert o.volume == pytest.approx(0.04 * 0.05 * 0.06, rel=1e-9)
    assert o.visual_mesh.is_watertight
    assert o.repairs == ("welded 1 near-duplicate vertex (closer than 0.00088 mm)",
                         "removed 1 degenerate face (slivers collapsed to a line or a point)",
                         "removed 1 back-to-back face pair (zero-volume fins)")
    assert o.params["repairs"] == list(o.repairs)


def test_a_t_junction_is_split():
    box = trimesh.creation.box((0.04, 0.05, 0.06))
    a, b, c = box.faces[1]
    v = np.vstack([box.vertices, 0.5 * (box.vertices[a] + box.vertices[b])])
    f = np.vstack([np.delete(box.faces, 1, axis=0), [[a, 8, c], [8, b, c]]])  # the neighbour across a-b is not split
    result = repair_mesh(v, f)
    assert result.steps == ["split 1 face at T-junctions"]
    assert result.mesh.is_watertight and result.mesh.volume == pytest.approx(0.04 * 0.05 * 0.06, rel=1e-12)


def test_a_scan_with_holes_loads(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    # Two missing triangles, and a missing fan of six around one vertex (a hexagonal hole).
    fan = np.nonzero(np.any(sphere.faces == 100, axis=1))[0]
    faces = np.delete(sphere.faces, np.concatenate([[10, 300], fan]), axis=0)
    assert _open_edges(sphere.vertices, faces) == 3 + 3 + len(fan)
    o = load_mesh_object(_write_obj(tmp_path / "holes.obj", sphere.vertices, faces), cache_dir=tmp_path / "cache")
    assert o.visual_mesh.is_watertight
    assert o.repairs == ("filled 3 holes (the largest 9 mm across)",)
    # The triangles come back as they were; the hexagon is closed by a fan through its centroid, just inside.
    assert o.volume == pytest.approx(sphere.volume, rel=2e-3)
    assert o.volume < sphere.volume


def test_a_scan_of_two_overlapping_shells_loads_as_their_union(tmp_path):
    a = trimesh.creation.box((0.04, 0.05, 0.06))
    b = trimesh.creation.box((0.04, 0.05, 0.06)).apply_translation((0.02, 0.0, 0.0))
    path = tmp_path / "two_shells.stl"
    trimesh.util.concatenate([a, b]).export(path)
    o = load_mesh_object(path, cache_dir=tmp_path / "cache")
    assert o.volume == pytest.approx(0.06 * 0.05 * 0.06, rel=1e-6)  # the overlap counted once
    assert o.mass == pytest.approx(500.0 * 0.06 * 0.05 * 0.06, rel=1e-6)
    assert o.repairs == ("united 2 shells into one solid (removed 60 cm^3 of overlap and 104 cm^2 of internal faces)",)


def test_shells_that_share_a_wall_become_one_solid():
    # Two boxes glued face to face with shared vertices: the wall's edges are shared by four faces each.
    left = trimesh.creation.box((0.02, 0.05, 0.06)).apply_translation((-0.01, 0.0, 0.0))
    right = trimesh.creation.box((0.02, 0.05, 0.06)).apply_translation((0.01, 0.0, 0.0))
    result = repair_mesh(np.vstack([left.vertices, right.vertices]), np.vstack([left.faces, right.faces + 8]))
    assert result.mesh.is_watertight and result.mesh.body_count == 1
    assert result.mesh.volume == pytest.approx(0.04 * 0.05 * 0.06, rel=1e-9)
    assert result.steps == ["merged 4 duplicate vertices",
                            "separated the shells that meet at 4 edges shared by more than two faces",
                            "united 2 shells into one solid (removed 60 cm^2 of internal faces)"]


def test_inconsistent_winding_is_turned_outwards():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    faces = sphere.faces.copy()
    faces[::4] = faces[::4, ::-1]
    result = repair_mesh(sphere.vertices, faces)
    assert result.steps == [f"made the winding consistent ({len(faces[::4])} faces turned)"]
    assert result.mesh.volume == pytest.approx(sphere.volume, rel=1e-12)


@pytest.mark.parametrize("case, reason", [
    ("sheet.obj", "open surface, not a solid"),
    ("tube.obj", r"not closed: 2 holes too large to fill \(the largest 40 mm across, 17 % of the surface"),
    ("cap.obj", r"not closed: 1 hole too large to fill"),
    ("garbage.stl", "cannot read|no triangle faces"),
])
def test_a_broken_file_is_refused_with_its_reason(tmp_path, case, reason):
    path = tmp_path / case
    if case == "sheet.obj":
        _write_obj(path, [[0, 0, 0], [0.05, 0, 0], [0.05, 0.05, 0], [0, 0.05, 0]], [[0, 1, 2], [0, 2, 3]])
    elif case == "tube.obj":
        tube = trimesh.creation.cylinder(radius=0.02, height=0.06, sections=32)
        _write_obj(path, tube.vertices, tube.faces[np.abs(tube.face_normals[:, 2]) < 0.5])
    elif case == "cap.obj":  # a scan whose top was never captured: 4 % of the surface missing
        s = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
        _write_obj(path, s.vertices, s.faces[s.triangles_center[:, 2] < 0.028])
    else:
        path.write_bytes(np.random.default_rng(1).bytes(3000))
    with pytest.raises(MeshLoadError, match=reason) as info:
        load_mesh_object(path, cache_dir=tmp_path / "cache")
    assert str(info.value).startswith(str(path))
    with pytest.raises(MeshLoadError, match=reason):
        user_mesh.check_mesh_file(path, cache_dir=tmp_path / "cache")


def test_trials_stop_before_the_first_scene_on_a_bad_mesh(tmp_path, monkeypatch, capsys):
    from experiments import trials

    folder = tmp_path / "scans"
    folder.mkdir()
    trimesh.creation.box((0.04, 0.05, 0.06)).export(folder / "box.stl")
    trimesh.creation.icosphere(radius=0.03).export(folder / "ball.stl")
    _write_obj(folder / "sheet.obj", [[0, 0, 0], [0.05, 0, 0], [0.05, 0.05, 0]], [[0, 1, 2]])

    def no_scene(*args, **kwargs):
        raise AssertionError("a scene was simulated")

    monkeypatch.setattr(trials.runner, "run_scene", no_scene)
    out = tmp_path / "run"
    code = trials.main(["--out", str(out), "--mesh_dir", str(folder), "--settings", "cluttered", "--scenes", "1",
                        "--objects", "1", "2", "--detectors", "antipodal", "--no_replay", "--no_progress"])
    assert code == 2
    err = capsys.readouterr().err
    assert "sheet.obj: mesh is an open surface, not a solid" in err
    assert not out.exists()  # stopped before the run folder was made


def test_preload_reports_repairs_and_masses_of_a_mesh_folder(tmp_path):
    folder = tmp_path / "scans"
    folder.mkdir()
    trimesh.creation.box((0.04, 0.05, 0.06)).export(folder / "box.stl")
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    _write_obj(folder / "ball.obj", sphere.vertices, np.delete(sphere.faces, [7], axis=0))
    (folder / "masses.yaml").write_text("box.stl: 0.411\n")
    config = ObjectsConfig(mesh_dir=str(folder), count=0, mesh_masses={"ball": 0.058})
    loaded = preload_objects(config)
    assert loaded["user/box"]["mass"] == 0.411 and loaded["user/box"]["repairs"] == []
    assert loaded["user/ball"]["mass"] == 0.058
    assert loaded["user/ball"]["repairs"] == ["filled 1 hole (the largest 4.7 mm across)"]
    # The scene's objects carry the real masses into the simulation.
    chosen = {o.name: o for o in choose_objects(config, seed=0)}
    assert chosen["user/box"].mesh_mass == 0.411
    box = chosen["user/box"].load()
    assert box.mass == pytest.approx(0.411, rel=1e-12)
    assert box.params["mass_source"] == "given mass"
    with pytest.raises(ScenarioError, match="'mug.stl', which is not a mesh"):
        preload_objects(ObjectsConfig(mesh_dir=str(folder), mesh_masses={"mug.stl": 0.3}))


def test_a_ycb_object_weighs_its_published_mass(tmp_path):
    o = ycb.make_ycb_object("ycb/009_gelatin_box", cache_dir=tmp_path / "cache")
    assert o.mass == pytest.approx(ycb.YCB_MASSES["009_gelatin_box"], rel=1e-12) == pytest.approx(0.097)
    assert o.split == "ycb" and o.family == "gelatin_box" and o.friction == ycb.FRICTION
    assert o.params["mass_source"].startswith("YCB published mass")
    # The scan as shipped is not closed; its two slivers are what was repaired.
    assert o.repairs == ("removed 4 degenerate faces (slivers collapsed to a line or a point)",
                         "removed 2 back-to-back face pairs (zero-volume fins)")
    assert np.allclose(sorted(o.extents), [0.0301, 0.0894, 0.1011], atol=2e-4)
    assert 1 <= o.num_pieces <= 16
    # Its density comes out of the mass, so the inertia is that of a 97 g box.
    assert o.params["density"] == pytest.approx(0.097 / o.volume)


def test_the_ycb_split_ships_its_decompositions(tmp_path):
    """One shipped decomposition per scan of the split, keyed by content, none stale; with an empty cache a scan
    loads from them without running CoACD (nothing is written to the cache)."""

    def key(ycb_id):
        data = ycb.mesh_file(ycb_id).read_bytes()
        return f"{user_mesh._cache_key(data, 1.0, user_mesh.DecompositionParams())}.npz"

    shipped = {p.name for p in user_mesh.SHIPPED_CONVEX.glob("*.npz")}
    assert shipped == {key(n.split("/")[1]) for n in ycb.list_ycb()} and len(shipped) == 69
    cache = tmp_path / "cache"
    o = ycb.make_ycb_object("ycb/003_cracker_box", cache_dir=cache)
    assert not cache.exists()
    pieces, _ = user_mesh._read_cache(user_mesh.SHIPPED_CONVEX / key("003_cracker_box"))
    assert o.num_pieces == len(pieces) == 4


def test_the_ycb_split_lists_the_graspable_scans_and_names_the_rest():
    excluded = ycb.excluded_objects()
    names = ycb.list_ycb()
    assert len(ycb.ycb_ids()) == 78 and len(names) + len(excluded) == 78
    assert set(ycb.YCB_MASSES) == set(ycb.ycb_ids())
    assert "ycb/003_cracker_box" in names and "ycb/025_mug" in names
    assert excluded["ycb/002_master_chef_can"] == ("wider than the 2F-85's 8.5 cm stroke in every direction "
                                                   "(narrowest width 10.2 cm)")
    assert excluded["ycb/059_chain"].startswith("a chain of loose links")
    assert all(reason for reason in excluded.values())
    assert ycb.narrowest_width(trimesh.creation.box((0.1, 0.09, 0.2)).vertices) == pytest.approx(0.09)


def test_ycb_names_go_through_the_library_and_the_scene():
    from station.objects import library

    assert library.list_objects("ycb") == ycb.list_ycb()
    chosen = choose_objects(ObjectsConfig(split="ycb", count=8), seed=3)
    assert len(chosen) == 8 and all(o.name.startswith("ycb/") and not o.mesh_file for o in chosen)
    assert not set(o.name for o in chosen) & set(ycb.excluded_objects())
    with pytest.raises(ValueError, match="no YCB scan 'no_such_thing'"):
        library.make_object("ycb/no_such_thing")


def test_training_data_refuses_the_evaluation_splits(tmp_path, capsys):
    from flexlog.data import __main__ as datagen
    from flexlog.data.generate import load_config

    for split in ("ycb", "novel"):
        with pytest.raises(ValueError, match=f"split '{split}' is held out for evaluation"):
            load_config(text=f"{{split: {split}}}")
    with pytest.raises(SystemExit) as info:
        datagen.main(["--out", str(tmp_path / "data"), "--config_text", "{split: ycb}"])
    assert info.value.code == 2 and "held out for evaluation" in capsys.readouterr().err
    assert not (tmp_path / "data").exists()


@pytest.mark.slow
def test_every_ycb_scan_becomes_a_solid():
    """All 78 scans read and repaired (no decomposition): every one a closed solid of about its hull's size."""
    for ycb_id in ycb.ycb_ids():
        mesh, _ = user_mesh.read_solid(ycb.mesh_file(ycb_id))
        assert mesh.is_watertight and mesh.volume > 0, ycb_id
        assert mesh.volume <= mesh.convex_hull.volume * (1 + 1e-9), ycb_id
