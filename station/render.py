"""Rendering a settled scene through the station's camera, without simulating: for benchmarks and datasets.

`render_scene(scenario, scene)` builds the station once, holds the robot at its initial configuration, and
returns the noisy depth, RGB and label images together with the ground truth a scorer needs (object meshes,
their poses in the world and camera frames, and the label of each object). Ground truth is for scoring and
training labels only, never for a robot's decisions.
"""

from dataclasses import dataclass, field

import numpy as np
import trimesh

from station import images
from station.scenario import CameraMount, Scenario
from station.scene import Scene
from station.station import BIN_INNER, X_WBIN, make_station_with_parts


@dataclass
class RenderedObject:
    name: str
    label: int  # its value in the label image
    mesh: trimesh.Trimesh  # visual mesh in the object frame O (origin at the centre of mass)
    X_WO: np.ndarray  # (4, 4)
    X_CO: np.ndarray  # (4, 4)
    friction: float


@dataclass
class RenderedView:
    depth: np.ndarray  # (H, W) float32 metres, noisy, 0 = no return
    depth_ideal: np.ndarray  # (H, W) float32 metres, the renderer's exact depth (inf/0 outside the range)
    rgb: np.ndarray  # (H, W, 3) uint8
    label: np.ndarray  # (H, W) int32, body index per pixel
    K: np.ndarray  # (3, 3) intrinsics
    X_WC: np.ndarray  # (4, 4) camera optical frame in the world
    objects: list[RenderedObject] = field(default_factory=list)
    obstacles: list[trimesh.Trimesh] = field(default_factory=list)  # static environment above the table, world

    def visible_objects(self, min_pixels: int = 200) -> list[RenderedObject]:
        counts = {o.label: int(np.count_nonzero(self.label == o.label)) for o in self.objects}
        return [o for o in self.objects if counts[o.label] >= min_pixels]


def bin_meshes() -> list[trimesh.Trimesh]:
    """The drop bin's floor and walls as world-frame boxes (the table top is the plane z = 0)."""
    (ix, iy, h), t = BIN_INNER, 0.01
    parts = [((0, 0, t / 2), (ix + 2 * t, iy + 2 * t, t)),
             ((ix / 2 + t / 2, 0, h / 2), (t, iy + 2 * t, h)), ((-ix / 2 - t / 2, 0, h / 2), (t, iy + 2 * t, h)),
             ((0, iy / 2 + t / 2, h / 2), (ix, t, h)), ((0, -iy / 2 - t / 2, h / 2), (ix, t, h))]
    X_WBin = X_WBIN.GetAsMatrix4()
    meshes = []
    for centre, extents in parts:
        X = X_WBin.copy()
        X[:3, 3] += X_WBin[:3, :3] @ np.asarray(centre)
        meshes.append(trimesh.creation.box(extents=extents, transform=X))
    return meshes


def render_scene(scenario: Scenario, scene: Scene, mounts: list[CameraMount] | None = None,
                 time: float = 0.0) -> list[RenderedView]:
    """One view per camera mount (default: the scenario's camera). The noise is seeded by the scenario's seed
    and `time` (a different time gives a different noise draw)."""
    station, parts = make_station_with_parts(scenario, scene=scene)
    context = station.CreateDefaultContext()
    context.SetTime(time)
    station.GetInputPort("ur5e.position").FixValue(context, scenario.robot.q0)
    station.GetInputPort("gripper.position").FixValue(context, [scenario.robot.gripper_width0])
    station.GetInputPort("gripper.force_limit").FixValue(context, [scenario.robot.gripper_force0])
    cam = scenario.camera.name
    plant_context = parts.plant.GetMyContextFromRoot(context)
    sensor = parts.camera.sensor
    views = []
    for mount in mounts or [scenario.camera.mount]:
        X_WC = mount.X_WC()
        # The sensor's pose in its parent (the world) is a context parameter: move it for each view.
        sensor_context = sensor.GetMyMutableContextFromRoot(context)
        sensor.SetX_PB(sensor_context, X_WC)
        X_WC_m = station.GetOutputPort(f"{cam}.X_WC").Eval(context).GetAsMatrix4()
        objects = []
        for body, model in zip(parts.object_bodies, parts.object_models, strict=True):
            X_WO = parts.plant.EvalBodyPoseInWorld(plant_context, body).GetAsMatrix4()
            objects.append(RenderedObject(model.name, int(body.index()), model.visual_mesh, X_WO,
                                          np.linalg.inv(X_WC_m) @ X_WO, model.friction))
        views.append(RenderedView(
            depth=images.depth_array(station.GetOutputPort(f"{cam}.depth_image").Eval(context)),
            depth_ideal=images.depth_array(sensor.depth_image_32F_output_port().Eval(sensor_context)),
            rgb=images.rgb_array(station.GetOutputPort(f"{cam}.rgb_image").Eval(context)),
            label=images.label_array(station.GetOutputPort(f"{cam}.label_image").Eval(context)),
            K=scenario.camera.intrinsics(), X_WC=X_WC_m, objects=objects, obstacles=bin_meshes()))
    return views
