"""Force closure as GraspNet-1Billion's metric judges it: two jaws closing on a signed-distance grid of the object.

graspnetAPI scores a grasp with dex-net's two-finger test on a 2 mm SDF of the object. This module does the same
steps on the same data, vectorised over grasps, so that `flexlog.evaluation.evaluate_scene` gives graspnetAPI's
verdicts without depending on it:

1. `SdfGrid.from_mesh`: the signed distance (negative inside, metres, float32) of the mesh at the nodes of a grid
   with 2 mm spacing whose origin lies 1 cm below the vertices' minimum corner and which reaches 1 cm beyond their
   maximum corner, computed by open3d's ray-casting scene, plus a seeded N(0, 1e-5 m) jitter: on a flat face an
   exactly linear SDF makes the quadratic zero-crossing fit degenerate and hides the contact. Values between nodes
   are trilinear; within the last half-open cell of an axis they snap onto its last node (as dex-net's lookup
   does).
2. The jaws close along the grasp's closing axis y on the line through c = t + depth * x (the fingertips; GraspNet's
   grasp centre), in the object frame. Each jaw starts at c -+ (width / 2) y and steps toward c through
   max(int(width / 2 mm), 3) evenly spaced samples.
3. The contact is the first sample within 2 mm * sqrt(2) / 2 of the surface (|sdf| below that) at which a quadratic
   through it and its neighbours crosses zero and the next sample is not nearer the surface; the crossing is the
   contact point. No such sample: no contact.
4. The normal there is the normal of the plane fitted (SVD) through the near-surface points among the point and 26
   points on a sphere of 1.5 grid cells around it.
5. At friction coefficient mu the two contacts are in force closure when the line between them lies within
   atan(mu) of both normals (their signs ignored: Nguyen's test, as dex-net runs it for two contacts).

`graspnet_quality` returns graspnetAPI's score: the smallest mu of (0.2, 0.4, ..., 1.2) reached from 1.2 without a
gap, -1 where force closure fails at 1.2 or a contact is missing.
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

SDF_RESOLUTION = 0.002  # m, graspnetAPI's SDF grid spacing
SDF_PADDING = 0.01  # m around the mesh's bounding box
SDF_JITTER = 1e-5  # m, standard deviation of the seeded jitter
NORMAL_RADIUS = 1.5  # grid cells: the sphere of samples the normal's plane is fitted through
GRASPNET_MUS = (1.2, 1.0, 0.8, 0.6, 0.4, 0.2)  # scanned from the largest, as graspnetAPI does


@dataclass
class SdfGrid:
    """Signed distance (m, float32, negative inside) at grid nodes origin + resolution * (i, j, k), object frame."""

    data: np.ndarray
    origin: np.ndarray
    resolution: float = SDF_RESOLUTION

    def __post_init__(self):
        self.data = np.asarray(self.data, dtype=np.float32)
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        if self.data.ndim != 3 or min(self.data.shape) < 2:
            raise ValueError(f"SdfGrid.data must be a 3-D grid of at least 2 nodes per axis, got {self.data.shape}")
        self.dims = np.array(self.data.shape)
        self.surface_threshold = self.resolution * np.sqrt(2) / 2
        self._scale = 1.0 / self.resolution
        self._surface_tree = None

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray, resolution: float = SDF_RESOLUTION,
                  padding: float = SDF_PADDING, jitter: float = SDF_JITTER, seed: int = 0) -> "SdfGrid":
        """The grid of a closed triangle mesh (vertices (V, 3) m, faces (F, 3)) in its own frame."""
        import open3d as o3d

        vertices = np.array(vertices, dtype=np.float64)  # a writeable copy: open3d cannot wrap read-only arrays
        faces = np.array(faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"SdfGrid.from_mesh needs (V, 3) vertices and (F, 3) faces, got {vertices.shape} "
                             f"and {faces.shape}")
        lo, hi = vertices.min(0) - padding, vertices.max(0) + padding
        dims = np.ceil((hi - lo) / resolution).astype(np.int64) + 1
        nodes = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), -1).reshape(-1, 3)
        legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
        query = o3d.core.Tensor((lo + nodes * resolution).astype(np.float32))
        data = np.array(scene.compute_signed_distance(query).numpy(), dtype=np.float32).reshape(tuple(dims))
        data += np.random.default_rng(seed).normal(0.0, jitter, data.shape)  # in place: stays float32
        return cls(data, lo, resolution)

    # -- frames ------------------------------------------------------------------------------------------------

    def to_grid(self, p_O: np.ndarray) -> np.ndarray:
        """Points (..., 3) in the object frame (m) to grid coordinates (cells); the points pass through float32 as
        dex-net's point clouds do."""
        return (np.asarray(p_O, dtype=np.float32).astype(np.float64) - self.origin) * self._scale

    def to_object(self, x_grid: np.ndarray) -> np.ndarray:
        return np.asarray(x_grid, dtype=np.float32).astype(np.float64) * self.resolution + self.origin

    # -- values ------------------------------------------------------------------------------------------------

    def values(self, x: np.ndarray) -> np.ndarray:
        """Signed distance (m) at grid coordinates x (..., 3): trilinear inside the grid (0 <= x < dims; past the
        last node it snaps onto it), and outside it the distance to the nearest near-surface node plus that node's
        value."""
        x = np.asarray(x, dtype=np.float64)
        shape = x.shape[:-1]
        x = x.reshape(-1, 3)
        out = np.empty(len(x))
        outside = np.any(x < 0, axis=1) | np.any(x >= self.dims, axis=1)
        inside = ~outside
        xi = np.minimum(x[inside], self.dims - 1)  # the last cell's far half snaps onto the last node
        base = np.floor(xi).astype(np.int64)
        frac = xi - base
        total = np.zeros(len(xi))
        for corner in np.ndindex(2, 2, 2):
            idx = base + corner
            weight = np.prod(np.where(corner, frac, 1.0 - frac), axis=1)
            valid = np.all(idx < self.dims, axis=1)
            value = np.zeros(len(xi))
            value[valid] = self.data[idx[valid, 0], idx[valid, 1], idx[valid, 2]]
            total += weight * value
        out[inside] = total
        if outside.any():
            out[outside] = self._outside(x[outside])
        return out.reshape(shape)

    def _outside(self, x: np.ndarray) -> np.ndarray:
        if self._surface_tree is None:
            nodes = np.argwhere(np.abs(self.data) < self.surface_threshold)
            if len(nodes) == 0:
                nodes = np.argwhere(self.data == self.data.min())
            self._surface_nodes = nodes
            self._surface_tree = cKDTree(nodes)
        _, nearest = self._surface_tree.query(x)
        node = self._surface_nodes[nearest]
        return (np.linalg.norm((node - x) * self.resolution, axis=1)
                + self.data[node[:, 0], node[:, 1], node[:, 2]])


# ----------------------------------------------------------------------------------------------------------------
# Contacts.


def _zero_crossing(x1, y1, x2, y2, x3, y3, eps: float = 1.0):
    """Where the quadratic through (0, y1), (t2, y2), (t3, y3) along the line x1 -> x2 crosses zero (grid
    coordinates), or None: the last real root in [0, 10] cells, else the vertex if it lies within `eps` cells."""
    v = x2 - x1
    v = v / np.linalg.norm(v)
    axis = np.flatnonzero(v != 0)
    if len(axis) == 0:
        return None
    a = axis[0]
    t2, t3 = (x2 - x1)[a] / v[a], (x3 - x1)[a] / v[a]
    try:
        w = np.linalg.solve(np.array([[0.0, 0.0, 1.0], [t2**2, t2, 1.0], [t3**2, t3, 1.0]]), np.array([y1, y2, y3]))
    except np.linalg.LinAlgError:
        return None
    t_zc = None
    for root in np.roots(w):
        if not np.iscomplex(root) and 0 <= np.real(root) <= 10:
            t_zc = float(np.real(root))
    if abs(w[0]) < 1e-10:
        return None
    if t_zc is None:
        t_zc = -w[1] / (2 * w[0])
    if t_zc < -eps or t_zc > eps:
        return None
    return x1 + t_zc * v


def _first_contact(line: np.ndarray, sdf: np.ndarray, threshold: float) -> np.ndarray | None:
    """Grid coordinates of the first contact along one jaw's samples line (n, 3) with SDF values sdf (n,)."""
    n = len(line)
    for i in np.flatnonzero(np.abs(sdf) < threshold):
        if i == 0:
            zc = _zero_crossing(line[0], sdf[0], line[1], sdf[1], line[2], sdf[2])
            if zc is not None and not abs(sdf[1]) < abs(sdf[0]):
                return zc
        elif i == n - 1:
            zc = _zero_crossing(line[i - 2], sdf[i - 2], line[i - 1], sdf[i - 1], line[i], sdf[i])
            if zc is not None:
                return zc
        else:
            zc = _zero_crossing(line[i - 1], sdf[i - 1], line[i], sdf[i], line[i + 1], sdf[i + 1])
            if zc is not None and not abs(sdf[i + 1]) < abs(sdf[i]):
                return zc
    return None


_SPHERE = np.array([d if not np.any(d) else NORMAL_RADIUS * d / np.linalg.norm(d)
                    for d in NORMAL_RADIUS * np.array(list(np.ndindex(3, 3, 3)), dtype=np.float64) - NORMAL_RADIUS])


def _normal(grid: SdfGrid, x: np.ndarray) -> np.ndarray | None:
    """Unit surface normal (object frame, sign arbitrary) at grid point x, or None off the surface."""
    samples = x + _SPHERE
    values = grid.values(samples)
    near = np.abs(values) < grid.surface_threshold
    if not abs(grid.values(x[None])[0]) < grid.surface_threshold:
        return None
    points = samples[near][np.argsort(values[near], kind="stable")]
    try:
        U, _, _ = np.linalg.svd((points - points.mean(axis=0)).T)
    except np.linalg.LinAlgError:
        return None
    return U[:, 2]


@dataclass
class JawContacts:
    """Contacts of K grasps' two jaws, object frame: points p1, p2 (K, 3), unit normals n1, n2 (K, 3) (sign
    arbitrary), found (K,) bool: both jaws met the surface and both normals exist."""

    p1: np.ndarray
    n1: np.ndarray
    p2: np.ndarray
    n2: np.ndarray
    found: np.ndarray


def close_jaws(grid: SdfGrid, centres_O: np.ndarray, axes_O: np.ndarray, widths: np.ndarray) -> JawContacts:
    """Closes each grasp's jaws on the grid: centres_O (K, 3) the closing lines' midpoints (t + depth x), axes_O
    (K, 3) the closing axes (y), widths (K,) the openings (m), all in the object frame of `grid`."""
    centres_O = np.asarray(centres_O, dtype=np.float64).reshape(-1, 3)
    axes_O = np.asarray(axes_O, dtype=np.float64).reshape(-1, 3)
    axes_O = axes_O / np.linalg.norm(axes_O, axis=1, keepdims=True)
    widths = np.asarray(widths, dtype=np.float64).reshape(-1)
    k = len(centres_O)
    contacts = JawContacts(np.zeros((k, 3)), np.zeros((k, 3)), np.zeros((k, 3)), np.zeros((k, 3)),
                           np.zeros(k, dtype=bool))
    for g in range(k):
        w, c, a = widths[g], centres_O[g], axes_O[g]
        n = max(int(2 * (w * grid._scale) / 2), 3)
        steps = np.linspace(0.0, w / 2, num=n)
        found = True
        for jaw, (start, direction) in enumerate(((c - w / 2 * a, a), (c + w / 2 * a, -a))):
            line = grid.to_grid(start + steps[:, None] * direction)
            zc = _first_contact(line, grid.values(line), grid.surface_threshold)
            normal = None
            if zc is not None:
                point = grid.to_object(zc)
                normal = _normal(grid, grid.to_grid(point))
            if normal is None:
                found = False
                break
            if jaw == 0:
                contacts.p1[g], contacts.n1[g] = point, normal
            else:
                contacts.p2[g], contacts.n2[g] = point, normal
        contacts.found[g] = found
    return contacts


def cone_angles(contacts: JawContacts) -> np.ndarray:
    """(K,) the larger of the angles (rad) between the line joining the contacts and each contact's normal line;
    inf where a contact is missing or the two coincide. NaN (a rounding of |cos| past 1) counts as inside the cone,
    as it does for dex-net."""
    diff = contacts.p2 - contacts.p1
    length = np.linalg.norm(diff, axis=1)
    angles = np.full(len(diff), np.inf)
    ok = contacts.found & np.any(contacts.p1 != contacts.p2, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        a1 = np.arccos(np.abs(np.einsum("ki,ki->k", contacts.n1, diff)) / np.linalg.norm(contacts.n1, axis=1) / length)
        a2 = np.arccos(np.abs(np.einsum("ki,ki->k", contacts.n2, diff)) / np.linalg.norm(contacts.n2, axis=1) / length)
    a1, a2 = np.nan_to_num(a1, nan=0.0), np.nan_to_num(a2, nan=0.0)
    angles[ok] = np.maximum(a1, a2)[ok]
    return angles


def graspnet_quality(angles: np.ndarray, mus=GRASPNET_MUS) -> np.ndarray:
    """graspnetAPI's score from the cone angles: the smallest mu of `mus` with angle <= atan(mu) (reached from the
    largest mu without a gap), -1.0 where the largest fails."""
    angles = np.asarray(angles, dtype=np.float64)
    mus = np.sort(np.round(np.asarray(mus, dtype=np.float64), 2))
    holds = angles[:, None] <= np.arctan(mus)[None, :]
    score = np.where(holds.any(axis=1), mus[np.argmax(holds, axis=1)], -1.0)
    return np.where(holds[:, -1], score, -1.0)
