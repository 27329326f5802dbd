"""Bad inputs and faults at every public entry point: each row is the input, the error class it must raise and a
word its message must contain (so that the message names what is wrong). The CLI rows also check that nothing
was written to --out."""

import functools
import io
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageDepth32F

from experiments.trials import TrialsConfigError
from experiments.trials import load_config as trials_config
from experiments.trials.__main__ import main as trials_main
from experiments.trials.records import RecordsError, read_results
from flexlog.baselines import AntipodalConfig, AntipodalDetector
from flexlog.checkpoint import CheckpointError, load_log, save_log
from flexlog.data.__main__ import main as data_main
from flexlog.detection import Detection
from flexlog.detector import SHIPPED_HEATMAP, SHIPPED_LOG, FlexLoG, FlexLoGConfig
from flexlog.geometry import DepthError, Intrinsics
from flexlog.grasp import GraspSet
from flexlog.guidance import Box, Click, GuidanceError, Heatmap, Mask, Uniform
from flexlog.heatmap_net import load_heatmap
from flexlog.inputs import InputError
from flexlog.system import GraspDetectorSystem
from flexlog.train import main as train_main
from planning.pick import PickAndPlaceController
from station.gripper import GripperDriver
from station.objects.user_mesh import MeshLoadError, load_mesh_object, mesh_files_in
from station.scenario import ScenarioError, load_scenario
from station.scene import load_scene

K = Intrinsics(160, 120, 120.0, 120.0, 79.5, 59.5)
X_WC = np.array([[0.0, -1.0, 0.0, 0.5], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.6], [0.0, 0.0, 0.0, 1.0]])


def table_depth() -> np.ndarray:
    """A table 0.6 m below the camera with a 4 cm box on it, in metres."""
    depth = np.full(K.shape, 0.6, dtype=np.float32)
    depth[50:70, 70:90] = 0.56
    return depth


@functools.cache
def flexlog() -> FlexLoG:
    return FlexLoG.pretrained()


@functools.cache
def antipodal() -> AntipodalDetector:
    return AntipodalDetector()


def with_pixel(value) -> np.ndarray:
    depth = table_depth()
    depth[10, 10] = value
    return depth


def scaled_pose(factor=2.0) -> np.ndarray:
    X = X_WC.copy()
    X[:3, :3] *= factor
    return X


# (id, keyword arguments of detect that replace the good ones, error class, word)
DETECT_CASES = [
    ("depth in millimetres", dict(depth=table_depth() * 1000), DepthError, "millimetres"),
    ("depth as uint16 sensor units", dict(depth=(table_depth() * 1000).astype(np.uint16)), DepthError, "integer"),
    ("depth as bool", dict(depth=table_depth() > 0), DepthError, "dtype"),
    ("depth as objects", dict(depth=table_depth().astype(object)), DepthError, "dtype"),
    ("depth as a string", dict(depth="depth.png"), DepthError, "shape"),
    ("depth with 3 channels", dict(depth=np.dstack([table_depth()] * 3)), DepthError, "shape"),
    ("depth transposed", dict(depth=table_depth().T), DepthError, "intrinsics"),
    ("depth of another size", dict(depth=np.full((240, 320), 0.6, np.float32)), DepthError, "intrinsics"),
    ("depth all zero", dict(depth=np.zeros(K.shape, np.float32)), DepthError, "no valid pixel"),
    ("depth all NaN", dict(depth=np.full(K.shape, np.nan, np.float32)), DepthError, "no valid pixel"),
    ("one depth pixel at 1e30 m", dict(depth=with_pixel(1e30)), DepthError, "beyond"),
    ("one depth pixel at 1e6 m", dict(depth=with_pixel(1e6)), DepthError, "metres"),
    ("X_WC 3x3", dict(X_WC=np.eye(3)), InputError, "4x4"),
    ("X_WC 3x4", dict(X_WC=X_WC[:3]), InputError, "4x4"),
    ("X_WC NaN", dict(X_WC=np.full((4, 4), np.nan)), InputError, "non-finite"),
    ("X_WC scaled rotation", dict(X_WC=scaled_pose()), InputError, "rotation"),
    ("X_WC a reflection", dict(X_WC=np.diag([1.0, 1.0, -1.0, 1.0])), InputError, "det"),
    ("X_WC bottom row", dict(X_WC=np.vstack([X_WC[:3], [0, 0, 1, 1]])), InputError, "bottom row"),
    ("X_WC in millimetres", dict(X_WC=np.vstack([np.hstack([X_WC[:3, :3], [[500], [0], [600]]]), X_WC[3]])),
     InputError, "metres"),
    ("X_WC a string", dict(X_WC="pose"), InputError, "X_WC"),
    ("seed -1", dict(seed=-1), InputError, "seed"),
    ("seed 1.5", dict(seed=1.5), InputError, "seed"),
    ("seed True", dict(seed=True), InputError, "seed"),
    ("intrinsics as a K matrix", dict(intrinsics=np.eye(3)), InputError, "from_matrix"),
    ("guidance as a string", dict(guidance="heatmap"), GuidanceError, "guidance"),
    ("rgb float", dict(rgb=np.zeros((*K.shape, 3), np.float32)), InputError, "uint8"),
    ("rgb of another size", dict(rgb=np.zeros((10, 10, 3), np.uint8)), InputError, "shape"),
    ("rgb a list", dict(rgb=[[0, 0, 0]]), InputError, "numpy"),
    ("click outside the image", dict(guidance=Click(pixels=((500, 10),))), GuidanceError, "outside"),
    ("box outside the image", dict(guidance=Box((400, 400, 500, 500))), GuidanceError, "outside"),
    ("mask of another shape", dict(guidance=Mask(np.ones((10, 10), bool))), GuidanceError, "shape"),
]


@pytest.mark.parametrize("detector", ["flexlog", "antipodal"])
@pytest.mark.parametrize("name, changes, error, word", DETECT_CASES, ids=[c[0] for c in DETECT_CASES])
def test_detect_refuses(detector, name, changes, error, word):
    args = dict(depth=table_depth(), intrinsics=K, guidance=Uniform(grid_px=16), X_WC=X_WC, seed=0, rgb=None)
    args.update(changes)
    with pytest.raises(error) as info:
        (flexlog() if detector == "flexlog" else antipodal()).detect(**args)
    assert word.lower() in str(info.value).lower(), str(info.value)


def _nan_weights(path):
    model, _ = load_log(SHIPPED_LOG)
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    return save_log(path, model)


def _truncated(path):
    data = SHIPPED_LOG.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    return path


class _Planted:
    def __reduce__(self):
        return (os.system, ("echo planted > planted.txt",))


def _planted_pickle(path):
    path.write_bytes(pickle.dumps({"format": "flexlog-checkpoint", "state_dict": _Planted()}, protocol=2))
    return path


def _foreign_torch_file(path):
    torch.save({"weights": torch.zeros(3)}, path)
    return path


def _missing_tensor(path):
    model, _ = load_log(SHIPPED_LOG)
    state = model.state_dict()
    state.pop(next(iter(state)))
    from flexlog.checkpoint import LOG_KIND, save_checkpoint

    return save_checkpoint(path, LOG_KIND, model.config.to_dict(), state, {})


def _write(text, suffix=".obj"):
    def make(path):
        path = path.with_suffix(suffix)
        path.write_text(text) if isinstance(text, str) else path.write_bytes(text)
        return path
    return make


def _cube_obj(size):
    import trimesh

    def make(path):
        path = path.with_suffix(".obj")
        trimesh.creation.box([size] * 3).export(path)
        return path
    return make


def _open_surface(path):
    path = path.with_suffix(".obj")
    path.write_text("v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nf 1 2 3\n")
    return path


def _nan_vertex(path):
    path = path.with_suffix(".obj")
    path.write_text("v 0 0 0\nv nan 0 0\nv 0 0.05 0\nv 0 0 0.05\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n")
    return path


# (id, a function of a tmp path that makes the file, the loader, error class, word)
FILE_CASES = [
    ("checkpoint missing", lambda p: p / "none.pt", load_log, CheckpointError, "not found"),
    ("checkpoint truncated", lambda p: _truncated(p / "t.pt"), load_log, CheckpointError, "not a readable"),
    ("checkpoint of random bytes", _write(b"\x00garbage" * 100, ".pt"), load_log, CheckpointError, "not a readable"),
    ("checkpoint a planted pickle", lambda p: _planted_pickle(p / "evil.pt"), load_log, CheckpointError,
     "not a readable"),
    ("checkpoint foreign torch file", lambda p: _foreign_torch_file(p / "f.pt"), load_log, CheckpointError, "marker"),
    ("checkpoint of the other network", lambda p: SHIPPED_HEATMAP, load_log, CheckpointError, "expected"),
    ("heatmap checkpoint given the LoG's", lambda p: SHIPPED_LOG, load_heatmap, CheckpointError, "expected"),
    ("checkpoint with NaN weights", lambda p: _nan_weights(p / "nan.pt"), load_log, CheckpointError, "NaN"),
    ("checkpoint missing a tensor", lambda p: _missing_tensor(p / "m.pt"), load_log, CheckpointError, "missing"),
    ("checkpoint a folder", lambda p: p, load_log, CheckpointError, "not found"),
    ("mesh missing", lambda p: p / "none.obj", load_mesh_object, MeshLoadError, "not found"),
    ("mesh a folder", lambda p: p, load_mesh_object, MeshLoadError, "not a file"),
    ("mesh empty file", _write(""), load_mesh_object, MeshLoadError, "empty"),
    ("mesh unsupported extension", _write("hello", ".txt"), load_mesh_object, MeshLoadError, "unsupported"),
    ("mesh of garbage bytes", _write(b"\x00\xff" * 200, ".stl"), load_mesh_object, MeshLoadError, "stl"),
    ("mesh in millimetres", _cube_obj(60.0), load_mesh_object, MeshLoadError, "millimetres"),
    ("mesh tiny", _cube_obj(0.0005), load_mesh_object, MeshLoadError, "tiny"),
    ("mesh open surface", _open_surface, load_mesh_object, MeshLoadError, "open surface"),
    ("mesh with a NaN vertex", _nan_vertex, load_mesh_object, MeshLoadError, "NaN"),
    ("mesh folder missing", lambda p: p / "nowhere", mesh_files_in, MeshLoadError, "not found"),
    ("mesh folder empty", lambda p: p, mesh_files_in, MeshLoadError, "empty"),
    ("scene file missing", lambda p: p / "scene.yaml", load_scene, ScenarioError, "not found"),
    ("scene file bad YAML", _write("objects: [", ".yaml"), load_scene, ScenarioError, "line"),
    ("scene object off the table", _write("objects: [{name: novel/torus_00, translation: [5, 0, 0.02]}]", ".yaml"),
     load_scene, ScenarioError, "not on the table"),
    ("scene object NaN pose", _write("objects: [{name: novel/torus_00, translation: [.nan, 0, 0.02]}]", ".yaml"),
     load_scene, ScenarioError, "finite"),
    ("scene object bad quaternion", _write("objects: [{name: novel/torus_00, quaternion_wxyz: [2, 0, 0, 0]}]",
                                           ".yaml"), load_scene, ScenarioError, "unit quaternion"),
    ("scene object without a source", _write("objects: [{translation: [0.5, 0, 0.02]}]", ".yaml"), load_scene,
     ScenarioError, "exactly one"),
]


@pytest.mark.parametrize("name, make, loader, error, word", FILE_CASES, ids=[c[0] for c in FILE_CASES])
def test_loaders_refuse(tmp_path, monkeypatch, name, make, loader, error, word):
    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "in"
    folder.mkdir()
    with pytest.raises(error) as info:
        loader(make(folder))
    assert word.lower() in str(info.value).lower(), str(info.value)
    assert not (tmp_path / "planted.txt").exists()


# (id, YAML overrides of the demo scenario, word); each raises ScenarioError.
SCENARIO_CASES = [
    ("YAML syntax error", "camera: {width: [", "line"),
    ("unknown key", "camera: {widht: 640}", "widht"),
    ("wrong type", "objects: {count: eight}", "count"),
    ("camera below the table", "camera: {mount: {position: [0.9, 0, -0.3]}}", "above the table"),
    ("camera in millimetres", "camera: {mount: {position: [980, 0, 620], target: [500, 0, 0]}}", "metres"),
    ("camera looking away", "camera: {mount: {position: [0.98, 0, 0.62], target: [2.0, 0, 0.5]}}", "image"),
    ("camera looking straight down", "camera: {mount: {position: [0.5, 0, 0.8], target: [0.5, 0, 0]}}",
     "vertical"),
    ("clutter beyond the camera's range", "camera: {max_depth: 0.5}", "depth range"),
    ("clutter centre off the table", "clutter: {center: [2.0, 0]}", "off the table"),
    ("clutter centre beyond reach", "clutter: {center: [1.0, 0.6]}", "reach"),
    ("clutter extent off the table", "clutter: {extent: [1.0, 1.0], center: [0.6, 0.4]}", "off the table"),
    ("clutter extent too large", "clutter: {extent: [3.0, 3.0]}", "extent"),
    ("q0 beyond the joint limits", "robot: {q0: [0, -1.9, 4.0, -1.571, -1.571, 0]}", "limits"),
    ("q0 of five joints", "robot: {q0: [0, 0, 0, 0, 0]}", "6 entries"),
    ("negative seed", "seed: -1", "seed"),
    ("time step too long", "plant: {time_step: 0.1}", "time_step"),
    ("camera width", "camera: {width: 8}", "camera.width"),
    ("depth range inverted", "camera: {min_depth: 2.0, max_depth: 1.0}", "min_depth"),
    ("too many objects", "objects: {count: 100}", "count"),
    ("unknown split", "objects: {split: kitchen}", "split"),
    ("mesh density", "objects: {mesh_density: 1.0e+6}", "mesh_density"),
    ("gripper force", "robot: {gripper_force0: 1000}", "gripper_force0"),
    ("NaN friction", "objects: {mesh_friction: .nan}", "mesh_friction"),
    ("drop height", "clutter: {drop_height: 3}", "drop_height"),
]


@pytest.mark.parametrize("name, text, word", SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES])
def test_scenario_refuses(name, text, word):
    with pytest.raises(ScenarioError) as info:
        load_scenario("demo", text=text)
    assert word.lower() in str(info.value).lower(), str(info.value)


def test_scenario_refuses_unknown_name_and_file(tmp_path):
    with pytest.raises(ScenarioError, match="no scenario named 'kitchen'"):
        load_scenario("kitchen")
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(file=tmp_path / "none.yaml")


# (id, keyword arguments of the constructor, error class, word)
CONSTRUCTOR_CASES = [
    ("Intrinsics width 0", lambda: Intrinsics(0, 120, 120.0, 120.0, 79.5, 59.5), ValueError, "width"),
    ("Intrinsics float width", lambda: Intrinsics(160.5, 120, 120.0, 120.0, 79.5, 59.5), ValueError, "integers"),
    ("Intrinsics inf focal", lambda: Intrinsics(160, 120, np.inf, 120.0, 79.5, 59.5), ValueError, "finite"),
    ("Intrinsics NaN centre", lambda: Intrinsics(160, 120, 120.0, 120.0, np.nan, 59.5), ValueError, "finite"),
    ("Intrinsics focal in metres", lambda: Intrinsics(160, 120, 0.0019, 0.0019, 79.5, 59.5), ValueError, "pixels"),
    ("Intrinsics centre outside", lambda: Intrinsics(160, 120, 120.0, 120.0, 800.0, 59.5), ValueError,
     "principal point"),
    ("Uniform grid 0", lambda: Uniform(grid_px=0), GuidanceError, "grid_px"),
    ("Heatmap k -1", lambda: Heatmap(k=-1), GuidanceError, "Heatmap.k"),
    ("Heatmap k 2.5", lambda: Heatmap(k=2.5), GuidanceError, "Heatmap.k"),
    ("Click no pixels", lambda: Click(pixels=()), GuidanceError, "empty"),
    ("Click NaN pixel", lambda: Click(pixels=((np.nan, 1),)), GuidanceError, "finite"),
    ("Box of three", lambda: Box((1, 2, 3)), GuidanceError, "four"),
    ("Box inverted", lambda: Box((50, 50, 10, 10)), GuidanceError, "inverted"),
    ("Mask of strings", lambda: Mask(np.full((4, 4), "a")), GuidanceError, "bool"),
    ("Mask with NaN", lambda: Mask(np.full((4, 4), np.nan)), GuidanceError, "NaN"),
    ("Mask of three dimensions", lambda: Mask(np.ones((4, 4, 3), bool)), GuidanceError, "(H, W)"),
    ("FlexLoG without a model", lambda: FlexLoG("log.pt"), TypeError, "LocalGraspModel"),
    ("FlexLoG config of the wrong type", lambda: FlexLoG(flexlog().model, config={"max_regions": 8}), TypeError,
     "FlexLoGConfig"),
    ("FlexLoGConfig max_regions 0", lambda: FlexLoGConfig(max_regions=0), ValueError, "max_regions"),
    ("FlexLoGConfig NaN nms distance", lambda: FlexLoGConfig(nms_distance=float("nan")), ValueError, "nms_distance"),
    ("FlexLoGConfig workspace of two", lambda: FlexLoGConfig(workspace=[0.0, 1.0]), ValueError, "workspace"),
    ("FlexLoGConfig float batch", lambda: FlexLoGConfig(batch_size=2.5), ValueError, "batch_size"),
    ("AntipodalConfig n_samples", lambda: AntipodalDetector(AntipodalConfig(n_samples=0)), ValueError, "n_samples"),
    ("baseline max_grasps -1", lambda: antipodal().detect(table_depth(), K, max_grasps=-1), InputError,
     "max_grasps"),
    ("block detector of the wrong type", lambda: GraspDetectorSystem(object(), K), TypeError, "GraspDetector"),
    ("block seed -1", lambda: GraspDetectorSystem(antipodal(), K, seed=-1), InputError, "seed"),
    ("block intrinsics as K", lambda: GraspDetectorSystem(antipodal(), np.eye(3)), InputError, "Intrinsics"),
]


@pytest.mark.parametrize("name, make, error, word", CONSTRUCTOR_CASES, ids=[c[0] for c in CONSTRUCTOR_CASES])
def test_constructors_refuse(name, make, error, word):
    with pytest.raises(error) as info:
        make()
    assert word.lower() in str(info.value).lower(), str(info.value)


def _port_values(**changes):
    values = dict(depth=table_depth(), X_WC=RigidTransform(X_WC), guidance=Uniform(grid_px=16))
    values.update(changes)
    return values


# (id, the port values that replace the good ones, error class, word: the port's name)
PORT_CASES = [
    ("depth image of another size", dict(depth=np.full((240, 320), 0.6, np.float32)), DepthError, "depth_image"),
    ("depth image in millimetres", dict(depth=table_depth() * 1000), DepthError, "depth_image"),
    ("camera pose in millimetres", dict(X_WC=RigidTransform([500.0, 0.0, 600.0])), InputError, "X_WC"),
    ("guidance a string", dict(guidance="uniform"), GuidanceError, "guidance"),
    ("guidance a dict", dict(guidance={"k": 48}), GuidanceError, "guidance"),
]


@pytest.mark.parametrize("name, changes, error, word", PORT_CASES, ids=[c[0] for c in PORT_CASES])
def test_detector_block_ports_refuse(name, changes, error, word):
    system = GraspDetectorSystem(antipodal(), K)
    context = system.CreateDefaultContext()
    values = _port_values(**changes)
    H, W = values["depth"].shape
    image = ImageDepth32F(W, H)
    image.mutable_data[:, :, 0] = values["depth"]
    system.GetInputPort("depth_image").FixValue(context, image)
    system.GetInputPort("X_WC").FixValue(context, values["X_WC"])
    system.GetInputPort("guidance").FixValue(context, values["guidance"])
    with pytest.raises(error) as info:
        system.GetOutputPort("detection").Eval(context)
    assert word in str(info.value), str(info.value)


def test_detector_block_says_a_blank_frame_has_no_grasp():
    system = GraspDetectorSystem(antipodal(), K)
    context = system.CreateDefaultContext()
    system.GetInputPort("depth_image").FixValue(context, ImageDepth32F(K.width, K.height))
    system.GetInputPort("X_WC").FixValue(context, RigidTransform(X_WC))
    detection = system.GetOutputPort("detection").Eval(context)
    assert len(detection.grasps) == 0 and "'depth_image' has no valid pixel" in detection.reason


@functools.cache
def _demo_scenario():
    return load_scenario("demo")


def _controller_fails(**changes):
    """Runs the pick controller alone on fixed inputs until its first perception; the error it raises."""
    scenario = _demo_scenario()
    camera = scenario.camera
    k = Intrinsics(camera.width, camera.height, camera.focal_x, camera.focal_y, camera.cx, camera.cy)
    controller = PickAndPlaceController(scenario, k)
    context = controller.CreateDefaultContext()
    depth = changes.get("depth", np.full(k.shape, 0.7, np.float32))
    image = ImageDepth32F(depth.shape[1], depth.shape[0])
    image.mutable_data[:, :, 0] = depth
    values = {"ur5e.state": np.r_[scenario.robot.q0, np.zeros(6)], "gripper.state": [0.085, 0.0],
              "detection": changes.get("detection", Detection(GraspSet.empty("W"))), "depth_image": image,
              "X_WC": changes.get("X_WC", camera.mount.X_WC()), "guidance": changes.get("guidance", Uniform())}
    for name, value in values.items():
        controller.GetInputPort(name).FixValue(context, value)
    Simulator(controller, context).AdvanceTo(2.0)


def _gripper_driver_fails(position, force):
    driver = GripperDriver(period=0.01, width0=0.085)
    context = driver.CreateDefaultContext()
    driver.GetInputPort("position").FixValue(context, [position])
    driver.GetInputPort("force_limit").FixValue(context, [force])
    driver.GetInputPort("state").FixValue(context, [0.08, 0.0])
    driver.GetOutputPort("finger_desired_state").Eval(context)


# (id, a call, error class, word): the other Drake blocks' ports and constructors.
BLOCK_CASES = [
    ("controller detection of the wrong type", lambda: _controller_fails(detection="grasps"), TypeError,
     "'detection'"),
    ("controller camera-frame grasps", lambda: _controller_fails(detection=Detection()), ValueError, "world-frame"),
    ("controller depth of another size", lambda: _controller_fails(depth=np.full((48, 64), 0.7, np.float32)),
     DepthError, "'depth_image'"),
    ("controller depth in millimetres", lambda: _controller_fails(depth=np.full((480, 848), 700.0, np.float32)),
     DepthError, "millimetres"),
    ("controller camera pose in millimetres", lambda: _controller_fails(X_WC=RigidTransform([980.0, 0.0, 620.0])),
     InputError, "'X_WC'"),
    ("controller guidance of the wrong type", lambda: _controller_fails(guidance=42), GuidanceError, "'guidance'"),
    ("controller scenario a name", lambda: PickAndPlaceController("demo", K), TypeError, "Scenario"),
    ("controller period 0", lambda: PickAndPlaceController(_demo_scenario(), K, period=0.0), ValueError, "period"),
    ("gripper force NaN", lambda: _gripper_driver_fails(0.05, float("nan")), ValueError, "force_limit"),
    ("gripper position NaN", lambda: _gripper_driver_fails(float("nan"), 40.0), ValueError, "gripper.position"),
    ("gripper driver period 0", lambda: GripperDriver(0.0, 0.085), ValueError, "period"),
]


@pytest.mark.parametrize("name, call, error, word", BLOCK_CASES, ids=[c[0] for c in BLOCK_CASES])
def test_blocks_refuse(name, call, error, word):
    with pytest.raises(error) as info:
        call()
    assert word.lower() in str(info.value).lower(), str(info.value)


# (id, trials CLI arguments after --out, word of the error on stderr); each exits 2 and writes nothing.
TRIALS_CLI_CASES = [
    ("seed -1", ["--seed", "-1"], "seed"),
    ("scenes 0", ["--scenes", "0"], "scenes"),
    ("objects inverted", ["--objects", "5", "2"], "objects"),
    ("unknown split", ["--split", "kitchen"], "split"),
    ("mesh folder missing", ["--mesh_dir", "/nonexistent/meshes"], "not found"),
    ("workers beyond the cores", ["--workers", "1000"], "cores"),
    ("workers 0", ["--workers", "0"], "workers"),
    ("unknown planner", ["--planner", "Dijkstra"], "planner"),
    ("LoG checkpoint missing", ["--log_checkpoint", "/nonexistent/log.pt"], "not found"),
    ("graspness checkpoint missing", ["--guidance", "graspness", "--graspness_checkpoint", "/nonexistent/g.pt"],
     "not found"),
    ("config file missing", ["--config_file", "/nonexistent/trials.yaml"], "not found"),
    ("config text bad YAML", ["--config_text", "{scenes: ["], "YAML"),
    ("config text unknown key", ["--config_text", "{scnes: 2}"], "scnes"),
    ("config text settings repeated", ["--config_text", "{settings: [click, click]}"], "settings"),
    ("max_attempts -1", ["--config_text", "{max_attempts: -1}"], "max_attempts"),
    ("moved key", ["--config_text", "{planner: RRTConnect}"], "pick.planner.planner"),
    ("station geometry", ["--config_text", "{station: {camera: {mount: {position: [0.9, 0, -0.2]}}}}"],
     "above the table"),
    ("retry_errors without resume", ["--retry_errors"], "resume"),
    ("more objects than the table holds", ["--split", "ycb", "--objects", "22", "22", "--scenes", "1",
                                           "--settings", "cluttered"], "fewer objects"),
]


@pytest.mark.parametrize("name, argv, word", TRIALS_CLI_CASES, ids=[c[0] for c in TRIALS_CLI_CASES])
def test_trials_cli_refuses_before_writing(tmp_path, capsys, name, argv, word):
    out = tmp_path / "run"
    assert trials_main(["--out", str(out), "--no_replay", "--no_progress", *argv]) == 2
    assert word.lower() in capsys.readouterr().err.lower()
    assert not out.exists()


def test_trials_cli_refuses_an_out_that_is_a_file_or_not_a_run(tmp_path, capsys):
    file = tmp_path / "file"
    file.write_text("mine")
    assert trials_main(["--out", str(file), "--no_replay"]) == 2
    assert "is a file" in capsys.readouterr().err and file.read_text() == "mine"
    folder = tmp_path / "photos"
    (folder / "scenes").mkdir(parents=True)
    assert trials_main(["--out", str(folder), "--no_replay", "--overwrite"]) == 2
    assert "run" in capsys.readouterr().err and (folder / "scenes").is_dir()
    assert trials_main(["--out", str(folder), "--resume"]) == 2
    assert "resume" in capsys.readouterr().err.lower()


# (id, station demo CLI arguments after --out_dir, word); each exits 2 and writes nothing.
STATION_CLI_CASES = [
    ("negative seed", ["--config_text", "seed: -1", "--no_meshcat"], "seed"),
    ("unknown scenario", ["--config_name", "kitchen", "--no_meshcat"], "kitchen"),
    ("camera under the table", ["--config_text", "{camera: {mount: {position: [0.9, 0, -0.2]}}}", "--no_meshcat"],
     "above the table"),
    ("Meshcat disabled offline", [], "--no_meshcat"),
]


@pytest.mark.parametrize("name, argv, word", STATION_CLI_CASES, ids=[c[0] for c in STATION_CLI_CASES])
def test_station_cli_refuses_before_writing(tmp_path, capsys, monkeypatch, name, argv, word):
    from station.__main__ import main as station_main

    monkeypatch.setenv("DRAKE_ALLOW_NETWORK", "none")
    out = tmp_path / "demo"
    assert station_main(["--out_dir", str(out), *argv]) == 2
    assert word.lower() in capsys.readouterr().err.lower()
    assert not out.exists()


# (id, detection benchmark CLI arguments after --out, word); each exits 2 and writes nothing.
BENCHMARK_CLI_CASES = [
    ("scenes 0", ["--scenes", "0"], "--scenes"),
    ("objects 0", ["--objects", "0"], "--objects"),
    ("negative seed offset", ["--seed_offset", "-1"], "--seed_offset"),
    ("k regions 0", ["--k_regions", "0"], "--k_regions"),
    ("negative decode depth", ["--decode_depths", "-0.01"], "--decode_depths"),
    ("ablation without a label", ["--ablation", "log.pt"], "LABEL=LOG.pt"),
    ("checkpoint missing", ["--log_checkpoint", "/nonexistent/log.pt"], "not found"),
    ("resume and overwrite", ["--resume", "--overwrite"], "exclude"),
]


@pytest.mark.parametrize("name, argv, word", BENCHMARK_CLI_CASES, ids=[c[0] for c in BENCHMARK_CLI_CASES])
def test_benchmark_cli_refuses_before_writing(tmp_path, capsys, name, argv, word):
    from experiments.benchmark_detection import main as benchmark_main

    out = tmp_path / "bench"
    with pytest.raises(SystemExit) as info:
        benchmark_main(["--out", str(out), *argv])
    assert info.value.code == 2
    assert word.lower() in capsys.readouterr().err.lower()
    assert not out.exists()


def test_torn_record_in_the_middle_is_refused_with_its_line(tmp_path):
    file = tmp_path / "results.jsonl"
    file.write_text('{"type": "scene", "format": 2, "key": "a"}\n{"type": "att\n{"type": "scene"}\n')
    with pytest.raises(RecordsError, match="line 2"):
        read_results(file)


# (id, data CLI arguments after --out, word); each exits 2 and writes nothing.
DATA_CLI_CASES = [
    ("seed -1", ["--seed", "-1"], "seed"),
    ("scenes 0", ["--scenes", "0"], "scenes"),
    ("shard size 0", ["--shard_size", "0"], "shard_size"),
    ("evaluation split", ["--config_text", "{split: ycb}"], "held out"),
    ("unknown key", ["--config_text", "{bogus: 1}"], "bogus"),
    ("bad YAML", ["--config_text", "{scenes: ["], "YAML"),
    ("config file missing", ["--config_file", "/nonexistent/data.yaml"], "not found"),
    ("workers beyond the cores", ["--workers", "1000"], "cores"),
    ("objects 0", ["--objects", "0"], "objects"),
]


@pytest.mark.parametrize("name, argv, word", DATA_CLI_CASES, ids=[c[0] for c in DATA_CLI_CASES])
def test_data_cli_refuses_before_writing(tmp_path, capsys, name, argv, word):
    out = tmp_path / "data"
    with pytest.raises(SystemExit) as info:
        data_main(["--out", str(out), "--no_progress", *argv])
    assert info.value.code == 2
    assert word.lower() in capsys.readouterr().err.lower()
    assert not out.exists()


def test_data_cli_refuses_an_out_that_is_a_file(tmp_path, capsys):
    file = tmp_path / "file"
    file.write_text("mine")
    with pytest.raises(SystemExit) as info:
        data_main(["--out", str(file), "--scenes", "1", "--no_progress"])
    assert info.value.code == 2 and "is a file" in capsys.readouterr().err and file.read_text() == "mine"


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """A folder with one stand-in shard file: the training CLI's checks that come before reading it."""
    folder = tmp_path_factory.mktemp("shards")
    np.savez(folder / "shard_00000.npz", nothing=np.zeros(1))
    return folder


# (id, training CLI arguments (DATA: the stand-in shards), word); each exits 2 and writes nothing.
TRAIN_CLI_CASES = [
    ("data folder missing", ["--data", "/nonexistent/data"], "not found"),
    ("data folder without shards", ["--data", "EMPTY"], "no shard"),
    ("shard missing its arrays", ["--data", "DATA"], "missing arrays"),
    ("epochs 0", ["--data", "DATA", "--config_text", "{log: {epochs: 0}}"], "epochs"),
    ("negative learning rate", ["--data", "DATA", "--config_text", "{log: {lr: -1}}"], "lr"),
    ("unknown key", ["--data", "DATA", "--config_text", "{log: {epoch: 2}}"], "epoch"),
    ("bad YAML", ["--data", "DATA", "--config_text", "{log: ["], "YAML"),
    ("device cuda without a GPU", ["--data", "DATA", "--device", "cuda:7"], "cuda"),
    ("device unknown", ["--data", "DATA", "--device", "tpu"], "device"),
    ("init checkpoint missing", ["--data", "DATA", "--config_text", "{log: {init: /nonexistent.pt}}"], "init"),
]


@pytest.mark.parametrize("name, argv, word", TRAIN_CLI_CASES, ids=[c[0] for c in TRAIN_CLI_CASES])
def test_train_cli_refuses_before_writing(tmp_path, capsys, shards, name, argv, word):
    if name == "device cuda without a GPU" and torch.cuda.device_count() > 7:
        pytest.skip("this machine has 8 GPUs")
    empty = tmp_path / "empty"
    empty.mkdir()
    argv = [str(shards) if a == "DATA" else str(empty) if a == "EMPTY" else a for a in argv]
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as info:
        train_main([*argv, "--out", str(out), "--no_progress"])
    assert info.value.code == 2
    assert word.lower() in capsys.readouterr().err.lower()
    assert not out.exists()


def test_train_refuses_a_planted_training_state(tmp_path, capsys):
    """A training state that is not plain tensors is refused, and never run (the data check comes first, so the
    run folder's state is read only once there are shards to train on)."""
    from flexlog.train import _load_state

    state = tmp_path / "log_state.pt"
    state.write_bytes(pickle.dumps(_Planted(), protocol=2))
    with pytest.raises(ValueError, match="unreadable training state"):
        _load_state(state)
    assert not (tmp_path / "planted.txt").exists() and not os.path.exists("planted.txt")


def test_flexlog_with_nan_weights_says_why_it_has_no_grasp():
    model, _ = load_log(SHIPPED_LOG)
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    detection = FlexLoG(model).detect(table_depth(), K, Uniform(grid_px=16))
    assert len(detection.grasps) == 0 and "not finite" in detection.reason


def test_process_crash_free_cli_on_a_directory_as_config(tmp_path):
    """A folder given where a YAML file goes is an error message, not a traceback (a fresh process: stderr)."""
    result = subprocess.run([sys.executable, "-m", "experiments.trials", "--out", str(tmp_path / "run"),
                             "--config_file", str(tmp_path), "--no_replay"], capture_output=True, text=True,
                            env={**os.environ, "DRAKE_ALLOW_NETWORK": "none"})
    assert result.returncode == 2 and "Traceback" not in result.stderr and "not found" in result.stderr


def test_strict_json_everywhere(tmp_path):
    from experiments.trials.records import strict_json

    text = io.StringIO()
    import json

    json.dump(strict_json({"a": float("nan"), "b": [float("inf"), 1.0]}), text, allow_nan=False)
    assert json.loads(text.getvalue()) == {"a": None, "b": [None, 1.0]}


def test_trials_config_checks_nested_station_geometry():
    with pytest.raises(TrialsConfigError, match="reach"):
        trials_config(text="{station: {clutter: {center: [1.0, 0.6]}}}")
