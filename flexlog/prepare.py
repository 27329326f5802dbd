"""Ready a fresh install for full-speed detection: compile the numba kernels into their cache and export the shipped
networks to ONNX into theirs (`flexlog.runtime`), then run one detection on a synthetic table. `make setup` runs it,
so that the first detection of `make demo` is as fast as the rest.

    python -m flexlog.prepare
"""

import argparse
import sys
import time

import numpy as np


def prepare() -> dict[str, float]:
    """Seconds spent on each step: compiling the kernels, loading and exporting the networks, one detection."""
    seconds = {}
    tic = time.perf_counter()
    from flexlog import compiled

    compiled.warm_up()
    seconds["kernels"] = time.perf_counter() - tic
    tic = time.perf_counter()
    from flexlog.detector import FlexLoG
    from flexlog.geometry import Intrinsics
    from flexlog.guidance import Heatmap

    detector = FlexLoG.pretrained()  # exports the networks on a first run, then warms up with one detection
    seconds["networks"] = time.perf_counter() - tic
    tic = time.perf_counter()
    intrinsics = Intrinsics(848, 480, 600.0, 600.0, 423.5, 239.5)
    depth = np.full(intrinsics.shape, 0.8, dtype=np.float32)  # a table seen from 0.8 m, a box on it
    depth[200:280, 380:460] = 0.74
    detector.detect(depth, intrinsics, Heatmap())
    seconds["detection"] = time.perf_counter() - tic
    return seconds


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args(argv)
    seconds = prepare()
    print("flexlog.prepare: " + ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items()), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
