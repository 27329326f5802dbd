"""The procedural object library and its splits.

- ``seen``: the training families with their default parameter ranges: eight named families and ``assembly``
  (random unions of bars and cylinders), the generic shapes that sim-trained grasp detectors learn from.
- ``similar``: the same families with other parameter ranges (other sizes and aspect ratios) and other seeds.
- ``novel``: families never used for training.
- ``ycb``: not procedural: the YCB scans (`station.objects.ycb`), for evaluation only; ``list_objects`` and
  ``make_object`` hand its names ("ycb/003_cracker_box") on to that module.
- ``corpus`` and ``corpus_val``: the training corpus's training and validation shapes (`station.objects.corpus`;
  names "corpus/<source>_<index>"), for training data only.

Objects are named ``"<split>/<family>_<index:02d>"`` (e.g. ``"novel/torus_02"``). An object is a pure function of
its name: the random generator is seeded with a CRC-32 of the name (stable across runs and machines, unlike
Python's ``hash``), so ``make_object(name)`` always builds the same geometry. Results are memoised.
"""

import functools
import zlib

import numpy as np

from station.objects.model import ObjectModel, build_object_model
from station.objects.procedural import make_shape

SPLITS = ("seen", "similar", "novel")  # the procedural splits
CORPUS_SPLITS = ("corpus", "corpus_val")  # the training corpus (station.objects.corpus)
ALL_SPLITS = (*SPLITS, "ycb", *CORPUS_SPLITS)

# Bump when a change to the generators is meant to change the objects (it is part of every seed).
LIBRARY_VERSION = 1

# Mass is kept in this range (kg) by adjusting the drawn density where needed.
MASS_RANGE = (0.02, 0.45)

# split -> family -> (number of objects, parameter-range overrides on the family defaults)
_PLAN: dict[str, dict[str, tuple[int, dict[str, tuple]]]] = {
    "seen": {
        "box": (5, {}),
        "cylinder": (5, {}),
        "ellipsoid": (4, {}),
        "bottle": (5, {}),
        "mug": (5, {}),
        "bowl": (4, {}),
        "banana": (4, {}),
        "l_shape": (4, {}),
        "assembly": (10, {}),
    },
    "similar": {
        "box": (5, {"size_a": (0.09, 0.14), "size_b": (0.025, 0.045), "size_c": (0.02, 0.035)}),
        "cylinder": (5, {"radius": (0.03, 0.04), "height": (0.035, 0.07)}),
        "ellipsoid": (4, {"semi_a": (0.045, 0.065), "ratio_ba": (0.45, 0.6), "ratio_cb": (0.7, 1.0)}),
        "bottle": (
            5,
            {
                "body_radius": (0.034, 0.04),
                "body_height": (0.05, 0.08),
                "shoulder_height": (0.02, 0.035),
                "neck_radius": (0.012, 0.017),
                "neck_height": (0.012, 0.02),
            },
        ),
        "mug": (
            5,
            {"outer_radius": (0.04, 0.046), "height": (0.055, 0.075), "handle_radius": (0.014, 0.02),
             "wall": (0.005, 0.007)},
        ),
        "bowl": (4, {"outer_radius": (0.065, 0.08), "base_angle_deg": (20.0, 28.0), "rim_angle_deg": (55.0, 68.0)}),
        "banana": (4, {"length": (0.09, 0.12), "bend_deg": (100.0, 130.0), "radius": (0.017, 0.021)}),
        "l_shape": (
            4,
            {"long_arm": (0.06, 0.09), "short_arm": (0.04, 0.06), "width": (0.03, 0.045), "thickness": (0.025, 0.04)},
        ),
        "assembly": (5, {"parts": (3, 4), "part_length": (0.025, 0.07), "part_width": (0.012, 0.035)}),
    },
    "novel": {
        "torus": (5, {}),
        "blob": (5, {}),
        "t_shape": (4, {}),
        "prism": (5, {}),
        "pill": (4, {}),
        "cone": (4, {}),
        "dumbbell": (4, {}),
        "cross": (5, {}),
    },
}


def _check_split(split: str) -> dict[str, tuple[int, dict[str, tuple]]]:
    if split not in _PLAN:
        raise ValueError(f"unknown object split {split!r}; valid splits: {SPLITS}")
    return _PLAN[split]


def families_of_split(split: str) -> list[str]:
    """Family names used by ``split``, in library order."""
    return list(_check_split(split))


def list_objects(split: str) -> list[str]:
    """All object names of ``split``, e.g. ``["seen/box_00", ..., "seen/l_shape_03"]``."""
    if split == "ycb":
        from station.objects import ycb

        return ycb.list_ycb()
    if split in CORPUS_SPLITS:
        from station.objects import corpus

        return corpus.corpus_names(split)
    return [f"{split}/{family}_{i:02d}" for family, (count, _) in _check_split(split).items() for i in range(count)]


def _parse(name: str) -> tuple[str, str, int]:
    if not isinstance(name, str) or "/" not in name:
        raise ValueError(f"bad object name {name!r}: expected '<split>/<family>_<index>' with split in {SPLITS}")
    split, rest = name.split("/", 1)
    if split not in _PLAN:
        raise ValueError(f"bad object name {name!r}: unknown split {split!r}; valid splits: {SPLITS}")
    family, _, index = rest.rpartition("_")
    plan = _PLAN[split]
    if family not in plan:
        raise ValueError(
            f"bad object name {name!r}: split {split!r} has no family {family!r}; families: {list(plan)} "
            f"(valid splits: {SPLITS})"
        )
    count = plan[family][0]
    if not (index.isdigit() and len(index) == 2 and int(index) < count):
        raise ValueError(
            f"bad object name {name!r}: {split}/{family} has indices 00..{count - 1:02d} (valid splits: {SPLITS})"
        )
    return split, family, int(index)


def object_seed(name: str) -> int:
    """The stable seed of an object name (CRC-32 of its UTF-8 bytes)."""
    return zlib.crc32(name.encode("utf-8"))


@functools.cache
def make_object(name: str) -> ObjectModel:
    """The library object called ``name`` (deterministic from the name alone, memoised; treat it as read-only).

    Raises ValueError naming ``name`` (and listing the valid splits) when it is not a library object.
    """
    if isinstance(name, str) and name.startswith("ycb/"):
        from station.objects import ycb

        try:
            return ycb.make_ycb_object(name)
        except ycb.YcbError as exc:
            raise ValueError(str(exc)) from exc
    if isinstance(name, str) and name.startswith("corpus/"):
        from station.objects import corpus

        try:
            return corpus.make_corpus_object(name)
        except corpus.CorpusError as exc:
            raise ValueError(str(exc)) from exc
    split, family, _ = _parse(name)
    overrides = _PLAN[split][family][1]
    rng = np.random.default_rng([LIBRARY_VERSION, object_seed(name)])
    shape = make_shape(family, rng, overrides)
    volume = float(shape.visual_mesh.volume)
    density = float(np.clip(shape.params["density"], MASS_RANGE[0] / volume, MASS_RANGE[1] / volume))
    params = {**shape.params, "density_drawn": shape.params["density"], "name": name,
              "library_version": LIBRARY_VERSION}
    return build_object_model(
        name=name,
        family=family,
        split=split,
        visual_mesh=shape.visual_mesh,
        convex_pieces=shape.convex_pieces,
        density=density,
        friction=shape.params["friction"],
        rest_rotations=shape.rest_rotations,
        params=params,
    )


def objects_of_split(split: str) -> list[ObjectModel]:
    """Every object of ``split`` (built on first use, then memoised)."""
    return [make_object(name) for name in list_objects(split)]
