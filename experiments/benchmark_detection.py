"""Grasp detection quality and speed on rendered held-out scenes: FlexLoG (each guidance) vs the antipodal baseline.

    python -m experiments.benchmark_detection --out runs/benchmark_detection --scenes 30 \
        [--log_checkpoint path/to/log.pt] [--heatmap_checkpoint path/to/heatmap.pt]
    python -m experiments.benchmark_detection --out runs/ablation --scenes 20 --detectors \
        --ablation default=runs/abl/default/log.pt pointnet=runs/abl/pointnet/log.pt   # the model ablation
    python -m experiments.benchmark_detection --out runs/decode_depth --scenes 8 --splits seen novel \
        --seed_offset 2000000 --detectors --decode_depths 0.01 0.02 0.03   # tune the decode depth

For each object split and each held-out seed: pour `--objects` objects of that split onto the table, settle, render
the station camera with its noise model, run every detector on the same depth image, and score the grasps in the
camera frame with the GraspNet-1Billion metric as graspnetAPI computes it, on the known meshes and poses (AP, AP0.8,
AP0.4), and beside it the physical AP (exact ray casts, `flexlog.evaluation.evaluate_physical`). TOAP: mask guidance
from the label image on one visible object per scene (chosen by the seed). Reports detections per second and the
per-stage split. Scenes use seeds `--seed_offset + i`, kept apart from the seeds training data uses (`python -m
flexlog.data` derives 31-bit scene seeds from its base seed; `check_held_out` verifies none of them is a benchmark
seed). Without checkpoints, FlexLoG runs the shipped weights (flexlog/weights). A scene that fails is recorded with
its error and the run goes on. Each scene's record is appended to `--out`/scenes.jsonl as it finishes, so
`--resume` goes on where a run stopped. Writes report.json and report.md (AP with its 95 % interval over scenes, and
FlexLoG-heatmap minus the baseline scene by scene) to `--out`.
"""

import argparse
import dataclasses
import functools
import hashlib
import json
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments.pipeline import station_workspace
from flexlog.baselines.antipodal import AntipodalConfig, AntipodalDetector
from flexlog.detector import SHIPPED_GRASPNESS, SHIPPED_HEATMAP, SHIPPED_LOG, FlexLoG
from flexlog.evaluation import SceneObjects, evaluate_physical, evaluate_scene, scene_point_cloud, toap
from flexlog.geometry import Intrinsics
from flexlog.guidance import Graspness, Heatmap, Mask, Uniform
from station.clutter import resolve_clutter, scene_for
from station.render import RenderedView, render_scene
from station.scenario import load_scenario

SPLITS = ("seen", "similar", "novel", "ycb")


@dataclass
class DetectorEntry:
    name: str
    run: object  # callable(depth, intrinsics, guidance, X_WC, seed) -> Detection (a GraspDetector's detect)
    guidance: object  # default guidance for AP (None for target-only)
    toap: bool = True  # also run mask guidance for TOAP (off for a second guidance of the same detector)
    config: object = None  # the detector's config, whose `workspace` follows each scene's clutter region


DETECTORS = ("uniform", "heatmap", "graspness", "antipodal")
REFERENCE = "[torch, all regions]"  # --reference: the networks in torch eager, every region through them
# (a, b): the paired differences the report gives, scene by scene, where both ran.
PAIRS = [("FlexLoG-heatmap", "antipodal"), ("FlexLoG-heatmap", f"FlexLoG-heatmap {REFERENCE}"),
         ("FlexLoG-uniform", f"FlexLoG-uniform {REFERENCE}")]


def file_digest(path: Path) -> str:
    """The first 12 hex digits of the file's SHA-256: the records name the weights by content, so a run resumes
    only with the weights it began with, wherever they lie. Read once per file and version in a process."""
    stat = Path(path).stat()
    return _digest(str(Path(path).resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=64)
def _digest(path: str, mtime_ns: int, size: int) -> str:
    return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]


def detector_configs(detectors: list[DetectorEntry]) -> dict[str, dict]:
    """Each detector's config as plain JSON (the workspace, which follows each scene, left out): the records hold
    it, so a run resumes only with the settings it began with."""
    out = {}
    for d in detectors:
        config = dataclasses.asdict(d.config) if dataclasses.is_dataclass(d.config) else {}
        config.pop("workspace", None)
        out[d.name] = json.loads(json.dumps(config, default=str))
    return out


def make_detectors(log_checkpoint: Path | None, heatmap_checkpoint: Path | None, k_regions: int,
                   workspace: list[float] | None = None, detectors: tuple[str, ...] = DETECTORS,
                   variants: list[tuple[str, Path]] | None = None,
                   decode_depths: list[float] | None = None,
                   reference: bool = False,
                   graspness_checkpoint: Path | None = None) -> tuple[list[DetectorEntry], str]:
    """The detectors to compare: FlexLoG with uniform and heatmap guidance and the antipodal baseline (those named
    in `detectors`), plus FlexLoG-heatmap with each (label, LoG checkpoint) of `variants` (a model ablation; they
    share the heatmap network) and with each of `decode_depths` (m) as its decode depth. With `reference`, each
    FlexLoG guidance also runs as REFERENCE: the torch runtime on every region (no table-ball cut)."""
    log = log_checkpoint if log_checkpoint is not None else SHIPPED_LOG
    heatmap = heatmap_checkpoint if heatmap_checkpoint is not None else SHIPPED_HEATMAP
    graspness = graspness_checkpoint if graspness_checkpoint is not None else \
        (SHIPPED_GRASPNESS if SHIPPED_GRASPNESS.is_file() and "graspness" in detectors else None)
    flexlog = FlexLoG.from_checkpoint(log, heatmap, graspness_path=graspness)
    weights = f"LoG weights {log} ({file_digest(log)}), heatmap weights {heatmap} ({file_digest(heatmap)})"
    if graspness is not None:
        weights += f", graspness weights {graspness} ({file_digest(graspness)})"
    flexlog.config.max_regions = k_regions
    flexlog.config.workspace = list(workspace or [])
    entries = []
    if "uniform" in detectors:
        entries.append(DetectorEntry("FlexLoG-uniform", flexlog.detect, Uniform(), config=flexlog.config))
    if "heatmap" in detectors and flexlog.heatmap_model is not None:
        entries.append(DetectorEntry("FlexLoG-heatmap", flexlog.detect, Heatmap(k=k_regions),
                                     toap="uniform" not in detectors, config=flexlog.config))
    if reference:
        config = dataclasses.replace(flexlog.config, runtime="torch", min_off_plane=0)
        plain = FlexLoG(flexlog.model, flexlog.heatmap_model, config)
        if "uniform" in detectors:
            entries.append(DetectorEntry(f"FlexLoG-uniform {REFERENCE}", plain.detect, Uniform(), toap=False,
                                         config=plain.config))
        if "heatmap" in detectors and flexlog.heatmap_model is not None:
            entries.append(DetectorEntry(f"FlexLoG-heatmap {REFERENCE}", plain.detect, Heatmap(k=k_regions),
                                         toap=False, config=plain.config))
    if "graspness" in detectors and flexlog.graspness_model is not None:
        entries.append(DetectorEntry("FlexLoG-graspness", flexlog.detect, Graspness(k=k_regions), toap=False,
                                     config=flexlog.config))
    for label, path in variants or []:
        variant = FlexLoG.from_checkpoint(path, heatmap, dataclasses.replace(flexlog.config))
        entries.append(DetectorEntry(f"FlexLoG-heatmap [{label}]", variant.detect, Heatmap(k=k_regions),
                                     toap=False, config=variant.config))
        weights += f"; [{label}] LoG weights {path} ({file_digest(path)})"
    for depth in decode_depths or []:
        config = dataclasses.replace(flexlog.config, decode=dataclasses.replace(flexlog.config.decode, depth=depth))
        variant = FlexLoG.from_checkpoint(log, heatmap, config)
        entries.append(DetectorEntry(f"FlexLoG-heatmap [depth {100 * depth:g} cm]", variant.detect,
                                     Heatmap(k=k_regions), toap=False, config=variant.config))
    if "antipodal" in detectors:
        baseline = AntipodalDetector(AntipodalConfig(workspace=list(workspace or [])))
        entries.append(DetectorEntry("antipodal", baseline.detect, Uniform(), config=baseline.config))
    return entries, weights


def check_held_out(log_checkpoint: Path, seeds: range) -> str:
    """A sentence on whether any benchmark seed was a training scene seed of the checkpoint's data (read from the
    data description the trainer stores in the checkpoint). Raises ValueError when one was."""
    import yaml

    from flexlog.checkpoint import load_checkpoint
    from flexlog.data.generate import scene_seed

    data = load_checkpoint(log_checkpoint, "log").extra.get("data", {})
    text = data.get("datagen_config", "") if isinstance(data, dict) else ""
    if not text:
        return "the checkpoint does not describe its training data; held-out seeds not verified"
    config = yaml.safe_load(text) or {}
    base, n = int(config.get("seed", 0)), int(config.get("scenes", 0))
    used = {scene_seed(base, s) for s in range(n)}
    overlap = sorted(set(seeds) & used)
    if overlap:
        raise ValueError(f"benchmark seeds {overlap[:5]} were training scenes of {log_checkpoint}")
    return f"none of the benchmark seeds is among the {n} training scene seeds (base seed {base})"


def scene_objects(view: RenderedView) -> SceneObjects:
    """The scene's ground truth in the world frame, with the station's table box."""
    from station.station import TABLE_CENTRE_XY, TABLE_HALF_XY

    X_WT = np.eye(4)
    X_WT[:2, 3] = TABLE_CENTRE_XY
    return SceneObjects(meshes=[o.mesh for o in view.objects], poses=[o.X_WO for o in view.objects],
                        object_ids=[o.label for o in view.objects], frame="W", obstacles=view.obstacles,
                        table_pose=X_WT, table_size=(2 * TABLE_HALF_XY[0], 2 * TABLE_HALF_XY[1], 0.05))


RECORDS = "scenes.jsonl"
RECORDS_VERSION = 1


def open_records(path: Path, settings: dict, resume: bool, overwrite: bool) -> dict[tuple[str, int], dict]:
    """The finished scene records of an earlier run with the same `settings`, keyed by (split, seed); {} for a
    new run. The first line of the file holds the settings. A torn last line (a crash mid-write) is dropped."""
    if not path.exists() or overwrite:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"version": RECORDS_VERSION, "settings": settings}) + "\n")
        return {}
    if not resume:
        raise ValueError(f"{path} holds an earlier run: pass --resume to go on with it, --overwrite to start again, "
                         "or another --out")
    lines = path.read_text().split("\n")
    try:
        header = json.loads(lines[0])
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: line 1 is not the run's settings ({e})") from e
    if header.get("version") != RECORDS_VERSION or header.get("settings") != settings:
        old = header.get("settings") or {}
        keys = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
        raise ValueError(f"{path} was written with other settings (differing: {keys or ['version']}); "
                         "use --overwrite or another --out")
    records, body = {}, [line for line in lines[1:] if line.strip()]
    for n, line in enumerate(body, start=2):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if n - 2 == len(body) - 1:  # the last line: torn by a crash, rerun that scene
                print(f"{path}: dropping a torn last line (line {n}); its scene runs again", flush=True)
                path.write_text("\n".join(lines[:1] + body[:-1]) + "\n")
                break
            raise ValueError(f"{path}: line {n} is not valid JSON; the file is corrupt") from None
        records[(record["split"], record["seed"])] = record
    return records


def score_scene(detectors: list[DetectorEntry], split: str, seed: int, objects: int) -> dict:
    """One scene's record: every detector's AP (GraspNet's, with its AP at each mu), physical AP, TOAP, time, stage
    times and grasp count, or its error."""
    record = {"split": split, "seed": seed, "detectors": {}}
    try:
        scenario = load_scenario("demo", text=f"seed: {seed}\nobjects: {{split: {split}, count: {objects}}}")
        scene = scene_for(scenario)
        view = render_scene(scenario, scene)[0]
        # The workspace follows the region the objects were poured into (as in the trials' pipeline).
        box = station_workspace(resolve_clutter(scenario, scene.models()))
    except Exception as e:  # a scene that cannot be made is recorded for every detector
        return {**record, "error": f"scene: {e!r}"}
    intrinsics = Intrinsics.from_matrix(view.K, view.depth.shape[1], view.depth.shape[0])
    X_CW = np.linalg.inv(view.X_WC)
    truth = scene_objects(view).transformed(X_CW, "C")  # GraspNet judges in the camera frame
    cloud = scene_point_cloud(truth, seed=seed)
    visible = view.visible_objects()
    target = visible[np.random.default_rng(seed).integers(len(visible))] if visible else None
    for d in detectors:
        if d.config is not None:
            d.config.workspace = list(box)
        try:
            start = time.perf_counter()
            detection = d.run(view.depth, intrinsics, d.guidance, view.X_WC, seed)
            seconds = time.perf_counter() - start
            stages = {k: float(v) for k, v in detection.timings.items()}
            grasps = detection.grasps.transformed(X_CW, "C")
            result = evaluate_scene(grasps, truth)
            entry = {"ap": float(result.ap), "ap_mu": {f"{m:g}": float(v) for m, v in result.ap_mu.items()},
                     "physical": float(evaluate_physical(grasps, truth, cloud=cloud).ap), "toap": None,
                     "seconds": seconds, "stages": stages, "count": len(grasps)}
            if target is not None and d.toap:
                mask = Mask(view.label == target.label)
                target_grasps = d.run(view.depth, intrinsics, mask, view.X_WC, seed).grasps.transformed(X_CW, "C")
                entry["toap"] = float(toap(target_grasps, truth, target.label, cloud=cloud))
        except Exception as e:
            entry = {"error": f"{e!r}\n{traceback.format_exc(limit=3)}"}
        record["detectors"][d.name] = entry
    return record


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _half_width(values: list[float]) -> float | None:
    """The half-width of the 95 % interval of the mean (normal approximation over scenes)."""
    return float(1.96 * np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) >= 2 else None


def summarize_records(records: list[dict], names: list[str], splits: list[str]) -> tuple[list[dict], list[dict]]:
    """(rows: one per detector and split, with AP and its 95 % interval (points); paired: FlexLoG-heatmap minus the
    baseline, scene by scene, per split)."""
    rows = []
    for name in names:
        for split in splits:
            entries, errors = [], []
            for r in records:
                if r["split"] != split:
                    continue
                e = r.get("detectors", {}).get(name) if "error" not in r else {"error": r["error"]}
                if e is None:
                    continue
                if "error" in e:
                    errors.append(f"seed {r['seed']}: {e['error']}")
                else:
                    entries.append(e)
            ap = [100 * e["ap"] for e in entries]
            stage_names = sorted({k for e in entries for k in e["stages"]})
            seconds = [e["seconds"] for e in entries]
            rows.append({
                "detector": name, "split": split, "scenes": len(entries), "AP": _mean(ap), "AP_ci95": _half_width(ap),
                **{f"AP{m}": _mean([100 * e["ap_mu"][m] for e in entries if m in e["ap_mu"]]) for m in ("0.8", "0.4")},
                "physical_AP": _mean([100 * e["physical"] for e in entries]),
                "TOAP": _mean([100 * e["toap"] for e in entries if e["toap"] is not None]),
                "detections_per_s": 1.0 / float(np.median(seconds)) if seconds else None,
                "grasps_per_scene": _mean([e["count"] for e in entries]) or 0.0,
                "stage_ms": {k: 1e3 * float(np.median([e["stages"].get(k, 0.0) for e in entries]))
                             for k in stage_names},
                "errors": errors})
    paired = []
    for first, second in PAIRS:
        for split in splits:
            diffs = []
            for r in records:
                d = r.get("detectors", {})
                a, b = d.get(first, {}), d.get(second, {})
                if r["split"] == split and "ap" in a and "ap" in b:
                    diffs.append(100 * (a["ap"] - b["ap"]))
            if diffs:
                paired.append({"a": first, "b": second, "split": split, "scenes": len(diffs),
                               "difference": _mean(diffs), "ci95": _half_width(diffs)})
    return rows, paired


def _fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def run(out: Path, scenes: int, objects: int, splits: list[str], seed_offset: int, log_checkpoint: Path | None,
        heatmap_checkpoint: Path | None, k_regions: int, detectors: tuple[str, ...] = DETECTORS,
        variants: list[tuple[str, Path]] | None = None, decode_depths: list[float] | None = None,
        resume: bool = False, overwrite: bool = False, reference: bool = False,
        graspness_checkpoint: Path | None = None) -> dict:
    workspace = station_workspace(load_scenario("demo"))
    detectors, weights = make_detectors(log_checkpoint, heatmap_checkpoint, k_regions, workspace, detectors, variants,
                                        decode_depths, reference, graspness_checkpoint)
    if not detectors:
        raise ValueError("no detector to run: name at least one of --detectors, --ablation or --decode_depths")
    sentences = [check_held_out(path, range(seed_offset, seed_offset + scenes))
                 for path in [log_checkpoint or SHIPPED_LOG] + [p for _, p in variants or []]]
    held_out = "; ".join(dict.fromkeys(sentences))  # each distinct sentence once
    names = [d.name for d in detectors]
    checkpoints = [log_checkpoint or SHIPPED_LOG, heatmap_checkpoint or SHIPPED_HEATMAP]
    checkpoints += [p for _, p in variants or []]
    settings = {"weights": [file_digest(p) for p in checkpoints], "detectors": names, "objects": objects,
                "k_regions": k_regions, "configs": detector_configs(detectors)}
    path = out / RECORDS
    done = open_records(path, settings, resume, overwrite)
    if done:
        print(f"resuming {path}: {len(done)} scenes done", flush=True)
    records = []
    for split in splits:
        for i in range(scenes):
            seed = seed_offset + i
            record = done.get((split, seed))
            if record is None:
                record = score_scene(detectors, split, seed, objects)
                with path.open("a") as f:
                    f.write(json.dumps(record) + "\n")
                print(f"{split} scene {i + 1}/{scenes} done", flush=True)
            records.append(record)
    rows, paired = summarize_records(records, names, splits)
    report = {"weights": weights, "held_out": held_out, "scenes_per_split": scenes, "objects_per_scene": objects,
              "seeds": [seed_offset, seed_offset + scenes - 1], "k_regions": k_regions, "rows": rows,
              "paired": paired}
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = ["# Detection benchmark", "", f"FlexLoG with {weights}; {scenes} held-out cluttered scenes per split, "
             f"{objects} objects each, seeds {seed_offset}..{seed_offset + scenes - 1}; K = {k_regions}; "
             f"{held_out}. AP in points, +- the 95 % interval over scenes.", "",
             "| detector | split | AP | AP0.8 | AP0.4 | physical AP | TOAP | det/s | grasps | errors |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ci = f" +- {r['AP_ci95']:.1f}" if r["AP_ci95"] is not None else ""
        lines.append(f"| {r['detector']} | {r['split']} | {_fmt(r['AP'])}{ci} | {_fmt(r['AP0.8'])} | "
                     f"{_fmt(r['AP0.4'])} | {_fmt(r['physical_AP'])} | {_fmt(r['TOAP'])} | "
                     f"{_fmt(r['detections_per_s'], 2)} | {r['grasps_per_scene']:.0f} | {len(r['errors'])} |")
    for first, second in PAIRS:
        these = [p for p in paired if (p["a"], p["b"]) == (first, second)]
        if these:
            lines += ["", f"{first} minus {second}, GraspNet AP scene by scene (points, 95 % interval):", ""]
            lines += [f"- {p['split']}: {p['difference']:+.2f}"
                      + (f" +- {p['ci95']:.2f}" if p["ci95"] is not None else "") + f" ({p['scenes']} scenes)"
                      for p in these]
    lines += ["", "Median per-stage time (ms):", ""]
    for r in rows:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in r["stage_ms"].items())
        lines.append(f"- {r['detector']} / {r['split']}: {stages}")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.benchmark_detection",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/benchmark_detection"))
    parser.add_argument("--scenes", type=int, default=30, help="held-out scenes per split")
    parser.add_argument("--objects", type=int, default=8)
    parser.add_argument("--splits", nargs="+", default=list(SPLITS), choices=SPLITS)
    parser.add_argument("--seed_offset", type=int, default=1_000_000)
    parser.add_argument("--log_checkpoint", type=Path, default=None)
    parser.add_argument("--heatmap_checkpoint", type=Path, default=None)
    parser.add_argument("--graspness_checkpoint", type=Path, default=None,
                        help="graspness weights for FlexLoG-graspness (default: the shipped ones, where there are)")
    parser.add_argument("--k_regions", type=int, default=48)
    parser.add_argument("--detectors", nargs="*", default=list(DETECTORS), choices=DETECTORS,
                        help="which of FlexLoG-uniform, -heatmap, -graspness and the antipodal baseline to run")
    parser.add_argument("--ablation", nargs="+", default=[], metavar="LABEL=LOG.pt",
                        help="also FlexLoG-heatmap with these LoG checkpoints (the model ablation)")
    parser.add_argument("--decode_depths", nargs="+", type=float, default=[], metavar="METRES",
                        help="also FlexLoG-heatmap with each of these decode depths (m), e.g. 0.01 0.02")
    parser.add_argument("--reference", action="store_true",
                        help=f"also run each FlexLoG guidance as '{REFERENCE}': the torch runtime on every region, "
                             "for speed and AP side by side in one run")
    parser.add_argument("--resume", action="store_true", help="go on with the scenes.jsonl of an earlier run")
    parser.add_argument("--overwrite", action="store_true", help="start again, discarding an earlier run's records")
    args = parser.parse_args(argv)
    variants = []
    for item in args.ablation:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            parser.error(f"--ablation takes LABEL=LOG.pt, got {item!r}")
        variants.append((label, Path(path)))
    for path in [args.log_checkpoint, args.heatmap_checkpoint, args.graspness_checkpoint] + [p for _, p in variants]:
        if path is not None and not path.is_file():
            parser.error(f"checkpoint not found: {path}")
    if args.resume and args.overwrite:
        parser.error("--resume and --overwrite exclude each other")
    if not 1 <= args.scenes <= 10_000:
        parser.error(f"--scenes must be in [1, 10000], got {args.scenes}")
    if not 1 <= args.objects <= 30:
        parser.error(f"--objects must be in [1, 30], got {args.objects}")
    if not 0 <= args.seed_offset < 2**31 - 10_000:
        parser.error(f"--seed_offset must be an integer in [0, 2^31 - 10000), got {args.seed_offset}")
    if not 1 <= args.k_regions <= 4096:
        parser.error(f"--k_regions must be in [1, 4096], got {args.k_regions}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} is a file, not a folder: name a folder")
    if (args.out / RECORDS).exists() and not (args.resume or args.overwrite):
        parser.error(f"{args.out / RECORDS} holds an earlier run: pass --resume, --overwrite or another --out")
    for depth in args.decode_depths:
        if not 0.0 <= depth <= 0.04:  # 0 to the 2F-85's usable finger length past the surface
            parser.error(f"--decode_depths takes depths in metres from 0 to 0.04, got {depth}")
    if not args.detectors and not variants and not args.decode_depths:
        parser.error("nothing to run: --detectors is empty and there is no --ablation or --decode_depths")
    run(args.out, args.scenes, args.objects, args.splits, args.seed_offset, args.log_checkpoint,
        args.heatmap_checkpoint, args.k_regions, tuple(args.detectors), variants, args.decode_depths,
        args.resume, args.overwrite, args.reference, args.graspness_checkpoint)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
