"""Reports of `experiments.trials` runs: the paper's Table IV per detector, failure reasons, timings, plots, and
the first camera view of a scene with its chosen grasps drawn."""

import json
import re
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from experiments.trials.records import strict_json

SETTING_TITLES = {"cluttered": "Cluttered", "arranged": "Random Arranged", "click": "Click-and-Grasp"}


def draw_grasps(path: Path, rgb: np.ndarray, X_WC: np.ndarray, K: np.ndarray, chosen: list) -> Path:
    """Writes the RGB image with each chosen grasp (17-float world-frame GraspNet row, success flag) drawn as the
    gripper's outline (fingers, palm, approach), numbered in attempt order; green succeeded, red failed."""
    image = cv2.cvtColor(np.ascontiguousarray(rgb[:, :, :3], dtype=np.uint8), cv2.COLOR_RGB2BGR)
    X_CW = np.linalg.inv(np.asarray(X_WC, dtype=float))
    for n, (row, ok) in enumerate(chosen, start=1):
        row = np.asarray(row, dtype=float)
        w, d = row[1], row[3]
        R, t = row[4:13].reshape(3, 3), row[13:16]
        # Outline in G: x approach, y jaw axis.
        lines = [((-0.02, -w / 2), (d, -w / 2)), ((-0.02, w / 2), (d, w / 2)), ((-0.02, -w / 2), (-0.02, w / 2)),
                 ((-0.02, 0.0), (-0.06, 0.0))]
        colour = (60, 200, 60) if ok else (40, 40, 230)
        for (x0, y0), (x1, y1) in lines:
            pts_W = (R @ np.array([[x0, y0, 0.0], [x1, y1, 0.0]]).T).T + t
            pts_C = (X_CW[:3, :3] @ pts_W.T).T + X_CW[:3, 3]
            if np.any(pts_C[:, 2] <= 0.01):
                continue
            uv = (K @ (pts_C / pts_C[:, 2:3]).T).T[:, :2]
            cv2.line(image, tuple(int(round(c)) for c in uv[0]), tuple(int(round(c)) for c in uv[1]), colour, 2,
                     cv2.LINE_AA)
        c_C = X_CW[:3, :3] @ t + X_CW[:3, 3]
        if c_C[2] > 0.01:
            u, v = (K @ (c_C / c_C[2]))[:2]
            cv2.putText(image, str(n), (int(u) + 6, int(v) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1,
                        cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)
    return path


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion `successes / n` (scipy's `binomtest(...).proportion_ci`);
    (nan, nan) when n is 0. 0/10 gives (0, 0.2775); 142/147 gives (0.9229, 0.9854)."""
    if n == 0:
        return float("nan"), float("nan")
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def _fraction(a: int, b: int) -> str:
    """A table cell: count, rate and its 95 % Wilson interval, "142/147 (96.6 %, 92.3–98.5)"."""
    if not b:
        return f"{a}/0"
    lo, hi = wilson_interval(a, b)
    return f"{a}/{b} ({100 * a / b:.1f} %, {100 * lo:.1f}–{100 * hi:.1f})"


def reason_kind(reason: str) -> str:
    """A failure reason without its tallies ("... sweeps the gripper through observed points x3" -> "... points");
    "no feasible grasp: a x16, b x4" (the candidates' refusals) becomes "no feasible grasp (most often: a)"."""
    head, _, rest = reason.partition(": ")
    if head == "no feasible grasp" and (tallies := re.findall(r"(.+?) x(\d+)(?:, |$)", rest)):
        return f"{head} (most often: {max(tallies, key=lambda t: int(t[1]))[0]})"
    return re.sub(r" x\d+", "", reason).strip()


def summarize(records: list[dict], settings: list[str], detectors: list[str]) -> dict:
    """Per detector and setting (and 'total'): attempts, successes, scenes, cleared, failure reasons, timings;
    `success_ci95` and `cleared_ci95` are the rates' 95 % Wilson intervals ([lo, hi], NaN without attempts)."""
    attempts = [r for r in records if r.get("type") == "attempt"]
    scenes = [r for r in records if r.get("type") == "scene"]
    out = {}
    for det in detectors:
        rows = {}
        for setting in [*settings, "total"]:
            a = [r for r in attempts if r["detector"] == det and (setting == "total" or r["setting"] == setting)]
            s = [r for r in scenes if r["detector"] == det and (setting == "total" or r["setting"] == setting)]
            ok = [r for r in s if "error" not in r]

            def median(key, items=a):
                values = [r[key] for r in items if key in r]
                return float(np.median(values)) if values else float("nan")

            successes, cleared = sum(r["outcome"] == "success" for r in a), sum(bool(r.get("cleared")) for r in ok)
            rows[setting] = {
                "attempts": len(a), "successes": successes,
                "success_rate": successes / len(a) if a else float("nan"),
                "success_ci95": list(wilson_interval(successes, len(a))),
                "scenes": len(s), "cleared": cleared, "cleared_ci95": list(wilson_interval(cleared, len(s))),
                "errors": len(s) - len(ok),
                "objects": sum(r["objects"] for r in ok), "in_bin": sum(r.get("in_bin", 0) for r in ok),
                "off_table": sum(r.get("off_table", 0) for r in ok),
                "attempts_with_robot_contacts": sum(bool(r.get("robot_contacts")) for r in a),
                "failure_reasons": dict(Counter(reason_kind(r["reason"]) for r in a
                                                if r["outcome"] != "success").most_common()),
                "median_detection_s": median("detection_s"), "median_planning_s": median("planning_s"),
                # The records' first attempt: with one worker, the process's first detection (kernels, sessions).
                "first_detection_s": float(a[0]["detection_s"]) if a and "detection_s" in a[0] else float("nan"),
                "median_execution_s": median("execution_s"), "median_scene_wall_s": median("wall_s", ok),
            }
        out[det] = rows
    return out


def write_report(out: Path, config, records: list[dict], wall_s: float = float("nan")) -> dict:
    """Writes report.md, summary.json and the plots into `out`; returns the summary."""
    from pydrake.common.yaml import yaml_dump_typed

    settings, detectors = list(config.settings), list(config.detectors)
    table = summarize(records, settings, detectors)
    scenes = sorted((r for r in records if r.get("type") == "scene"), key=lambda r: r["key"])
    summary = {"wall_s": wall_s, "config": yaml_dump_typed(config), "results": table,
               "scene_errors": [{"key": r["key"], "error": r["error"]} for r in scenes if "error" in r]}
    (out / "summary.json").write_text(json.dumps(strict_json(summary), indent=2, allow_nan=False) + "\n")
    plots = _plots(out, table, settings, detectors)
    chosen = config.station.objects
    objects = chosen.mesh_dir or f"`{chosen.split}` objects"
    if chosen.mesh_dir:
        objects += (f" (scale {chosen.mesh_scale:g}, density {chosen.mesh_density:g} kg/m^3, friction "
                    f"{chosen.mesh_friction:g})")
    clutter = config.station.clutter
    region = (f"{clutter.extent[0]:.2f} x {clutter.extent[1]:.2f} m" if clutter.extent else "sized to the objects")
    limit = (f"{config.max_attempts} attempt(s)" if config.max_attempts > 0
             else f"{config.attempts_factor} x objects attempts")
    lines = ["# Trials", "",
             f"{config.scenes} scene(s) per setting, {config.objects[0]}-{config.objects[1]} {objects} per scene, "
             f"clutter region {region} around ({clutter.center[0]:.2f}, {clutter.center[1]:.2f}), grip force "
             f"{config.pick.grip_force:g} N, seed {config.seed}, planner {config.pick.planner.planner}, FlexLoG "
             f"guidance `{config.detector.guidance}` "
             f"(clicks in Click-and-Grasp). A scene ends when the table is clear, when the objects left all lie "
             f"outside the robot's workspace (not cleared), after {config.max_failures_in_a_row} failures in a "
             f"row, or after {limit}. Rates are followed by their 95 % Wilson score interval (%). "
             f"Wall time {wall_s:.0f} s.", ""]
    for det in detectors:
        name = "FlexLoG" if det == "flexlog" else "Antipodal baseline"
        lines += [f"## {name}", "", "| setting | Success / Attempt | Cleared / Total | objects in bin | knocked off |",
                  "|---|---|---|---|---|"]
        for setting in [*settings, "total"]:
            r = table[det][setting]
            title = "Total" if setting == "total" else SETTING_TITLES[setting]
            err = f" ({r['errors']} error)" if r["errors"] else ""
            lines.append(f"| {title} | {_fraction(r['successes'], r['attempts'])} | "
                         f"{_fraction(r['cleared'], r['scenes'])}{err} | {r['in_bin']}/{r['objects']} | "
                         f"{r['off_table']} |")
        total = table[det]["total"]
        reasons = ", ".join(f"{k} x{v}" for k, v in total["failure_reasons"].items()) or "none"
        contacts = total["attempts_with_robot_contacts"]
        lines += ["", f"Failures: {reasons}. Attempts in which the arm or the palm touched the table, the bin or an "
                  f"object (sampled every {config.step} s): {contacts}.", "",
                  f"Median per attempt: detection {1e3 * total['median_detection_s']:.0f} ms (the first "
                  f"{1e3 * total['first_detection_s']:.0f} ms), planning "
                  f"{1e3 * total['median_planning_s']:.0f} ms, execution {total['median_execution_s']:.1f} s "
                  f"(simulated); median scene wall time {total['median_scene_wall_s']:.0f} s.", ""]
    lines += ["## Scenes", "", "| scene | seed | objects | attempts | successes | cleared | stop | files |",
              "|---|---|---|---|---|---|---|---|"]
    for r in scenes:
        if "error" in r:
            lines.append(f"| {r['key']} | {r['seed']} | {r['objects']} | - | - | error | {r['error'][:80]} | |")
            continue
        files = ", ".join(f"[{k}]({v})" for k, v in r.get("files", {}).items())
        lines.append(f"| {r['key']} | {r['seed']} | {r['objects']} | {r['attempts']} | {r['successes']} | "
                     f"{'yes' if r['cleared'] else 'no'} | {r['stop']} | {files} |")
    lines += ["", "Plots: " + ", ".join(f"[{p.stem}]({p.name})" for p in plots), ""]
    lines += ["## Configuration", "", "The run's config (config.yaml): the station's objects and clutter region "
              "(`station`) and the pick settings (`pick`) as every scene used them (each scene sets its seed, "
              "object count, clutter mode, `pick.max_attempts` and `pick.planner.seed`).", "", "```yaml",
              summary["config"].rstrip(), "```", ""]
    (out / "report.md").write_text("\n".join(lines))
    return summary


def _plots(out: Path, table: dict, settings: list[str], detectors: list[str]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    x = np.arange(len(settings) + 1)
    width = 0.8 / len(detectors)
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for i, det in enumerate(detectors):
        rates = [100 * table[det][s]["success_rate"] if table[det][s]["attempts"] else 0 for s in [*settings, "total"]]
        ax.bar(x + i * width, rates, width, label=det)
    ax.set_xticks(x + width * (len(detectors) - 1) / 2, [SETTING_TITLES.get(s, "Total") for s in [*settings, "total"]])
    ax.set_ylabel("success / attempt (%)")
    ax.set_ylim(0, 105)
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    paths.append(out / "success_per_setting.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3.2))
    reasons = sorted({k for det in detectors for k in table[det]["total"]["failure_reasons"]})
    y = np.arange(max(1, len(reasons)))
    for i, det in enumerate(detectors):
        counts = [table[det]["total"]["failure_reasons"].get(k, 0) for k in reasons]
        if reasons:
            ax.barh(y + i * width, counts, width, label=det)
    ax.set_yticks(y + width * (len(detectors) - 1) / 2, [r[:50] for r in reasons] or ["no failures"])
    ax.set_xlabel("attempts")
    if reasons:
        ax.legend()
    fig.tight_layout()
    paths.append(out / "failure_reasons.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.2))
    stages = [("detection", "median_detection_s", 1e3), ("planning", "median_planning_s", 1e3)]
    for i, det in enumerate(detectors):
        values = [table[det]["total"][k] * s for _, k, s in stages]
        ax.bar(np.arange(len(stages)) + i * width, np.nan_to_num(values), width, label=det)
    ax.set_xticks(np.arange(len(stages)) + width * (len(detectors) - 1) / 2, [s for s, _, _ in stages])
    ax.set_ylabel("median per attempt (ms)")
    ax.legend()
    fig.tight_layout()
    paths.append(out / "time_per_stage.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths
