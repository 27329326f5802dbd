"""Headless Meshcat: start a server, record a run, save it as a self-contained replay page."""

from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, MeshcatParams, MeshcatVisualizer


def meshcat_allowed() -> bool:
    """Whether Drake may open Meshcat here: DRAKE_ALLOW_NETWORK unset, or listing `meshcat` (Drake's own rule)."""
    import os

    allowed = os.environ.get("DRAKE_ALLOW_NETWORK")
    return allowed is None or "meshcat" in allowed.split(":")


def start_meshcat(port: int | None = None) -> Meshcat:
    """Starts Drake's Meshcat server on localhost (port 7000 or the next free one) and prints its URL."""
    params = MeshcatParams()
    params.host = "localhost"
    if port is not None:
        params.port = port
    meshcat = Meshcat(params)
    frame_work_cell(meshcat)
    print(f"Meshcat is live at {meshcat.web_url()}", flush=True)
    return meshcat


def frame_work_cell(meshcat: Meshcat) -> None:
    """Points Meshcat's camera at the table from the front-right, the robot and the clutter in view."""
    meshcat.SetCameraPose(np.array([1.45, 0.95, 0.85]), np.array([0.3, -0.1, 0.05]))


def save_replay(meshcat: Meshcat, visualizer: MeshcatVisualizer, path: str | Path) -> Path:
    """Publishes the visualizer's recording and writes the page (three.js and the scene inlined) to `path`."""
    visualizer.StopRecording()
    visualizer.PublishRecording()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(meshcat.StaticHtml())
    return path
