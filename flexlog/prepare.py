"""Ready a fresh install for full-speed detection: compile the numba kernels into their cache and export the shipped
networks to ONNX into theirs (`flexlog.runtime`), with the detector's warm-up detections. `make setup` runs it,
so that the first detection of `make demo` is as fast as the rest.

    python -m flexlog.prepare
"""

import argparse
import sys
import time


def prepare() -> dict[str, float]:
    """Seconds spent on each step: compiling the kernels, then loading the shipped networks, exporting them on a
    first run and warming up (`FlexLoG.warm_up`: detections on a synthetic table)."""
    seconds = {}
    tic = time.perf_counter()
    from flexlog import compiled

    compiled.warm_up()
    seconds["kernels"] = time.perf_counter() - tic
    tic = time.perf_counter()
    from flexlog.detector import FlexLoG

    FlexLoG.pretrained()
    seconds["networks and warm-up"] = time.perf_counter() - tic
    return seconds


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args(argv)
    seconds = prepare()
    print("flexlog.prepare: " + ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items()), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
