"""A settled scene: which objects lie where. Saved as YAML, reloaded to rebuild the same station.

Object sources: a library name (`"novel/torus_02"`) or a user mesh file (`mesh_file` plus its scale, density and
friction). Poses are the objects' body frames O (centre of mass) in the world.
"""

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.math import RigidTransform

from station.objects import ObjectModel, library, user_mesh
from station.scenario import ObjectsConfig, Scenario, ScenarioError


@dataclass
class SceneObject:
    name: str = ""
    mesh_file: str = ""
    mesh_scale: float = 1.0
    mesh_density: float = 500.0
    mesh_friction: float = 0.8
    translation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    quaternion_wxyz: list[float] = field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0])

    def X_WO(self) -> RigidTransform:
        q = np.asarray(self.quaternion_wxyz, float)
        return RigidTransform(Quaternion(q / np.linalg.norm(q)), np.asarray(self.translation, float))

    def with_pose(self, X_WO: RigidTransform) -> "SceneObject":
        q = X_WO.rotation().ToQuaternion()
        return dataclasses.replace(self, translation=[float(v) for v in X_WO.translation()],
                                   quaternion_wxyz=[float(q.w()), float(q.x()), float(q.y()), float(q.z())])

    def load(self) -> ObjectModel:
        if self.mesh_file:
            return user_mesh.load_mesh_object(self.mesh_file, scale=self.mesh_scale, density=self.mesh_density,
                                              friction=self.mesh_friction)
        return library.make_object(self.name)


@dataclass
class Scene:
    """Objects and their poses. `settled` says whether the poses are the result of settling."""

    objects: list[SceneObject] = field(default_factory=list)
    seed: int = 0
    mode: str = ""
    settled: bool = False

    def models(self) -> list[ObjectModel]:
        return [o.load() for o in self.objects]

    def poses(self) -> list[RigidTransform]:
        return [o.X_WO() for o in self.objects]


def save_scene(scene: Scene, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml_dump_typed(scene))
    return path


def load_scene(path: str | Path) -> Scene:
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"scene file not found: {path}")
    try:
        return yaml_load_typed(schema=Scene, filename=str(path))
    except Exception as e:
        raise ScenarioError(f"bad scene file {path}: {e}") from e


def choose_objects(config: ObjectsConfig, seed: int) -> list[SceneObject]:
    """The scene's objects (no poses yet), drawn deterministically from `seed`."""
    rng = np.random.default_rng([seed, 101])
    if config.names:
        for name in config.names:
            library.make_object(name)  # raises a ValueError naming a bad entry
        return [SceneObject(name=n) for n in config.names]
    if config.mesh_dir:
        path = Path(config.mesh_dir).expanduser()
        if path.is_dir():
            files = user_mesh.mesh_files_in(path)
        elif path.is_file():
            files = [path]
        else:
            raise ScenarioError(f"objects.mesh_dir not found: {path}")
        count = len(files) if config.count == 0 else config.count
        picks = sorted(rng.choice(len(files), size=count, replace=count > len(files)))
        return [SceneObject(name=f"user/{files[i].stem}", mesh_file=str(files[i].resolve()),
                            mesh_scale=config.mesh_scale, mesh_density=config.mesh_density,
                            mesh_friction=config.mesh_friction) for i in picks]
    names = library.list_objects(config.split)
    picks = rng.choice(len(names), size=config.count, replace=config.count > len(names))
    return [SceneObject(name=names[i]) for i in picks]


def scene_for(scenario: Scenario) -> Scene:
    """The scenario's settled scene: loaded from `clutter.scene_file`, or generated and settled."""
    if scenario.clutter.scene_file:
        return load_scene(scenario.clutter.scene_file)
    from station.clutter import generate_scene

    return generate_scene(scenario)
