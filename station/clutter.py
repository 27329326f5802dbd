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

The region and the box are the scenario's (`clutter.center`, `clutter.extent`, `clutter.box_size`), or, when
those are "auto" (`extent: []`, `box_size: 0`), sized to the objects by `clutter_region`: the region holds their
footprints at `PACKING`, bounded by the table the camera sees and the robot's reach; the box holds their bounding
spheres `BOX_LAYERS` deep.
"""

import copy
import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from station.environment import BIN_INNER, REACH, TABLE_CENTRE_XY, TABLE_HALF_XY, X_WBIN, add_environment
from station.object_bodies import add_object
from station.objects import ObjectModel
from station.scenario import AUTO_BOX_SIZE, AUTO_EXTENT, ClutterConfig, Scenario, ScenarioError
from station.scene import Scene, choose_objects, load_scene

MAX_POURS = 4
PUT_BACK_ROUNDS = 2  # objects still outside after the pours are put back by hand at most this often
# The pour tumbles thin scans (a knife: its long axis' inertia 140x below the others) against the pile; the
# plant's explicit gyroscopic terms then pump energy into their spin at 2 ms steps (docs/decisions.md, "Settling
# at 1 ms"). Settling is offline, so it steps at most this long.
SETTLE_TIME_STEP = 0.001
# Objects may roll out of the pour region; those farther than this beyond it are poured again (or put back).
KEEP_MARGIN = 0.12
ARRANGE_GAP = 0.01  # m between footprints of arranged objects
SETTLED_SPEED = 0.02  # m/s: an object moving slower than this counts as at rest
# An auto region is the objects' footprint area over PACKING: the density that rejection sampling of random yaws
# still arranges quickly and reliably (boxes and cylinders), with room to spare in the pour.
PACKING = 0.35
# An auto box holds the objects' bounding spheres (as squares of their diameter) this many layers deep: the fullest
# procedural scenes fit the 0.22 m box, and larger objects get a wider box rather than a tower.
BOX_LAYERS = 3.5
# An auto region keeps this far inside the table's edge and the camera's view of it (whole objects in the image),
# and past the bin's outer wall.
REGION_MARGIN = 0.03
MAX_EXTENT = 1.0  # the largest clutter.extent entry a scenario accepts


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
    scenario = resolve_clutter(scenario, models)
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


def resolve_clutter(scenario: Scenario, models: list[ObjectModel]) -> Scenario:
    """The scenario with its clutter region and box (`clutter_region`) for these objects."""
    return dataclasses.replace(scenario, clutter=clutter_region(scenario, models))


def clutter_region(scenario: Scenario, models: list[ObjectModel]) -> ClutterConfig:
    """`scenario.clutter` with an auto `extent` and `box_size` sized to `models`; given values stay as they are.

    The auto region has the aspect of AUTO_EXTENT and the area of the objects' footprints (seen from above in
    their most natural rest pose) over `PACKING`, at least AUTO_EXTENT's. It must fit around `clutter.center` on
    the table, in the camera's view of it, past the bin and within `REACH` (`region_fits`); when the preferred
    shape does not, the fitting shape of that area closest to it is taken. Raises ClutterError when no region
    fits the objects. The auto box holds their bounding spheres `BOX_LAYERS` deep, at least AUTO_BOX_SIZE, and
    grows at most to 0.5 m and the region's shorter side."""
    c = scenario.clutter
    extent = [float(e) for e in c.extent] if c.extent else _auto_extent(scenario, models)
    box = c.box_size
    if not box:
        need = math.sqrt(sum((2 * m.bounding_radius) ** 2 for m in models) / BOX_LAYERS)
        box = max(AUTO_BOX_SIZE, min(need, 0.5, min(extent)))
    return dataclasses.replace(c, extent=extent, box_size=float(box))


def footprint_area(model: ObjectModel) -> float:
    """Area (m^2) of the object's outline seen from above in its most natural rest pose."""
    return float(ConvexHull(_footprint(model, np.asarray(model.rest_rotations[0]))).volume)


def region_fits(scenario: Scenario):
    """A test `fits(ex, ey)` of a region of extent (ex, ey) around `clutter.center`: on the table, in the camera's
    view of it (both `REGION_MARGIN` inside), past the bin's +x wall (the robot's base is behind it) by that much,
    its corners within `REACH` of the robot's base, and no side over MAX_EXTENT."""
    centre = np.asarray(scenario.clutter.center, float)
    table_lo = np.subtract(TABLE_CENTRE_XY, TABLE_HALF_XY) + REGION_MARGIN
    table_hi = np.add(TABLE_CENTRE_XY, TABLE_HALF_XY) - REGION_MARGIN
    x_min = X_WBIN.translation()[0] + BIN_INNER[0] / 2 + 0.02 + REGION_MARGIN  # 2 cm: the bin's wall
    view = scenario.camera.view_on_table()
    if view is not None:  # the view's edges as half-planes n . p <= offset, n pointing out
        if np.cross(view[1] - view[0], view[2] - view[1]) < 0:
            view = view[::-1]
        edges = np.roll(view, -1, axis=0) - view
        normals = np.column_stack([edges[:, 1], -edges[:, 0]]) / np.linalg.norm(edges, axis=1, keepdims=True)
        offsets = np.sum(normals * view, axis=1) - REGION_MARGIN
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)

    def fits(ex: float, ey: float) -> bool:
        if ex > MAX_EXTENT or ey > MAX_EXTENT:
            return False
        corners = centre + signs * [ex / 2, ey / 2]
        if np.any(corners < table_lo) or np.any(corners > table_hi) or corners[:, 0].min() < x_min:
            return False
        if np.any(np.hypot(corners[:, 0], corners[:, 1]) > REACH):
            return False
        return view is None or bool(np.all(corners @ normals.T <= offsets))

    return fits


def largest_regions(fits, step: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """(widths, heights): for each x extent on a grid of `step`, the largest y extent that `fits` (0: none)."""
    widths = np.arange(0.05, MAX_EXTENT + 1e-9, step)
    heights = np.zeros_like(widths)
    for i, w in enumerate(widths):
        lo, hi = 0.0, MAX_EXTENT
        if not fits(w, 1e-3):
            continue
        for _ in range(30):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if fits(w, mid) else (lo, mid)
        heights[i] = lo
    return widths, heights


def _auto_extent(scenario: Scenario, models: list[ObjectModel]) -> list[float]:
    total = sum(footprint_area(m) for m in models)
    need = total / PACKING
    fits = region_fits(scenario)
    floor = AUTO_EXTENT[0] * AUTO_EXTENT[1]
    if need <= floor and fits(*AUTO_EXTENT):
        return list(AUTO_EXTENT)
    aspect = AUTO_EXTENT[0] / AUTO_EXTENT[1]
    area = max(need, floor)
    ex, ey = math.sqrt(area * aspect), math.sqrt(area / aspect)
    if fits(ex, ey):
        return [ex, ey]
    widths, heights = largest_regions(fits)
    best = int(np.argmax(widths * heights))
    largest = float(widths[best] * heights[best])
    if largest < need:
        c = scenario.clutter.center
        most = int(largest * PACKING / (total / len(models)))
        raise ClutterError(
            f"{len(models)} objects whose footprints total {total:.3f} m^2 need a {need:.2f} m^2 clutter region "
            f"(at {PACKING:.0%} packing), but the largest around ({c[0]:.2f}, {c[1]:.2f}) on the table in the "
            f"camera's view and within the robot's reach is {widths[best]:.2f} x {heights[best]:.2f} m "
            f"({largest:.2f} m^2): use fewer objects (about {most} of this size fit)")
    area = min(area, largest)
    ok = widths * heights >= area
    i = int(np.argmin(np.where(ok, np.abs(np.log(widths ** 2 / area / aspect)), np.inf)))
    return [float(widths[i]), float(area / widths[i])]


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
                       f"{c.extent[1]:.2f} m region; use fewer objects, a larger clutter.extent or auto "
                       "(clutter.extent: [])")


class _Settler:
    """A physics-only plant (table, bin, objects) that drops and settles objects."""

    def __init__(self, models: list[ObjectModel], scenario: Scenario):
        self._scenario = scenario
        builder = DiagramBuilder()
        plant_config = copy.copy(scenario.plant)
        plant_config.time_step = min(plant_config.time_step, SETTLE_TIME_STEP)
        plant, _ = AddMultibodyPlant(plant_config, builder)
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


def scene_for(scenario: Scenario) -> Scene:
    """The scenario's settled scene: loaded from `clutter.scene_file`, or generated and settled."""
    if scenario.clutter.scene_file:
        return load_scene(scenario.clutter.scene_file)
    return generate_scene(scenario)
