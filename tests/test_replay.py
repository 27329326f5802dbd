"""The Meshcat replay page renders the scene in a real (headless) browser."""

import shutil
import subprocess

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from station.drive import drive_station
from station.meshcat_tools import save_replay, start_meshcat
from station.scenario import load_scenario
from station.scene import Scene
from station.station import make_station_with_parts

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def screenshot(html_path, png_path, tmp_path, size=(960, 720), tries=2):
    """Opens `html_path` in headless Chromium and writes a screenshot; returns the image (BGR). Headless Chromium
    with a virtual time budget now and then never exits (seen once in a full test run on a loaded 2-core machine;
    the same page rendered in 7 s alone): such a run is killed after 120 s and retried with a fresh profile."""
    for attempt in range(tries):
        cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader",
               "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={tmp_path / f'chromium-profile-{attempt}'}", f"--window-size={size[0]},{size[1]}",
               "--virtual-time-budget=8000", f"--screenshot={png_path}", f"file://{html_path}"]
        try:
            subprocess.run(cmd, check=True, capture_output=True, timeout=120)
            break
        except subprocess.TimeoutExpired:
            if attempt == tries - 1:
                raise
    return cv2.imread(str(png_path))


@pytest.mark.skipif(CHROMIUM is None, reason="Debian package chromium is not installed (make setup installs it)")
def test_replay_html_renders_a_non_blank_scene(tmp_path):
    meshcat = start_meshcat()
    scenario = load_scenario("empty")
    builder = DiagramBuilder()
    station, parts = make_station_with_parts(scenario, meshcat=meshcat, scene=Scene(settled=True))
    builder.AddSystem(station)
    drive_station(builder, station, scenario.robot.q0, 0.085)
    simulator = Simulator(builder.Build())
    parts.visualizer.StartRecording()
    simulator.AdvanceTo(0.2)
    html = save_replay(meshcat, parts.visualizer, tmp_path / "replay.html")
    assert html.stat().st_size > 100_000  # three.js and the scene are inlined
    image = screenshot(html, tmp_path / "replay.png", tmp_path)
    assert image is not None and image.shape[:2] == (720, 960)
    # The wooden table top (diffuse 0.72 0.62 0.50) must be on screen: many warm brown pixels (B < G < R).
    b, g, r = (image[:, :, i].astype(int) for i in range(3))
    table = (r - b > 25) & (r > g) & (g > b)
    assert table.mean() > 0.05, f"only {table.mean():.3f} of the page shows the table"
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 200  # shaded geometry, not a flat page
