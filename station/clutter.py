"""Clutter generation: the paper's "Cluttered" (poured from a shaken box) and "Random Arranged" layouts.

Both settle in a physics-only plant (table, bin and the objects; the robot waits at home out of the way) and are
deterministic for the scenario's seed:

- `cluttered`: the objects start inside a box of `clutter.box_size` held just above the table centre, stacked
  in layers with random orientations (the shaken box), and fall onto the table as the box is lifted away. Objects
  that roll more than `KEEP_MARGIN` beyond the clutter region (or off the table) are poured again on top of the
  pile (up to `MAX_POURS` pours in all); any still out there once everything is at rest are put back by hand
  (`_put_back`), as the person setting up a real trial would.
- `arranged`: each object takes its most natural resting pose (`ObjectModel.rest_rotations[0]`: bottles and mugs
  upright, boxes flat) with a random yaw, placed inside the region by rejection sampling so that the outlines seen
  from above stay `ARRANGE_GAP` apart; one that rolls out all the same is put back by hand too.
"""

import time
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from station.object_bodies import add_object
from station.objects import ObjectModel
from station.scenario import Scenario, ScenarioError
from station.scene import Scene, choose_objects

MAX_POURS = 4
PUT_BACK_ROUNDS = 2  # objects still outside after the pours are put back by hand at most this often
# Objects may roll out of the pour region; those farther than this beyond it are poured again (or put back).
KEEP_MARGIN = 0.12
ARRANGE_GAP = 0.01  # m between footprints of arranged objects
SETTLED_SPEED = 0.02  # m/s: an object moving slower than this counts as at rest


class ClutterError(RuntimeError):
    """The objects could not be laid out (e.g. too many arranged objects for the region)."""


@dataclass
class SettleReport:
    wall_time: float
    sim_time: float
    pours: int
    max_speed: float


def generate_scene(scenario: Scenario, report: list | None = None) -> Scene:
    """Chooses the scenario's objects, lays them out with `clutter.mode` and settles them."""
    objects = choose_objects(scenario.objects, scenario.seed)
    models = [o.load() for o in objects]
    mode = scenario.clutter.mode
    if mode == "none":
        raise ScenarioError("clutter.mode 'none' loads clutter.scene_file; there is nothing to generate")
    rng = np.random.default_rng([scenario.seed, 202])
    start = time.perf_counter()
    if not models:
        return Scene(objects=[], seed=scenario.seed, mode=mode, settled=True)
    if mode == "cluttered":
        poses = _box_poses(models, scenario, rng)
    else:
        poses = _arranged_poses(models, scenario, rng)
    settler = _Settler(models, scenario)
    poses, pours, sim_time = settler.settle(poses, rng, pour_again=(mode == "cluttered"))
    max_speed = settler.max_speed()
    if report is not None:
        report.append(SettleReport(time.perf_counter() - start, sim_time, pours, max_speed))
    return Scene(objects=[o.with_pose(X) for o, X in zip(objects, poses, strict=True)], seed=scenario.seed,
                 mode=mode, settled=True)


def _random_rotation(rng: np.random.Generator) -> RotationMatrix:
    return RotationMatrix(Rotation.random(random_state=rng.integers(2**31)).as_matrix())


def _box_poses(models: list[ObjectModel], scenario: Scenario, rng: np.random.Generator,
               base_z: float | None = None) -> list[RigidTransform]:
    """Objects packed inside the box above the table centre, random orientations, no overlap.

    Each object (in random order) drops, as its bounding sphere, onto the ones already in the box at the lowest
    of several random spots of the box's footprint: a compact heap like a box of objects about to be tipped out.
    """
    c = scenario.clutter
    floor = c.drop_height if base_z is None else base_z
    half = c.box_size / 2.0
    placed: list[tuple[np.ndarray, float]] = []  # sphere centres and radii
    slots: dict[int, RigidTransform] = {}
    for i in rng.permutation(len(models)):
        r = models[i].bounding_radius
        span = max(half - r, 0.0)
        best = None
        for xy in np.asarray(c.center) + rng.uniform(-span, span, size=(12, 2)):
            z = floor + r
            for p, q in placed:
                d2 = float(np.sum((xy - p[:2]) ** 2))
                if d2 < (r + q) ** 2:
                    z = max(z, p[2] + np.sqrt((r + q) ** 2 - d2) + 1e-3)
            if best is None or z < best[2]:
                best = np.array([xy[0], xy[1], z])
        placed.append((best, r))
        slots[i] = RigidTransform(_random_rotation(rng), best)
    return [slots[i] for i in range(len(models))]


def _footprint(model: ObjectModel, R: np.ndarray) -> np.ndarray:
    """(n, 2) convex outline (counter-clockwise) of the object seen from above when rotated by R."""
    xy = (model.visual_mesh.vertices @ R.T)[:, :2]
    return xy[ConvexHull(xy).vertices]


def _separated(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """Whether convex polygons a and b are at least `gap` apart along some edge normal (separating axes)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.column_stack([edges[:, 1], -edges[:, 0]])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(0) + gap < pb.min(0)) | (pb.max(0) + gap < pa.min(0))):
            return True
    return False


def _region_bounds(clutter) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): the xy corners of the clutter region."""
    half = np.asarray(clutter.extent) / 2.0
    return np.asarray(clutter.center) - half, np.asarray(clutter.center) + half


def _free_rest_pose(model: ObjectModel, outlines: list[np.ndarray], lo: np.ndarray, hi: np.ndarray,
                    rng: np.random.Generator, tries: int = 300) -> RigidTransform | None:
    """A pose of `model` in its most natural rest pose with a random yaw, its outline seen from above inside [lo,
    hi] (xy) and `ARRANGE_GAP` from every outline in `outlines` (to which its own is added), or None when `tries`
    random spots all fail."""
    for _ in range(tries):
        R = RotationMatrix.MakeZRotation(rng.uniform(-np.pi, np.pi)) @ RotationMatrix(model.rest_rotations[0])
        outline = _footprint(model, R.matrix())
        span_lo, span_hi = lo - outline.min(0), hi - outline.max(0)
        if np.any(span_lo > span_hi):
            continue
        xy = rng.uniform(span_lo, span_hi)
        moved = outline + xy
        if all(_separated(moved, other, ARRANGE_GAP) for other in outlines):
            outlines.append(moved)
            return RigidTransform(R, [xy[0], xy[1], model.rest_height(R.matrix()) + 0.002])
    return None


def _arranged_poses(models: list[ObjectModel], scenario: Scenario, rng: np.random.Generator,
                    attempts: int = 20) -> list[RigidTransform]:
    """Rest poses with random yaw at random spots, outlines `ARRANGE_GAP` apart; retried in a new random order
    `attempts` times before giving up."""
    c = scenario.clutter
    lo, hi = _region_bounds(c)
    for _ in range(attempts):
        placed: dict[int, RigidTransform] = {}
        outlines: list[np.ndarray] = []
        for i in rng.permutation(len(models)):
            X = _free_rest_pose(models[i], outlines, lo, hi, rng)
            if X is None:
                break
            placed[i] = X
        if len(placed) == len(models):
            return [placed[i] for i in range(len(models))]
    raise ClutterError(f"cannot arrange {len(models)} objects without overlap in a {c.extent[0]:.2f} x "
                       f"{c.extent[1]:.2f} m region; use fewer objects or a larger clutter.extent")


class _Settler:
    """A physics-only plant (table, bin, objects) that drops and settles objects."""

    def __init__(self, models: list[ObjectModel], scenario: Scenario):
        from station.station import add_environment

        self._scenario = scenario
        builder = DiagramBuilder()
        plant, _ = AddMultibodyPlant(scenario.plant, builder)
        add_environment(plant)
        self._bodies = [add_object(plant, m, i) for i, m in enumerate(models)]
        plant.Finalize()
        self._plant = plant
        self._models = models
        self._diagram = builder.Build()
        self._simulator = Simulator(self._diagram)
        self._context = self._simulator.get_mutable_context()
        self._plant_context = plant.GetMyMutableContextFromRoot(self._context)

    def _poses(self) -> list[RigidTransform]:
        return [self._plant.EvalBodyPoseInWorld(self._plant_context, b) for b in self._bodies]

    def max_speed(self) -> float:
        speeds = [np.linalg.norm(self._plant.EvalBodySpatialVelocityInWorld(self._plant_context, b)
                                 .translational()) for b in self._bodies]
        return float(max(speeds, default=0.0))

    def _outside(self, poses: list[RigidTransform]) -> list[int]:
        c = self._scenario.clutter
        half = np.asarray(c.extent) / 2.0 + KEEP_MARGIN
        return [i for i, X in enumerate(poses)
                if np.any(np.abs(X.translation()[:2] - np.asarray(c.center)) > half) or X.translation()[2] < 0]

    def settle(self, poses: list[RigidTransform], rng: np.random.Generator, pour_again: bool,
               ) -> tuple[list[RigidTransform], int, float]:
        for body, X in zip(self._bodies, poses, strict=True):
            self._plant.SetFreeBodyPose(self._plant_context, body, X)
            self._plant.SetFreeBodySpatialVelocity(self._plant_context, body, _zero_velocity())
        duration = self._scenario.clutter.settle_time
        self._simulator.AdvanceTo(self._context.get_time() + duration)
        pours = 1
        while pour_again and pours < MAX_POURS:
            current = self._poses()
            outside = self._outside(current)
            if not outside:
                break
            top = max(X.translation()[2] for X in current) + 0.02
            again = _box_poses([self._models[i] for i in outside], self._scenario, rng, base_z=top)
            for i, X in zip(outside, again, strict=True):
                self._plant.SetFreeBodyPose(self._plant_context, self._bodies[i], X)
                self._plant.SetFreeBodySpatialVelocity(self._plant_context, self._bodies[i], _zero_velocity())
            self._simulator.AdvanceTo(self._context.get_time() + duration)
            pours += 1
        self._come_to_rest(duration)
        for _ in range(PUT_BACK_ROUNDS):
            if not self._put_back(rng):
                break
            self._simulator.AdvanceTo(self._context.get_time() + duration)
            self._come_to_rest(duration)
        return self._poses(), pours, self._context.get_time()

    def _come_to_rest(self, duration: float) -> None:
        """Lets anything still rolling come to rest, for up to `duration` more."""
        deadline = self._context.get_time() + duration
        while self.max_speed() > SETTLED_SPEED and self._context.get_time() < deadline:
            self._simulator.AdvanceTo(self._context.get_time() + 0.1)

    def _put_back(self, rng: np.random.Generator) -> bool:
        """Puts the objects lying more than `KEEP_MARGIN` beyond the clutter region back by hand, each in its
        most natural rest pose at a free spot of the region (clear of the others' outlines seen from above; on top
        of the pile when there is none). Returns whether any was out there. In 18 trial scenes of 7-9 `novel`
        objects (seed 0) 2 had one left after the pours: a dumbbell rolled to x = 0.91, beyond the camera's view,
        and a pill to 0.84."""
        poses = self._poses()
        outside = self._outside(poses)
        if not outside:
            return False
        lo, hi = _region_bounds(self._scenario.clutter)
        outlines = [_footprint(m, X.rotation().matrix()) + X.translation()[:2]
                    for i, (m, X) in enumerate(zip(self._models, poses, strict=True)) if i not in outside]
        top = max(X.translation()[2] for X in poses) + 0.02
        for i in outside:
            X = _free_rest_pose(self._models[i], outlines, lo, hi, rng)
            if X is None:
                X = _box_poses([self._models[i]], self._scenario, rng, base_z=top)[0]
            self._plant.SetFreeBodyPose(self._plant_context, self._bodies[i], X)
            self._plant.SetFreeBodySpatialVelocity(self._plant_context, self._bodies[i], _zero_velocity())
        return True


def _zero_velocity():
    from pydrake.multibody.math import SpatialVelocity

    return SpatialVelocity(np.zeros(3), np.zeros(3))
