"""Dense analytic grasp annotation of one object mesh (the FlexLoG paper's regional data, step 1).

Construction (GraspNet-1Billion's idea, made exact on our watertight meshes), everything in the object frame O:

1. Surface points: `n_points` points by farthest-point sampling over a dense area-uniform sample of the mesh
   (`8 * n_points` samples, generator seeded with zlib.crc32 of the object name), each with its face's outward
   normal n.
2. Views: `n_views` approach directions v on a Fibonacci sphere; a view is used at a point when it approaches
   against the surface, v . n <= -cos(max_approach_deg).
3. Grasp frame G (flexlog.grasp convention): x = v; for in-plane angle a = k pi / n_angles (k < n_angles; the jaws
   are symmetric, so [0, pi) covers every closing line), y = cos(a) u + sin(a) (v x u) with u a fixed unit vector
   perpendicular to v; z = x x y.
4. Depth d (GraspNet's convention, docs/metric.md): the grasp point t is the surface point p and the jaws close on
   the line through c0 = t + d v, d beyond it along the approach, where GraspNet's fingers (x from -0.02 to d in
   G) end.
5. Contacts: from each jaw at c0 +- (max_width / 2) y a ray runs toward the other over max_width / 2
   (`flexlog.evaluation._first_hits`, exact Moller-Trumbore on the mesh). Both first hits must be front faces (the
   face normal against the ray); otherwise (a jaw starting inside the object, or a missing contact) the grasp is
   invalid. The grasp is moved along y to centre the closing line on the two contacts (t = their midpoint
   - d v), and width = contact distance + `width_margin`; width > max_width is invalid.
6. Collision: the gripper boxes (`flexlog.gripper.check_grasps`, tail per `tail_length`) against a dense surface
   sample of the object itself (`collision_spacing`); a point inside a finger or the palm, or fewer than
   `min_between` points between the fingers, is invalid. The sample is doubled by a copy `clearance` (1.5 mm)
   outside the surface, so a finger that grazes the surface between samples still meets a point.
7. Score: the smallest mu in `mus` with the two contacts in force closure (`flexlog.evaluation.antipodal_min_mu`,
   face normals of the hits), 0.0 where none holds; invalid grasps score -1.

Known simplification: a jaw ray that starts inside one part of a non-convex object and meets a front face of
another part counts as a contact; the collision check of step 6 removes most such cases.
"""

import hashlib
import json
import os
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from flexlog.evaluation import MUS, _first_hits, _sample_count, antipodal_min_mu
from flexlog.grasp import GraspSet
from flexlog.gripper import GripperModel, check_grasps

ANNOTATION_VERSION = 2  # bump when the construction changes: it is part of the cache key
_CHUNK = 20_000  # grasps per vectorised chunk


@dataclass
class AnnotationConfig:
    """Settings of the per-object annotation. Lengths in metres, angles in degrees.

    n_points: surface points; n_views: Fibonacci approach directions (the spec's ~300 is a later tuning knob;
    100 points x 30 views keep an object at a few seconds on one core, 200 x 60 costs ~30 s for a 1,400-face mug);
    n_angles: in-plane angles over [0, pi); depths: finger depths; max_width: the gripper stroke (2F-85);
    width_margin: added to the contact distance; mus: friction coefficients tried, ascending;
    max_approach_deg: largest angle between the approach and the inward normal at the point;
    collision_spacing: spacing of the object's own surface sample for the gripper check; clearance: the sample is
    doubled by a copy this far outside the surface (a safety margin against grazing contacts); tail_length: the
    gripper's approach tail (0 = fingers and palm only); min_between: fewer points between the fingers = invalid.
    """

    n_points: int = 100
    n_views: int = 30
    n_angles: int = 12
    # Lists, not tuples, so that `yaml_load_typed` can read this config (the cache key is the same JSON either way).
    depths: list[float] = field(default_factory=lambda: [0.01, 0.02, 0.03, 0.04])
    max_width: float = 0.085
    width_margin: float = 0.01
    mus: list[float] = field(default_factory=lambda: list(MUS))
    max_approach_deg: float = 60.0
    collision_spacing: float = 0.002
    clearance: float = 0.0015
    tail_length: float = 0.0
    min_between: int = 1

    def __post_init__(self):
        for name in ("n_points", "n_views", "n_angles"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"AnnotationConfig.{name} must be >= 1, got {getattr(self, name)}")
        self.depths = [float(d) for d in self.depths]
        self.mus = sorted(float(m) for m in self.mus)
        if not self.depths or min(self.depths) <= 0:
            raise ValueError(f"AnnotationConfig.depths must be non-empty and > 0 m, got {self.depths}")
        if not self.mus or min(self.mus) <= 0:
            raise ValueError(f"AnnotationConfig.mus must be non-empty and > 0, got {self.mus}")
        if not 0 < self.max_width <= 0.2:
            raise ValueError(f"AnnotationConfig.max_width must be in (0, 0.2] m, got {self.max_width}")
        if not 0 <= self.width_margin < self.max_width:
            raise ValueError(f"AnnotationConfig.width_margin must be in [0, max_width), got {self.width_margin}")
        if not 0 < self.max_approach_deg <= 90:
            raise ValueError(f"AnnotationConfig.max_approach_deg must be in (0, 90], got {self.max_approach_deg}")
        if not self.collision_spacing > 0:
            raise ValueError(f"AnnotationConfig.collision_spacing must be > 0 m, got {self.collision_spacing}")
        if self.tail_length < 0 or self.min_between < 0 or self.clearance < 0:
            raise ValueError("AnnotationConfig.tail_length, clearance and min_between must be >= 0")


@dataclass
class ObjectGrasps:
    """M candidate grasps of one object, frame O. R: (M, 3, 3) R_OG; t: (M, 3) p_OG (m); width, depth: (M,) m;
    score: (M,) smallest force-closure mu (0.0 none holds, -1.0 invalid); point_index: (M,) index into `points`;
    points, normals: (n_points, 3) the annotated surface points and outward normals; seconds: annotation time."""

    name: str
    R: np.ndarray
    t: np.ndarray
    width: np.ndarray
    depth: np.ndarray
    score: np.ndarray
    point_index: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    seconds: float = 0.0

    def __len__(self) -> int:
        return len(self.score)

    @property
    def valid(self) -> np.ndarray:
        """(M,) bool: grasps with contacts, within the stroke and collision free (score >= 0)."""
        return self.score >= 0

    def to_grasp_set(self, valid_only: bool = True, frame: str = "O") -> GraspSet:
        """The grasps as a GraspSet in frame O with a quality score (higher is better): 1.1 - mu for grasps in force
        closure at some mu (0.9 at mu = 0.2 down to -0.1 at mu = 1.2), -0.5 for collision-free grasps that fail at
        every mu (raw 0.0, which must not rank above mu = 1.2) and -1.0 for invalid ones (valid_only=False). The raw
        mu stays in `ObjectGrasps.score` and goes along as GraspSet.meta["mu"] (with "point_index", "object")."""
        keep = self.valid if valid_only else np.ones(len(self), dtype=bool)
        mu = self.score[keep]
        quality = np.where(mu > 0, 1.1 - mu, np.where(mu == 0, -0.5, -1.0))
        return GraspSet(self.R[keep], self.t[keep], self.width[keep], self.depth[keep], score=quality, frame=frame,
                        meta={"mu": mu, "point_index": self.point_index[keep], "object": self.name})

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        arrays = {k: getattr(self, k) for k in ("R", "t", "width", "depth", "score", "point_index", "points",
                                                 "normals")}
        np.savez_compressed(path, name=np.array(self.name), seconds=np.array(self.seconds), **arrays)
        return path

    @staticmethod
    def load(path: str | Path) -> "ObjectGrasps":
        with np.load(path) as f:
            return ObjectGrasps(name=str(f["name"]), seconds=float(f["seconds"]),
                                **{k: f[k] for k in ("R", "t", "width", "depth", "score", "point_index", "points",
                                                     "normals")})


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (golden-angle spiral)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(1.0 - z**2, 0.0))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _farthest_points(points: np.ndarray, m: int) -> np.ndarray:
    """Indices of m farthest-point samples of points (N, 3), starting from point 0."""
    m = min(m, len(points))
    index = np.zeros(m, dtype=np.int64)
    dist = np.linalg.norm(points - points[0], axis=1)
    for i in range(1, m):
        index[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[index[i]], axis=1))
    return index


def surface_points(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points and (n, 3) outward normals: FPS over 8 n area-uniform samples drawn with `seed`."""
    dense, face = trimesh.sample.sample_surface(mesh, 8 * n, seed=np.random.default_rng(seed))
    keep = _farthest_points(np.asarray(dense), n)
    return np.asarray(dense)[keep], np.asarray(mesh.face_normals)[face[keep]]


def _frames(views: np.ndarray, n_angles: int) -> np.ndarray:
    """(V, A, 3, 3) rotations with x = view and y swept over [0, pi) about x."""
    helper = np.eye(3)[np.argmin(np.abs(views), axis=1)]
    u = np.cross(views, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(views, u)
    a = np.arange(n_angles) * np.pi / n_angles
    y = np.cos(a)[None, :, None] * u[:, None] + np.sin(a)[None, :, None] * w[:, None]
    x = np.broadcast_to(views[:, None], y.shape)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def _candidates(points, normals, config: AnnotationConfig):
    """All (point, view, angle, depth) candidates before contacts: R (M, 3, 3), closing-line point t + d x (M, 3),
    depth (M,), point index (M,)."""
    views = fibonacci_sphere(config.n_views)
    frames = _frames(views, config.n_angles)  # (V, A, 3, 3)
    depths = np.asarray(config.depths)
    ok = normals @ views.T <= -np.cos(np.deg2rad(config.max_approach_deg))  # (P, V)
    pi, vi = np.nonzero(ok)
    n_a, n_d = config.n_angles, len(depths)
    pi = np.repeat(pi, n_a * n_d)
    vi_r = np.repeat(vi, n_a * n_d)
    ai = np.tile(np.repeat(np.arange(n_a), n_d), len(vi))
    di = np.tile(np.arange(n_d), len(vi) * n_a)
    depth = depths[di]
    centre = points[pi] + depth[:, None] * views[vi_r]
    return frames[vi_r, ai], centre, depth, pi


def collision_cloud(mesh: trimesh.Trimesh, config: AnnotationConfig, seed: int) -> np.ndarray:
    """(N, 3) points for the gripper check: one random surface sample per collision_spacing^2 of area, plus a copy
    pushed `clearance` outward along the face normals, so that a finger grazing the surface between samples still
    meets a point (module docstring, step 6)."""
    count = _sample_count(mesh, config.collision_spacing, 200_000)
    points, face = trimesh.sample.sample_surface(mesh, count, seed=np.random.default_rng([seed, 1]))
    points = np.asarray(points)
    if config.clearance <= 0:
        return points
    return np.concatenate([points, points + config.clearance * np.asarray(mesh.face_normals)[face]])


def _contacts(R, centre, triangles, face_normals, half: float):
    """Jaw contacts of candidates (rotations R (K, 3, 3), closing-line points centre (K, 3)) against the faces given,
    rays of length `half` from centre +- half y toward each other (module docstring, step 5). Returns p1, n1 (from
    the +y jaw), p2, n2 (K, 3) and found (K,) bool (both first hits on front faces)."""
    k = len(R)
    y = R[:, :, 1]
    origins = np.concatenate([centre + half * y, centre - half * y])
    dirs = np.concatenate([-y, y])
    s, face = _first_hits(origins, dirs, np.full(2 * k, half), triangles, face_normals)
    hit = face >= 0
    normal = np.where(hit[:, None], face_normals[np.maximum(face, 0)], 0.0)
    front = hit & (np.einsum("ni,ni->n", normal, dirs) < 0)
    point = origins + dirs * np.where(hit, s, 0.0)[:, None]
    return point[:k], normal[:k], point[k:], normal[k:], front[:k] & front[k:]


def _near_faces(triangles: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the faces that may meet a ball of `radius` about `centre` (centroid distance - circumradius)."""
    centroid = triangles.mean(axis=1)
    reach = np.linalg.norm(triangles - centroid[:, None], axis=2).max(axis=1)
    return np.nonzero(np.linalg.norm(centroid - centre, axis=1) - reach <= radius)[0]


def annotate_mesh(mesh: trimesh.Trimesh, config: AnnotationConfig | None = None, seed: int = 0,
                  name: str = "") -> ObjectGrasps:
    """Annotate a watertight mesh (frame O, metres) without caching; `seed` fixes the surface samples.

    Rays are cast per surface point against the faces near it only (every jaw segment of a point lies in a ball
    about it); gripper collision and force closure run over all grasps in chunks."""
    config = config or AnnotationConfig()
    start = time.perf_counter()
    points, normals = surface_points(mesh, config.n_points, seed)
    R, centre, depth, point_index = _candidates(points, normals, config)
    triangles = np.asarray(mesh.triangles, dtype=np.float64)
    face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
    half = config.max_width / 2
    radius = np.hypot(half, max(config.depths)) + 1e-4
    m = len(R)
    p1, n1, p2, n2 = (np.zeros((m, 3)) for _ in range(4))
    found = np.zeros(m, dtype=bool)
    bounds = np.searchsorted(point_index, np.arange(len(points) + 1))  # candidates are grouped by point
    for i in range(len(points)):
        sl = slice(bounds[i], bounds[i + 1])
        if sl.start == sl.stop:
            continue
        faces = _near_faces(triangles, points[i], radius)
        p1[sl], n1[sl], p2[sl], n2[sl], found[sl] = _contacts(R[sl], centre[sl], triangles[faces],
                                                                face_normals[faces], half)
    width = np.linalg.norm(p1 - p2, axis=1) + config.width_margin
    t = np.where(found[:, None], (p1 + p2) / 2, centre) - depth[:, None] * R[:, :, 0]
    ok = found & (width <= config.max_width)
    width = np.where(ok, width, 0.0)
    score = np.full(m, -1.0)
    cloud = collision_cloud(mesh, config, seed)
    gripper = GripperModel(tail_length=config.tail_length, max_width=config.max_width)
    index = np.nonzero(ok)[0]
    for c0 in range(0, len(index), _CHUNK):
        j = index[c0:c0 + _CHUNK]
        check = check_grasps(cloud, GraspSet(R[j], t[j], width[j], depth[j], frame="O"), gripper,
                             min_between=config.min_between)
        mu = antipodal_min_mu(p1[j], n1[j], p2[j], n2[j], config.mus, oriented=True)
        score[j] = np.where(check.collides | check.empty, -1.0, mu)
    return ObjectGrasps(name, R, t, width, depth, score, point_index, points, normals,
                        seconds=time.perf_counter() - start)


def default_cache_dir() -> Path:
    """``$STATION_CACHE_DIR/grasps`` if that variable is set, else ``~/.cache/flexlog-station/grasps``."""
    root = os.environ.get("STATION_CACHE_DIR")
    base = Path(root).expanduser() if root else Path.home() / ".cache" / "flexlog-station"
    return base / "grasps"


def cache_key(name: str, mesh: trimesh.Trimesh, config: AnnotationConfig) -> str:
    """Hex key of (version, name, vertices, faces, config)."""
    h = hashlib.sha1()
    h.update(f"{ANNOTATION_VERSION}|{name}|".encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(json.dumps(asdict(config), sort_keys=True).encode())
    return h.hexdigest()[:20]


def cache_file(model, config: AnnotationConfig, cache_dir: str | os.PathLike | None = None) -> Path:
    """Where `annotate_object` keeps the annotation of `model` under `config`."""
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return folder / f"{model.name.replace('/', '__')}-{cache_key(model.name, model.visual_mesh, config)}.npz"


def annotate_object(model, config: AnnotationConfig | None = None,
                    cache_dir: str | os.PathLike | None = None) -> ObjectGrasps:
    """Grasps of a station ObjectModel (its visual mesh, frame O), seeded by zlib.crc32 of its name and cached as
    ``<cache_dir>/<name with / as __>-<key>.npz`` (cache_dir: `default_cache_dir()` when None, created on
    demand); a cached file is read back instead of annotating again."""
    config = config or AnnotationConfig()
    file = cache_file(model, config, cache_dir)
    folder = file.parent
    if file.exists():
        try:
            return ObjectGrasps.load(file)
        except (OSError, ValueError, KeyError):
            pass  # unreadable or partial file: annotate again
    result = annotate_mesh(model.visual_mesh, config, seed=zlib.crc32(model.name.encode("utf-8")), name=model.name)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(file.stem + f".tmp{os.getpid()}.npz")
    result.save(tmp)
    os.replace(tmp, file)
    return result
