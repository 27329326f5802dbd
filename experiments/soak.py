"""The soak: many first-pick trials (`max_attempts: 1`, no replays) over every split, setting, guidance and a
folder of user meshes, each run a separate `python -m experiments.trials` process, so that a crash of one is seen
as a crash (a signal or a traceback) and not as a failed attempt.

    python -m experiments.soak --out runs/soak            # the shipped plan (PLAN), >= 300 first picks
    python -m experiments.soak --out runs/soak --scale 0.1   # a short one

It resumes: a run folder that holds records continues with `--resume`. The report (`soak.md`, `soak.json`) counts
the attempts, their outcomes and failure reasons, the scenes that errored (with their recorded reason) and the
processes that crashed or exited with an unexpected status.
"""

import argparse
import collections
import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from experiments.trials.records import read_results, strict_json


@dataclass
class SoakRun:
    """One trials invocation of the soak: its folder name, scenes per setting and the trials' CLI arguments."""

    name: str
    scenes: int
    args: list[str] = field(default_factory=list)
    user_meshes: bool = False  # --mesh_dir: a folder of scans copied as a user would bring them


BOTH = ["--detectors", "flexlog", "antipodal"]
ALL_SETTINGS = ["--settings", "cluttered", "arranged", "click"]
# 2 detectors x 3 settings x scenes = first picks per run; 306 in all.
PLAN = [
    SoakRun("novel", 16, ["--split", "novel", *BOTH, *ALL_SETTINGS, "--seed", "100"]),
    SoakRun("seen", 9, ["--split", "seen", *BOTH, *ALL_SETTINGS, "--seed", "200"]),
    SoakRun("similar", 8, ["--split", "similar", *BOTH, *ALL_SETTINGS, "--seed", "300"]),
    SoakRun("ycb", 8, ["--split", "ycb", *BOTH, *ALL_SETTINGS, "--seed", "400"]),
    SoakRun("user_meshes", 6, [*BOTH, "--settings", "cluttered", "arranged", "--seed", "500", "--objects", "5", "7"],
            user_meshes=True),
    SoakRun("novel_uniform", 6, ["--split", "novel", "--detectors", "flexlog", "--guidance", "uniform",
                                 "--settings", "cluttered", "arranged", "--seed", "600"]),
    SoakRun("ycb_few", 6, ["--split", "ycb", *BOTH, "--settings", "cluttered", "click", "--seed", "700",
                           "--objects", "2", "4"]),
]
# The scans copied into the user-mesh folder (STL in metres, as a user's scans would be), with a masses.yaml.
USER_SCANS = ("003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle", "010_potted_meat_can",
              "011_banana", "021_bleach_cleanser", "024_bowl", "025_mug", "035_power_drill", "044_flat_screwdriver",
              "065-a_cups")
EXPECTED_EXIT = {0: "ok", 1: "scene errors (recorded)"}


def user_mesh_folder(folder: Path) -> Path:
    """A folder of YCB scans under user-chosen names (the way a user brings their own), with their masses."""
    from station.objects import ycb

    folder.mkdir(parents=True, exist_ok=True)
    masses = {}
    for ycb_id in USER_SCANS:
        target = folder / f"scan_{ycb_id}.stl"
        if not target.exists():
            shutil.copyfile(ycb.mesh_file(ycb_id), target)
        mass, _ = ycb.mass_of(ycb_id, 0.0)
        if mass:
            masses[target.stem] = float(mass)
    (folder / "masses.yaml").write_text("".join(f"{name}: {kg}\n" for name, kg in sorted(masses.items())))
    return folder


def run_one(run: SoakRun, out: Path, scale: float, workers: int) -> dict:
    """Runs (or resumes) one trials invocation; its exit status, wall time and the stderr's last lines."""
    folder = out / run.name
    scenes = max(1, math.ceil(run.scenes * scale))
    args = [sys.executable, "-m", "experiments.trials", "--out", str(folder), "--scenes", str(scenes),
            "--no_replay", "--no_progress", "--config_text", "{max_attempts: 1}", "--workers", str(workers),
            *run.args]
    if run.user_meshes:
        args += ["--mesh_dir", str(user_mesh_folder(out / "user_meshes_folder"))]
    if (folder / "results.jsonl").exists():
        args.append("--resume")
    start = time.monotonic()
    with open(out / f"{run.name}.log", "a") as log:
        process = subprocess.run(args, stdout=log, stderr=subprocess.PIPE, text=True)
    stderr = process.stderr or ""
    with open(out / f"{run.name}.log", "a") as log:
        log.write(stderr)
    lines = [line for line in stderr.splitlines() if line and not line.startswith("INFO:drake")]
    return {"name": run.name, "scenes_per_setting": scenes, "returncode": process.returncode,
            "status": EXPECTED_EXIT.get(process.returncode, "crash" if process.returncode < 0 else "unexpected exit"),
            "traceback": "Traceback (most recent call last)" in stderr, "stderr_tail": lines[-5:],
            "wall_s": round(time.monotonic() - start, 1)}


def summarise(out: Path, processes: list[dict]) -> dict:
    """The soak's figures from the runs' records."""
    attempts, outcomes, reasons, errors, per_run = 0, collections.Counter(), collections.Counter(), [], {}
    for proc in processes:
        file = out / proc["name"] / "results.jsonl"
        records = read_results(file) if file.exists() else []
        run_attempts = [r for r in records if r["type"] == "attempt"]
        scenes = [r for r in records if r["type"] == "scene"]
        attempts += len(run_attempts)
        for r in run_attempts:
            outcomes[f"{r['detector']} {r['outcome']}"] += 1
            if r["outcome"] != "success":
                reasons[r["reason"].split(":")[0][:80]] += 1
        for s in scenes:
            if s.get("error"):
                errors.append({"run": proc["name"], "key": s["key"], "error": s["error"][:200]})
        per_run[proc["name"]] = {"attempts": len(run_attempts), "scenes": len(scenes),
                                 "successes": sum(r["outcome"] == "success" for r in run_attempts),
                                 "scene_errors": sum(bool(s.get("error")) for s in scenes),
                                 "returncode": proc["returncode"], "status": proc["status"], "wall_s": proc["wall_s"]}
    crashes = [p for p in processes if p["status"] in ("crash", "unexpected exit")
               or (p["traceback"] and p["returncode"] != 1)]
    return {"attempts": attempts, "processes": len(processes), "process_crashes": len(crashes),
            "crashed": [{k: p[k] for k in ("name", "returncode", "stderr_tail")} for p in crashes],
            "scene_errors": errors, "outcomes": dict(outcomes), "failure_reasons": dict(reasons.most_common()),
            "runs": per_run}


def write_report(out: Path, summary: dict) -> None:
    (out / "soak.json").write_text(json.dumps(strict_json(summary), indent=1) + "\n")
    lines = ["# Soak", "", f"- first-pick attempts: {summary['attempts']}",
             f"- trials processes: {summary['processes']}, crashed: {summary['process_crashes']}",
             f"- scenes that errored (recorded with their reason): {len(summary['scene_errors'])}", "",
             "| run | scenes | attempts | successes | scene errors | exit | wall (s) |",
             "|---|---|---|---|---|---|---|"]
    for name, r in summary["runs"].items():
        lines.append(f"| {name} | {r['scenes']} | {r['attempts']} | {r['successes']} | {r['scene_errors']} | "
                     f"{r['returncode']} ({r['status']}) | {r['wall_s']:.0f} |")
    lines += ["", "| outcome | attempts |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in sorted(summary["outcomes"].items())]
    lines += ["", "| failure reason | attempts |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in summary["failure_reasons"].items()]
    if summary["scene_errors"]:
        lines += ["", "| run | scene | error |", "|---|---|---|"]
        lines += [f"| {e['run']} | {e['key']} | {e['error']} |" for e in summary["scene_errors"]]
    (out / "soak.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.soak", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="soak folder (resumed when it exists)")
    parser.add_argument("--scale", type=float, default=1.0, help="scenes per run x scale (at least 1)")
    parser.add_argument("--workers", type=int, default=1, help="local processes per trials run")
    parser.add_argument("--runs", nargs="+", choices=[r.name for r in PLAN], help="only these runs of the plan")
    args = parser.parse_args(argv)
    if not 0 < args.scale <= 10:
        parser.error(f"--scale must be in (0, 10], got {args.scale}")
    args.out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("DRAKE_ALLOW_NETWORK", "none")
    processes = []
    for run in PLAN:
        if args.runs and run.name not in args.runs:
            continue
        processes.append(run_one(run, args.out, args.scale, args.workers))
        summary = summarise(args.out, processes)
        write_report(args.out, summary)  # after every run: a stopped soak keeps what it measured
        print(f"{run.name}: exit {processes[-1]['returncode']}, {summary['runs'][run.name]['attempts']} attempts, "
              f"{processes[-1]['wall_s']:.0f} s", flush=True)
    print((args.out / "soak.md").read_text())
    return 1 if summary["process_crashes"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
