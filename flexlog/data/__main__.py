"""Generates FlexLoG's regional training data: ``python -m flexlog.data --out DIR --scenes N --shard_size S``.

Resumable: rerun the same command to finish the missing shards (see flexlog.data.generate)."""

import argparse
import sys

from flexlog.config import OutFolderError, check_out_folder, check_workers
from flexlog.data.generate import RayNotInstalled, load_config, run


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m flexlog.data", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="output folder (shards, manifest.jsonl, config.yaml)")
    parser.add_argument("--config_file", help="YAML file of a DatagenConfig")
    parser.add_argument("--config_text", help="YAML overrides on top, e.g. '{annotation: {n_points: 20}}'")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--scenes", type=int)
    parser.add_argument("--shard_size", type=int, help="scenes per shard")
    parser.add_argument("--views_per_scene", type=int)
    parser.add_argument("--objects", type=int, help="objects per scene")
    parser.add_argument("--regions_per_view", type=int)
    parser.add_argument("--workers", type=int, default=1,
                        help="local processes (spawn): one object each to annotate, then one shard each (at most "
                        "the CPU count)")
    parser.add_argument("--force_workers", action="store_true", help="allow more --workers than CPU cores")
    parser.add_argument("--ray_address", help="run on this Ray cluster instead (optional extra: ray)")
    parser.add_argument("--no_progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        config = load_config(args.config_file, args.config_text, seed=args.seed, scenes=args.scenes,
                             shard_size=args.shard_size, views_per_scene=args.views_per_scene, objects=args.objects,
                             regions_per_view=args.regions_per_view)
        check_workers(args.workers, args.force_workers)
        check_out_folder(args.out)
    except ValueError as e:  # every check runs before anything is written to --out
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    try:
        run(config, args.out, workers=args.workers, show_progress=not args.no_progress, ray_address=args.ray_address)
    except (RayNotInstalled, OutFolderError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e

if __name__ == "__main__":
    main()
