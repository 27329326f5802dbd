"""The D435i-like RGB-D camera: Drake's RgbdSensor rendered by VTK (EGL, headless) plus the stereo noise model.

`camera0.depth_image` is the noisy depth (float32 metres, 0 = no return: too close, too far, holes, stereo
shadow); the ideal rendered depth stays available inside the diagram for tests. RGB, depth and label images share
one set of intrinsics from `CameraSpec` (depth aligned to colour, as `rs2::align` gives on the real camera).
"""

import dataclasses
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from station.depth_noise import DepthNoiseSystem
from station.scenario import CameraSpec

RENDERER_NAME = "station_vtk"


def camera_info(spec: CameraSpec) -> CameraInfo:
    return CameraInfo(width=spec.width, height=spec.height, focal_x=spec.focal_x, focal_y=spec.focal_y,
                      center_x=spec.cx, center_y=spec.cy)


def make_render_cameras(spec: CameraSpec) -> tuple[ColorRenderCamera, DepthRenderCamera]:
    clipping = (0.5 * spec.min_depth, spec.max_depth + 1.0)
    core = RenderCameraCore(RENDERER_NAME, camera_info(spec), ClippingRange(*clipping), RigidTransform())
    color = ColorRenderCamera(core, show_window=False)
    # The ideal depth covers a wider range than the sensor's; the noise model applies the sensor's limits.
    depth = DepthRenderCamera(core, DepthRange(clipping[0] + 1e-4, clipping[1] - 1e-4))
    return color, depth


def add_renderer(scene_graph: SceneGraph) -> None:
    if not scene_graph.HasRenderer(RENDERER_NAME):
        scene_graph.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(RenderEngineVtkParams(backend="EGL")))


@dataclass
class CameraSystems:
    sensor: RgbdSensor
    noise: DepthNoiseSystem


def add_camera(builder: DiagramBuilder, scene_graph: SceneGraph, spec: CameraSpec, seed: int = 0) -> CameraSystems:
    """Adds the sensor (fixed in the world at `spec.mount`) and its depth noise model to `builder`.

    The noise stream is seeded by (`seed`, `spec.noise.seed`): the scenario's seed changes it too."""
    add_renderer(scene_graph)
    color, depth = make_render_cameras(spec)
    sensor = builder.AddNamedSystem(
        f"{spec.name}_sensor",
        RgbdSensor(scene_graph.world_frame_id(), spec.mount.X_WC(), color, depth))
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    # The camera's depth range is the noise model's validity range.
    noise_seed = int(np.random.SeedSequence([seed, spec.noise.seed]).generate_state(1)[0])
    noise_config = dataclasses.replace(spec.noise, min_depth=spec.min_depth, max_depth=spec.max_depth,
                                       seed=noise_seed)
    noise = builder.AddNamedSystem(
        f"{spec.name}_depth_noise", DepthNoiseSystem(spec.width, spec.height, spec.focal_x, noise_config))
    builder.Connect(sensor.depth_image_32F_output_port(), noise.get_input_port(0))
    return CameraSystems(sensor=sensor, noise=noise)
