"""Sharded, resumable generation of FlexLoG's regional training data.

Each scene (index s) gets its own seed derived from (config.seed, s): its objects (the `seen` split), clutter mode,
settled poses, camera poses and depth noise all follow from it, so any shard can be regenerated alone. Shard i
covers scenes [i * shard_size, (i + 1) * shard_size) and is written atomically as ``shard_00000.npz`` holding

    points_L: (R, N, 3) float16, region frame L, metres
    theta_bin, theta_residual, width_log, anchor_soft, offset, offset_mask: the LoGTargets arrays (R leading)
    label_R, label_offset, label_count, label_theta, shift_angles: the regions' RegionLabelSets (float16 where
        float), from which training re-derives the anchor targets when the anchor shifter moves the anchors
    scene: (R,) int64 scene index; view: (R,) int64 view index within the scene
    heatmap_x: (V, C, rows, cols) float16 heatmap-network input of each view's noisy depth (default HeatmapConfig)
    heatmap_target: (V, r, c) float16 and heatmap_valid: (V, r, c) bool, its target (regional.heatmap_sample)
    graspness_target: (V, r, c) float16, the graspness network's target on the same input (regional.graspness_sample)
    view_scene, view_index: (V,) int64, the scene and view of each heatmap sample

plus one json line in ``manifest.jsonl`` (shard, scenes, regions, views, seconds, failed). Finished shards (their file
exists and loads) are skipped, so a crash loses only the shard in progress.
"""

import dataclasses
import json
import math
import multiprocessing
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed

from flexlog.config import OutFolderError, check_out_folder, load_typed
from flexlog.data.annotate import AnnotationConfig
from flexlog.loss import LoGTargets
from flexlog.regions import RegionConfig
from station.scenario import CameraMount

TARGET_FIELDS = LoGTargets._fields
CLUTTER_MIX = ("alternate", "random", "cluttered", "arranged")
TRAINING_SPLITS = ("seen", "corpus")  # corpus: station.objects.corpus (its validation scenes use corpus_val)


@dataclass
class CameraCap:
    """Where the sampled cameras sit: on a spherical cap around `center` (world, metres).

    distance: [min, max] from the centre; elevation_deg: [min, max] above the table plane; azimuth_deg: half-width
    of the allowed azimuth interval around the +x axis (keeps the camera off the robot at -x); jitter: the look-at
    point is the centre plus a uniform offset in [-jitter, jitter] per axis (z: half of it)."""

    center: list[float] = field(default_factory=lambda: [0.5, 0.0, 0.0])
    distance: list[float] = field(default_factory=lambda: [0.6, 0.9])
    elevation_deg: list[float] = field(default_factory=lambda: [35.0, 75.0])
    azimuth_deg: float = 100.0
    jitter: float = 0.03

    def __post_init__(self):
        _check(len(self.center) == 3, "camera.center must have 3 entries")
        _check(len(self.distance) == 2 and 0.2 <= self.distance[0] <= self.distance[1] <= 3.0,
               f"camera.distance must be [min, max] within [0.2, 3.0] m, got {self.distance}")
        _check(len(self.elevation_deg) == 2 and 5.0 <= self.elevation_deg[0] <= self.elevation_deg[1] <= 89.0,
               f"camera.elevation_deg must be [min, max] within [5, 89], got {self.elevation_deg}")
        _check(0.0 <= self.azimuth_deg <= 180.0, f"camera.azimuth_deg must be in [0, 180], got {self.azimuth_deg}")
        _check(0.0 <= self.jitter <= 0.2, f"camera.jitter must be in [0, 0.2] m, got {self.jitter}")


@dataclass
class DatagenConfig:
    """Everything that decides the generated data (written to ``<out>/config.yaml``).

    seed: base seed (scene seeds derive from it); scenes: total scenes; shard_size: scenes per shard;
    views_per_scene: camera poses per scene; objects: objects per scene (library split `split`: 'seen', or
    'corpus', the training corpus, whose validation scenes draw its validation shapes); val_every: scenes with index
    % val_every == 0 are validation scenes (the trainer's `val_every` must match);
    clutter_mix: 'alternate' (even scenes cluttered, odd arranged), 'random' (seeded draw), or a single mode;
    regions_per_view: k of `make_samples`; region_radius: metres; settle_time: clutter settling (s);
    corpus_shapes: with split 'corpus', the training scenes draw from this many of its training shapes
    (`station.objects.corpus.corpus_subset`; 0 = all), to measure how AP grows with the corpus;
    cache_dir: annotation cache ('' = the default)."""

    seed: int = 0
    scenes: int = 100
    shard_size: int = 10
    views_per_scene: int = 4
    objects: int = 8
    split: str = "seen"
    val_every: int = 10
    clutter_mix: str = "alternate"
    settle_time: float = 1.5
    regions_per_view: int = 128
    region_radius: float = 0.06
    corpus_shapes: int = 0
    camera: CameraCap = field(default_factory=CameraCap)
    annotation: AnnotationConfig = field(default_factory=AnnotationConfig)
    cache_dir: str = ""

    def __post_init__(self):
        _check(not isinstance(self.seed, bool) and isinstance(self.seed, int) and 0 <= self.seed < 2**31,
               f"seed must be an integer in [0, 2^31), got {self.seed!r}")
        _check(self.scenes >= 1, f"scenes must be >= 1, got {self.scenes}")
        _check(self.scenes <= 1_000_000, f"scenes must be <= 1,000,000, got {self.scenes}")
        _check(0.1 <= self.settle_time <= 20.0, f"settle_time must be in [0.1, 20] s, got {self.settle_time}")
        _check(self.shard_size >= 1, f"shard_size must be >= 1, got {self.shard_size}")
        _check(self.views_per_scene >= 1, f"views_per_scene must be >= 1, got {self.views_per_scene}")
        _check(1 <= self.objects <= 30, f"objects must be in [1, 30], got {self.objects}")
        _check(self.split not in ("ycb", "novel", "similar"),
               f"split {self.split!r} is held out for evaluation (the trials and benchmarks); training data is "
               "generated from the 'seen' split or the 'corpus' only")
        _check(self.split in TRAINING_SPLITS, f"split must be one of {TRAINING_SPLITS} (training data), got "
               f"{self.split!r}")
        _check(self.val_every >= 2, f"val_every must be >= 2, got {self.val_every}")
        _check(self.clutter_mix in CLUTTER_MIX, f"clutter_mix must be one of {CLUTTER_MIX}, got {self.clutter_mix!r}")
        _check(1 <= self.regions_per_view <= 4096, f"regions_per_view must be in [1, 4096], got "
               f"{self.regions_per_view}")
        _check(0.01 <= self.region_radius <= 0.3, f"region_radius must be in [0.01, 0.3] m, got {self.region_radius}")
        _check(self.corpus_shapes >= 0, f"corpus_shapes must be >= 0 (0 = all), got {self.corpus_shapes}")
        _check(self.corpus_shapes == 0 or self.split == "corpus",
               f"corpus_shapes applies to split 'corpus' only, got split {self.split!r}")

    @property
    def n_shards(self) -> int:
        return math.ceil(self.scenes / self.shard_size)

    def shard_scenes(self, shard: int) -> range:
        return range(shard * self.shard_size, min((shard + 1) * self.shard_size, self.scenes))


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def load_config(file: str | None = None, text: str | None = None, **overrides) -> DatagenConfig:
    """DatagenConfig from defaults, then `file`, then `text` (YAML), then the non-None `overrides`."""
    config = load_typed(DatagenConfig, file=file, text=text, what="data config")
    changes = {k: v for k, v in overrides.items() if v is not None}
    return validated(dataclasses.replace(config, **changes))


def validated(config: DatagenConfig) -> DatagenConfig:
    """Runs the __post_init__ checks again (the typed YAML loader sets fields after construction)."""
    config.camera.__post_init__()
    config.annotation.__post_init__()
    config.__post_init__()
    return config


def scene_seed(seed: int, scene: int) -> int:
    """A 31-bit seed of scene `scene` under base `seed` (independent of shards and workers)."""
    return int(np.random.default_rng([seed, scene, 7177]).integers(0, 2**31 - 1))


def clutter_mode(config: DatagenConfig, scene: int) -> str:
    if config.clutter_mix == "alternate":
        return ("cluttered", "arranged")[scene % 2]
    if config.clutter_mix == "random":
        return ("cluttered", "arranged")[int(np.random.default_rng([config.seed, scene, 31]).integers(2))]
    return config.clutter_mix


def sample_camera_mounts(cap: CameraCap, n: int, seed: int) -> list[CameraMount]:
    """`n` camera mounts on the cap (uniform in azimuth, elevation and distance), each looking at the cap's centre
    plus jitter."""
    rng = np.random.default_rng([seed, 9001])
    centre = np.asarray(cap.center, dtype=float)
    mounts = []
    for _ in range(n):
        azimuth = math.radians(rng.uniform(-cap.azimuth_deg, cap.azimuth_deg))
        elevation = math.radians(rng.uniform(*cap.elevation_deg))
        distance = rng.uniform(*cap.distance)
        direction = np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                              math.sin(elevation)])
        target = centre + rng.uniform(-cap.jitter, cap.jitter, 3) * np.array([1.0, 1.0, 0.5])
        mounts.append(CameraMount(position=(centre + distance * direction).tolist(), target=target.tolist()))
    return mounts


def scene_split(config: DatagenConfig, scene: int) -> str:
    """The object split scene `scene` draws from: the corpus's validation shapes for its validation scenes."""
    if config.split == "corpus" and scene % config.val_every == 0:
        return "corpus_val"
    return config.split


def scenario_for(config: DatagenConfig, scene: int):
    """The station Scenario of scene `scene`: its seed, objects and clutter mode."""
    from station.scenario import Scenario

    base = Scenario()
    split = scene_split(config, scene)
    names: list[str] = []
    if config.corpus_shapes and split == "corpus":
        from station.objects.corpus import corpus_subset

        pool = corpus_subset(config.corpus_shapes)
        rng = np.random.default_rng([scene_seed(config.seed, scene), 1])
        names = [pool[i] for i in rng.choice(len(pool), size=config.objects, replace=config.objects > len(pool))]
    return dataclasses.replace(
        base, seed=scene_seed(config.seed, scene),
        objects=dataclasses.replace(base.objects, split=split, count=config.objects, names=names),
        clutter=dataclasses.replace(base.clutter, mode=clutter_mode(config, scene), settle_time=config.settle_time))


REGION_FIELDS = ("points_L", *TARGET_FIELDS, "label_R", "label_offset", "label_count", "label_theta",
                 "shift_angles", "scene", "view")
VIEW_FIELDS = ("heatmap_x", "heatmap_target", "heatmap_valid", "graspness_target", "view_scene", "view_index")
_FLOAT16 = ("points_L", "label_R", "label_offset", "shift_angles", "heatmap_x", "heatmap_target", "graspness_target")


def generate_scene(config: DatagenConfig, scene: int) -> dict[str, np.ndarray]:
    """All views of one scene as the shard arrays (module docstring): region arrays (R leading) and view arrays
    (V leading)."""
    from flexlog.anchors import initial_anchors
    from flexlog.data.labels import object_grasps_for, scene_labels
    from flexlog.data.regional import graspness_sample, heatmap_sample, make_samples
    from station.clutter import scene_for
    from station.render import render_scene

    scenario = scenario_for(config, scene)
    seed = scenario.seed
    settled = scene_for(scenario)
    views = render_scene(scenario, settled, mounts=sample_camera_mounts(config.camera, config.views_per_scene, seed))
    anchors = initial_anchors(7)
    region_config = RegionConfig(radius=config.region_radius)
    parts = {k: [] for k in (*REGION_FIELDS, *VIEW_FIELDS)}
    for v, view in enumerate(views):
        grasps = object_grasps_for(view, config.annotation, cache_dir=config.cache_dir or None)
        labels = scene_labels(view, grasps)
        p, t, sets = make_samples(view, labels, anchors, anchors, region_config, k=config.regions_per_view,
                                  seed=seed * 1000 + v, with_label_sets=True)
        for name, a in zip(TARGET_FIELDS, t, strict=True):
            parts[name].append(a)
        parts["points_L"].append(p)
        parts["label_R"].append(sets.R_LG)
        parts["label_offset"].append(sets.offset)
        parts["label_count"].append(sets.count)
        parts["label_theta"].append(sets.theta)
        parts["shift_angles"].append(sets.shift_angles)
        parts["scene"].append(np.full(len(p), scene, dtype=np.int64))
        parts["view"].append(np.full(len(p), v, dtype=np.int64))
        x, target, valid = heatmap_sample(view, labels)
        parts["heatmap_x"].append(x[None])
        parts["heatmap_target"].append(target[None])
        parts["heatmap_valid"].append(valid[None])
        parts["graspness_target"].append(graspness_sample(view, labels, grasps)[0][None])
        parts["view_scene"].append(np.array([scene], np.int64))
        parts["view_index"].append(np.array([v], np.int64))
    return {k: _as_stored(k, np.concatenate(a)) for k, a in parts.items()}


def _as_stored(name: str, a: np.ndarray) -> np.ndarray:
    return a.astype(np.float16) if name in _FLOAT16 else a


def shard_path(out: Path, shard: int) -> Path:
    return Path(out) / f"shard_{shard:05d}.npz"


def shard_done(path: Path) -> bool:
    """True when the shard file exists and loads with all its arrays."""
    try:
        with np.load(path) as data:
            return all(k in data.files for k in (*REGION_FIELDS, *VIEW_FIELDS))
    except (OSError, ValueError, EOFError, KeyError):
        return False


def generate_shard(config: DatagenConfig, out: Path, shard: int, progress=None) -> dict:
    """Generates shard `shard` into `out` (atomically) and returns its manifest record. A failing scene is
    recorded under 'failed' (scene, reason) and skipped."""
    start = time.perf_counter()
    scenes, failed = [], []
    for s in config.shard_scenes(shard):
        try:
            scenes.append(generate_scene(config, s))
        except Exception as e:  # a bad scene must not stop the run
            failed.append({"scene": s, "reason": f"{type(e).__name__}: {e}"})
        if progress is not None:
            progress()
    arrays = {k: np.concatenate([sc[k] for sc in scenes]) for k in scenes[0]} if scenes else _empty_shard()
    path = shard_path(out, shard)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # an interrupted write leaves nothing behind
    scene_range = config.shard_scenes(shard)
    return {"shard": shard, "scenes": [scene_range.start, scene_range.stop], "regions": int(len(arrays["points_L"])),
            "views": int(len(arrays["heatmap_x"])), "seconds": round(time.perf_counter() - start, 3),
            "failed": failed}


def _empty_shard() -> dict[str, np.ndarray]:
    return {k: np.zeros(0, np.float16 if k in _FLOAT16 else np.float32) for k in (*REGION_FIELDS, *VIEW_FIELDS)}


def _worker(args) -> dict:
    config_text, out, shard = args
    config = load_typed(DatagenConfig, text=config_text, what="data config")
    return generate_shard(config, Path(out), shard)


def _prepare_out(config: DatagenConfig, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    text = yaml_dump_typed(config)
    file = out / "config.yaml"
    if file.exists():
        old = file.read_text()
        if old != text:
            import yaml

            a, b = yaml.safe_load(old) or {}, yaml.safe_load(text) or {}
            defaults = yaml.safe_load(yaml_dump_typed(DatagenConfig())) or {}
            # A key the older file lacks matches when the new value is its default (fields added since).
            keys = sorted(k for k in set(a) | set(b) if a.get(k, defaults.get(k)) != b.get(k))
            if keys:
                raise OutFolderError(f"{file} was written by a different config (differing keys: {keys}); use another "
                                 "--out or the same config to resume")
    else:
        tmp = file.with_name(".config.yaml.tmp")
        tmp.write_text(text)
        os.replace(tmp, file)


def scene_object_names(config: DatagenConfig, scene: int) -> list[str]:
    """The library names of the objects scene `scene` pours (without settling or rendering it)."""
    from station.scene import choose_objects

    scenario = scenario_for(config, scene)
    return [o.name for o in choose_objects(scenario.objects, scenario.seed)]


def _annotate_task(args) -> dict:
    name, annotation, cache_dir = args
    from flexlog.data.annotate import annotate_object
    from station.objects.library import make_object

    start = time.perf_counter()
    try:
        annotate_object(make_object(name), annotation, cache_dir=cache_dir)
        error = ""
    except Exception as e:  # recorded: the scenes with this object fail with their own reason
        error = f"{type(e).__name__}: {e}"
    return {"name": name, "seconds": round(time.perf_counter() - start, 3), "error": error}


def annotate_objects(config: DatagenConfig, names: list[str], workers: int = 1, show_progress: bool = True) -> dict:
    """Annotates each object of `names` into the annotation cache (cached ones are read, not redone), spread over
    `workers` processes. Returns {"objects", "seconds", "failed": [{"name", "error"}]}."""
    from tqdm import tqdm

    names = list(dict.fromkeys(names))
    jobs = [(n, config.annotation, config.cache_dir or None) for n in names]
    start = time.perf_counter()
    results = []
    with tqdm(total=len(jobs), unit="object", desc="annotation", disable=not show_progress) as bar:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                results.append(_annotate_task(job))
                bar.update(1)
        else:
            with multiprocessing.get_context("spawn").Pool(workers) as pool:
                for r in pool.imap_unordered(_annotate_task, jobs):
                    results.append(r)
                    bar.update(1)
    return {"objects": len(names), "seconds": round(time.perf_counter() - start, 3),
            "failed": [{"name": r["name"], "error": r["error"]} for r in results if r["error"]]}


def run(config: DatagenConfig, out: str | os.PathLike, workers: int = 1, show_progress: bool = True,
        ray_address: str | None = None) -> list[dict]:
    """Generates the missing shards of `config` into `out`; returns the manifest records written this run.

    First every object the missing scenes pour is annotated (cached per object, spread over the workers), then
    the scenes are settled, rendered and labelled shard by shard. `ray_address`: run both on a Ray cluster
    instead; its nodes need no shared disk (annotations and shards travel through Ray)."""
    from tqdm import tqdm

    out = check_out_folder(out)
    _prepare_out(config, out)
    todo = [i for i in range(config.n_shards) if not shard_done(shard_path(out, i))]
    skipped = config.n_shards - len(todo)
    names = {i: sorted({n for s in config.shard_scenes(i) for n in scene_object_names(config, s)}) for i in todo}
    records = []
    start = time.perf_counter()

    def finished(record):
        records.append(record)
        with open(out / "manifest.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")

    if ray_address:
        annotation = _run_ray(config, out, todo, names, ray_address, finished, show_progress)
    else:
        annotation = annotate_objects(config, [n for i in todo for n in names[i]], workers, show_progress)
        n_scenes = sum(len(config.shard_scenes(i)) for i in todo)
        bar = tqdm(total=n_scenes, unit="scene", disable=not show_progress)
        try:
            if workers <= 1:
                for i in todo:
                    finished(generate_shard(config, out, i, progress=lambda: bar.update(1)))
            else:
                text = yaml_dump_typed(config)
                ctx = multiprocessing.get_context("spawn")
                with ctx.Pool(workers) as pool:
                    for record in pool.imap_unordered(_worker, [(text, str(out), i) for i in todo]):
                        finished(record)
                        bar.update(record["scenes"][1] - record["scenes"][0])
        finally:
            bar.close()
    seconds = time.perf_counter() - start
    regions = sum(r["regions"] for r in records)
    n_failed = sum(len(r["failed"]) for r in records)
    rate = regions / seconds * 3600 if seconds > 0 else 0.0
    print(f"{annotation['objects']} objects annotated or read in {annotation['seconds']:.1f} s "
          f"({len(annotation['failed'])} failed); {len(records)} shards written, {skipped} skipped, {regions} "
          f"regions, {n_failed} failed scenes, {seconds:.1f} s, {rate:.0f} regions/hour")
    for f in annotation["failed"]:
        print(f"annotation failed: {f['name']}: {f['error']}")
    return records


class RayNotInstalled(RuntimeError):
    """`ray_address` was given but Ray is not installed."""


def _run_ray(config: DatagenConfig, out: Path, todo: list[int], names: dict[int, list[str]], address: str,
             finished, show_progress: bool) -> dict:
    """Both phases of `run` on a Ray cluster: objects missing from the local annotation cache are annotated on the
    nodes and written here; each shard task gets its objects' annotations and returns the shard file's bytes."""
    try:
        import ray
    except ImportError as e:
        raise RayNotInstalled("--ray_address needs Ray: pip install -e '.[ray]' (an optional extra)") from e
    import tempfile

    from tqdm import tqdm

    from flexlog.data.annotate import cache_file
    from station.objects.library import make_object

    if not ray.is_initialized():  # a caller may already be connected (a notebook, a test)
        ray.init(address=address)
    cache = Path(config.cache_dir) if config.cache_dir else None

    @ray.remote(num_cpus=1)
    def annotate_remote(name, annotation):
        with tempfile.TemporaryDirectory() as tmp:
            result = _annotate_task((name, annotation, tmp))
            blob = None if result["error"] else cache_file(make_object(name), annotation, tmp).read_bytes()
            return name, blob, result["error"]

    @ray.remote(num_cpus=1)
    def shard_remote(config, shard, file_names, *blobs):
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp) / "grasps"
            folder.mkdir()
            for file_name, blob in zip(file_names, blobs, strict=True):
                (folder / file_name).write_bytes(blob)
            record = generate_shard(dataclasses.replace(config, cache_dir=str(folder)), Path(tmp), shard)
            return record, shard_path(Path(tmp), shard).read_bytes()

    start = time.perf_counter()
    files = {n: cache_file(make_object(n), config.annotation, cache) for n in {n for i in todo for n in names[i]}}
    missing = [n for n, f in files.items() if not f.exists()]
    failed = []
    pending = [annotate_remote.remote(n, config.annotation) for n in missing]
    with tqdm(total=len(pending), unit="object", desc="annotation", disable=not show_progress) as bar:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            name, blob, error = ray.get(ready[0])
            if error:
                failed.append({"name": name, "error": error})
            else:
                _write_atomically(files[name], blob)
            bar.update(1)
    annotation = {"objects": len(files), "seconds": round(time.perf_counter() - start, 3), "failed": failed}
    refs = {n: ray.put(f.read_bytes()) for n, f in files.items() if f.exists()}
    pending = [shard_remote.remote(config, i, [files[n].name for n in names[i] if n in refs],
                                   *[refs[n] for n in names[i] if n in refs]) for i in todo]
    with tqdm(total=len(pending), unit="shard", disable=not show_progress) as bar:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            record, blob = ray.get(ready[0])
            _write_atomically(shard_path(out, record["shard"]), blob)
            finished(record)
            bar.update(1)
    return annotation


def _write_atomically(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
