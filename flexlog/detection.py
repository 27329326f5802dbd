"""The detection contract: every grasp detector (FlexLoG, the antipodal baseline, your own) answers `detect(...)`
with a `Detection`, so that the Drake block (`flexlog.system.GraspDetectorSystem`), the benchmarks and the trials
serve any of them the same way and no result travels through the detector's own state.

    detection = detector.detect(depth, intrinsics, guidance, X_WC=X_WC, seed=0)
    detection.grasps      # GraspSet, ranked by score (world frame when X_WC is given)
    detection.reason      # why there is no grasp ("" when there is one)
    detection.timings     # seconds per stage, "total" included
"""

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from flexlog.geometry import Intrinsics
from flexlog.grasp import GraspSet
from flexlog.guidance import GuidanceRequest


@dataclass
class Detection:
    """The result of one `detect` call.

    grasps: ranked by descending score; reason: why there is no grasp ("" otherwise); timings: seconds per stage
    and "total"; heatmap: (H, W) float32 best local score per region spliced into the image (FlexLoG's uniform and
    heatmap guidance; None otherwise); guidance_heatmap: (H, W) float32 of a heatmap guidance network; n_regions:
    the regions the local model saw; fallback_from: when a first pass found nothing and a second ran (FlexLoG's
    heatmap -> uniform fallback), why the first found nothing; the other fields are then the second pass's and
    timings["heatmap_pass"] is the first pass's total."""

    grasps: GraspSet = field(default_factory=lambda: GraspSet.empty("C"))
    reason: str = ""
    timings: dict[str, float] = field(default_factory=dict)
    heatmap: np.ndarray | None = None
    guidance_heatmap: np.ndarray | None = None
    n_regions: int = 0
    fallback_from: str = ""


@runtime_checkable
class GraspDetector(Protocol):
    """What a grasp source implements to plug into `GraspDetectorSystem`, the benchmarks and the trials.

    depth: (H, W) float32 metres (0 / NaN / inf = no return), matching `intrinsics`; guidance: a request of
    `flexlog.guidance` (None = Uniform()); X_WC: (4, 4) camera pose in the world, grasps then in the world frame;
    seed: every random choice; rgb: optional (H, W, 3) uint8, used by detectors that can (ignored otherwise)."""

    def detect(self, depth: np.ndarray, intrinsics: Intrinsics, guidance: GuidanceRequest | None = None,
               X_WC: np.ndarray | None = None, seed: int = 0, rgb: np.ndarray | None = None) -> Detection: ...
