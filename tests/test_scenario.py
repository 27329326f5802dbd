import numpy as np
import pytest

from station.scenario import CameraMount, Scenario, ScenarioError, load_scenario, scenario_names


def test_named_scenarios_load():
    names = scenario_names()
    assert {"demo", "cluttered_novel", "arranged_novel", "empty"} <= set(names)
    for name in names:
        assert isinstance(load_scenario(name), Scenario)
    assert load_scenario("cluttered_novel").objects.split == "novel"
    assert load_scenario("arranged_novel").clutter.mode == "arranged"


def test_overrides_apply_on_top_of_a_named_scenario():
    s = load_scenario("demo", text="seed: 7\nobjects: {count: 3}\ncamera: {width: 640}")
    assert (s.seed, s.objects.count, s.objects.split, s.camera.width) == (7, 3, "seen", 640)


@pytest.mark.parametrize("text, field", [
    ("objects: {split: unseen}", "objects.split"),
    ("objects: {count: -1}", "objects.count"),
    ("clutter: {mode: heap}", "clutter.mode"),
    ("robot: {q0: [0, 0, 0]}", "robot.q0"),
    ("camera: {min_depth: 2.0, max_depth: 1.0}", "min_depth"),
    ("plant: {time_step: 0.0}", "time_step"),
    ("camera: {noise: {baseline: -0.05}}", "baseline"),
    ("robot: {gripper_speed: 0.5}", "robot.gripper_speed"),
])
def test_bad_values_name_the_field(text, field):
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        load_scenario("demo", text=text)


def test_unknown_key_and_unknown_name_are_errors():
    with pytest.raises(ScenarioError, match="objetcs"):
        load_scenario(text="objetcs: {count: 2}")
    with pytest.raises(ScenarioError, match="no scenario named 'nope'"):
        load_scenario("nope")


def test_camera_defaults_are_d435i_like():
    cam = Scenario().camera
    fov_x, fov_y = cam.fov_degrees()
    assert (cam.width, cam.height) == (848, 480)
    assert 85 < fov_x < 92 and 55 < fov_y < 60
    X_WC = cam.mount.X_WC()
    R = X_WC.rotation().matrix()
    # Optical z points at the target; image x is horizontal in the world (no roll).
    z = np.subtract(cam.mount.target, cam.mount.position)
    np.testing.assert_allclose(R[:, 2], z / np.linalg.norm(z), atol=1e-12)
    assert abs(R[2, 0]) < 1e-12 and R[2, 1] < 0  # image y points down in the world


def test_vertical_view_is_rejected():
    with pytest.raises(ScenarioError, match="vertical"):
        CameraMount(position=[0.5, 0, 1.0], target=[0.5, 0, 0])
