"""The trials' command line: `python -m experiments.trials` (and the console script `flexlog-trials`)."""

import argparse
import sys
from pathlib import Path

from experiments.trials import __doc__ as trials_doc
from experiments.trials import runner
from experiments.trials.config import DETECTORS, GUIDANCE, SETTINGS, TrialsConfigError, load_config
from flexlog.config import check_workers


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.trials", description=trials_doc,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, type=Path, help="run folder")
    parser.add_argument("--config_file", help="YAML file of a TrialsConfig")
    parser.add_argument("--config_text", help="YAML overrides, e.g. '{max_failures_in_a_row: 2, station: {objects: "
                        "{mesh_density: 400}, clutter: {extent: [0.5, 0.6]}}, pick: {grip_force: 60}}'")
    parser.add_argument("--settings", nargs="+", choices=SETTINGS)
    parser.add_argument("--scenes", type=int, help="scenes per setting")
    parser.add_argument("--objects", type=int, nargs=2, metavar=("MIN", "MAX"), help="objects per scene")
    parser.add_argument("--split", help="object split (station.objects.split): seen, similar, novel, ycb")
    parser.add_argument("--mesh_dir", help="a folder of your own meshes instead of a split (station.objects.mesh_dir)")
    parser.add_argument("--detectors", nargs="+", choices=DETECTORS, help="flexlog and/or antipodal")
    parser.add_argument("--guidance", choices=GUIDANCE, help="FlexLoG's scene-level guidance (detector.guidance)")
    parser.add_argument("--log_checkpoint", help="FlexLoG LoG weights (detector.log_checkpoint)")
    parser.add_argument("--heatmap_checkpoint", help="FlexLoG heatmap weights (detector.heatmap_checkpoint)")
    parser.add_argument("--graspness_checkpoint", help="FlexLoG graspness weights (detector.graspness_checkpoint)")
    parser.add_argument("--planner", help="OMPL planner (pick.planner.planner)")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--no_replay", action="store_true", help="skip Meshcat and the replays")
    parser.add_argument("--workers", type=int, default=1, help="local processes, one Meshcat each (at most the CPU "
                        "count)")
    parser.add_argument("--force_workers", action="store_true", help="allow more --workers than CPU cores")
    parser.add_argument("--ray_address", help="run the scenes on this Ray cluster (optional extra: ray)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out (alone: with the config stored there)")
    parser.add_argument("--retry_errors", action="store_true",
                        help="with --resume: also rerun the scenes whose simulation failed (their records are dropped)")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier run in --out")
    parser.add_argument("--no_progress", action="store_true")
    args = parser.parse_args(argv)
    overrides = dict(settings=args.settings, scenes=args.scenes, objects=list(args.objects) if args.objects else None,
                     split=args.split, mesh_dir=args.mesh_dir, detectors=args.detectors, guidance=args.guidance,
                     log_checkpoint=args.log_checkpoint, heatmap_checkpoint=args.heatmap_checkpoint,
                     graspness_checkpoint=args.graspness_checkpoint,
                     planner=args.planner, seed=args.seed, replay=False if args.no_replay else None)
    config_file = args.config_file
    if args.resume and config_file is None and args.config_text is None and all(
            v is None for v in overrides.values()):
        config_file = str(args.out / "config.yaml")  # `--resume` alone continues the run with its own config
        if not Path(config_file).is_file():
            print(f"error: --resume: {args.out} holds no run (no config.yaml); start one without --resume",
                  file=sys.stderr)
            return 2
    try:
        try:
            check_workers(args.workers, args.force_workers)
        except ValueError as e:
            raise TrialsConfigError(str(e)) from e
        config = load_config(config_file, args.config_text, **overrides)
        summary = runner.run(config, args.out, workers=args.workers, resume=args.resume, ray_address=args.ray_address,
                      show_progress=not args.no_progress, overwrite=args.overwrite, retry_errors=args.retry_errors)
    except TrialsConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((args.out / "report.md").read_text())
    print(f"run folder: {args.out}  ({summary['wall_s']:.0f} s)")
    errors = summary.get("scene_errors", [])
    if errors:  # the run finished, but not every scene: say so, and exit non-zero
        print(f"error: {len(errors)} scene(s) failed to simulate, first {errors[0]['key']}: {errors[0]['error']} "
              "(their records hold the tracebacks; --resume --retry_errors reruns them)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
