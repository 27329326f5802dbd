"""The training corpus: over a thousand distinct shapes for learning grasps, none of the evaluation sets.

    from station.objects import list_objects, make_object
    list_objects("corpus")        # training shapes: ["corpus/urdf_0001", ..., "corpus/revolved_0099"]
    list_objects("corpus_val")    # validation shapes: every 10th index of each source
    make_object("corpus/box_0007")

Sources (`SOURCES`; names are ``"corpus/<source>_<index:04d>"``):

- ``urdf``: pybullet's ``random_urdfs``, 1,000 procedurally generated objects, each a union of convex parts (the
  pybullet wheel, zlib licence, is the optional ``train`` extra). Read from the installed wheel, never copied.
  Each part is one convex piece, grown by `URDF_GROWTH` so that parts which only touch fuse. The meshes are scaled
  as their URDFs say, then by a drawn factor. `URDF_EXCLUDED` lists the ids the corpus leaves out, with reasons.
- household-size instances of the training families (``box``, ``cylinder``, ``bottle``, ...): the ``seen``
  families drawn over the sizes of real household objects (boxes up to 17 cm wide, which only side grasps hold).
- ``superquadric``: superellipsoids with exponents 0.25-1.4 (boxy to octahedral, convex: one piece).
- ``revolved``: solids of revolution of a random smooth radius profile (jars, vases, spools), one convex frustum
  piece per pair of rings.

The ``novel`` families and the ``ycb`` scans are never drawn here. An object is a pure function of its name (seeded
with the CRC-32 of the name, like the procedural library), and memoised by the library.
"""

import functools
import zlib
from pathlib import Path

import numpy as np
import trimesh
from scipy.interpolate import PchipInterpolator

from station.objects.data_packages import package_folder
from station.objects.geometry import (
    MAX_PIECE_VERTICES,
    GeometryError,
    face_down_phase,
    hull_vertices,
    limit_vertices,
    ring,
    union_of_pieces,
)
from station.objects.model import ObjectModel, build_object_model
from station.objects.procedural import _MATERIAL, _scaled_and_turned_to_rest, make_shape

CORPUS_VERSION = 1  # part of every seed: bump when a change is meant to change the shapes
VAL_EVERY = 10  # index % VAL_EVERY == 0: a validation shape
PYBULLET = "pybullet==3.2.7"
URDF_COUNT = 1000
URDF_GROWTH = 0.0005  # m each part is grown outward, so that parts sharing a face fuse into one body
URDF_SCALE = (0.8, 1.25)  # drawn factor on the URDF's own mesh scale
MAX_PIECES = 16  # collision pieces per object, as many as the scanned objects get
MASS_RANGE = (0.02, 0.6)  # kg, the range of the YCB objects a 2F-85 holds

# The household-size families: each seen family's builder, drawn over these ranges (sizes in m).
HOUSEHOLD: dict[str, tuple[int, dict[str, tuple]]] = {
    "box": (100, {"size_a": (0.05, 0.22), "size_b": (0.03, 0.17), "size_c": (0.015, 0.09)}),
    "cylinder": (60, {"radius": (0.015, 0.05), "height": (0.04, 0.2)}),
    "ellipsoid": (40, {"semi_a": (0.025, 0.09), "ratio_ba": (0.4, 1.0), "ratio_cb": (0.4, 1.0)}),
    "bottle": (
        60,
        {"body_radius": (0.02, 0.045), "body_height": (0.05, 0.17), "shoulder_height": (0.015, 0.04),
         "neck_radius": (0.008, 0.018), "neck_height": (0.01, 0.04), "max_height": (0.25, 0.25)},
    ),
    "mug": (40, {"outer_radius": (0.03, 0.048), "height": (0.06, 0.12), "handle_radius": (0.014, 0.03)}),
    "bowl": (30, {"outer_radius": (0.05, 0.09), "base_angle_deg": (20.0, 35.0), "rim_angle_deg": (55.0, 90.0)}),
    "banana": (30, {"length": (0.09, 0.2), "bend_deg": (60.0, 130.0), "radius": (0.012, 0.024)}),
    "l_shape": (
        40,
        {"long_arm": (0.06, 0.18), "short_arm": (0.04, 0.1), "width": (0.02, 0.06), "thickness": (0.012, 0.05)},
    ),
    "assembly": (
        100,
        {"parts": (2, 4), "part_length": (0.025, 0.15), "part_width": (0.012, 0.06), "max_extent": (0.22, 0.22)},
    ),
}
SUPERQUADRICS = 100
REVOLVED = 100

SOURCES: dict[str, int] = {"urdf": URDF_COUNT, **{k: n for k, (n, _) in HOUSEHOLD.items()},
                           "superquadric": SUPERQUADRICS, "revolved": REVOLVED}

# random_urdfs ids left out, with the reason: more parts than MAX_PIECES, parts that do not touch, or a broken part
# (`check_urdfs` derives them again).
URDF_EXCLUDED: dict[int, str] = {
    37: '53 parts', 72: '84 parts', 86: '100 parts', 109: '89 parts', 110: '60 parts', 123: '123 parts',
    127: '56 parts', 134: '81 parts', 167: '46 parts', 168: 'non-finite vertices', 178: '85 parts',
    217: 'falls apart into 2 bodies', 230: '49 parts', 232: '37 parts', 267: '51 parts', 278: '64 parts',
    284: '52 parts', 292: '42 parts', 295: '22 parts', 297: '26 parts', 302: '96 parts', 304: '41 parts',
    315: '62 parts', 316: '42 parts', 321: '37 parts', 338: '52 parts', 350: '34 parts', 355: '87 parts',
    357: '43 parts', 360: '104 parts', 362: '51 parts', 378: '78 parts', 384: '48 parts', 395: '100 parts',
    429: '94 parts', 433: '80 parts', 439: '79 parts', 444: '63 parts', 454: '38 parts', 479: '70 parts',
    497: 'falls apart into 2 bodies', 503: '126 parts', 505: '51 parts', 507: '53 parts', 524: '83 parts',
    546: '49 parts', 552: '47 parts', 556: 'falls apart into 2 bodies', 570: '44 parts', 578: '21 parts',
    580: '46 parts', 602: '66 parts', 668: 'falls apart into 2 bodies', 703: '54 parts', 706: '40 parts',
    741: '49 parts', 748: '51 parts', 777: '104 parts', 781: 'falls apart into 2 bodies', 782: '127 parts',
    784: '26 parts', 795: '68 parts', 806: '98 parts', 815: '18 parts', 817: '46 parts', 824: '19 parts',
    840: 'falls apart into 3 bodies', 853: '58 parts', 858: '117 parts', 859: '46 parts', 882: '47 parts',
    895: '46 parts', 897: '37 parts', 922: '60 parts', 933: '57 parts', 990: '85 parts',
}


class CorpusError(RuntimeError):
    """A corpus source is missing (pybullet not installed) or a name is not a corpus object."""


@functools.cache
def urdf_dir() -> Path:
    """pybullet_data's random_urdfs folder (the `train` extra), found without importing pybullet."""
    return package_folder("pybullet_data", "random_urdfs", PYBULLET, CorpusError)


def corpus_names(split: str = "corpus") -> list[str]:
    """The training (``"corpus"``) or validation (``"corpus_val"``) shape names, source by source."""
    if split not in ("corpus", "corpus_val"):
        raise ValueError(f"corpus split must be 'corpus' or 'corpus_val', got {split!r}")
    val = split == "corpus_val"
    return [f"corpus/{source}_{i:04d}" for source, n in SOURCES.items() for i in range(n)
            if (i % VAL_EVERY == 0) == val and not (source == "urdf" and i in URDF_EXCLUDED)]


def corpus_subset(n: int) -> list[str]:
    """The first `n` training shapes in one fixed shuffled order, so a smaller corpus is a subset of every larger
    one and mixes the sources in proportion."""
    names = corpus_names("corpus")
    if not 1 <= n <= len(names):
        raise CorpusError(f"corpus subset size must be in [1, {len(names)}] (the training shapes), got {n}")
    order = np.random.default_rng(20261222).permutation(len(names))
    return [names[i] for i in order[:n]]


def parse_name(name: str) -> tuple[str, int]:
    """(source, index) of a corpus name; CorpusError naming what is wrong otherwise."""
    if not isinstance(name, str) or not name.startswith("corpus/"):
        raise CorpusError(f"bad corpus object name {name!r}: expected 'corpus/<source>_<index>', e.g. "
                          "'corpus/urdf_0001'")
    source, _, index = name[len("corpus/"):].rpartition("_")
    if source not in SOURCES:
        raise CorpusError(f"bad corpus object name {name!r}: unknown source {source!r}; sources: {list(SOURCES)}")
    if not (index.isdigit() and len(index) == 4 and int(index) < SOURCES[source]):
        raise CorpusError(f"bad corpus object name {name!r}: {source} has indices 0000..{SOURCES[source] - 1:04d}")
    if source == "urdf" and int(index) in URDF_EXCLUDED:
        raise CorpusError(f"corpus object {name!r} is excluded: {URDF_EXCLUDED[int(index)]}")
    return source, int(index)


def make_corpus_object(name: str) -> ObjectModel:
    """The corpus object called `name` (deterministic from the name alone)."""
    source, index = parse_name(name)
    rng = np.random.default_rng([CORPUS_VERSION, zlib.crc32(name.encode("utf-8"))])
    if source == "urdf":
        pieces, params = _urdf_pieces(index, rng)
    elif source == "superquadric":
        pieces, params = _superquadric_pieces(rng)
    elif source == "revolved":
        pieces, params = _revolved_pieces(rng)
    else:
        return _household(name, source, rng)
    pieces, rests, _ = _scaled_and_turned_to_rest(pieces, max_extent=np.inf)
    mesh = union_of_pieces(pieces)
    density = _density(rng, float(mesh.volume))
    friction = float(rng.uniform(*_MATERIAL["friction"]))
    return build_object_model(name=name, family=source, split="corpus", visual_mesh=mesh,
                              convex_pieces=pieces, density=density, friction=friction, rest_rotations=rests,
                              params={**params, "name": name, "corpus_version": CORPUS_VERSION})


def _density(rng: np.random.Generator, volume: float) -> float:
    drawn = float(rng.uniform(*_MATERIAL["density"]))
    return float(np.clip(drawn, MASS_RANGE[0] / volume, MASS_RANGE[1] / volume))


def _household(name: str, family: str, rng: np.random.Generator) -> ObjectModel:
    shape = make_shape(family, rng, HOUSEHOLD[family][1])
    density = _density(rng, float(shape.visual_mesh.volume))
    return build_object_model(name=name, family=family, split="corpus", visual_mesh=shape.visual_mesh,
                              convex_pieces=shape.convex_pieces, density=density,
                              friction=shape.params["friction"], rest_rotations=shape.rest_rotations,
                              params={**shape.params, "name": name, "corpus_version": CORPUS_VERSION})


def urdf_parts(index: int) -> list[np.ndarray]:
    """The convex parts of random_urdfs object `index` in metres (the URDF's mesh scale), each its hull's vertices.
    Raises GeometryError when a part is not a finite solid."""
    path = urdf_dir() / f"{index:03d}" / f"{index:03d}.obj"
    if not path.is_file():
        raise CorpusError(f"{path} is missing; reinstall {PYBULLET}")
    mesh = trimesh.load(path, force="mesh", process=False)
    mesh.apply_scale(_urdf_scale(path.with_suffix(".urdf")))
    parts = []
    for body in mesh.split(only_watertight=False):
        if not np.isfinite(body.vertices).all():
            raise GeometryError(f"{path.name}: a part has non-finite vertices")
        parts.append(hull_vertices(body.vertices))
    if not parts:
        raise GeometryError(f"{path.name}: no parts")
    return parts


def _urdf_scale(urdf: Path) -> float:
    import xml.etree.ElementTree as ET

    mesh = ET.parse(urdf).getroot().find("./link/visual/geometry/mesh")
    scales = {float(s) for s in (mesh.get("scale", "1 1 1") if mesh is not None else "1 1 1").split()}
    if len(scales) != 1:
        raise GeometryError(f"{urdf.name}: non-uniform mesh scale {sorted(scales)}")
    return scales.pop()


def _grown(points: np.ndarray, by: float) -> np.ndarray:
    centre = points.mean(axis=0)
    d = points - centre
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return centre + d * (1.0 + by / np.maximum(n, 1e-9))


def _urdf_pieces(index: int, rng: np.random.Generator) -> tuple[list[np.ndarray], dict]:
    parts = urdf_parts(index)
    if len(parts) > MAX_PIECES:
        raise GeometryError(f"random_urdfs {index:03d}: {len(parts)} parts > {MAX_PIECES} collision pieces")
    scale = float(rng.uniform(*URDF_SCALE))
    pieces = [limit_vertices(_grown(q * scale, URDF_GROWTH), MAX_PIECE_VERTICES) for q in parts]
    return pieces, {"source": f"pybullet_data/random_urdfs/{index:03d}", "scale": scale, "parts": len(parts)}


def _superquadric_pieces(rng: np.random.Generator) -> tuple[list[np.ndarray], dict]:
    a, b, c = sorted(rng.uniform(0.015, 0.09, size=3), reverse=True)
    e1, e2 = rng.uniform(0.25, 1.4, size=2)
    eta = np.linspace(-np.pi / 2, np.pi / 2, 9)
    omega = np.linspace(-np.pi, np.pi, 16, endpoint=False) + np.pi / 16
    E, W = np.meshgrid(eta, omega, indexing="ij")

    def f(x, e):
        return np.sign(x) * np.abs(x) ** e

    points = np.stack([a * f(np.cos(E), e1) * f(np.cos(W), e2), b * f(np.cos(E), e1) * f(np.sin(W), e2),
                       c * f(np.sin(E), e1)], axis=-1).reshape(-1, 3)
    piece = limit_vertices(np.unique(np.round(points, 6), axis=0), MAX_PIECE_VERTICES, keep_volume=True)
    return [piece], {"semi_axes": [float(a), float(b), float(c)], "exponents": [float(e1), float(e2)]}


def _revolved_pieces(rng: np.random.Generator) -> tuple[list[np.ndarray], dict]:
    height = float(rng.uniform(0.04, 0.22))
    knots = int(rng.integers(3, 7))
    radii = rng.uniform(0.01, 0.042, size=knots)
    z = np.linspace(0.0, height, 13)
    r = PchipInterpolator(np.linspace(0.0, height, knots), radii)(z)  # shape-preserving: no overshoot below 0
    n_az = 24
    rings = [ring(n_az, (0.0, 0.0, zi), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), float(ri), phase=face_down_phase(n_az))
             for zi, ri in zip(z, r, strict=True)]
    pieces = []
    for i in range(len(rings) - 1):  # each frustum reaches a little into the next, so the union fuses
        lo = rings[i] if i == 0 else rings[i] - [0.0, 0.0, 0.0005]
        hi = rings[i + 1] if i == len(rings) - 2 else rings[i + 1] + [0.0, 0.0, 0.0005]
        pieces.append(np.vstack([lo, hi]))
    return pieces, {"height": height, "profile_radii": [float(x) for x in radii]}


def check_urdfs() -> dict[int, str]:
    """Every random_urdfs id that cannot be a corpus object, with the reason (what `URDF_EXCLUDED` must hold)."""
    bad = {}
    for index in range(URDF_COUNT):
        try:
            pieces, _ = _urdf_pieces(index, np.random.default_rng(0))
            union_of_pieces(pieces)
        except GeometryError as e:
            bad[index] = str(e)
    return bad
