"""Runs the scenes of a trials config into a run folder: fresh, resumed (`--resume`, with `--retry_errors`), in
local worker processes (`--workers`) or on a Ray cluster (`--ray_address`), and writes the report.

    summary = run(load_config(...), "runs/trials", workers=2, resume=True)

A crash or Ctrl-C loses nothing that was judged: each record is appended to results.jsonl as it happens, and a
resumed run reruns only the unfinished scenes (from their beginning; everything is seeded, so the records are
those of an uninterrupted run).
"""

import json
import os
import time
from pathlib import Path

from pydrake.common.yaml import yaml_dump_typed

from experiments.trials.config import TrialsConfig, TrialsConfigError, config_from_text, scenario_for, scene_jobs
from experiments.trials.records import RecordsError, append, read_results
from experiments.trials.scene import run_scene


def _prepare_out(out: Path, config: TrialsConfig, resume: bool, overwrite: bool = False,
                 retry_errors: bool = False) -> list[dict]:
    """Readies the run folder (`run` made it and holds its lock); returns the records of finished scenes to keep
    (resume) or [] (fresh). overwrite: forget an earlier run in `out` (its results, config, report and scene
    folders). retry_errors: also drop the scenes whose simulation failed, so that they are run again."""
    file = out / "config.yaml"
    results = out / "results.jsonl"
    holds_run = file.exists() or results.exists()
    if overwrite and not resume:
        if any(p.name != RunLock.NAME for p in out.iterdir()) and not holds_run:
            raise TrialsConfigError(f"--overwrite: {out} holds no trials run (no config.yaml or results.jsonl); "
                                    "nothing in it is removed. Use an empty or new --out")
        import shutil

        for name in ("results.jsonl", "config.yaml", "report.md", "summary.json"):
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / "scenes", ignore_errors=True)
    text = yaml_dump_typed(config)
    if file.exists() or results.exists():
        if not resume:
            raise TrialsConfigError(f"{out} already holds a run; pass --resume to continue it or use another --out")
        if file.exists() and file.read_text() != text:
            raise TrialsConfigError(f"{file} was written by a different trials config; use the same config to "
                                    "resume, or another --out")
    tmp = file.with_name(".config.yaml.tmp")
    tmp.write_text(text)
    os.replace(tmp, file)
    try:
        records = read_results(results)
    except RecordsError as e:
        raise TrialsConfigError(str(e)) from e
    done = {r["key"] for r in records if r.get("type") == "scene" and not (retry_errors and "error" in r)}
    kept = [r for r in records if r.get("key") in done]
    tmp = results.with_name(".results.jsonl.tmp")  # drop the attempts of scenes to rerun
    tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
    os.replace(tmp, results)
    return kept


def _append(path: Path, record: dict) -> None:
    append(path, record)


class RunLock:
    """`out/.lock`, holding "pid@host" of the run that owns the folder while it runs: a second invocation on a
    live run is refused, naming the holder; the lock of a process gone from this host is taken over with a
    warning."""

    NAME = ".lock"

    def __init__(self, out: Path):
        self.path = Path(out) / self.NAME

    def __enter__(self) -> "RunLock":
        import socket
        import warnings

        me, host = os.getpid(), socket.gethostname()
        while True:
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    holder = self.path.read_text().strip()
                except FileNotFoundError:
                    continue  # released meanwhile
                pid, _, where = holder.partition("@")
                if where == host and pid.isdigit() and not _alive(int(pid)):
                    warnings.warn(f"{self.path}: the run of process {pid} on {host} is gone; taking its lock over",
                                  stacklevel=2)
                    self.path.unlink(missing_ok=True)
                    continue
                raise TrialsConfigError(f"{self.path.parent} is in use by the trials run of process {pid} on "
                                        f"{where or 'an unknown host'} (lock {self.path}); wait for it to end, or "
                                        "delete the lock if that run is gone") from None
            with os.fdopen(fd, "w") as f:
                f.write(f"{me}@{host}\n")
            return self

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


class OrphanedWorker(BaseException):
    """A worker process whose run was killed (a BaseException: no scene's error handler records it)."""


def _append_while_parent(path: Path, record: dict, parent: int) -> None:
    """`_append`, unless the run that started this worker is gone: a worker process outlives a parent killed by a
    signal and would go on appending its scene to a results file that a later run (`--resume`) now owns."""
    if os.getppid() != parent:
        raise OrphanedWorker(f"the trial run (pid {parent}) is gone; record not written")
    _append(path, record)


def _worker(args) -> list[dict]:
    config_text, job, out, replay, workers, parent = args
    config = config_from_text(config_text)
    results = Path(out) / "results.jsonl"
    if workers > 1 and not config.detector.flexlog.threads:  # the workers share the cores
        config.detector.flexlog.threads = max(1, (os.cpu_count() or 1) // workers)
    try:
        return run_scene(config, job, Path(out), emit=lambda r: _append_while_parent(results, r, parent),
                         use_meshcat=replay)
    except OrphanedWorker:
        os._exit(1)  # nobody is left to return records to


def run(config: TrialsConfig, out: str | os.PathLike, workers: int = 1, resume: bool = False,
        ray_address: str | None = None, show_progress: bool = True, overwrite: bool = False,
        retry_errors: bool = False) -> dict:
    """Runs every unfinished scene of `config` into `out` and writes the report; returns the summary.
    retry_errors (with resume): run the scenes whose simulation failed again too."""
    out = Path(out)
    if retry_errors and not resume:
        raise TrialsConfigError("retry_errors reruns the failed scenes of an earlier run: pass --resume with it")
    from station.meshcat_tools import meshcat_allowed

    if config.replay and not ray_address and not meshcat_allowed():
        setting = os.environ.get("DRAKE_ALLOW_NETWORK")
        raise TrialsConfigError(f"the replays need Meshcat, which DRAKE_ALLOW_NETWORK={setting} disables here: pass "
                                "--no_replay (or allow meshcat)")
    # Every object the run can draw is loaded first: a bad mesh stops the run here, not scene after scene.
    from station.scenario import ScenarioError
    from station.scene import preload_objects

    try:
        loaded = preload_objects(config.station.objects)
    except ScenarioError as e:
        raise TrialsConfigError(f"station.objects: {e}") from e
    if out.exists() and not out.is_dir():
        raise TrialsConfigError(f"--out {out} is a file, not a folder: name a folder for the run")
    check_scenes_fit(config)
    out.mkdir(parents=True, exist_ok=True)
    with RunLock(out):
        return _run_locked(config, out, workers, resume, ray_address, show_progress, overwrite, retry_errors,
                           loaded)


def check_scenes_fit(config: TrialsConfig) -> None:
    """TrialsConfigError naming the first scene whose objects no clutter region on the table holds (too many, or
    too large, for the camera's view within the robot's reach), before any scene is simulated. Each object is
    loaded once (a user mesh's collision pieces are then cached for the scenes)."""
    from station.clutter import ClutterError, clutter_region
    from station.scene import choose_objects

    models, checked = {}, set()
    for job in scene_jobs(config):
        if (job.setting, job.index) in checked:  # every detector sees the same scene
            continue
        checked.add((job.setting, job.index))
        scenario = scenario_for(config, job)
        chosen = []
        for o in choose_objects(scenario.objects, scenario.seed):
            key = (o.name, o.mesh_file)
            if key not in models:
                models[key] = o.load()
            chosen.append(models[key])
        try:
            clutter_region(scenario, chosen)
        except ClutterError as e:
            raise TrialsConfigError(f"scene {job.setting} {job.index} ({job.n_objects} objects): {e}") from e


def _run_locked(config, out: Path, workers, resume, ray_address, show_progress, overwrite, retry_errors,
                loaded) -> dict:
    from tqdm import tqdm

    from experiments.trials.report import write_report

    kept = _prepare_out(out, config, resume, overwrite, retry_errors)
    (out / "objects.json").write_text(json.dumps(loaded, indent=1))
    done = {r["key"] for r in kept if r.get("type") == "scene"}
    todo = [j for j in scene_jobs(config) if j.key not in done]
    results = out / "results.jsonl"
    n_attempts = sum(r.get("type") == "attempt" for r in kept)
    n_success = sum(r.get("outcome") == "success" for r in kept)
    bar = tqdm(total=len(todo) + len(done), initial=len(done), unit="scene", disable=not show_progress)
    start = time.perf_counter()

    def tally(record):
        nonlocal n_attempts, n_success
        if record.get("type") == "attempt":
            n_attempts += 1
            n_success += record["outcome"] == "success"
            bar.set_postfix(attempts=n_attempts, success=f"{100 * n_success / n_attempts:.0f}%")
        elif record.get("type") == "scene":
            bar.update(1)

    try:
        if ray_address:
            _run_ray(config, todo, out, ray_address, results, tally)
        elif workers <= 1:
            for job in todo:
                run_scene(config, job, out, emit=lambda r: (_append(results, r), tally(r)))
        else:
            import multiprocessing

            text = yaml_dump_typed(config)
            ctx = multiprocessing.get_context("spawn")
            jobs = [(text, j, str(out), config.replay, workers, os.getpid()) for j in todo]
            with ctx.Pool(workers) as pool:
                for records in pool.imap_unordered(_worker, jobs):
                    for r in records:
                        tally(r)
    finally:
        bar.close()
    wall = time.perf_counter() - start
    summary = write_report(out, config, read_results(results), wall_s=wall)
    return summary


def _run_ray(config, jobs, out: Path, address: str, results: Path, tally) -> None:
    try:
        import ray
    except ImportError as e:
        raise TrialsConfigError("--ray_address needs Ray: pip install 'ray[default]' (an optional extra)") from e
    ray.init(address=address)
    text = yaml_dump_typed(config)

    @ray.remote(num_cpus=1)
    def remote_scene(job):
        import tempfile

        cfg = config_from_text(text)
        cfg.detector.flexlog.threads = cfg.detector.flexlog.threads or 1
        with tempfile.TemporaryDirectory() as tmp:  # the node writes locally; records and files come back
            records = run_scene(cfg, job, Path(tmp), use_meshcat=cfg.replay)
            files = {str(p.relative_to(tmp)): p.read_bytes() for p in Path(tmp).rglob("*") if p.is_file()}
            return records, files

    pending = [remote_scene.remote(j) for j in jobs]
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        for records, files in ray.get(ready):
            for name, data in files.items():
                (out / name).parent.mkdir(parents=True, exist_ok=True)
                (out / name).write_bytes(data)
            for r in records:
                _append(results, r)
                tally(r)
