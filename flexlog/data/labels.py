"""Scene grasp labels (the FlexLoG paper's regional data, step 2): per-object annotations moved into a rendered view.

`scene_labels(view, object_grasps)` takes the valid annotated grasps of every object in a `RenderedView`, moves them
into the camera frame C with the object's ground-truth pose X_CO, and keeps those that

1. fit the gripper: ``min_width <= width <= max_width``;
2. come from the camera side: the approach x_G has a positive component along the viewing ray from the camera
   centre to the grasp point t, at most ``max_approach_angle_deg`` away from it (``x_G . t/|t| >= cos(angle)``);
3. are observed (our visibility rule): the grasp point t (on the object's surface, GraspNet's convention) projects,
   rounded to the nearest pixel, inside the image onto a pixel whose label is the grasp's own object, and the
   visible surface on that pixel's ray is not behind the point: ``depth_ideal[v, u] <= t_z + visible_tolerance``.
   So the first surface the camera sees along the ray through t belongs to the grasped object and lies in front
   of t or within the tolerance of it;
4. miss the table: no gripper box reaches below the world plane z_W = 0 (moved into C; `collides_with_plane`);
5. miss the full scene: no point of a dense surface sample of every object (its own included, checked again) and of
   the bin meshes (``view.obstacles``), all in C, lies in a finger, the palm or the tail (`check_grasps`,
   min_between=0). The sample (one random point per ``collision_spacing``^2 of area) is doubled by a copy pushed
   ``clearance`` outwards along the face normals, a margin against grazing contacts the sparse sample would miss.

Ground truth (meshes, poses, labels) is used on purpose: these are training labels. The labels carry
GraspSet.score = 1.1 - mu (higher is better: 0.9 at mu = 0.2 down to -0.1 at mu = 1.2) and -0.5 for collision-free
grasps in force closure at no tried mu (raw mu 0), the convention of `ObjectGrasps.to_grasp_set`; object_id is the
object's label value in ``view.label``. meta holds per-label arrays "mu" (the raw smallest mu), "point_index" (into
that object's ObjectGrasps.points), "object_index" (into view.objects) and the list "object_names".
"""

from dataclasses import dataclass

import numpy as np
import trimesh

from flexlog.data.annotate import AnnotationConfig, ObjectGrasps, annotate_object
from flexlog.geometry import invert
from flexlog.grasp import GraspSet
from flexlog.gripper import GripperModel, check_grasps, collides_with_plane


@dataclass
class LabelConfig:
    """Filters of `scene_labels`. Lengths in metres, angles in degrees.

    max_width, min_width: the kept stroke range; max_approach_angle_deg: largest angle between the approach and the
    camera ray to the grasp point; visible_tolerance: how far the visible surface may lie behind the grasp point;
    collision_spacing: spacing of the scene's collision sample; clearance: offset of its outward copy (0 = none);
    tail_length: the gripper's approach tail (0 = fingers and palm, as in the annotation); max_points_per_mesh: cap
    of the sample per mesh; seed: of the sample (labels are deterministic for a given seed).
    """

    max_width: float = 0.085
    min_width: float = 0.0
    max_approach_angle_deg: float = 75.0
    visible_tolerance: float = 0.01
    collision_spacing: float = 0.003
    clearance: float = 0.0015
    tail_length: float = 0.0
    max_points_per_mesh: int = 100_000
    seed: int = 0

    def __post_init__(self):
        if not 0 <= self.min_width <= self.max_width:
            raise ValueError(f"LabelConfig: need 0 <= min_width <= max_width, got {self.min_width}, {self.max_width}")
        if not 0 < self.max_approach_angle_deg <= 90:
            raise ValueError(f"LabelConfig.max_approach_angle_deg must be in (0, 90], got "
                             f"{self.max_approach_angle_deg}")
        if not self.collision_spacing > 0:
            raise ValueError(f"LabelConfig.collision_spacing must be > 0 m, got {self.collision_spacing}")
        if self.visible_tolerance < 0 or self.clearance < 0 or self.tail_length < 0:
            raise ValueError("LabelConfig.visible_tolerance, clearance and tail_length must be >= 0")

    @property
    def gripper(self) -> GripperModel:
        return GripperModel(tail_length=self.tail_length)


def _sample_with_normals(mesh: trimesh.Trimesh, spacing: float, cap: int, rng: np.random.Generator):
    """(n, 3) area-uniform surface points and their face normals, one per spacing^2 of area (at most cap)."""
    count = int(min(max(np.ceil(mesh.area / spacing**2), 1), cap))
    cum = np.cumsum(mesh.area_faces)
    face = np.minimum(np.searchsorted(cum, rng.random(count) * cum[-1], side="right"), len(cum) - 1)
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    tri = mesh.triangles[face]
    p = ((1 - r1)[:, None] * tri[:, 0] + (r1 * (1 - r2))[:, None] * tri[:, 1] + (r1 * r2)[:, None] * tri[:, 2])
    return p, mesh.face_normals[face]


def scene_collision_cloud(view, config: LabelConfig | None = None) -> np.ndarray:
    """(P, 3) camera-frame surface sample of every object in the view and of its obstacles (world-frame meshes),
    plus the outward copy at `config.clearance`. Mesh i draws from the generator seeded with (seed, i)."""
    config = config or LabelConfig()
    X_CW = invert(view.X_WC)
    posed = [(o.mesh, np.asarray(o.X_CO, dtype=np.float64)) for o in view.objects]
    posed += [(mesh, X_CW) for mesh in view.obstacles]
    chunks = []
    for i, (mesh, X) in enumerate(posed):
        p, n = _sample_with_normals(mesh, config.collision_spacing, config.max_points_per_mesh,
                                    np.random.default_rng([config.seed, i]))
        p, n = p @ X[:3, :3].T + X[:3, 3], n @ X[:3, :3].T
        chunks.append(p)
        if config.clearance > 0:
            chunks.append(p + config.clearance * n)
    return np.concatenate(chunks) if chunks else np.zeros((0, 3))


def _observed(grasps: GraspSet, object_label: np.ndarray, view, tolerance: float) -> np.ndarray:
    """(K,) bool: the visibility rule of the module docstring (grasps in C)."""
    t = grasps.t
    h, w = view.label.shape
    K = np.asarray(view.K, dtype=np.float64)
    z = t[:, 2]
    ok = z > 1e-6
    zs = np.where(ok, z, 1.0)
    u = np.rint(K[0, 0] * t[:, 0] / zs + K[0, 2])
    v = np.rint(K[1, 1] * t[:, 1] / zs + K[1, 2])
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ui, vi = np.where(ok, u, 0).astype(np.int64), np.where(ok, v, 0).astype(np.int64)
    depth = np.asarray(view.depth_ideal, dtype=np.float64)[vi, ui]
    ok &= np.asarray(view.label)[vi, ui] == object_label
    ok &= np.isfinite(depth) & (depth > 0) & (depth <= z + tolerance)
    return ok


def scene_labels(view, object_grasps: dict[str, ObjectGrasps], config: LabelConfig | None = None) -> GraspSet:
    """Ground-truth grasp labels of one rendered view in its camera frame "C" (see the module docstring for the
    filters and the score). object_grasps: annotations by object name; objects without one are skipped."""
    config = config or LabelConfig()
    sets, names, labels, obj_index, mus, point_index = [], [], [], [], [], []
    for i, obj in enumerate(view.objects):
        og = object_grasps.get(obj.name)
        if og is None:
            continue
        g = og.to_grasp_set(valid_only=True)
        if len(g) == 0:
            continue
        keep = (g.width <= config.max_width) & (g.width >= config.min_width)
        g, mu, pidx = g.take(np.flatnonzero(keep)), g.meta["mu"][keep], g.meta["point_index"][keep]
        g = g.transformed(np.asarray(obj.X_CO, dtype=np.float64), "C")
        g.object_id[:] = obj.label
        sets.append(g)
        names.append(obj.name)
        labels.append(np.full(len(g), obj.label, dtype=np.int64))
        obj_index.append(np.full(len(g), i, dtype=np.int64))
        mus.append(mu)
        point_index.append(pidx)
    names_all = [o.name for o in view.objects]
    if not sets:
        out = GraspSet.empty("C")
        out.meta = {"mu": np.zeros(0), "point_index": np.zeros(0, np.int64), "object_index": np.zeros(0, np.int64),
                    "object_names": names_all}
        return out
    grasps = GraspSet.concatenate(sets, frame="C")
    label = np.concatenate(labels)
    obj_index, mus, point_index = np.concatenate(obj_index), np.concatenate(mus), np.concatenate(point_index)

    # Cheap filters first: camera side, observed centre, table plane.
    ray = grasps.t / np.maximum(np.linalg.norm(grasps.t, axis=1, keepdims=True), 1e-12)
    keep = np.einsum("kj,kj->k", grasps.approach, ray) >= np.cos(np.deg2rad(config.max_approach_angle_deg))
    keep &= _observed(grasps, label, view, config.visible_tolerance)
    idx = np.flatnonzero(keep)
    X_CW = invert(view.X_WC)
    if len(idx):
        above = ~collides_with_plane(grasps.take(idx), X_CW[:3, 3], X_CW[:3, 2], config.gripper)
        idx = idx[above]
    if len(idx):
        check = check_grasps(scene_collision_cloud(view, config), grasps.take(idx), config.gripper, min_between=0)
        idx = idx[~check.collides]
    out = grasps.take(idx)
    out.meta = {"mu": mus[idx], "point_index": point_index[idx], "object_index": obj_index[idx],
                "object_names": names_all}
    return out


def object_grasps_for(view, config: AnnotationConfig | None = None, cache_dir=None) -> dict[str, ObjectGrasps]:
    """Annotations (`annotate_object`, cached) of the library objects in the view, by name. Names that are not
    library objects (e.g. "user/..." meshes, for which `make_object` raises ValueError) are skipped: annotate those
    with `annotate_mesh` yourself and add them to the dict."""
    from station.objects.library import make_object

    out = {}
    for obj in view.objects:
        if obj.name in out:
            continue
        try:
            model = make_object(obj.name)
        except ValueError:
            continue
        out[obj.name] = annotate_object(model, config, cache_dir=cache_dir)
    return out
