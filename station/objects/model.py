"""`ObjectModel`: one graspable object's geometry, mass properties, friction and everyday resting poses.

Frames: O is the object frame; its origin is the centre of mass, all geometry is expressed in O, in metres.
`rest_rotations` hold R_WO for a world W whose z axis points up out of a flat table.

The simulator side turns an ObjectModel into Drake bodies (visual = `obj_text_visual()`, one convex collision
geometry per `obj_text_of_piece(i)`); this module does not import pydrake.
"""

from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh

from station.objects.geometry import hull_mesh, obj_text

MODEL_SPLITS = ("seen", "similar", "novel", "ycb", "user", "corpus")


class SharedMesh(trimesh.Trimesh):
    """A Trimesh that refuses in-place changes of its geometry: library objects are memoised and shared, so editing
    one would silently change it for every user. ``copy()`` returns an ordinary, editable ``trimesh.Trimesh``."""

    def _refuse(self, what: str):
        raise TypeError(f"this object's visual mesh is shared (memoised); call .copy() before {what}")

    def apply_transform(self, matrix):
        self._refuse("transforming it")

    @property
    def vertices(self):
        return trimesh.Trimesh.vertices.fget(self)

    @vertices.setter
    def vertices(self, values):
        self._refuse("setting its vertices")

    @property
    def faces(self):
        return trimesh.Trimesh.faces.fget(self)

    @faces.setter
    def faces(self, values):
        self._refuse("setting its faces")


def _share(mesh: trimesh.Trimesh) -> SharedMesh:
    mesh.vertices.setflags(write=False)
    mesh.faces.setflags(write=False)
    mesh.__class__ = SharedMesh
    return mesh


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """A rigid object for the station.

    Instances returned by the library are memoised and shared, so they are read-only: the numpy arrays are flagged
    read-only and ``visual_mesh`` (a `SharedMesh`) refuses in-place transforms; ``visual_mesh.copy()`` is editable.

    Attributes:
        name: unique name, "<split>/<family>_<index>" for the library, "ycb/<YCB id>" for the YCB scans,
            "user/<file stem>" for user meshes.
        family: shape family ("mug", "torus", ...; the YCB object for YCB scans; "user" for user meshes).
        split: "seen" | "similar" | "novel" | "ycb" | "user".
        visual_mesh: watertight triangle mesh in O, metres, O's origin at the centre of mass.
        convex_pieces: per convex collision piece, its (n_i, 3) float64 vertices in O (the piece is their hull).
        mass: kg.
        inertia: (3, 3) rotational inertia about the centre of mass, expressed in O, kg m^2.
        friction: Coulomb friction coefficient (static = dynamic).
        rest_rotations: (3, 3) rotations R_WO of everyday stable resting poses on a flat table, most natural first.
        params: generating parameters (JSON-friendly), enough to reproduce the object.
        repairs: what was repaired in a scanned mesh to make it a solid (`station.objects.mesh_repair`), in order.
    """

    name: str
    family: str
    split: str
    visual_mesh: trimesh.Trimesh
    convex_pieces: tuple[np.ndarray, ...]
    mass: float
    inertia: np.ndarray
    friction: float
    rest_rotations: tuple[np.ndarray, ...]
    params: dict[str, Any]
    repairs: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.split not in MODEL_SPLITS:
            raise ValueError(f"ObjectModel {self.name!r}: split must be one of {MODEL_SPLITS}, got {self.split!r}")
        if not (np.isfinite(self.mass) and self.mass > 0.0):
            raise ValueError(f"ObjectModel {self.name!r}: mass must be positive, got {self.mass}")
        if not (np.isfinite(self.friction) and self.friction >= 0.0):
            raise ValueError(f"ObjectModel {self.name!r}: friction must be >= 0, got {self.friction}")
        if np.shape(self.inertia) != (3, 3):
            raise ValueError(f"ObjectModel {self.name!r}: inertia must be 3x3")
        if not self.convex_pieces:
            raise ValueError(f"ObjectModel {self.name!r}: needs at least one convex piece")
        for i, q in enumerate(self.convex_pieces):
            if q.ndim != 2 or q.shape[1] != 3 or q.shape[0] < 4:
                raise ValueError(f"ObjectModel {self.name!r}: convex piece {i} must be (n>=4, 3), got {q.shape}")
        if not self.rest_rotations:
            raise ValueError(f"ObjectModel {self.name!r}: needs at least one rest rotation")
        for R in self.rest_rotations:
            if np.shape(R) != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
                raise ValueError(f"ObjectModel {self.name!r}: rest rotations must be proper rotation matrices")

    # ------------------------------------------------------------------------------------------------------------
    @property
    def bounding_radius(self) -> float:
        """Largest distance of a visual-mesh vertex from the origin of O (the centre of mass), metres."""
        return float(np.max(np.linalg.norm(self.visual_mesh.vertices, axis=1)))

    @property
    def extents(self) -> np.ndarray:
        """Side lengths of the axis-aligned bounding box of the visual mesh in O, metres."""
        return np.asarray(self.visual_mesh.extents, dtype=float)

    @property
    def num_pieces(self) -> int:
        return len(self.convex_pieces)

    @property
    def volume(self) -> float:
        """Volume of the visual mesh, m^3."""
        return float(self.visual_mesh.volume)

    def rest_height(self, R_WO: np.ndarray) -> float:
        """Height of O's origin above the table when the object rests on it with rotation ``R_WO`` (= minus the lowest
        z of the rotated visual mesh)."""
        R = np.asarray(R_WO, dtype=float)
        return float(-np.min(self.visual_mesh.vertices @ R[2, :]))

    def rest_pose(self, index: int = 0, xy: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0,
                  table_z: float = 0.0) -> np.ndarray:
        """4x4 pose X_WO resting in ``rest_rotations[index]``, turned by ``yaw`` about the world z axis, with O above
        ``xy`` on a table whose top is at ``table_z``."""
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ self.rest_rotations[index]
        X = np.eye(4)
        X[:3, :3] = R
        X[:3, 3] = (xy[0], xy[1], table_z + self.rest_height(R))
        return X

    def obj_text_visual(self) -> str:
        """Wavefront OBJ text of the visual mesh (frame O, metres)."""
        m = self.visual_mesh
        return obj_text(m.vertices, m.faces, comment=f"{self.name} visual mesh, frame O (centre of mass), metres")

    def piece_mesh(self, i: int) -> trimesh.Trimesh:
        """Convex piece ``i`` as a closed triangle mesh (its convex hull)."""
        return hull_mesh(self.convex_pieces[i])

    def obj_text_of_piece(self, i: int) -> str:
        """Wavefront OBJ text of convex piece ``i`` (its hull; frame O, metres)."""
        if not 0 <= i < len(self.convex_pieces):
            raise IndexError(f"{self.name} has {len(self.convex_pieces)} convex pieces, asked for piece {i}")
        h = self.piece_mesh(i)
        return obj_text(h.vertices, h.faces, comment=f"{self.name} convex piece {i}, frame O, metres")

    def __repr__(self) -> str:
        return (
            f"ObjectModel(name={self.name!r}, family={self.family!r}, split={self.split!r}, mass={self.mass:.4f}, "
            f"pieces={len(self.convex_pieces)}, faces={len(self.visual_mesh.faces)}, "
            f"extents={np.round(self.extents, 4).tolist()})"
        )


def build_object_model(
    *,
    name: str,
    family: str,
    split: str,
    visual_mesh: trimesh.Trimesh,
    convex_pieces: list[np.ndarray] | tuple[np.ndarray, ...],
    density: float,
    friction: float,
    rest_rotations: list[np.ndarray] | tuple[np.ndarray, ...],
    params: dict[str, Any],
    repairs: tuple[str, ...] | list[str] = (),
) -> ObjectModel:
    """Assemble an ObjectModel from geometry in any frame whose axes are O's: mass and inertia come from the
    watertight ``visual_mesh`` and ``density`` (kg/m^3), then mesh and pieces are shifted so that O = centre of mass.
    ``rest_rotations`` are unaffected by the shift."""
    if not visual_mesh.is_watertight:
        raise ValueError(f"{name}: visual mesh is not watertight; mass properties would be meaningless")
    if not (np.isfinite(density) and density > 0.0):
        raise ValueError(f"{name}: density must be positive, got {density}")
    mesh = visual_mesh.copy()
    props = trimesh.triangles.mass_properties(mesh.triangles, density=float(density))
    volume = float(props.volume)
    if not volume > 0.0:
        raise ValueError(f"{name}: visual mesh has non-positive volume {volume}")
    com = np.asarray(props.center_mass, dtype=float)
    mesh.apply_translation(-com)
    # Recompute about the shifted origin: removes round-off in the parallel-axis shift.
    props = trimesh.triangles.mass_properties(mesh.triangles, density=float(density), center_mass=np.zeros(3))
    inertia = np.asarray(props.inertia, dtype=float)
    inertia = 0.5 * (inertia + inertia.T)
    mesh = _share(mesh)
    pieces = tuple(_frozen(np.asarray(q, dtype=float) - com) for q in convex_pieces)
    full_params = dict(params)
    full_params["density"] = float(density)
    full_params["friction"] = float(friction)
    return ObjectModel(
        name=name,
        family=family,
        split=split,
        visual_mesh=mesh,
        convex_pieces=pieces,
        mass=float(props.mass),
        inertia=_frozen(inertia),
        friction=float(friction),
        rest_rotations=tuple(_frozen(R) for R in rest_rotations),
        params=full_params,
        repairs=tuple(repairs),
    )
