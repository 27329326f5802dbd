"""The FlexLoG detector: depth + guidance -> ranked 6-DoF grasps (paper Fig. 4), with per-stage timings.

    detector = FlexLoG.pretrained()  # the weights shipped in flexlog/weights (see its README.md)
    detector = FlexLoG.from_checkpoint("log.pt", heatmap_path="heatmap.pt")  # or your own
    detection = detector.detect(depth, intrinsics, Heatmap(), X_WC=X_WC)  # flexlog.detection.Detection
    detection.grasps, detection.reason, detection.timings

Stages: point cloud -> guidance picks region centres -> regions (ball query + FPS, local frames) -> Local Grasp
model -> decode -> restriction to the target (box / mask / click guidance) -> collision filter against the
observed points with the gripper boxes -> NMS -> ranking. Knows nothing of Drake (`flexlog/system.py` adapts it).
"""

import contextlib
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from flexlog import compiled
from flexlog.checkpoint import load_log
from flexlog.decode import DecodeConfig, decode
from flexlog.detection import Detection
from flexlog.geometry import Intrinsics, check_depth, project
from flexlog.grasp import GraspSet, nms, nms_checked
from flexlog.gripper import GripperModel, PointChecker, plane_depth_limit
from flexlog.guidance import MASKABLE, Click, Graspness, GuidanceRequest, Heatmap, Uniform, select_centres
from flexlog.heatmap_net import GRASPNESS_KIND, HeatmapNet, load_heatmap
from flexlog.inputs import check_detect_inputs
from flexlog.model import LocalGraspModel
from flexlog.pointops import detection_clouds, fit_support_plane, in_box
from flexlog.regions import RegionConfig, make_regions
from flexlog.runtime import (
    RUNTIMES,
    available_cores,
    check_runtime,
    default_runtime,
    heatmap_runner,
    log_runner,
    single_threaded_blas,
)

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
SHIPPED_LOG = WEIGHTS_DIR / "log.pt"
SHIPPED_HEATMAP = WEIGHTS_DIR / "heatmap.pt"
SHIPPED_GRASPNESS = WEIGHTS_DIR / "graspness.pt"


@dataclass
class FlexLoGConfig:
    """Detector settings (the network's own settings live in its checkpoint)."""

    region: RegionConfig = field(default_factory=RegionConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    max_regions: int = 48  # for heatmap / target guidance; uniform guidance uses its whole grid
    batch_size: int = 256  # regions per forward pass
    nms_distance: float = 0.03
    nms_angle_deg: float = 30.0
    max_grasps: int = 100
    # Only the best-scoring decoded grasps go on to the collision check and NMS (a full uniform grid decodes
    # ~25k); 20 x max_grasps leaves NMS plenty to choose from.
    max_candidates: int = 2000
    collision_filter: bool = True
    collision_stride: int = 2  # use every n-th pixel's point (rows and columns) for the collision check
    check_block: int = 64  # grasps point-checked at once, in score order, inside the NMS walk
    # Grasps whose approach turns more than this from the camera's ray to their centre are dropped: their fingers
    # and palm would go where the camera cannot see (180: keep all).
    max_approach_deg: float = 180.0
    # The support plane (the table): the dominant plane of the observed cloud (RANSAC). Grasps whose gripper
    # boxes reach below it are made shallower or dropped (below; the cloud cannot show the table hidden under an
    # object), and its points do not count as something between the fingers.
    support_plane: bool = True
    plane_threshold: float = 0.006  # m: RANSAC inlier distance; points this close to the plane are "table"
    # A grasp whose fingertips would reach below the support plane at its decoded depth closes as deep as keeps
    # them `plane_clearance` above it, but no shallower than `plane_min_depth` (shallower ones are dropped): a part
    # thinner than the decoded depth lying flat is otherwise held only from the side (the baseline, too, takes
    # the deepest depth that clears).
    plane_min_depth: float = 0.01
    plane_clearance: float = 0.001
    min_between: int = 10  # observed off-plane points between the fingers, at collision_stride spacing
    # Regions with fewer of their points off the support plane are not run through the network: a ball of table
    # holds nothing to grasp (its grasps would fail the content check above), and on the full uniform grid most
    # regions are such balls. 0: run every region.
    min_off_plane: int = 8
    # Workspace box [x_min, x_max, y_min, y_max, z_min, z_max] (m) in the world frame (used only when detect gets
    # X_WC): heatmap peaks and box / mask centres are chosen among the pixels inside it, region centres and grasp
    # centres outside it are dropped, so fixtures (the robot, a bin and what lies in it) are never grasp
    # candidates. Empty: no box.
    workspace: list[float] = field(default_factory=list)
    # When heatmap or graspness guidance ends without a grasp, detect again on the full uniform grid.
    # With one or two objects left, all K peaks can fall on the table or off the objects' graspable parts (the
    # trials' scenes that ended with 2-3 such misses in a row). Target guidance (click, box, mask) never falls back.
    fallback_uniform: bool = True
    # The networks' runtime: "onnx" (ONNX Runtime) or "torch"; "" takes `flexlog.runtime.default_runtime()` (onnx
    # where onnxruntime is installed, or the FLEXLOG_RUNTIME environment variable).
    runtime: str = ""
    # Threads for the networks (0: the cores this process may use). Processes that share the cores (the trials'
    # workers) set their share.
    threads: int = 0

    def __post_init__(self):
        if self.workspace and (len(self.workspace) != 6 or any(self.workspace[2 * i] >= self.workspace[2 * i + 1]
                                                               for i in range(3))):
            raise ValueError(f"FlexLoGConfig.workspace must be [x_min, x_max, y_min, y_max, z_min, z_max] with "
                             f"min < max, got {self.workspace}")
        if not 0.0 < self.max_approach_deg <= 180.0:
            raise ValueError(f"FlexLoGConfig.max_approach_deg must be in (0, 180], got {self.max_approach_deg}")
        for name in ("max_regions", "batch_size", "max_grasps", "max_candidates", "collision_stride", "check_block"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"FlexLoGConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("min_between", "min_off_plane"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"FlexLoGConfig.{name} must be an integer >= 0, got {value!r}")
        for name, low, high in (("nms_distance", 0.0, 0.5), ("nms_angle_deg", 0.0, 180.0),
                                ("plane_threshold", 0.0, 0.1), ("plane_min_depth", 0.0, 0.05),
                                ("plane_clearance", -0.01, 0.02)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not low < value <= high:
                raise ValueError(f"FlexLoGConfig.{name} must be in ({low:g}, {high:g}], got {value!r}")
        if self.runtime not in ("", *RUNTIMES):
            raise ValueError(f"FlexLoGConfig.runtime must be one of {['', *RUNTIMES]} ('' = the default), got "
                             f"{self.runtime!r}")
        if isinstance(self.threads, bool) or not isinstance(self.threads, int) or self.threads < 0:
            raise ValueError(f"FlexLoGConfig.threads must be an integer >= 0 (0 = every core), got {self.threads!r}")
        if not all(isinstance(v, int | float) and np.isfinite(v) for v in self.workspace):
            raise ValueError(f"FlexLoGConfig.workspace must hold finite numbers, got {self.workspace}")


class FlexLoG:
    """The grasp detector object (plain Python; see `FlexLoGSystem` for the Drake block)."""

    def __init__(self, model: LocalGraspModel, heatmap_model: HeatmapNet | Callable | None = None,
                 config: FlexLoGConfig | None = None, gripper: GripperModel | None = None,
                 graspness_model: HeatmapNet | Callable | None = None):
        if not isinstance(model, LocalGraspModel):
            raise TypeError(f"FlexLoG: model must be a flexlog.model.LocalGraspModel (FlexLoG.from_checkpoint loads "
                            f"one), got {type(model).__name__}")
        if heatmap_model is not None and not callable(heatmap_model):
            raise TypeError(f"FlexLoG: heatmap_model must be a HeatmapNet, a callable (depth, intrinsics) -> (H, W) "
                            f"or None, got {type(heatmap_model).__name__}")
        if graspness_model is not None and not callable(graspness_model):
            raise TypeError(f"FlexLoG: graspness_model must be a HeatmapNet trained on graspness, a callable "
                            f"(depth, intrinsics) -> (H, W) or None, got {type(graspness_model).__name__}")
        if config is not None and not isinstance(config, FlexLoGConfig):
            raise TypeError(f"FlexLoG: config must be a FlexLoGConfig, got {type(config).__name__}")
        self.model = model.eval()
        # A HeatmapNet, or any callable (depth, intrinsics) -> (H, W) heatmap (see guidance.select_centres); the
        # graspness model alike.
        self.heatmap_model = heatmap_model.eval() if isinstance(heatmap_model, torch.nn.Module) else heatmap_model
        self.graspness_model = graspness_model.eval() if isinstance(graspness_model, torch.nn.Module) \
            else graspness_model
        self.config = config or FlexLoGConfig()
        self.config.__post_init__()  # a config changed after construction is checked here
        self.gripper = gripper or GripperModel()
        self._runners_for: tuple | None = None  # built on the first detection (`runners`)
        self.persist_exports = False  # cache the ONNX exports on disk (from_checkpoint: weights in a file)

    def runners(self) -> tuple:
        """(the Local Grasp model's runner, the heatmap model and the graspness model select_centres calls) under
        the config's runtime and threads (`flexlog.runtime`); rebuilt when those change."""
        cfg = self.config
        runtime = check_runtime(cfg.runtime) if cfg.runtime else default_runtime()
        threads = cfg.threads or available_cores()
        key = (runtime, threads, id(self.model), id(self.heatmap_model), id(self.graspness_model))
        if self._runners_for != key:
            persist = self.persist_exports
            self._runners = (log_runner(self.model, runtime, threads, persist),
                             *(heatmap_runner(net, runtime, threads, persist) if net is not None else None
                               for net in (self.heatmap_model, self.graspness_model)))
            self._runners_for = key
        return self._runners

    @property
    def runtime(self) -> str:
        """The runtime the networks run in: "onnx" or "torch"."""
        self.runners()
        return self._runners_for[0]

    @staticmethod
    def pretrained(config: FlexLoGConfig | None = None, heatmap: bool = True) -> "FlexLoG":
        """The detector with the package's shipped weights (`SHIPPED_LOG`, and `SHIPPED_HEATMAP` unless heatmap is
        False, and `SHIPPED_GRASPNESS` where the package has it); flexlog/weights/README.md says how they were
        trained and how to reproduce them."""
        graspness = SHIPPED_GRASPNESS if SHIPPED_GRASPNESS.is_file() else None
        return FlexLoG.from_checkpoint(SHIPPED_LOG, SHIPPED_HEATMAP if heatmap else None, config, graspness)

    @staticmethod
    def from_checkpoint(log_path: str | Path, heatmap_path: str | Path | None = None,
                        config: FlexLoGConfig | None = None,
                        graspness_path: str | Path | None = None) -> "FlexLoG":
        model, _ = load_log(log_path)
        heatmap_model = load_heatmap(heatmap_path)[0] if heatmap_path is not None else None
        graspness_model = load_heatmap(graspness_path, GRASPNESS_KIND)[0] if graspness_path is not None else None
        detector = FlexLoG(model, heatmap_model, config, graspness_model=graspness_model)
        detector.persist_exports = True
        detector.warm_up()
        return detector

    def warm_up(self) -> None:
        """Load what the first detection would otherwise wait for (the compiled kernels from their cache, or
        compiled for the argument types a detection passes; the ONNX sessions and their first run's allocations)
        with detections on a synthetic table and box, seen from above, with a workspace box (heatmap or graspness
        guidance, and the uniform grid), and one full batch of regions, so that the first real detection runs at
        full speed. `from_checkpoint` calls it."""
        compiled.warm_up()
        self.runners()
        intrinsics = Intrinsics(424, 240, 300.0, 300.0, 211.5, 119.5)
        depth = np.full(intrinsics.shape, 0.8, dtype=np.float32)
        depth[90:150, 170:250] = 0.72
        X_WC = np.diag([1.0, -1.0, -1.0, 1.0])  # looking straight down from 0.8 m onto the table at z = 0
        X_WC[:3, 3] = [0.5, 0.0, 0.8]
        saved = self.config.workspace
        self.config.workspace = [0.2, 0.8, -0.4, 0.4, -0.05, 0.5]  # the synthetic scene's, not the real one
        try:
            for guidance in (Heatmap() if self.heatmap_model is not None else None,
                             Graspness() if self.graspness_model is not None else None, Uniform(grid_px=24)):
                if guidance is not None:
                    self.detect(depth, intrinsics, guidance, X_WC=X_WC)
        finally:
            self.config.workspace = saved
        # One full batch, as the uniform grid sends: the runtime sizes its buffers for it now.
        n = self.model.config.n_points
        regions = np.random.default_rng(0).uniform(-0.05, 0.05, (self.config.batch_size, n, 3)).astype(np.float32)
        with torch.inference_mode(), single_threaded_blas():
            self.runners()[0](torch.from_numpy(regions))

    def detect(self, depth: np.ndarray, intrinsics: Intrinsics, guidance: GuidanceRequest | None = None,
               X_WC: np.ndarray | None = None, seed: int = 0, rgb: np.ndarray | None = None) -> Detection:
        """Ranked grasps (camera frame, or world frame when `X_WC` (4x4) is given) with the reason when there is
        none, per-stage timings and the heatmaps (`flexlog.detection.Detection`).

        depth: (H, W) float32 metres; rgb: optional (H, W, 3) uint8 for an RGB-D heatmap network. Heatmap and
        graspness guidance that find no grasp fall back to the uniform grid (`FlexLoGConfig.fallback_uniform`).
        Inputs are checked first (`flexlog.inputs.check_detect_inputs`): a wrong one raises an error naming it."""
        depth, intrinsics, guidance, X_WC, seed, rgb = check_detect_inputs(depth, intrinsics, guidance, X_WC, seed,
                                                                           rgb)
        self.runners()
        with _torch_threads(self._torch_threads(guidance)), single_threaded_blas():
            return self._detect_with_fallback(depth, intrinsics, guidance, X_WC, seed, rgb)

    def _torch_threads(self, guidance: GuidanceRequest) -> int:
        """Torch's intra-op threads during a detection. Under ONNX Runtime torch only runs small tensor ops: 1.
        Under torch, the full uniform grid's large batches gain from every core, while a few dozen regions run
        faster on one thread beside the compiled kernels' pool (docs/benchmarks.md, "Detection speed")."""
        if self._runners_for[0] == "onnx" or not isinstance(guidance, Uniform):  # detect built the runners
            return 1
        return self.config.threads or available_cores()

    def _detect_with_fallback(self, depth, intrinsics, guidance, X_WC, seed, rgb) -> Detection:
        detection = self._detect(depth, intrinsics, guidance, X_WC, seed, rgb)
        if len(detection.grasps) == 0 and isinstance(guidance, Heatmap | Graspness) and self.config.fallback_uniform:
            first = detection
            with _torch_threads(self._torch_threads(Uniform())):
                detection = self._detect(depth, intrinsics, Uniform(), X_WC, seed, rgb)
            detection.fallback_from = first.reason or "no grasp"
            detection.guidance_heatmap = first.guidance_heatmap
            detection.timings["heatmap_pass"] = first.timings.get("total", 0.0)
            detection.timings["total"] += detection.timings["heatmap_pass"]
            if len(detection.grasps) == 0:
                kind = type(guidance).__name__.lower()
                detection.reason = f"{detection.reason} (also on the uniform grid after {kind} guidance: " \
                                   f"{detection.fallback_from})"
        return detection

    def _detect(self, depth: np.ndarray, intrinsics: Intrinsics, guidance: GuidanceRequest,
                X_WC: np.ndarray | None, seed: int, rgb: np.ndarray | None) -> Detection:
        cfg = self.config
        timings: dict[str, float] = {}
        clock = time.perf_counter()
        start = clock

        def lap(name: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timings[name] = now - clock
            clock = now

        depth = check_depth(depth, intrinsics)
        # From one pass over the image: the cloud the regions are cut from (thinned here unless a voxel grid
        # comes first), the collision filter's cloud at collision_stride, and the workspace's pixels for guidance
        # whose budget goes inside it.
        region_cfg = cfg.region
        keep = region_cfg.cloud_points if region_cfg.voxel is None else None
        if region_cfg.voxel is None:
            region_cfg = dataclasses.replace(region_cfg, cloud_points=None)
        box = _workspace_box(X_WC, cfg.workspace) if cfg.workspace and X_WC is not None \
            and isinstance(guidance, MASKABLE) else None
        cloud, sparse, allowed = detection_clouds(depth, intrinsics, keep, cfg.collision_stride, box)
        plane = None
        if cfg.support_plane and (cfg.collision_filter or isinstance(guidance, Click)):
            # The plane from every 32nd point of the sparse cloud: a table holds tens of thousands of points, and
            # a thinned fit finds the same plane. The collision filter and a click's segment both use it.
            plane = fit_support_plane(sparse[::32], cfg.plane_threshold, rng=np.random.default_rng(seed))
        lap("cloud")
        max_centres = None if isinstance(guidance, Uniform) else cfg.max_regions
        log_model, heatmap_model, graspness_model = self._runners  # built by detect
        centres = select_centres(guidance, depth, intrinsics, heatmap_model=heatmap_model,
                                 graspness_model=graspness_model,
                                 max_centres=max_centres, seed=seed, rgb=rgb, allowed=allowed, plane=plane)
        if cfg.workspace and X_WC is not None and len(centres.points_C):
            inside = np.flatnonzero(_in_workspace(centres.points_C, X_WC, cfg.workspace))
            centres = dataclasses.replace(centres, points_C=centres.points_C[inside], pixels=centres.pixels[inside])
            if len(inside) == 0:
                centres = dataclasses.replace(centres, reason="no region centre inside the workspace")
        lap("guidance")
        frame = "W" if X_WC is not None else "C"
        result = Detection(GraspSet.empty(frame), reason=centres.reason,
                           guidance_heatmap=getattr(centres, "heatmap", None), timings=timings)
        if len(centres.points_C) == 0:
            timings["total"] = time.perf_counter() - start
            return result
        regions = make_regions(cloud, centres, region_cfg, plane=plane, min_off_plane=cfg.min_off_plane,
                               plane_threshold=cfg.plane_threshold)
        kept = np.nonzero(regions.keep)[0]
        result.n_regions = len(kept)
        lap("regions")
        if len(kept) == 0:
            on_table = plane is not None and cfg.min_off_plane and not regions.counts.any()
            result.reason = "every region lies on the support plane (the table): nothing there to grasp" \
                if on_table else "no region has enough points"
            timings["total"] = time.perf_counter() - start
            return result
        outputs = []
        with torch.inference_mode():
            points_L = torch.from_numpy(np.ascontiguousarray(regions.points_L[kept], dtype=np.float32))
            for i in range(0, len(kept), cfg.batch_size):
                outputs.append(log_model(points_L[i:i + cfg.batch_size]))
        output = type(outputs[0])(*[torch.cat([getattr(o, f) for o in outputs]) for f in outputs[0]._fields])
        lap("network")
        if not all(bool(torch.isfinite(getattr(output, f)).all()) for f in output._fields):
            result.reason = "the Local Grasp model's output is not finite (do its weights hold NaN or inf?)"
            timings["total"] = time.perf_counter() - start
            return result
        grasps = decode(output, regions.centres_C[kept], regions.R_CL[kept], kept,
                        self.model.anchors_gamma.numpy(), self.model.anchors_beta.numpy(), self.model.config,
                        cfg.decode)
        lap("decode")
        if centres.target_mask is not None and len(grasps):
            uv = np.round(project(grasps.t, intrinsics)).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < intrinsics.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intrinsics.height)
            on_target = np.zeros(len(grasps), dtype=bool)
            on_target[inside] = centres.target_mask[uv[inside, 1], uv[inside, 0]]
            grasps = grasps.take(np.nonzero(on_target)[0])
            if len(grasps) == 0:
                result.reason = "no grasp on the target"
        if cfg.workspace and X_WC is not None and len(grasps):
            grasps = grasps.take(np.flatnonzero(_in_workspace(grasps.t, X_WC, cfg.workspace)))
        if cfg.max_approach_deg < 180.0 and len(grasps):
            ray = grasps.t / np.linalg.norm(grasps.t, axis=1, keepdims=True)
            facing = np.einsum("ki,ki->k", grasps.approach, ray) >= np.cos(np.deg2rad(cfg.max_approach_deg))
            grasps = grasps.take(np.flatnonzero(facing))
        if len(grasps) > cfg.max_candidates:
            grasps = grasps.take(np.argsort(-grasps.score, kind="stable")[:cfg.max_candidates])
        if cfg.collision_filter and len(grasps):
            grasps, check_seconds = self._collision_free_nms(grasps, sparse, plane)
            if len(grasps) == 0 and not result.reason:
                result.reason = "every predicted grasp collides with the observed points or holds nothing"
            lap("nms")
            timings["collision"], timings["nms"] = check_seconds, timings["nms"] - check_seconds
        else:
            lap("collision")
            if len(grasps):
                grasps = grasps.take(nms(grasps, cfg.nms_distance, np.deg2rad(cfg.nms_angle_deg)))
                grasps = grasps.take(np.arange(min(cfg.max_grasps, len(grasps))))
            lap("nms")
        if isinstance(guidance, (Uniform, Heatmap)):
            cell = guidance.grid_px if isinstance(guidance, Uniform) else guidance.cell_px
            result.heatmap = _splice_heatmap(output, centres.pixels[regions.index[kept]], intrinsics, cell)
        timings["total"] = time.perf_counter() - start
        if X_WC is not None:
            grasps = grasps.transformed(np.asarray(X_WC, dtype=np.float64), "W")
        result.grasps = grasps
        return result

    def _collision_free_nms(self, grasps: GraspSet, sparse: np.ndarray, plane) -> tuple[GraspSet, float]:
        """NMS over the grasps that clear the support plane (`plane`, (normal, point) or None) and the observed
        points (`sparse`, the cloud at `collision_stride`) and hold something, the best `max_grasps`; the point
        check runs lazily in score order (`nms_checked`), `check_block` grasps at a time. Returns the grasps and
        the seconds spent checking."""
        cfg = self.config
        tic = time.perf_counter()
        # Only points that some gripper can reach: the box around the grasp centres grown by the gripper's
        # extent (an exact superset, and most of the cloud is table far from the grasps).
        reach = _gripper_reach(self.gripper, grasps)
        lo, hi = grasps.t.min(axis=0) - reach, grasps.t.max(axis=0) + reach
        near = sparse[in_box(sparse, np.eye(3), np.zeros(3), lo, hi)]
        if plane is not None:
            normal, point = plane
            limit = plane_depth_limit(grasps, point, normal, self.gripper, cfg.plane_clearance)
            clear = np.flatnonzero(limit >= np.minimum(grasps.depth, cfg.plane_min_depth))
            grasps = grasps.take(clear)
            grasps.depth = np.minimum(grasps.depth, limit[clear])
            near = near[np.abs((near - point) @ normal) >= cfg.plane_threshold]
        decisions = np.full(len(grasps), -1, dtype=np.int8)  # of the score-sorted grasps nms_checked walks
        checker = PointChecker(near, self.gripper)
        seconds = time.perf_counter() - tic

        def keep(sorted_grasps: GraspSet, j: int, alive: np.ndarray) -> bool:
            nonlocal seconds
            start = time.perf_counter()
            # The next check_block grasps still alive from j on: the ones NMS already suppressed are never needed.
            block = j + np.flatnonzero(alive[j:] & (decisions[j:] < 0))[:cfg.check_block]
            check = checker.check(sorted_grasps.take(block), min_between=cfg.min_between)
            decisions[block] = ~check.collides & ~check.empty
            seconds += time.perf_counter() - start
            return bool(decisions[j])

        kept = nms_checked(grasps, cfg.nms_distance, np.deg2rad(cfg.nms_angle_deg), cfg.max_grasps, keep, decisions)
        return kept, seconds


@contextlib.contextmanager
def _torch_threads(n: int):
    """Torch's intra-op threads set to n inside the block, then back to the caller's setting."""
    before = torch.get_num_threads()
    if n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def _workspace_box(X_WC: np.ndarray, box: list[float]) -> tuple:
    """(R_WC, p_WC, lower corner, upper corner): the workspace box of world-frame bounds [x0, x1, y0, y1, z0, z1]
    as `pointops.in_box` takes it for camera-frame points."""
    X = np.asarray(X_WC, dtype=np.float64)
    return X[:3, :3], X[:3, 3], np.asarray(box[0::2], dtype=np.float64), np.asarray(box[1::2], dtype=np.float64)


def _in_workspace(points_C: np.ndarray, X_WC: np.ndarray, box: list[float]) -> np.ndarray:
    return in_box(points_C, *_workspace_box(X_WC, box))


def _gripper_reach(gripper: GripperModel, grasps: GraspSet) -> float:
    """An upper bound of the distance from a grasp centre to any point of its gripper boxes (m)."""
    back = gripper.back + gripper.palm_depth + gripper.tail_length
    front = float(grasps.depth.max())
    half_width = min(float(grasps.width.max()), gripper.max_width) / 2 + gripper.finger_width
    half_height = float(grasps.height.max()) / 2
    return float(np.sqrt(max(back, front) ** 2 + half_width**2 + half_height**2)) + 1e-3


def _splice_heatmap(output, pixels: np.ndarray, intrinsics: Intrinsics, cell_px: int) -> np.ndarray:
    """(H, W) image: each region's best anchor score painted over the cell_px x cell_px cell around its pixel."""
    with torch.no_grad():
        best = torch.sigmoid(output.anchor_logits).max(dim=1).values.numpy().astype(np.float32)
    image = np.zeros(intrinsics.shape, dtype=np.float32)
    half = cell_px // 2
    for (u, v), s in zip(pixels, best, strict=True):
        v0, u0 = max(v - half, 0), max(u - half, 0)
        cell = image[v0:v + cell_px - half, u0:u + cell_px - half]
        np.maximum(cell, s, out=cell)
    return image
