"""Objects from the user's mesh files (OBJ, STL, PLY, GLB), with validation, repair and cached convex decomposition.

    obj = load_mesh_object("parts/bracket.stl", scale=0.001)   # a file in millimetres
    objs = load_mesh_folder("parts/")

Every problem with a file raises `MeshLoadError` (a ValueError) whose message names the file and says what is wrong:
missing file, unsupported extension, unreadable file, no faces, a surface that is not closed even after repair,
non-positive volume, too large (with a hint to use ``scale``) or too small.

Scans are repaired first (`station.objects.mesh_repair`: welded seams, slivers, fins, T-junctions, small holes,
winding, several shells); the steps taken are listed in ``ObjectModel.repairs`` (and ``params["repairs"]``).
`check_mesh_file` does the reading and repair alone, without the decomposition, to vet files before a run. Mass is
density x volume unless ``mass`` gives the real one (then the density is what makes it so).

Collision geometry is a CoACD convex decomposition (each hull thinned to at most 64 vertices; a nearly convex mesh
is its own hull) of the mesh simplified within 0.5 % of its size. It is cached on disk, with the stable resting
poses and the repairs, as a small .npz keyed by the SHA-256 of the file's bytes, the scale, the repair version and
the decomposition parameters, in ``cache_dir``, else ``$STATION_CACHE_DIR/convex``, else
``~/.cache/flexlog-station/convex``; a second load of the same file does not run CoACD. The decompositions of
the ``ycb`` split's scans ship with the package (`SHIPPED_CONVEX`, read when the cache lacks an entry), so a fresh
install does not spend the half hour CoACD takes on them.
"""

import dataclasses
import functools
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from station.objects.geometry import (
    MAX_PIECE_VERTICES,
    GeometryError,
    limit_vertices,
    manifold_of_mesh,
    stable_rest_rotations,
    trimesh_of_manifold,
)
from station.objects.mesh_repair import REPAIR_VERSION, MeshRepairError, repair_mesh
from station.objects.model import ObjectModel, build_object_model

SUPPORTED_EXTENSIONS = (".obj", ".stl", ".ply", ".glb")
MAX_FACES = 2_000_000
MAX_EXTENT = 0.5  # m, largest bounding-box side after scaling
MIN_EXTENT = 0.005  # m
CACHE_FORMAT = 2


class MeshLoadError(ValueError):
    """A user mesh file cannot be turned into an object; the message names the file and the problem."""


@dataclass(frozen=True)
class DecompositionParams:
    """CoACD settings (see coacd.run_coacd) plus the per-piece vertex limit. All of them are part of the cache key."""

    threshold: float = 0.05
    max_convex_hull: int = 16
    max_vertices: int = MAX_PIECE_VERTICES
    seed: int = 0
    resolution: int = 2000
    mcts_nodes: int = 20
    mcts_iterations: int = 150
    mcts_max_depth: int = 3
    preprocess_mode: str = "auto"
    preprocess_resolution: int = 50
    convex_tolerance: float = 0.005  # a mesh within this volume fraction of its hull is used as one hull, no CoACD
    # CoACD gets the mesh simplified within this fraction of its bounding-box diagonal (0: as it is): its time grows
    # with the face count, and a detailed scan only slows it down, the pieces being coarse hulls anyway.
    simplify_relative: float = 0.005

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold <= 1.0:
            raise ValueError(f"DecompositionParams.threshold must be in (0, 1], got {self.threshold}")
        if self.max_convex_hull < 1 and self.max_convex_hull != -1:
            raise ValueError(f"DecompositionParams.max_convex_hull must be >= 1 (or -1), got {self.max_convex_hull}")
        if self.max_vertices < 4:
            raise ValueError(f"DecompositionParams.max_vertices must be >= 4, got {self.max_vertices}")


# Read-only decompositions shipped with the package (the ycb split's), found by the same content key as the cache.
SHIPPED_CONVEX = Path(__file__).resolve().parent / "ycb_convex"


def default_cache_dir() -> Path:
    """``$STATION_CACHE_DIR/convex`` if that variable is set, else ``~/.cache/flexlog-station/convex``."""
    root = os.environ.get("STATION_CACHE_DIR")
    if root:
        return Path(root).expanduser() / "convex"
    return Path.home() / ".cache" / "flexlog-station" / "convex"


def mesh_files_in(folder: str | os.PathLike) -> list[Path]:
    """The supported mesh files directly inside ``folder``, sorted by name (extensions matched case-insensitively).

    Raises MeshLoadError when the folder is missing, is not a folder, is empty or holds no supported file.
    """
    folder = Path(folder).expanduser()
    if not folder.exists():
        raise MeshLoadError(f"{folder}: mesh folder not found")
    if not folder.is_dir():
        raise MeshLoadError(f"{folder}: not a folder")
    entries = sorted(p for p in folder.iterdir() if not p.name.startswith("."))
    if not entries:
        raise MeshLoadError(f"{folder}: mesh folder is empty")
    files = [p for p in entries if p.is_file() and p.suffix.lower() in SUPPORTED_EXTENSIONS]
    if not files:
        raise MeshLoadError(
            f"{folder}: no mesh files with a supported extension {SUPPORTED_EXTENSIONS} "
            f"(found {', '.join(p.name for p in entries[:5])}{', ...' if len(entries) > 5 else ''})"
        )
    return files


def load_mesh_folder(folder: str | os.PathLike, **kwargs) -> list[ObjectModel]:
    """Every supported mesh file in ``folder`` (sorted by name) as an ObjectModel; ``kwargs`` go to
    `load_mesh_object`. Files sharing a stem ("cup.obj", "cup.stl") are named after the whole file name."""
    files = mesh_files_in(folder)
    stems = [p.stem for p in files]
    return [
        load_mesh_object(p, name=None if stems.count(p.stem) == 1 else f"user/{p.name}", **kwargs) for p in files
    ]


def load_mesh_object(
    path: str | os.PathLike,
    scale: float = 1.0,
    density: float = 500.0,
    friction: float = 0.8,
    cache_dir: str | os.PathLike | None = None,
    *,
    name: str | None = None,
    decomposition: DecompositionParams | None = None,
    mass: float | None = None,
    mass_source: str = "",
    split: str = "user",
    family: str = "user",
) -> ObjectModel:
    """An ObjectModel from one mesh file.

    Args:
        path: an .obj, .stl, .ply or .glb file (a GLB scene is flattened into one mesh).
        scale: multiplies the file's coordinates to give metres (0.001 for a file in millimetres).
        density: kg/m^3; mass and inertia come from the closed mesh.
        friction: Coulomb friction coefficient.
        cache_dir: where convex decompositions are cached (see `default_cache_dir`).
        name: the object's name; default ``"user/<file stem>"``.
        decomposition: CoACD settings; default `DecompositionParams()`.
        mass: the object's real mass in kg, if known: it replaces density x volume (the density is set to match,
            so the inertia is that of a uniform body of this mass); ``mass_source`` says where it comes from.
        split, family: what the object is recorded as (the YCB set loads through here too).

    The object frame O has the file's axes (scaled) with its origin moved to the centre of mass. Rest rotations
    are the stable poses of the convex hull, most probable first. Loads are memoised per file version and
    arguments (treat the result as read-only).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise MeshLoadError(f"{path}: mesh file not found" if not path.exists() else f"{path}: not a file")
    for arg, value, ok in (("scale", scale, scale > 0), ("density", density, density > 0),
                           ("friction", friction, friction >= 0),
                           ("mass", 1.0 if mass is None else mass, mass is None or mass > 0)):
        if not (np.isfinite(value) and ok):
            raise ValueError(f"load_mesh_object({path.name}): {arg} must be positive and finite, got {value}")
    st = path.stat()
    cache = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    return _load_cached(
        str(path.resolve()), st.st_mtime_ns, st.st_size, float(scale), float(density), float(friction), str(cache),
        name, decomposition or DecompositionParams(), None if mass is None else float(mass), mass_source, split,
        family,
    )


@functools.lru_cache(maxsize=128)
def _load_cached(
    path_str: str, _mtime_ns: int, _size: int, scale: float, density: float, friction: float, cache_dir: str,
    name: str | None, decomposition: DecompositionParams, mass: float | None, mass_source: str, split: str,
    family: str,
) -> ObjectModel:
    path = Path(path_str)
    data = path.read_bytes()
    key = _cache_key(data, scale, decomposition)
    file = Path(cache_dir) / f"{key}.npz"
    cached = _read_cache(file) or _read_cache(SHIPPED_CONVEX / file.name)
    mesh, repairs = read_solid(path, scale, data=data)
    com = np.asarray(mesh.center_mass, dtype=float)
    mesh.apply_translation(-com)
    if cached is not None:
        pieces, rests = [q - com for q in cached[0]], cached[1]
    else:
        try:
            pieces = decompose(mesh, decomposition)
        except Exception as exc:  # CoACD failures come in many types
            raise MeshLoadError(f"{path}: convex decomposition failed ({type(exc).__name__}: {exc})") from exc
        rests = stable_rest_rotations(mesh, max_poses=4, seed=0)
        _write_cache(file, [q + com for q in pieces], rests, mesh, repairs)
    if mass is not None:
        density = mass / float(mesh.volume)
    return build_object_model(
        name=name or f"user/{path.stem}",
        family=family,
        split=split,
        visual_mesh=mesh,
        convex_pieces=pieces,
        density=density,
        friction=friction,
        rest_rotations=rests,
        repairs=repairs,
        params={
            "path": str(path),
            "sha256": hashlib.sha256(data).hexdigest(),
            "scale": scale,
            "decomposition": dataclasses.asdict(decomposition),
            "repairs": list(repairs),
            "mass_source": mass_source or ("given mass" if mass is not None else "density x volume"),
        },
    )


@dataclass(frozen=True)
class MeshCheck:
    """What `check_mesh_file` found: the repairs a load makes, the solid's volume (m^3) and bounding box (m)."""

    path: Path
    repairs: tuple[str, ...]
    volume: float
    extents: tuple[float, float, float]


def check_mesh_file(path: str | os.PathLike, scale: float = 1.0,
                    cache_dir: str | os.PathLike | None = None) -> MeshCheck:
    """Reads and repairs one mesh file as `load_mesh_object` does, without the convex decomposition (a file whose
    decomposition is cached was checked when it was made, so only its record is read). Raises MeshLoadError naming
    the file and the problem."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise MeshLoadError(f"{path}: mesh file not found" if not path.exists() else f"{path}: not a file")
    data = path.read_bytes()
    cache = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    name = f"{_cache_key(data, scale, DecompositionParams())}.npz"
    record = _read_record(cache / name) or _read_record(SHIPPED_CONVEX / name)
    if record is not None:
        return MeshCheck(path, *record)
    mesh, repairs = read_solid(path, scale, data=data)
    return MeshCheck(path, repairs, float(mesh.volume), tuple(float(e) for e in mesh.extents))


def read_closed_mesh(path: str | os.PathLike, scale: float = 1.0, data: bytes | None = None) -> trimesh.Trimesh:
    """Read, scale, validate and repair one mesh file into a closed (watertight) triangle mesh of positive volume,
    in metres. Raises MeshLoadError naming the file and the problem."""
    return read_solid(path, scale, data)[0]


def read_solid(path: str | os.PathLike, scale: float = 1.0,
               data: bytes | None = None) -> tuple[trimesh.Trimesh, tuple[str, ...]]:
    """`read_closed_mesh` and the repairs it made (`station.objects.mesh_repair`), in the order made."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise MeshLoadError(f"{path}: unsupported mesh extension {path.suffix!r}; supported: {SUPPORTED_EXTENSIONS}")
    if data is None:
        if not path.is_file():
            raise MeshLoadError(f"{path}: mesh file not found")
        data = path.read_bytes()
    if not data.strip():
        raise MeshLoadError(f"{path}: file is empty")
    try:
        loaded = trimesh.load(str(path), file_type=ext[1:], force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for broken files
        kind = ext[1:].upper()
        raise MeshLoadError(f"{path}: cannot read it as a {kind} file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshLoadError(
            f"{path}: no triangle faces could be read (the file is broken, is not a valid "
            f"{ext[1:].upper()} mesh, or holds only points or lines)"
        )
    n_faces = len(loaded.faces)
    if n_faces > MAX_FACES:
        raise MeshLoadError(f"{path}: mesh is huge ({n_faces} faces > {MAX_FACES}); simplify it first")
    vertices = np.asarray(loaded.vertices, float) * scale
    faces = np.asarray(loaded.faces, np.int64)
    if not np.all(np.isfinite(vertices)):
        raise MeshLoadError(f"{path}: mesh has NaN or infinite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshLoadError(f"{path}: faces refer to vertices the file does not have")
    extents = np.ptp(vertices[np.unique(faces)], axis=0)
    if extents.max() > MAX_EXTENT:
        raise MeshLoadError(
            f"{path}: mesh is huge: {extents.max():.3g} m across after scale={scale:g} (limit {MAX_EXTENT} m); "
            f"if the file is in millimetres pass scale=0.001 (centimetres: scale=0.01), or use the `scale` option"
        )
    if extents.max() < MIN_EXTENT:
        raise MeshLoadError(
            f"{path}: mesh is tiny: {extents.max() * 1000:.3g} mm across after scale={scale:g} "
            f"(at least {MIN_EXTENT * 1000:g} mm); if the file is in another unit use the `scale` option"
        )
    try:
        with np.errstate(invalid="ignore", divide="ignore"):  # a flat mesh has zero volume: caught below
            result = repair_mesh(vertices, faces, soup=ext == ".stl")
    except MeshRepairError as exc:
        raise MeshLoadError(f"{path}: mesh {exc}") from exc
    mesh = result.mesh
    volume = float(mesh.volume)
    if not volume > 1e-12:
        raise MeshLoadError(f"{path}: mesh encloses no volume ({volume:.3g} m^3); it must be a solid")
    return mesh, tuple(result.steps)


# ----------------------------------------------------------------------------------------------------------------
# Convex decomposition and its cache.


def _cache_key(data: bytes, scale: float, decomposition: DecompositionParams) -> str:
    h = hashlib.sha256()
    h.update(data)
    h.update(json.dumps({"format": CACHE_FORMAT, "repair": REPAIR_VERSION, "scale": repr(float(scale)),
                         "decomposition": dataclasses.asdict(decomposition)}, sort_keys=True).encode())
    return h.hexdigest()


def _read_cache(file: Path) -> tuple[list[np.ndarray], list[np.ndarray]] | None:
    """Convex pieces (in the scaled file frame) and rest rotations of a cache entry, or None."""
    if not file.is_file():
        return None
    try:
        with np.load(file, allow_pickle=False) as z:
            vertices = np.asarray(z["vertices"], np.float64)
            counts = np.asarray(z["counts"], np.int64)
            rests = np.asarray(z["rest_rotations"], np.float64)
        if (vertices.ndim != 2 or vertices.shape[1] != 3 or counts.sum() != len(vertices) or np.any(counts < 4)
                or rests.ndim != 3 or rests.shape[1:] != (3, 3) or len(rests) == 0):
            return None
        return np.split(vertices, np.cumsum(counts)[:-1]), list(rests)
    except (OSError, ValueError, KeyError, EOFError):
        return None  # unreadable cache entry: recompute and overwrite it


def _read_record(file: Path) -> tuple[tuple[str, ...], float, tuple[float, float, float]] | None:
    """The repairs, volume and extents stored with a cache entry, or None."""
    if _read_cache(file) is None:
        return None
    try:
        with np.load(file, allow_pickle=False) as z:
            record = json.loads(str(z["record"]))
        return tuple(record["repairs"]), float(record["volume"]), tuple(float(e) for e in record["extents"])
    except (OSError, ValueError, KeyError, TypeError, EOFError):
        return None


def _write_cache(file: Path, pieces: list[np.ndarray], rests: list[np.ndarray], mesh: trimesh.Trimesh,
                 repairs: tuple[str, ...]) -> None:
    record = json.dumps({"repairs": list(repairs), "volume": float(mesh.volume),
                         "extents": [float(e) for e in mesh.extents]})
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=file.parent, suffix=".npz.tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, vertices=np.vstack(pieces), counts=np.array([len(q) for q in pieces]),
                                rest_rotations=np.stack(rests), record=np.array(record))
        os.chmod(tmp, 0o644)
        os.replace(tmp, file)
    except OSError:
        pass  # an unwritable cache location only costs time


def clear_memory_cache() -> None:
    """Forget the in-process memo of loaded user meshes (the on-disk convex cache is kept)."""
    _load_cached.cache_clear()


def decompose(mesh: trimesh.Trimesh, params: DecompositionParams | None = None) -> list[np.ndarray]:
    """Convex pieces (vertex arrays, at most ``params.max_vertices`` each) covering a closed mesh: its hull when the
    mesh is (nearly) convex, else a CoACD decomposition of the mesh simplified within ``params.simplify_relative``
    of its bounding-box diagonal."""
    params = params or DecompositionParams()
    hull = mesh.convex_hull
    if mesh.volume >= (1.0 - params.convex_tolerance) * hull.volume:
        return [limit_vertices(hull.vertices, params.max_vertices, keep_volume=True)]
    import coacd  # imported here: it prints a banner and is only needed on a cache miss

    coarse = mesh
    if params.simplify_relative > 0:
        try:
            coarse = trimesh_of_manifold(
                manifold_of_mesh(mesh).simplify(params.simplify_relative * float(np.linalg.norm(mesh.extents))))
        except GeometryError:
            coarse = mesh
    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(coarse.vertices, np.float64), np.asarray(coarse.faces, np.int32)),
        threshold=params.threshold,
        max_convex_hull=params.max_convex_hull,
        preprocess_mode=params.preprocess_mode,
        preprocess_resolution=params.preprocess_resolution,
        resolution=params.resolution,
        mcts_nodes=params.mcts_nodes,
        mcts_iterations=params.mcts_iterations,
        mcts_max_depth=params.mcts_max_depth,
        seed=params.seed,
    )
    pieces = []
    for vertices, _faces in parts:
        try:
            pieces.append(limit_vertices(np.asarray(vertices, np.float64), params.max_vertices, keep_volume=True))
        except GeometryError:
            continue  # a flat sliver
    if not pieces:
        raise GeometryError("CoACD returned no pieces with volume")
    return pieces
