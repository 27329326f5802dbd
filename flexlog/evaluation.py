"""GraspNet-1Billion AP (and TOAP) on our own scenes, with known object meshes and poses, as graspnetAPI computes it.

Plain data in, numbers out: `SceneObjects` holds object meshes (each in its own frame O) with their poses X_FO in
one frame F (the grasps' frame; GraspNet's is the camera frame "C"), a table (a box whose top face is the plane z = 0
of its frame T) and optional extra obstacle meshes. `evaluate_scene` follows graspnetAPI 1.2.11's `eval_grasp`
step by step (docs/metric.md has the convention and the check against graspnetAPI's own results):

1. widths are clipped to [0, max_width] (0.10 m), then `flexlog.grasp.nms` (0.03 m, 30 deg);
2. model points: per object, 20,000 area-uniform surface samples (open3d, seed 0) voxel-downsampled at 8 mm
   (`graspnet_object`); each grasp is assigned to the object owning the posed model point nearest to its t;
3. per object its grasps are sorted by score and the first 10 kept; the score of the 50th best of those (or of the
   last, when fewer) is a threshold, and per object the kept grasps at or above it are evaluated;
4. collision and empty tests in the grasp frame G against the scene points (all posed model points, obstacle points
   sampled the same way, and the table's 8 mm grid of points), cropped to the object's model-point bounding box
   grown by 5 cm. With w = width, d = depth: a finger is -0.02 < x < d, |z| < 0.01, w/2 < |y| < w/2 + 0.01; the
   palm is -0.03 < x < -0.02, |y| < w/2 + 0.01, |z| < 0.01; the closing region is -0.02 < x < d, |y| <= w/2,
   |z| < 0.01. Collided: a point in a finger or the palm. Empty: fewer than 10 points in the closing region. Either
   scores -1;
5. otherwise force closure on the object's SDF with the jaws closing through t + d x (the fingertips), dex-net's
   test (`flexlog.force_closure`): the score is the smallest mu of (0.2, ..., 1.2) that holds, -1 if 1.2 fails;
6. the evaluated grasps are sorted by score; for each mu and k = 1..50, precision@k = #(top k with
   0 < score <= mu) / k (divided by k even when fewer than k grasps exist); AP = the mean over k and mu, AP_mu the
   mean over k at one mu.

TOAP (`toap`, `evaluate_target`) keeps the grasps whose t lies on the target object (nearest to it, and inside its
mesh or within 1 cm of its surface), NMS, the top 10, judges them as above and averages precision@k over k = 1..10.

`evaluate_physical` is a second, stricter-geometry variant beside the headline: the same selection, but the jaws'
contacts come from exact ray casts on the mesh through t + d x, collisions from a dense surface cloud (2 mm) and an
exact table plane, and "empty" counts object points only. It resolves thin walls (a bowl's rim) that a 2 mm SDF
misses. It is reported as "physical AP", never instead of GraspNet AP.

All numbers are fractions in [0, 1] (GraspNet reports them x 100). Everything is deterministic for the seed.
"""

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from flexlog.force_closure import SdfGrid, close_jaws, cone_angles, graspnet_quality
from flexlog.grasp import DEFAULT_HEIGHT, MAX_WIDTH, GraspSet, nms
from flexlog.gripper import GripperModel, check_grasps, collides_with_plane

MUS = (0.2, 0.4, 0.6, 0.8, 1.0, 1.2)  # friction coefficients of GraspNet's AP
GRASPNET_EMPTY_POINTS = 10  # graspnetAPI: fewer scene points between the fingers = empty ...
GRASPNET_VOXEL = 0.008  # ... counted on model points voxel-downsampled at 8 mm
TABLE_SIZE = (1.4, 1.6, 0.05)  # m, the station's table (and the default table box)
# graspnetAPI's gripper boxes: fingers and palm of its numbers, no tail; its test ignores the row's height (0.02 m).
GRASPNET_GRIPPER = GripperModel(tail_length=0.0)


class EvaluationError(ValueError):
    """A scene or grasp set cannot be evaluated (frames differ, bad mesh or pose, unknown target)."""


@dataclass
class EvalConfig:
    """Settings of the metric (defaults: GraspNet-1Billion's). Lengths in metres, angles in degrees.

    The `physical_*` fields, `spacing`, `max_points_per_object`, `min_between` and `gripper` set only
    `evaluate_physical`."""

    nms_distance: float = 0.03
    nms_angle_deg: float = 30.0
    per_object: int = 10  # grasps kept per object
    top_k: int = 50  # grasps kept in all; precision@k for k = 1..top_k
    mus: list[float] = field(default_factory=lambda: list(MUS))
    max_width: float = MAX_WIDTH
    model_samples: int = 20_000  # surface samples per object before the voxel downsampling
    voxel: float = GRASPNET_VOXEL  # model-point voxel size
    table_grid: float = GRASPNET_VOXEL  # spacing of the table's points
    crop_margin: float = 0.05  # scene points within the object's model-point box grown by this count
    empty_points: int = GRASPNET_EMPTY_POINTS
    seed: int = 0
    spacing: float = 0.002  # physical variant: one cloud sample per spacing^2 of surface
    max_points_per_object: int = 100_000  # physical variant: above it an object's cloud gets sparser
    min_between: int | None = None  # physical variant: None = 10 * (0.008 / spacing)^2 object points
    gripper: GripperModel = field(default_factory=lambda: GripperModel(tail_length=0.0))
    toap_top_k: int = 10
    toap_radius: float = 0.01  # a TOAP grasp's centre lies within this of the target's surface

    def __post_init__(self):
        positive = ("nms_distance", "nms_angle_deg", "max_width", "spacing", "toap_radius", "voxel", "table_grid")
        for name in positive:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"EvalConfig.{name} must be > 0, got {value}")
        for name in ("per_object", "top_k", "max_points_per_object", "toap_top_k", "model_samples"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"EvalConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.mus or any(not (np.isfinite(m) and m > 0) for m in self.mus):
            raise ValueError(f"EvalConfig.mus must be a non-empty list of friction coefficients > 0, got {self.mus}")
        self.mus = sorted(float(m) for m in self.mus)
        if self.min_between is not None and self.min_between < 0:
            raise ValueError(f"EvalConfig.min_between must be >= 0 or None, got {self.min_between}")
        if not (np.isfinite(self.crop_margin) and self.crop_margin >= 0) or self.empty_points < 0:
            raise ValueError(f"EvalConfig.crop_margin and empty_points must be >= 0, got {self.crop_margin}, "
                             f"{self.empty_points}")

    @property
    def empty_threshold(self) -> int:
        """Physical variant: object points needed between the fingers for a grasp not to be empty."""
        if self.min_between is not None:
            return int(self.min_between)
        return int(round(GRASPNET_EMPTY_POINTS * (GRASPNET_VOXEL / self.spacing) ** 2))


def _plane_frame(point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """X_FT of a table top: origin `point`, z = `normal`, x = F's x axis (else y) projected onto the plane."""
    z = normal / np.linalg.norm(normal)
    x = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = x - z * (x @ z)
    x /= np.linalg.norm(x)
    X = np.eye(4)
    X[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    X[:3, 3] = point
    return X


@dataclass
class SceneObjects:
    """The ground truth of one scene, in frame `frame` (that of the grasps to score).

    meshes: M trimesh.Trimesh, each in its object frame O; poses: (M, 4, 4) X_FO; object_ids: (M,) int (default
    0..M-1). The table is a box of `table_size` (lx, ly, lz) whose top face is centred at the origin of the frame T
    given by `table_pose` (X_FT, z up); without it, the table top is the plane through `table_point` with upward
    normal `table_normal` (its centre at `table_point`), and with neither it is the world's z = 0 plane, which needs
    frame "W" (give the table for any other frame, or use_table=False). obstacles: extra meshes already in F (a
    bin) that only count for collision.
    """

    meshes: list
    poses: np.ndarray
    object_ids: np.ndarray | None = None
    frame: str = "W"
    table_point: np.ndarray | None = None
    table_normal: np.ndarray | None = None
    use_table: bool = True
    obstacles: list = field(default_factory=list)
    table_pose: np.ndarray | None = None
    table_size: tuple = TABLE_SIZE

    def __post_init__(self):
        self.meshes = list(self.meshes)
        m = len(self.meshes)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4) if m else np.zeros((0, 4, 4))
        if len(self.poses) != m:
            raise EvaluationError(f"SceneObjects: {m} meshes but {len(self.poses)} poses")
        if not np.all(np.isfinite(self.poses)):
            raise EvaluationError("SceneObjects: poses must be finite")
        self.object_ids = np.arange(m) if self.object_ids is None else np.asarray(self.object_ids, np.int64)
        if self.object_ids.shape != (m,) or len(set(self.object_ids.tolist())) != m:
            raise EvaluationError(f"SceneObjects: need {m} distinct object ids, got {self.object_ids}")
        for i, mesh in enumerate([*self.meshes, *self.obstacles]):
            if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
                raise EvaluationError(f"SceneObjects: mesh {i} is not a trimesh.Trimesh with faces")
        self.table_size = tuple(float(v) for v in self.table_size)
        if len(self.table_size) != 3 or not all(np.isfinite(v) and v > 0 for v in self.table_size):
            raise EvaluationError(f"SceneObjects: table_size must be 3 lengths > 0, got {self.table_size}")
        if not self.use_table:
            return
        if self.table_pose is not None:
            self.table_pose = np.asarray(self.table_pose, dtype=np.float64).reshape(4, 4)
            if not np.all(np.isfinite(self.table_pose)):
                raise EvaluationError("SceneObjects: table_pose must be finite")
            self.table_point, self.table_normal = self.table_pose[:3, 3].copy(), self.table_pose[:3, 2].copy()
            return
        if self.table_point is None and self.table_normal is None:
            if self.frame != "W":
                raise EvaluationError(f"SceneObjects in frame {self.frame!r}: give table_pose (or table_point and "
                                      "table_normal) in that frame (the default z = 0 plane is the world's), "
                                      "or use_table=False")
            self.table_point, self.table_normal = np.zeros(3), np.array([0.0, 0.0, 1.0])
        self.table_point = np.asarray(self.table_point, dtype=np.float64).reshape(3)
        normal = np.asarray(self.table_normal, dtype=np.float64).reshape(3)
        if not np.linalg.norm(normal) > 0:
            raise EvaluationError("SceneObjects: table_normal must be non-zero")
        self.table_normal = normal / np.linalg.norm(normal)
        self.table_pose = _plane_frame(self.table_point, self.table_normal)

    def transformed(self, X_AF: np.ndarray, frame: str) -> "SceneObjects":
        """The same scene expressed in frame A, given X_AF (4x4) the pose of the current frame F in A."""
        X_AF = np.asarray(X_AF, dtype=np.float64)
        table = dict(table_pose=X_AF @ self.table_pose) if self.use_table else {}
        obstacles = [mesh.copy().apply_transform(X_AF) for mesh in self.obstacles]
        return SceneObjects(self.meshes, X_AF @ self.poses, self.object_ids.copy(), frame, use_table=self.use_table,
                            obstacles=obstacles, table_size=self.table_size, **table)

    def table_points(self, grid: float = GRASPNET_VOXEL) -> np.ndarray:
        """(N, 3) graspnetAPI's table points in F: a regular grid over the table box, int(l / grid) points from 0 to
        l along each side l (so the spacing is a little over `grid`)."""
        if not self.use_table:
            return np.zeros((0, 3))
        lx, ly, lz = self.table_size
        axes = [np.linspace(0.0, length, int(length / grid)) for length in (lx, ly, lz)]
        x, y, z = np.meshgrid(*axes, indexing="xy")
        p_T = np.stack([x - lx / 2, y - ly / 2, z - lz], axis=-1).reshape(-1, 3)
        return p_T @ self.table_pose[:3, :3].T + self.table_pose[:3, 3]


@dataclass
class ScenePoints:
    """Surface samples of a scene in its frame F (the physical variant and TOAP's on-target test): points (P, 3) of
    the objects, object_index (P,) (index into SceneObjects.meshes), obstacle_points (Q, 3), and the nominal
    spacing (m) they were drawn at."""

    points: np.ndarray
    object_index: np.ndarray
    obstacle_points: np.ndarray
    spacing: float


@dataclass
class SceneResult:
    """Metric of one scene. precision: (len(mus), top_k) precision@k; ap_mu: {mu: mean over k}; ap: mean of all.
    kept: the M evaluated grasps in ranked order (descending predicted score; object_id = the assigned object's
    id); quality (M,): the smallest mu that holds, -1 collided, empty or no force closure at the largest mu;
    object_of_grasp (M,) the assigned object ids; collided, empty (M,) bool; input_index (M,) each kept grasp's
    index in the grasps given."""

    ap: float
    ap_mu: dict[float, float]
    precision: np.ndarray
    quality: np.ndarray
    kept: GraspSet
    object_of_grasp: np.ndarray
    collided: np.ndarray
    empty: np.ndarray
    input_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


# ----------------------------------------------------------------------------------------------------------------
# graspnetAPI's object models: model points and the SDF.


@dataclass
class GraspNetObject:
    """What graspnetAPI knows of one object, in its frame O: points (P, 3) its model points, sdf its SdfGrid."""

    points: np.ndarray
    sdf: SdfGrid


def model_points(mesh: trimesh.Trimesh, samples: int = 20_000, voxel: float = GRASPNET_VOXEL,
                 seed: int = 0) -> np.ndarray:
    """(P, 3) graspnetAPI's model points of a mesh (its frame): `samples` area-uniform surface points (open3d,
    seeded) averaged per `voxel`-sized cell (open3d's voxel downsampling)."""
    import open3d as o3d

    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(mesh.vertices, dtype=np.float64)),
                                       o3d.utility.Vector3iVector(np.array(mesh.faces, dtype=np.int32)))
    o3d.utility.random.seed(seed)
    cloud = legacy.sample_points_uniformly(samples)
    return np.asarray(cloud.voxel_down_sample(voxel).points)


_OBJECT_CACHE: "OrderedDict[tuple, GraspNetObject]" = OrderedDict()
_OBJECT_CACHE_SIZE = 128


def graspnet_object(mesh: trimesh.Trimesh, config: EvalConfig | None = None) -> GraspNetObject:
    """The model points and SDF of a mesh, cached per mesh content and settings (a scene's meshes are judged by
    every detector)."""
    config = config or EvalConfig()
    vertices, faces = np.ascontiguousarray(mesh.vertices, np.float64), np.ascontiguousarray(mesh.faces, np.int64)
    key = (hashlib.sha1(vertices.tobytes() + faces.tobytes()).hexdigest(), config.model_samples, config.voxel,
           config.seed)
    if key in _OBJECT_CACHE:
        _OBJECT_CACHE.move_to_end(key)
        return _OBJECT_CACHE[key]
    obj = GraspNetObject(model_points(mesh, config.model_samples, config.voxel, config.seed),
                         SdfGrid.from_mesh(vertices, faces, seed=config.seed))
    _OBJECT_CACHE[key] = obj
    while len(_OBJECT_CACHE) > _OBJECT_CACHE_SIZE:
        _OBJECT_CACHE.popitem(last=False)
    return obj


# ----------------------------------------------------------------------------------------------------------------
# Scene cloud.


def _sample_surface(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) area-uniform random points on the mesh's faces."""
    areas = mesh.area_faces
    cum = np.cumsum(areas)
    face = np.minimum(np.searchsorted(cum, rng.random(count) * cum[-1], side="right"), len(areas) - 1)
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    tri = mesh.triangles[face]
    return ((1 - r1)[:, None] * tri[:, 0] + (r1 * (1 - r2))[:, None] * tri[:, 1]
            + (r1 * r2)[:, None] * tri[:, 2])


def _sample_count(mesh: trimesh.Trimesh, spacing: float, cap: int) -> int:
    return int(min(max(np.ceil(mesh.area / spacing**2), 1), cap))


def scene_point_cloud(scene: SceneObjects, spacing: float = 0.002, seed: int = 0,
                      max_points_per_object: int = 100_000) -> ScenePoints:
    """Surface points of every object (posed into F) and obstacle, one random sample per spacing^2 of area (at most
    `max_points_per_object` each); object i draws from the generator seeded with (seed, i), so adding an object
    leaves the others' samples unchanged."""
    chunks, index = [], []
    for i, (mesh, X_FO) in enumerate(zip(scene.meshes, scene.poses, strict=True)):
        rng = np.random.default_rng([seed, i])
        p_O = _sample_surface(mesh, _sample_count(mesh, spacing, max_points_per_object), rng)
        chunks.append(p_O @ X_FO[:3, :3].T + X_FO[:3, 3])
        index.append(np.full(len(p_O), i, dtype=np.int64))
    obstacles = [_sample_surface(mesh, _sample_count(mesh, spacing, max_points_per_object),
                                 np.random.default_rng([seed, len(scene.meshes) + j]))
                 for j, mesh in enumerate(scene.obstacles)]
    return ScenePoints(np.concatenate(chunks) if chunks else np.zeros((0, 3)),
                       np.concatenate(index) if index else np.zeros(0, dtype=np.int64),
                       np.concatenate(obstacles) if obstacles else np.zeros((0, 3)), spacing)


# ----------------------------------------------------------------------------------------------------------------
# Force closure.


def antipodal_min_mu(p1, n1, p2, n2, mus=MUS, oriented: bool = False):
    """Smallest friction coefficient in `mus` at which two contacts are in force closure, 0.0 where none is.

    p1, p2: (..., 3) contact points; n1, n2: (..., 3) surface normals there (outward when `oriented`). The test is
    graspnetAPI's (dex-net's) antipodal one: the line between the contacts must make an angle < atan(mu) with both
    normals. With `oriented` False the normals' signs are ignored (|cos|, as dex-net); with True, n1 must point
    away from p2 and n2 away from p1. Coincident contacts or zero normals give 0. Returns a float for single
    contacts, an array of shape (...) otherwise.
    """
    p1, n1, p2, n2 = (np.asarray(a, dtype=np.float64) for a in (p1, n1, p2, n2))
    line = p1 - p2
    length = np.linalg.norm(line, axis=-1)
    len1, len2 = np.linalg.norm(n1, axis=-1), np.linalg.norm(n2, axis=-1)
    ok = (length > 1e-9) & (len1 > 0) & (len2 > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos1 = np.einsum("...i,...i->...", line, n1) / (length * len1)
        cos2 = -np.einsum("...i,...i->...", line, n2) / (length * len2)
        if not oriented:
            cos1, cos2 = np.abs(cos1), np.abs(cos2)
        angle = np.arccos(np.clip(np.minimum(cos1, cos2), -1.0, 1.0))
    mus = np.sort(np.asarray(mus, dtype=np.float64))
    holds = (angle[..., None] < np.arctan(mus)) & ok[..., None]
    result = np.where(holds.any(axis=-1), mus[np.argmax(holds, axis=-1)], 0.0)
    return float(result) if result.ndim == 0 else result


def _intersections(origins: np.ndarray, dirs: np.ndarray, triangles: np.ndarray, block: int = 1 << 19):
    """Rays o + s dir against triangles (F, 3, 3), Moller-Trumbore, vectorised over blocks of faces: yields
    (face slice, s (n, f), hit (n, f) bool) with hit = the line meets the triangle (any s, edges included)."""
    n = len(origins)
    v0 = triangles[:, 0]
    e1, e2 = triangles[:, 1] - v0, triangles[:, 2] - v0
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    step = max(block // max(n, 1), 1)
    tol = 1e-9
    for f0 in range(0, len(triangles), step):
        sl = slice(f0, f0 + step)
        pvec = np.cross(dirs[:, None, :], e2[None, sl])  # (n, f, 3)
        det = np.einsum("fi,nfi->nf", e1[sl], pvec)
        hit = np.abs(det) > 1e-12 * scale[None, sl]
        inv = np.where(hit, 1.0 / np.where(hit, det, 1.0), 0.0)
        tvec = origins[:, None, :] - v0[None, sl]
        u = np.einsum("nfi,nfi->nf", tvec, pvec) * inv
        qvec = np.cross(tvec, e1[None, sl])
        v = np.einsum("ni,nfi->nf", dirs, qvec) * inv
        s = np.einsum("fi,nfi->nf", e2[sl], qvec) * inv
        hit &= (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol)
        yield sl, s, hit


def _first_hits(origins: np.ndarray, dirs: np.ndarray, lengths: np.ndarray, triangles: np.ndarray,
                normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First intersection of each ray segment o + s dir (0 <= s <= length, dir unit) with triangles (F, 3, 3) of
    face normals (F, 3). Where several faces are hit at the same s (a ray through a shared edge), a face turned
    toward the ray wins. Returns (s (n,), face (n,) int, -1 where none)."""
    n = len(origins)
    best_key, best_s, best_face = np.full(n, np.inf), np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
    rows = np.arange(n)
    for sl, s, hit in _intersections(origins, dirs, triangles):
        hit &= (s >= -1e-9) & (s <= lengths[:, None] + 1e-9)
        back = (dirs @ normals[sl].T) >= 0
        key = np.where(hit, s + 1e-7 * back, np.inf)
        j = np.argmin(key, axis=1)
        better = key[rows, j] < best_key
        best_key[better], best_s[better] = key[rows, j][better], s[rows, j][better]
        best_face[better] = j[better] + sl.start
    return best_s, best_face


def _inside(points: np.ndarray, mesh: trimesh.Trimesh, X_FO: np.ndarray) -> np.ndarray:
    """(n,) bool: points (F) inside the posed mesh, by the parity of a ray's crossings (watertight meshes)."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    triangles = mesh.triangles @ X_FO[:3, :3].T + X_FO[:3, 3]
    direction = np.array([0.5773, 0.5776, 0.5771])  # skewed, to stay off edges of axis-aligned meshes
    dirs = np.broadcast_to(direction / np.linalg.norm(direction), points.shape)
    crossings = np.zeros(len(points), dtype=np.int64)
    for _, s, hit in _intersections(points, dirs, triangles):
        crossings += np.sum(hit & (s > 1e-9), axis=1)
    return crossings % 2 == 1


def _contacts(grasps: GraspSet, mesh: trimesh.Trimesh, X_FO: np.ndarray):
    """Contacts of each grasp's jaws with the mesh (posed by X_FO) along the closing axis through t + depth x.

    Returns p1, n1 (reached from the +y jaw), p2, n2 (from the -y jaw), each (K, 3) in F, and found (K,) bool:
    both rays hit the mesh first on a face turned toward them."""
    R_FO, p_FO = X_FO[:3, :3], X_FO[:3, 3]
    triangles = mesh.triangles @ R_FO.T + p_FO
    normals = mesh.face_normals @ R_FO.T
    y, w = grasps.R[:, :, 1], grasps.width
    k = len(grasps)
    centre = grasps.t + grasps.depth[:, None] * grasps.R[:, :, 0]
    origins = np.concatenate([centre + y * (w / 2)[:, None], centre - y * (w / 2)[:, None]])
    dirs = np.concatenate([-y, y])
    s, face = _first_hits(origins, dirs, np.concatenate([w, w]), triangles, normals)
    hit = face >= 0
    normal = np.where(hit[:, None], normals[np.maximum(face, 0)], 0.0)
    front = hit & (np.einsum("ni,ni->n", normal, dirs) < 0)
    point = origins + dirs * np.where(hit, s, 0.0)[:, None]
    found = front[:k] & front[k:]
    return point[:k], normal[:k], point[k:], normal[k:], found


# ----------------------------------------------------------------------------------------------------------------
# Scoring.


def precision_at_k(quality: np.ndarray, mus=MUS, top_k: int = 50) -> np.ndarray:
    """(len(mus), top_k): precision@k = #(first k qualities with 0 < q <= mu) / k, k = 1..top_k; `quality` in the
    ranked order (best predicted first); divided by k even when fewer than k grasps exist."""
    q = np.asarray(quality, dtype=np.float64)[:top_k]
    mus = np.asarray(mus, dtype=np.float64)
    hits = (q[None, :] > 0) & (q[None, :] <= mus[:, None] + 1e-9)
    cum = np.zeros((len(mus), top_k))
    if len(q):
        cum[:, :len(q)] = np.cumsum(hits, axis=1)
        cum[:, len(q):] = cum[:, len(q) - 1:len(q)]
    return cum / np.arange(1, top_k + 1)


def _assign(centres: np.ndarray, points: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(object index (K,), distance (K,) to the nearest point) of each grasp centre."""
    if len(centres) == 0 or len(points) == 0:
        return np.full(len(centres), -1, dtype=np.int64), np.full(len(centres), np.inf)
    distance, nearest = cKDTree(points).query(centres)
    return index[nearest], distance


def _prepare(grasps: GraspSet, scene: SceneObjects, config: EvalConfig) -> GraspSet:
    if grasps.frame != scene.frame:
        raise EvaluationError(f"grasps are in frame {grasps.frame!r} but the scene is in {scene.frame!r}; "
                              "move one of them (GraspSet.transformed / SceneObjects.transformed)")
    clipped = grasps.take(np.arange(len(grasps)))
    clipped.width = np.clip(clipped.width, 0.0, config.max_width)
    return clipped


@dataclass
class _Posed:
    """A scene as graspnetAPI sees it: posed model points per object, their concatenation and owners, and every
    point the collision test counts (models, obstacles, table)."""

    models: list
    points: np.ndarray
    owner: np.ndarray
    collision_points: np.ndarray


def _posed(scene: SceneObjects, objects: list[GraspNetObject], config: EvalConfig) -> _Posed:
    models = [obj.points @ X[:3, :3].T + X[:3, 3] for obj, X in zip(objects, scene.poses, strict=True)]
    owner = np.concatenate([np.full(len(m), i, dtype=np.int64) for i, m in enumerate(models)]) if models else \
        np.zeros(0, dtype=np.int64)
    points = np.concatenate(models) if models else np.zeros((0, 3))
    obstacles = [model_points(mesh, config.model_samples, config.voxel, config.seed) for mesh in scene.obstacles]
    collision = np.concatenate([points, *obstacles, scene.table_points(config.table_grid)])
    return _Posed(models, points, owner, collision)


def _select(scores: np.ndarray, obj: np.ndarray, n_objects: int, per_object: int, top_k: int) -> np.ndarray:
    """graspnetAPI's choice of grasps to evaluate (indices into `scores`, in object order): per object its
    `per_object` best, then those at or above the score of the `top_k`-th best of all these."""
    best = []
    for i in range(n_objects):
        members = np.flatnonzero(obj == i)
        best.append(members[np.argsort(scores[members])[::-1]][:per_object])
    pooled = np.concatenate(best) if best else np.zeros(0, dtype=np.int64)
    if len(pooled) == 0:
        return pooled
    threshold = scores[pooled][np.argsort(scores[pooled])[::-1][min(top_k - 1, len(pooled) - 1)]]
    return np.concatenate([b[scores[b] >= threshold] for b in best])


def _judge(kept: GraspSet, obj: np.ndarray, scene: SceneObjects, objects: list[GraspNetObject], posed: _Posed,
           config: EvalConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(quality, collided, empty), each (K,), of grasps assigned to object indices `obj` (steps 4 and 5)."""
    k = len(kept)
    quality, collided, empty = np.full(k, -1.0), np.zeros(k, dtype=bool), np.zeros(k, dtype=bool)
    for i in np.unique(obj):
        members = np.flatnonzero(obj == i)
        model = posed.models[i]
        lo, hi = model.min(axis=0) - config.crop_margin, model.max(axis=0) + config.crop_margin
        workspace = posed.collision_points[np.all((posed.collision_points > lo) & (posed.collision_points < hi),
                                                  axis=1)]
        g = kept.take(members)
        g.height = np.full(len(g), DEFAULT_HEIGHT)
        check = check_grasps(workspace, g, GRASPNET_GRIPPER, min_between=config.empty_points)
        collided[members], empty[members] = check.collides, check.empty
        valid = ~(check.collides | check.empty)
        if not valid.any():
            continue
        X_OF = np.linalg.inv(scene.poses[i])
        centres_F = g.t[valid] + g.depth[valid, None] * g.R[valid, :, 0]
        centres_O = centres_F @ X_OF[:3, :3].T + X_OF[:3, 3]
        axes_O = np.einsum("ji,kjl->kil", scene.poses[i][:3, :3], g.R[valid])[:, :, 1]
        contacts = close_jaws(objects[i].sdf, centres_O, axes_O, g.width[valid])
        quality[members[valid]] = graspnet_quality(cone_angles(contacts), config.mus)
    return quality, collided, empty


def _result(grasps: GraspSet, chosen: np.ndarray, obj: np.ndarray, scene: SceneObjects, objects, posed: _Posed,
            config: EvalConfig, top_k: int, judge=None) -> SceneResult:
    """Judges grasps[chosen] (assigned to object indices obj[chosen]) and ranks them by predicted score."""
    kept = grasps.take(chosen)
    kept.object_id = scene.object_ids[obj[chosen]] if len(chosen) else np.zeros(0, dtype=np.int64)
    if judge is None:
        quality, collided, empty = _judge(kept, obj[chosen], scene, objects, posed, config)
    else:
        quality, collided, empty = judge(kept, obj[chosen])
    order = np.argsort(-kept.score)  # graspnetAPI's ranking, ties as numpy's default sort leaves them
    kept = kept.take(order)
    precision = precision_at_k(quality[order], config.mus, top_k)
    ap_mu = {mu: float(row.mean()) for mu, row in zip(config.mus, precision, strict=True)}
    return SceneResult(float(precision.mean()), ap_mu, precision, quality[order], kept, kept.object_id.copy(),
                       collided[order], empty[order], chosen[order])


def _objects(scene: SceneObjects, config: EvalConfig, objects: list | None) -> list[GraspNetObject]:
    if objects is None:
        return [graspnet_object(mesh, config) for mesh in scene.meshes]
    if len(objects) != len(scene.meshes):
        raise EvaluationError(f"{len(objects)} GraspNet objects for {len(scene.meshes)} meshes")
    return list(objects)


def evaluate_scene(grasps: GraspSet, scene: SceneObjects, config: EvalConfig | None = None,
                   objects: list[GraspNetObject] | None = None) -> SceneResult:
    """GraspNet AP of predicted grasps (frame = scene.frame) on one scene, as graspnetAPI computes it (see the module
    docstring). objects: the scene's `graspnet_object`s in mesh order, when they are already at hand (by default
    they are built, and cached, from the meshes). `result.input_index` maps the kept grasps back to `grasps`."""
    config = config or EvalConfig()
    grasps = _prepare(grasps, scene, config)
    objects = _objects(scene, config, objects)
    posed = _posed(scene, objects, config)
    survivors = nms(grasps, config.nms_distance, np.deg2rad(config.nms_angle_deg))
    obj = np.full(len(grasps), -1, dtype=np.int64)
    obj[survivors], _ = _assign(grasps.t[survivors], posed.points, posed.owner)
    chosen = survivors[_select(grasps.score[survivors], obj[survivors], len(scene.meshes), config.per_object,
                               config.top_k)]
    return _result(grasps, chosen, obj, scene, objects, posed, config, config.top_k)


def evaluate_target(grasps: GraspSet, scene: SceneObjects, target_id: int, config: EvalConfig | None = None,
                    cloud: ScenePoints | None = None, objects: list[GraspNetObject] | None = None) -> SceneResult:
    """Target-oriented metric: only grasps whose centre lies on object `target_id` count: nearest to it (a dense
    surface cloud, `cloud` or sampled) and inside its mesh or within config.toap_radius of its surface; then NMS
    and the top config.toap_top_k (10), judged as `evaluate_scene` judges. Filtering comes before NMS so that
    grasps on other objects never suppress the target's."""
    config = config or EvalConfig()
    matches = np.flatnonzero(scene.object_ids == target_id)
    if len(matches) == 0:
        raise EvaluationError(f"target object id {target_id} is not in the scene (ids {scene.object_ids.tolist()})")
    grasps = _prepare(grasps, scene, config)
    cloud = cloud or scene_point_cloud(scene, config.spacing, config.seed, config.max_points_per_object)
    objects = _objects(scene, config, objects)
    posed = _posed(scene, objects, config)
    obj, distance = _assign(grasps.t, cloud.points, cloud.object_index)
    on_target = (obj == matches[0]) & (distance <= config.toap_radius)
    maybe_inside = np.flatnonzero((obj == matches[0]) & ~on_target)
    on_target[maybe_inside] = _inside(grasps.t[maybe_inside], scene.meshes[matches[0]], scene.poses[matches[0]])
    candidates = np.flatnonzero(on_target)
    keep = nms(grasps.take(candidates), config.nms_distance, np.deg2rad(config.nms_angle_deg))
    chosen = candidates[keep][:config.toap_top_k]
    return _result(grasps, chosen, obj, scene, objects, posed, config, config.toap_top_k)


def toap(grasps: GraspSet, scene: SceneObjects, target_id: int, config: EvalConfig | None = None,
         cloud: ScenePoints | None = None, objects: list[GraspNetObject] | None = None) -> float:
    """TOAP of the grasps for object `target_id` (see `evaluate_target`)."""
    return evaluate_target(grasps, scene, target_id, config, cloud, objects).ap


# ----------------------------------------------------------------------------------------------------------------
# The physical variant.


def _physical_judge(kept: GraspSet, obj: np.ndarray, scene: SceneObjects, cloud: ScenePoints, config: EvalConfig):
    check = check_grasps(cloud.points, kept, config.gripper, min_between=config.empty_threshold)
    collided, empty = check.collides.copy(), check.empty
    if len(cloud.obstacle_points):
        collided |= check_grasps(cloud.obstacle_points, kept, config.gripper, min_between=0).collides
    if scene.use_table:
        collided |= collides_with_plane(kept, scene.table_point, scene.table_normal, config.gripper)
    valid = ~(collided | empty)
    quality = np.full(len(kept), -1.0)
    for i in np.unique(obj[valid]):
        members = np.flatnonzero(valid & (obj == i))
        p1, n1, p2, n2, found = _contacts(kept.take(members), scene.meshes[i], scene.poses[i])
        mu = np.atleast_1d(antipodal_min_mu(p1, n1, p2, n2, config.mus, oriented=True))
        quality[members] = np.where(found & (mu > 0), mu, -1.0)
    return quality, collided, empty


def evaluate_physical(grasps: GraspSet, scene: SceneObjects, config: EvalConfig | None = None,
                      cloud: ScenePoints | None = None) -> SceneResult:
    """"Physical AP": GraspNet's selection and ranking, judged on exact geometry (see the module docstring).

    cloud: a `scene_point_cloud` of this scene to reuse (e.g. when scoring several detectors on it); by default it
    is sampled from config.spacing and config.seed."""
    config = config or EvalConfig()
    grasps = _prepare(grasps, scene, config)
    cloud = cloud or scene_point_cloud(scene, config.spacing, config.seed, config.max_points_per_object)
    survivors = nms(grasps, config.nms_distance, np.deg2rad(config.nms_angle_deg))
    obj = np.full(len(grasps), -1, dtype=np.int64)
    obj[survivors], _ = _assign(grasps.t[survivors], cloud.points, cloud.object_index)
    chosen = survivors[_select(grasps.score[survivors], obj[survivors], len(scene.meshes), config.per_object,
                               config.top_k)]
    return _result(grasps, chosen, obj, scene, None, None, config, config.top_k,
                   judge=lambda kept, o: _physical_judge(kept, o, scene, cloud, config))


def physical_ap(grasps: GraspSet, scene: SceneObjects, config: EvalConfig | None = None,
                cloud: ScenePoints | None = None) -> float:
    return evaluate_physical(grasps, scene, config, cloud).ap


def summarize(results: list[SceneResult]) -> dict:
    """Means over scenes: {"AP", "AP0.8", "AP0.4", "n_scenes"} (NaN where there is no scene or that mu)."""

    def mean_at(mu):
        values = [v for r in results for m, v in r.ap_mu.items() if abs(m - mu) < 1e-9]
        return float(np.mean(values)) if values else float("nan")

    return {"AP": float(np.mean([r.ap for r in results])) if results else float("nan"), "AP0.8": mean_at(0.8),
            "AP0.4": mean_at(0.4), "n_scenes": len(results)}
