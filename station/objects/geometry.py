"""Convex-piece geometry helpers shared by the procedural families and the user-mesh loader.

A *piece* is an ``(n, 3)`` float64 array of points whose convex hull is one convex solid. Objects are unions of
pieces; :func:`union_of_pieces` turns them into one watertight triangle mesh with manifold3d.

Everything here is plain numpy / scipy / trimesh / manifold3d (no pydrake).
"""

from collections.abc import Sequence

import manifold3d
import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError

MAX_PIECE_VERTICES = 64
SIMPLIFY_TOLERANCE = 1e-5  # m; features of the union smaller than this are merged away
OVERLAP = 0.02  # how far (fraction of a piece) tilted neighbouring pieces reach into each other


class GeometryError(ValueError):
    """A set of pieces does not make a valid solid (empty, open, several bodies, ...)."""


# ----------------------------------------------------------------------------------------------------------------
# Rotations.


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_putting_down(d_O: Sequence[float]) -> np.ndarray:
    """The smallest rotation R_WO that maps the object-frame direction ``d_O`` onto world -z (the table normal,
    pointing into the table). Use it to say "rest on the face whose outward normal is d_O"."""
    d = np.asarray(d_O, dtype=float)
    d = d / np.linalg.norm(d)
    target = np.array([0.0, 0.0, -1.0])
    axis = np.cross(d, target)
    s = np.linalg.norm(axis)
    c = float(np.dot(d, target))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        return rot_x(np.pi)  # d = +z: turn upside down
    k = axis / s
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    angle = np.arctan2(s, c)
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


# ----------------------------------------------------------------------------------------------------------------
# Building pieces.


def hull_vertices(points: np.ndarray) -> np.ndarray:
    """The extreme points of ``points`` (the vertices of its convex hull), in their original order.

    Raises GeometryError for fewer than 4 points or a flat (zero-volume) set.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) < 4:
        raise GeometryError(f"a convex piece needs at least 4 points, got {len(points)}")
    try:
        hull = ConvexHull(points)
    except QhullError as exc:
        raise GeometryError(f"convex piece is degenerate (flat or too few distinct points): {exc}") from exc
    return points[np.sort(hull.vertices)].copy()


def ring(
    n: int,
    center: Sequence[float],
    u: Sequence[float],
    v: Sequence[float],
    radius_u: float,
    radius_v: float | None = None,
    phase: float = 0.0,
) -> np.ndarray:
    """``n`` points ``center + radius_u cos(a) u + radius_v sin(a) v`` at angles ``a = phase + 2 pi k / n``."""
    radius_v = radius_u if radius_v is None else radius_v
    a = phase + 2.0 * np.pi * np.arange(n) / n
    c, u, v = (np.asarray(x, dtype=float) for x in (center, u, v))
    return c + np.outer(radius_u * np.cos(a), u) + np.outer(radius_v * np.sin(a), v)


def face_down_phase(n: int) -> float:
    """Ring phase that puts the middle of a polygon edge (not a vertex) at angle -pi/2 (and, for n % 4 == 0, also at
    0, pi/2 and pi), so that a lathed solid lying on its side rests on a flat face."""
    return -0.5 * np.pi + np.pi / n


def lathe(
    z: Sequence[float],
    r: Sequence[float],
    n_az: int,
    phase: float | None = None,
    max_vertices: int = MAX_PIECE_VERTICES,
) -> list[np.ndarray]:
    """Pieces of a solid of revolution about the z axis through rings ``(z[i], r[i])`` (r = 0 is a single point).

    Consecutive rings are grouped into pieces of at most ``max_vertices`` points; neighbouring pieces share a ring.
    The union of the pieces is the polyhedral solid of revolution only where the profile r(z) is concave (a convex
    body); callers split a non-convex profile into convex sections and lathe each one.
    """
    phase = face_down_phase(n_az) if phase is None else phase
    if len(z) != len(r) or len(z) < 2:
        raise ValueError("lathe needs at least two rings and as many radii as heights")
    rings = []
    for zi, ri in zip(z, r, strict=True):
        if ri <= 0.0:
            rings.append(np.array([[0.0, 0.0, float(zi)]]))
        else:
            rings.append(ring(n_az, (0.0, 0.0, zi), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), float(ri), phase=phase))
    pieces = []
    i = 0
    while i < len(rings) - 1:
        j, count = i, len(rings[i])
        while j + 1 < len(rings) and count + len(rings[j + 1]) <= max_vertices:
            j += 1
            count += len(rings[j])
        if j == i:
            raise ValueError(f"two rings of {n_az} points exceed {max_vertices} vertices per piece")
        pieces.append(np.vstack(rings[i : j + 1]))
        i = j
    return pieces


def sweep(
    centers: np.ndarray,
    u_axes: np.ndarray,
    v_axes: np.ndarray,
    radii_u: np.ndarray,
    radii_v: np.ndarray,
    n_sides: int,
    phase: float = 0.0,
    closed: bool = False,
    overlap: float = OVERLAP,
) -> list[np.ndarray]:
    """Pieces of a tube: one polygonal cross-section per centre (in the plane spanned by ``u_axes[i]`` and
    ``v_axes[i]``), each piece the hull of two consecutive cross-sections. ``closed`` joins the last one to the first.

    Each piece reaches ``overlap`` (a fraction of its length) into its neighbours, so that the union does not hinge
    on two hulls triangulating a shared, tilted face identically in floating point (they do not; exactly touching
    pieces leave slivers). The tube's two end faces are not extended.
    """
    sections = [
        ring(n_sides, c, u, v, ru, rv, phase)
        for c, u, v, ru, rv in zip(centers, u_axes, v_axes, radii_u, radii_v, strict=True)
    ]
    n = len(sections)
    pairs = [(i, i + 1) for i in range(n - 1)] + ([(n - 1, 0)] if closed else [])
    pieces = []
    for i, j in pairs:
        a, b = sections[i], sections[j]
        a_ext = a + overlap * (a - b) if (closed or i > 0) else a
        b_ext = b + overlap * (b - a) if (closed or j < n - 1) else b
        pieces.append(np.vstack([a_ext, b_ext]))
    return pieces


def box_piece(lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """The 8 corners of the axis-aligned box [lo, hi]."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)
    return lo + corners * (hi - lo)


def sphere_points(n_az: int, latitudes_deg: Sequence[float], poles: bool) -> np.ndarray:
    """Points on the unit sphere: rings at the given latitudes (degrees), optionally the two poles."""
    pts = []
    for lat in np.radians(np.asarray(latitudes_deg, dtype=float)):
        pts.append(ring(n_az, (0.0, 0.0, np.sin(lat)), (1, 0, 0), (0, 1, 0), np.cos(lat), phase=face_down_phase(n_az)))
    if poles:
        pts.append(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    return np.vstack(pts)


def transform_pieces(
    pieces: Sequence[np.ndarray], R: np.ndarray | None = None, p: Sequence[float] | None = None
) -> list[np.ndarray]:
    """Apply ``x -> R x + p`` to every piece."""
    R = np.eye(3) if R is None else np.asarray(R, dtype=float)
    p = np.zeros(3) if p is None else np.asarray(p, dtype=float)
    return [np.asarray(q, dtype=float) @ R.T + p for q in pieces]


def limit_vertices(points: np.ndarray, max_vertices: int = MAX_PIECE_VERTICES, keep_volume: bool = False) -> np.ndarray:
    """Hull vertices of ``points``, thinned to at most ``max_vertices`` by farthest-point sampling (deterministic;
    starts from the point farthest from the centroid).

    The thinned hull lies inside the original one; with ``keep_volume`` it is then scaled about its centroid to the
    original hull's volume, which splits the error between inside and outside (about +-1 mm for a 3 cm sphere
    thinned to 64 vertices) instead of shrinking the piece.
    """
    verts = hull_vertices(points)
    if len(verts) <= max_vertices:
        return verts
    chosen = [int(np.argmax(np.linalg.norm(verts - verts.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(verts - verts[chosen[0]], axis=1)
    while len(chosen) < max_vertices:
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(verts - verts[k], axis=1))
    thin = hull_vertices(verts[np.sort(chosen)])
    if keep_volume:
        full, part = ConvexHull(verts), ConvexHull(thin)
        c = thin.mean(axis=0)
        thin = c + (thin - c) * (full.volume / part.volume) ** (1.0 / 3.0)
    return thin


# ----------------------------------------------------------------------------------------------------------------
# Meshes.


def manifold_of_points(points: np.ndarray) -> manifold3d.Manifold:
    return manifold3d.Manifold.hull_points(np.array(points, dtype=np.float64, order="C"))


def manifold_of_mesh(mesh: trimesh.Trimesh) -> manifold3d.Manifold:
    m = manifold3d.Manifold(
        manifold3d.Mesh64(
            vert_properties=np.array(mesh.vertices, dtype=np.float64, order="C"),  # writable copy
            tri_verts=np.array(mesh.faces, dtype=np.uint64, order="C"),
        )
    )
    if m.status() != manifold3d.Error.NoError:
        raise GeometryError(f"mesh is not a closed manifold ({m.status()})")
    return m


def trimesh_of_manifold(m: manifold3d.Manifold) -> trimesh.Trimesh:
    """Manifold's output is already an indexed manifold mesh; trimesh must not merge its vertices again (merging the
    nearly coincident vertices of tiny sliver triangles would break it)."""
    out = m.to_mesh64()
    return trimesh.Trimesh(
        vertices=np.asarray(out.vert_properties, dtype=np.float64)[:, :3],
        faces=np.asarray(out.tri_verts, dtype=np.int64),
        process=False,
    )


def union_of_pieces(pieces: Sequence[np.ndarray]) -> trimesh.Trimesh:
    """The watertight union of the convex hulls of ``pieces``, as one connected triangle mesh.

    Raises GeometryError when the union is empty, not watertight, of non-positive volume, or falls apart into
    several bodies.
    """
    if not pieces:
        raise GeometryError("no convex pieces")
    solids = [manifold_of_points(q) for q in pieces]
    for i, s in enumerate(solids):
        if s.is_empty():
            raise GeometryError(f"convex piece {i} is degenerate")
    union = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)
    if union.status() != manifold3d.Error.NoError or union.is_empty():
        raise GeometryError(f"union of {len(pieces)} pieces failed ({union.status()})")
    union = union.simplify(SIMPLIFY_TOLERANCE)  # drops slivers where overlapping pieces meet
    n_bodies = len(union.decompose())
    if n_bodies != 1:
        raise GeometryError(f"union of {len(pieces)} pieces has {n_bodies} separate bodies")
    mesh = trimesh_of_manifold(union)
    if not mesh.is_watertight or mesh.volume <= 0.0:
        raise GeometryError("union of pieces is not a watertight solid of positive volume")
    return mesh


def hull_mesh(points: np.ndarray) -> trimesh.Trimesh:
    """Convex hull of ``points`` as a trimesh with outward-facing triangles."""
    return trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))


def obj_text(vertices: np.ndarray, faces: np.ndarray, comment: str = "") -> str:
    """Wavefront OBJ text (1-based face indices, counter-clockwise seen from outside)."""
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(vertices, dtype=float)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(faces, dtype=np.int64)]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------------------
# Resting on a table.


def support_margin(vertices_O: np.ndarray, R_WO: np.ndarray, com_O: Sequence[float] = (0.0, 0.0, 0.0),
                   contact_tol: float = 1e-4) -> float:
    """Signed distance (metres) from the projected centre of mass to the edge of the support polygon when a rigid
    body with these vertices rests on a flat table with rotation ``R_WO``: > 0 means statically stable (the COM is
    inside the polygon of the vertices touching the table), < 0 means it topples. A support of fewer than three
    non-collinear points gives a negative value."""
    p = np.asarray(vertices_O, dtype=float) @ np.asarray(R_WO, dtype=float).T
    c = np.asarray(R_WO, dtype=float) @ np.asarray(com_O, dtype=float)
    touching = p[p[:, 2] <= p[:, 2].min() + contact_tol, :2]
    try:
        hull = ConvexHull(touching)
    except (QhullError, ValueError):
        return -1.0
    # hull.equations: n . x + d <= 0 inside, with unit n.
    return float(-np.max(hull.equations[:, :2] @ c[:2] + hull.equations[:, 2]))


def stable_rest_rotations(
    mesh_O: trimesh.Trimesh,
    max_poses: int = 4,
    min_probability: float = 0.02,
    min_margin: float = 0.002,
    seed: int = 0,
    max_hull_vertices: int = 256,
) -> list[np.ndarray]:
    """Stable resting rotations R_WO of a body (centre of mass at the origin of O) on a flat table, most probable
    first, from trimesh's quasi-static drop probabilities on the convex hull (seeded, so deterministic).

    Kept: poses of probability >= ``min_probability`` whose centre of mass lies at least ``min_margin`` (m) inside
    the support polygon (precarious poses are dropped); poses that differ only by a yaw are merged. When no pose
    passes, the most probable one is returned alone. Hulls of more than ``max_hull_vertices`` vertices are thinned
    first (trimesh's toppling graph is slow on big hulls).
    """
    hull = mesh_O.convex_hull
    if len(hull.vertices) > max_hull_vertices:
        hull = hull_mesh(limit_vertices(hull.vertices, max_hull_vertices))
    transforms, probs = trimesh.poses.compute_stable_poses(hull, center_mass=np.zeros(3), seed=seed)
    out: list[np.ndarray] = []
    downs: list[np.ndarray] = []
    for T, prob in zip(transforms, probs, strict=True):
        if prob < min_probability:
            continue
        R = np.asarray(T, dtype=float)[:3, :3]
        down_O = R.T @ np.array([0.0, 0.0, -1.0])
        if any(np.dot(down_O, d) > 1.0 - 1e-6 for d in downs):
            continue
        if support_margin(hull.vertices, R, contact_tol=1e-5) < min_margin:
            continue
        out.append(R)
        downs.append(down_O)
        if len(out) == max_poses:
            break
    if not out:
        out.append(np.asarray(transforms[0], dtype=float)[:3, :3])
    return out
