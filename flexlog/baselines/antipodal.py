"""Analytic antipodal grasp sampler: the no-learning baseline that FlexLoG is compared against.

    detector = AntipodalDetector()
    detection = detector.detect(depth, intrinsics, X_WC=X_WC)  # flexlog.detection.Detection
    detection.grasps, detection.reason, detection.timings      # ranked GraspSet, why none, seconds per stage

The classic hand-written sampler (as in the MIT manipulation course's clutter clearing: sample points on the
objects, estimate the surface normals, close the jaws along them, turn the gripper about the closing axis, reject
collisions, score antipodality), made to work on what one oblique depth image of a pile on a table shows. Nothing
but the depth image (and the intrinsics) is used: no labels, no poses; every random choice comes from `seed`.
Geometry is computed in the camera frame C (x right, y down, z forward, metres) and in a table frame T fitted to
the image (step 2), where grasps come from above: top-down, or turned from it about the closing axis.

1. Cloud. An edge-preserving mean over (2 `smoothing_px` + 1)^2 valid pixels takes the sensor noise off surfaces
   (a pixel keeps its raw depth where the mean differs by more than `smoothing_tolerance`, i.e. at depth jumps).
   The smoothed pixels are back-projected and averaged per `voxel` cube.
2. Table. The dominant plane of the voxels (RANSAC: `plane_iterations` planes through three random voxels,
   inliers within `plane_threshold`, the best refitted by least squares), its normal n turned toward the camera.
   T has axes (e1, e2, n), e1 along the camera's x axis; "height" is the distance above the plane. Without such a
   plane (it must hold `min_plane_share` of the voxels) heights are measured toward the camera from the farthest
   voxel: the depth image itself is the height map.
3. Objects. Voxels higher than `min_object_height` are grouped into connected clusters (`cluster_link` cells,
   26-neighbours); one of fewer than `min_cluster_voxels` is a speck of noise. What is not to be picked (a bin's
   walls, the robot's base) lies outside `workspace`, a world-frame box from the static environment (the one
   FlexLoG gets, `experiments.pipeline.station_workspace`): voxels outside it are obstacles, never seeds. Without a
   workspace (or without X_WC) every cluster counts, however large: a pile of real objects is one wide, tall
   cluster.
4. Height map. The pixels' heights rasterised into `cell` squares of the table plane (the highest point per
   cell), small holes filled from their lowest known neighbours, unseen cells (shadows behind objects) at table
   height, cells the camera cannot see at all (outside the image) blocked. Smoothed over `normal_radius`, its
   gradient points uphill across the objects' outlines (the outline normals).
5. Seeds: at most `n_samples` object voxels, at most one per `seed_spacing` square of the table plane (spread
   evenly over all objects), in random order; with target-oriented guidance only voxels on the target mask.
6. Chords. Through each seed, `n_angles` closing directions y over a half turn in the table plane. The height
   profile along y through the seed and `_SLAB_LINES` - 1 parallel lines across the finger height (the slab: the
   highest of them) is the cross-section the jaws close on. The slab's run around the seed at its mid height
   gives the object's top under the palm and what lies beside it under the fingers; the origin height h (where
   the jaws meet the object) is their mid height, but at most 2 cm - `palm_clearance` below the top (the palm sits
   `GripperModel.back`, 2 cm, behind the origin) and at least `finger_clearance` below the seed. Of `depths`,
   the one whose fingers clear and overlap the object by nearest `grip_overlap` (fingertips at h - depth):
   everything of the slab higher than the fingertips less `finger_clearance` forms one run around the seed, the
   fingers close outside it (width = run + 2 `width_margin`, at most `max_width`, at least `min_width`), nothing
   beside the run under the fingers reaches that high and the palm clears the top. The contacts are the ends of
   the centre line's run at h; the fingers' run may pass them by a round object's bulge below h only (`_BULGE`;
   more is another object between the fingers).
7. Normals and antipodal quality. The normal at each contact: the outline normal of the height map (step 4), tilted
   by the surface's slope along y (how far the centre line's runs `_SLOPE_RISE` below and above h reach beyond
   each other; a wall reaches within a cell). A hidden side behind an object shows as a wall (the shadow is at
   table height). antipodal = min over both contacts of cos(normal, closing line). The jaw is aligned with the
   normals (y turned to the mean inward outline normal of the two contacts) and the chord is cut again along it;
   kept when antipodal >= cos(`max_contact_angle`) (the grasp holds for friction >= tan(acos(antipodal))) and
   support >= `_MIN_SUPPORT`, the share of the slab's lines on which the object reaches both contacts (a contact
   at a corner or at the end of a ridge is held by part of the finger pad only).
8. Approaches. The top-down grasp (approach x = -n) and its copies turned about the closing axis by each of
   `tilts`, each with the deepest depth (at most the top-down one) whose tilted fingertips still clear; kept when
   the approach comes from the camera side, x . ray >= cos(`max_approach_angle`). (Chords within 2 mm and 3 deg
   of a better one, which neighbouring seeds often cut, are dropped before.)
9. Score = antipodal^2 x support x ((1 - approach_weight) + approach_weight cos(tilt)), in (0, 1].
10. Collisions, with the GraspNet gripper boxes of `flexlog.gripper`: every candidate against the table plane
   (exact), then, lazily inside the NMS walk (in score order: a candidate suppressed before its turn is never
   checked): against the voxels off the table, boxes grown by `collision_clearance` (`PointChecker`;
   also rejects grasps with fewer than `min_points_between` voxels between the fingers), and each grasp that
   would be kept against every observed pixel off the table in the raw depth image under it (table pixels scatter
   around the plane by the sensor noise: the plane test stands for them). With target-oriented guidance, only
   origins that project into the target mask. Greedy NMS (GraspNet's 3 cm / 30 deg) and the `max_grasps` best.

Not modelled: occluded space (a finger may go where the camera cannot see: behind an object the table is
assumed), overhangs (the height map is 2.5-D: the wall of a flared bowl below its rim cannot be seen from above),
approaches from the side and closing axes not parallel to the table, and the friction coefficient itself (the
score is the cone angle).
"""

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from flexlog.detection import Detection
from flexlog.geometry import DepthError, Intrinsics, project, valid_depth_mask
from flexlog.grasp import DEFAULT_HEIGHT, GraspSet, nms_checked
from flexlog.gripper import GripperModel, PointChecker, collides_with_plane, gripper_boxes
from flexlog.guidance import GuidanceRequest, Heatmap, Uniform, select_centres
from flexlog.inputs import check_count, check_detect_inputs
from flexlog.pointops import fit_support_plane

_SLAB_LINES = 5  # profile lines across the finger height
_BULGE = 0.015  # m, how far the fingers' run may pass a contact (an object widening below the contacts)
_SLOPE_RISE = 0.005  # m, height step over which a contact's surface slope is measured
_SAME_CENTRE, _SAME_ANGLE = 0.002, float(np.deg2rad(3.0))  # closer candidates (m, rad) are duplicates
_MIN_SUPPORT = 0.5  # candidates held by less of the finger pad are dropped
_CHECK_BLOCK = 256  # candidates voxel-checked at once, in score order


@dataclass
class AntipodalConfig:
    """Settings of the antipodal sampler (SI units: metres, radians). See the module docstring for the algorithm."""

    n_samples: int = 800  # seed points per detection
    voxel: float = 0.004  # voxel edge of the downsampled cloud
    seed_spacing: float = 0.006  # at most one seed per square of this edge in the table plane
    cell: float = 0.0025  # height-map cell edge
    normal_radius: float = 0.0025  # the height map is smoothed over this (Gaussian sigma) for its outline normals
    n_angles: int = 12  # closing directions over a half turn in the table plane
    tilts: list[float] = field(default_factory=lambda: [0.0, 0.55, -0.55, 1.05, -1.05])  # approaches turned from
    # top-down about the closing axis
    depths: list[float] = field(default_factory=lambda: [0.005, 0.01, 0.02])  # fingertip reach past the origin
    grip_overlap: float = 0.02  # wanted overlap of the fingers with the object, from its top to the fingertips
    min_width: float = 0.01
    max_width: float = 0.085  # the 2F-85's stroke
    width_margin: float = 0.003  # clearance added on each side of what lies between the fingers
    max_contact_angle: float = float(np.deg2rad(40.0))  # contact normals within this of the closing line
    max_approach_angle: float = float(np.deg2rad(75.0))  # approach within this of the viewing ray
    approach_weight: float = 0.2  # score factor (1 - a) + a cos(tilt): a small preference for top-down
    plane_threshold: float = 0.006  # RANSAC inlier distance of the table plane
    plane_iterations: int = 100
    min_plane_share: float = 0.1  # the table plane must hold this share of the voxels
    min_object_height: float = 0.008  # voxels higher than this above the table belong to objects
    cluster_link: float = 0.012  # cell edge of the object clustering grid
    min_cluster_voxels: int = 15  # smaller clusters are noise
    # [x_min, x_max, y_min, y_max, z_min, z_max] in the world (m): where objects to pick may lie; [] = anywhere.
    workspace: list[float] = field(default_factory=list)
    finger_clearance: float = 0.003  # fingertips stay this far above what lies under them
    palm_clearance: float = 0.003  # the palm stays this far above the top between the fingers
    smoothing_px: int = 2  # edge-preserving mean over (2 s + 1)^2 valid pixels before anything else (0 = off)
    smoothing_tolerance: float = 0.006  # ... applied where the mean differs from the pixel by at most this
    min_points_between: int = 5  # fewer voxel points between the fingers = an empty grasp
    collision_clearance: float = 0.002  # voxel check: the boxes grown by this (outer faces, height, palm back),
    # since voxel centroids stand for points up to half a voxel away
    nms_distance: float = 0.03
    nms_angle: float = float(np.deg2rad(30.0))

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming the first bad field (yaml_load_typed skips __post_init__: call it again)."""

        def check(name: str, ok: bool, allowed: str) -> None:
            if not ok:
                raise ValueError(f"AntipodalConfig.{name} must be {allowed}, got {getattr(self, name)!r}")

        def finite(name: str) -> bool:
            value = getattr(self, name)
            return isinstance(value, int | float) and not isinstance(value, bool) and bool(np.isfinite(value))

        def integer(name: str) -> bool:
            value = getattr(self, name)
            return isinstance(value, int) and not isinstance(value, bool)

        def positive_list(name: str, limit: float) -> bool:
            values = getattr(self, name)
            return isinstance(values, list | tuple) and len(values) > 0 and all(
                isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v) and 0 < v <= limit
                for v in values)

        for name in ("n_samples", "n_angles", "plane_iterations", "min_cluster_voxels"):
            check(name, integer(name) and getattr(self, name) >= 1, "an integer >= 1")
        check("smoothing_px", integer("smoothing_px") and 0 <= self.smoothing_px <= 10,
              "an integer in [0, 10] (pixels)")
        check("min_points_between", integer("min_points_between") and self.min_points_between >= 0, "an integer >= 0")
        for name in ("voxel", "seed_spacing", "cell", "normal_radius", "min_width", "max_width", "nms_distance",
                     "plane_threshold", "min_object_height", "cluster_link"):
            check(name, finite(name) and getattr(self, name) > 0, "> 0 (metres)")
        check("cell", self.cell <= 0.02, "<= 0.02 (metres; a height-map cell)")
        check("max_width", self.max_width > self.min_width, "> min_width")
        for name in ("width_margin", "smoothing_tolerance", "collision_clearance", "finger_clearance",
                     "palm_clearance", "grip_overlap"):
            check(name, finite(name) and getattr(self, name) >= 0, ">= 0 (metres)")
        check("width_margin", self.min_width + 2 * self.width_margin < self.max_width,
              "small enough that min_width + 2 x width_margin < max_width")
        check("depths", positive_list("depths", 0.1), "a non-empty list of depths in (0, 0.1] m")
        check("tilts", isinstance(self.tilts, list | tuple) and len(self.tilts) > 0 and all(
            isinstance(b, int | float) and not isinstance(b, bool) and np.isfinite(b) and abs(b) < np.pi / 2
            for b in self.tilts), "a non-empty list of angles in (-pi/2, pi/2) rad")
        check("max_contact_angle", finite("max_contact_angle") and 0 < self.max_contact_angle < np.pi / 2,
              "in (0, pi/2) rad")
        check("max_approach_angle", finite("max_approach_angle") and 0 <= self.max_approach_angle <= np.pi / 2,
              "in [0, pi/2] rad")
        check("nms_angle", finite("nms_angle") and 0 <= self.nms_angle <= np.pi, "in [0, pi] rad")
        check("approach_weight", finite("approach_weight") and 0 <= self.approach_weight <= 1, "in [0, 1]")
        check("min_plane_share", finite("min_plane_share") and 0 < self.min_plane_share <= 1, "in (0, 1]")
        box = self.workspace
        check("workspace", isinstance(box, list | tuple) and (len(box) == 0 or (
            len(box) == 6 and all(isinstance(v, int | float) and np.isfinite(v) for v in box)
            and all(box[2 * i] < box[2 * i + 1] for i in range(3)))),
            "[] or [x_min, x_max, y_min, y_max, z_min, z_max] (m, world frame) with min < max")


class AntipodalDetector:
    """Ranked antipodal grasps from one depth image (plain Python; no learning, no Drake), a
    `flexlog.detection.GraspDetector`.

    The timings of its `Detection` are per stage: guidance, cloud (smoothing, voxels and table plane), normals
    (objects and height map), sampling (seeds, chords and candidates), collision, nms and total.
    """

    def __init__(self, config: AntipodalConfig | None = None, gripper: GripperModel | None = None):
        self.config = config if config is not None else AntipodalConfig()
        self.config.validate()
        self.gripper = gripper if gripper is not None else GripperModel()
        if self.config.palm_clearance >= self.gripper.back:
            raise ValueError(f"AntipodalConfig.palm_clearance must be < the gripper's back ({self.gripper.back} m), "
                             f"got {self.config.palm_clearance!r}")

    def detect(self, depth: np.ndarray, intrinsics: Intrinsics, guidance: GuidanceRequest | None = None,
               X_WC: np.ndarray | None = None, seed: int = 0, max_grasps: int = 100,
               rgb: np.ndarray | None = None) -> Detection:
        """Grasps ranked by descending score, in the camera frame, or the world frame when `X_WC` (4x4, the camera
        pose in the world) is given, with the reason when there is none and the timings (a `Detection`).

        depth: (H, W) float32 metres (0 / NaN / inf = no return), matching `intrinsics`. guidance: Uniform() by
        default; Heatmap behaves like Uniform here; Click / Box / Mask (target-oriented) restrict seeds and results
        to the request's target mask (a click's segment also follows colour edges when `rgb`, (H, W, 3) uint8, is
        given, as FlexLoG's). Raises DepthError for an unusable image; guidance errors pass through.
        """
        cfg = self.config
        timings: dict[str, float] = {}
        start = clock = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timings[name] = now - clock
            clock = now

        frame = "W" if X_WC is not None else "C"
        depth, intrinsics, guidance, X_WC, seed, rgb = check_detect_inputs(depth, intrinsics, guidance, X_WC, seed,
                                                                           rgb)
        max_grasps = check_count(max_grasps, "max_grasps")
        valid = valid_depth_mask(depth)
        if not valid.any():
            raise DepthError("depth image has no valid pixel (all 0, NaN or inf)")

        def finish(grasps: GraspSet, reason: str = "") -> Detection:
            for name in ("cloud", "normals", "sampling", "collision", "nms"):
                timings.setdefault(name, 0.0)
            timings["total"] = time.perf_counter() - start
            return Detection(grasps.transformed(X_WC, "W") if X_WC is not None else grasps, reason, timings)

        raw = depth
        if cfg.smoothing_px > 0:
            depth = _smooth_depth(depth, valid, cfg.smoothing_px, cfg.smoothing_tolerance)
        rng = np.random.default_rng(seed)
        scene = _Scene(depth, valid, intrinsics, cfg, rng)
        lap("cloud")
        # A click's segment leaves out the table: the plane just fitted (of the smoothed voxels) stands for it.
        target_mask, target_reason = self._target_mask(guidance, raw, intrinsics, seed, rgb,
                                                       (scene.n, scene.p0) if scene.has_plane else None)
        lap("guidance")
        eligible = scene.find_objects(cfg)
        if cfg.workspace and X_WC is not None:
            p_W = scene.points @ X_WC[:3, :3].T + X_WC[:3, 3]
            eligible &= np.all((p_W >= cfg.workspace[0::2]) & (p_W <= cfg.workspace[1::2]), axis=1)
        if target_mask is not None:
            eligible &= scene.voxel_share(target_mask) >= 0.5
        eligible = np.flatnonzero(eligible)
        if len(eligible) == 0:
            lap("normals")
            return finish(GraspSet.empty(frame), target_reason or ("no object above the table" if target_mask is None
                                                                   else "no object voxel on the target"))
        scene.build_height_map(cfg)
        lap("normals")
        seeds = eligible[_spread(scene.uvh[eligible, :2], cfg.seed_spacing, cfg.n_samples, rng)]
        grasps = _candidates(scene, seeds, cfg, self.gripper)
        lap("sampling")
        if len(grasps) == 0:
            return finish(GraspSet.empty(frame), "no antipodal chord fits the gripper")
        grasps = grasps.take(np.flatnonzero(~collides_with_plane(grasps, scene.p0, scene.n, self.gripper)))
        if target_mask is not None:
            grasps = grasps.take(np.flatnonzero(_in_mask(grasps.t, intrinsics, target_mask)))
        lap("collision")
        if len(grasps) == 0:
            return finish(GraspSet.empty(frame), "every candidate reaches into the table"
                          if target_mask is None else "no candidate on the target")
        check_time = 0.0
        voxels = scene.points[scene.off_table]
        observed = _ObservedPoints(raw, valid & ~scene.table_pixels(raw, cfg), intrinsics)
        voxel_free = np.zeros(len(grasps), dtype=bool)
        checked = np.zeros(len(grasps), dtype=bool)
        voxel_checker = PointChecker(voxels, self._grown_gripper())  # indexed once for every block

        def collision_free(candidates: GraspSet, j: int, alive: np.ndarray) -> bool:
            """The voxel check (for a block of the candidates still alive from j on, in score order), then the
            exact one."""
            nonlocal check_time
            tic = time.perf_counter()
            if not checked[j]:
                block = j + np.flatnonzero(alive[j:] & ~checked[j:])[:_CHECK_BLOCK]
                voxel_free[block] = self._voxel_free(voxel_checker, candidates.take(block))
                checked[block] = True
            free = bool(voxel_free[j]) and observed.free(candidates, j, self.gripper)
            check_time += time.perf_counter() - tic
            return free

        grasps = nms_checked(grasps, cfg.nms_distance, cfg.nms_angle, int(max_grasps), collision_free)
        lap("nms")
        timings["collision"] += check_time
        timings["nms"] -= check_time
        return finish(grasps, "" if len(grasps) or max_grasps == 0 else
                      "every candidate collides with the observed points or is empty")

    def _grown_gripper(self) -> GripperModel:
        """The gripper with fingers and palm grown by `collision_clearance` (the voxel check's boxes)."""
        cfg, g = self.config, self.gripper
        return dataclasses.replace(g, finger_width=g.finger_width + cfg.collision_clearance,
                                   palm_depth=g.palm_depth + cfg.collision_clearance)

    def _voxel_free(self, voxels: PointChecker, grasps: GraspSet) -> np.ndarray:
        """(K,) bool: no voxel point in the gripper boxes grown by `collision_clearance` (`voxels` holds the
        voxels and the grown gripper), fingertips shortened by half a voxel, and not empty. (At an object's foot a
        voxel mixes side and table points and its centroid stands off the side face: the fingertips there are left
        to the exact pixel check.)"""
        cfg = self.config
        padded = grasps.take(np.arange(len(grasps)))
        padded.depth = grasps.depth - cfg.voxel / 2
        padded.height = grasps.height + 2 * cfg.collision_clearance
        check = voxels.check(padded, min_between=cfg.min_points_between)
        return ~check.collides & ~check.empty

    @staticmethod
    def _target_mask(guidance, depth, intrinsics, seed, rgb=None, plane=None) -> tuple[np.ndarray | None, str]:
        """(H, W) bool target of a target-oriented request (None for Uniform / Heatmap: the whole image) and the
        guidance's reason when it found no target; `plane`: the support plane, (normal, point), or None."""
        if guidance is None or isinstance(guidance, Uniform | Heatmap):
            return None, ""
        centres = select_centres(guidance, depth, intrinsics, heatmap_model=None, seed=seed, rgb=rgb, plane=plane)
        if centres.target_mask is None:
            return None, centres.reason
        return np.asarray(centres.target_mask, dtype=bool).reshape(intrinsics.shape), centres.reason


# ----------------------------------------------------------------------------------------------------------------
# The observed scene: cloud, table, objects, height map.


class _Scene:
    """One depth image seen from the table: voxels `points` (M, 3) in C, the table plane (point `p0`, unit normal
    `n` toward the camera; `has_plane` False when none was found), `basis` (rows e1, e2, n in C), the voxels' and
    pixels' table coordinates `uvh` (M, 3) and `pixel_uvh` (u, v, height), `off_table` (M,) bool."""

    def __init__(self, depth: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics, cfg: AntipodalConfig,
                 rng: np.random.Generator):
        k = self.intrinsics = intrinsics
        self.v, self.u = np.nonzero(valid)
        z = depth[self.v, self.u]
        pixels = np.column_stack([(self.u.astype(np.float32) - np.float32(k.cx)) * (z / np.float32(k.fx)),
                                  (self.v.astype(np.float32) - np.float32(k.cy)) * (z / np.float32(k.fy)), z])
        self.points, self.voxel_of, self.voxel_count = _voxelize(pixels, cfg.voxel)
        plane = _fit_plane(self.points, cfg, rng)
        self.has_plane = plane is not None
        if plane is None:  # heights toward the camera from the farthest voxel
            n, p0 = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, float(self.points[:, 2].max())])
        else:
            n, p0 = plane
        e1 = np.array([1.0, 0.0, 0.0]) - n[0] * n
        if np.linalg.norm(e1) < 0.3:
            e1 = np.array([0.0, 1.0, 0.0]) - n[1] * n
        e1 /= np.linalg.norm(e1)
        self.n, self.p0 = n, p0
        self.basis = np.stack([e1, np.cross(n, e1), n])
        self.uvh = _to_table(self.points, p0, self.basis)
        self.pixel_uvh = _to_table(pixels, p0, self.basis)
        # Table voxels are left to the exact plane test (they scatter around it by the sensor noise).
        self.off_table = self.uvh[:, 2] > cfg.plane_threshold if self.has_plane else np.ones(len(self.uvh), bool)

    def table_pixels(self, depth: np.ndarray, cfg: AntipodalConfig) -> np.ndarray:
        """(H, W) bool: pixels of `depth` within `plane_threshold` of the table plane (none without a plane)."""
        if not self.has_plane:
            return np.zeros(depth.shape, dtype=bool)
        k, n = self.intrinsics, self.n.astype(np.float32)
        x = (np.arange(k.width, dtype=np.float32) - np.float32(k.cx)) / np.float32(k.fx)
        y = (np.arange(k.height, dtype=np.float32) - np.float32(k.cy)) / np.float32(k.fy)
        height = depth * (n[0] * x[None, :] + n[1] * y[:, None] + n[2]) - np.float32(self.n @ self.p0)
        return np.abs(height) <= cfg.plane_threshold

    def voxel_share(self, pixel_flags: np.ndarray) -> np.ndarray:
        """(M,) share of each voxel's pixels for which the (H, W) bool `pixel_flags` holds."""
        flags = pixel_flags[self.v, self.u]
        return np.bincount(self.voxel_of, weights=flags, minlength=len(self.points)) / self.voxel_count

    def find_objects(self, cfg: AntipodalConfig) -> np.ndarray:
        """(M,) bool: the voxels of graspable objects (module docstring, step 3); also kept as `objects`."""
        above = np.flatnonzero(self.uvh[:, 2] > cfg.min_object_height)
        self.objects = np.zeros(len(self.points), dtype=bool)
        if len(above) == 0:
            return self.objects.copy()
        uvh = self.uvh[above].astype(np.float64)
        cells = np.floor(uvh / cfg.cluster_link).astype(np.int64)
        cells -= cells.min(axis=0)
        grid = np.zeros(cells.max(axis=0) + 1, dtype=bool)
        grid[cells[:, 0], cells[:, 1], cells[:, 2]] = True
        labels, count = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
        label = labels[cells[:, 0], cells[:, 1], cells[:, 2]] - 1
        size = np.bincount(label, minlength=count)
        good = size >= cfg.min_cluster_voxels
        self.objects[above] = good[label]
        return self.objects.copy()

    def build_height_map(self, cfg: AntipodalConfig) -> None:
        """The height map over the objects' footprint (module docstring, step 4): `height` (I, J) float32 with
        `inf` where blocked, gradients `grad_u`, `grad_v` (I, J) (m/m) of the smoothed map, `origin` (2,) of cell
        (0, 0) in the table plane, `cell` its edge."""
        c = self.cell = cfg.cell
        reach = cfg.max_width / 2 + 0.03  # a profile's half length and then some, past the outermost seed
        lo = self.uvh[self.objects, :2].min(axis=0).astype(np.float64) - reach
        hi = self.uvh[self.objects, :2].max(axis=0).astype(np.float64) + reach
        shape = np.ceil((hi - lo) / c).astype(np.int64) + 1
        self.origin = lo
        ij = np.floor((self.pixel_uvh[:, :2] - lo) / c).astype(np.int64)
        inside = np.all((ij >= 0) & (ij < shape), axis=1)
        height = np.full(int(shape[0] * shape[1]), -np.inf, dtype=np.float32)
        np.maximum.at(height, ij[inside, 0] * shape[1] + ij[inside, 1], self.pixel_uvh[inside, 2])
        height = height.reshape(shape)
        for _ in range(2):  # holes: the lowest known neighbour (does not grow objects into their shadows)
            known = np.isfinite(height)
            height = np.where(known, height, -ndimage.maximum_filter(np.where(known, -height, -np.inf), size=3))
        height = np.where(np.isfinite(height), height, 0.0).astype(np.float32)
        smooth = ndimage.gaussian_filter(height, cfg.normal_radius / c)
        self.grad_u = np.gradient(smooth, axis=0) / np.float32(c)
        self.grad_v = np.gradient(smooth, axis=1) / np.float32(c)
        # Cells whose table point projects outside the image may hold anything: blocked.
        gi, gj = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
        centres = np.stack([lo[0] + (gi.ravel() + 0.5) * c, lo[1] + (gj.ravel() + 0.5) * c], axis=1)
        p = self.p0 + centres @ self.basis[:2]
        k = self.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            pu, pv = k.fx * p[:, 0] / p[:, 2] + k.cx, k.fy * p[:, 1] / p[:, 2] + k.cy
        seen = (p[:, 2] > 0) & (pu >= -0.5) & (pu < k.width - 0.5) & (pv >= -0.5) & (pv < k.height - 0.5)
        self.height = np.where(seen.reshape(shape), height, np.float32(np.inf))

    def cells(self, uv: np.ndarray) -> np.ndarray:
        """Flat height-map indices of table-plane points uv (..., 2), clipped to the map."""
        shape = self.height.shape
        i = np.clip(np.floor((uv[..., 0] - self.origin[0]) / self.cell).astype(np.int64), 0, shape[0] - 1)
        j = np.clip(np.floor((uv[..., 1] - self.origin[1]) / self.cell).astype(np.int64), 0, shape[1] - 1)
        return i * shape[1] + j


def _to_table(points: np.ndarray, p0: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(N, 3) float32 table coordinates (u, v, height) of points (N, 3) in C (column by column: a strided (N, 3)
    matrix product is slow)."""
    d = [points[:, i].astype(np.float32) - np.float32(p0[i]) for i in range(3)]
    b = basis.astype(np.float32)
    return np.stack([d[0] * b[r, 0] + d[1] * b[r, 1] + d[2] * b[r, 2] for r in range(3)], axis=1)


def _fit_plane(points: np.ndarray, cfg: AntipodalConfig, rng: np.random.Generator):
    """The dominant plane of the points (module docstring, step 2): `pointops.fit_support_plane`."""
    return fit_support_plane(points, cfg.plane_threshold, cfg.plane_iterations, cfg.min_plane_share, rng)


def _spread(uv: np.ndarray, spacing: float, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most `count` of the points uv (N, 2), at most one per `spacing` square (a random one), in
    random order."""
    order = rng.permutation(len(uv))
    cells = np.floor(uv[order] / spacing).astype(np.int64)
    cells -= cells.min(axis=0)
    _, first = np.unique(cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1], return_index=True)
    pick = order[np.sort(first)]
    return pick[rng.permutation(len(pick))[:count]]


# ----------------------------------------------------------------------------------------------------------------
# Chords and candidate grasps.


def _runs(above: np.ndarray, centre: int) -> tuple[np.ndarray, np.ndarray]:
    """First and last index (N,) of the run of True around `centre` in each row of `above` (N, A); where
    above[:, centre] is False, last = first - 2."""
    return centre - _leading(above[:, centre::-1]) + 1, centre + _leading(above[:, centre:]) - 1


def _leading(flags: np.ndarray) -> np.ndarray:
    """How many True values (N,) each row of `flags` (N, L) starts with."""
    stops = ~flags
    return np.where(stops.any(axis=1), np.argmax(stops, axis=1), flags.shape[1])


def _masked_max(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return np.where(mask, values, -np.inf).max(axis=1)


@dataclass
class _Chords:
    """Cross-sections of N (seed, closing direction) pairs (module docstring, steps 6-7), positions along the
    direction from the seed: `ok` (N,) bool; the contacts `a_l` < `a_r`; grasp centre `mid` and `width`; origin
    height `h_o`; `depth`; `room`, the free height under the fingertips; `inward_l`, `inward_r` (N, 2) the height
    map's unit outline normals at the contacts, pointing into the chord; `steep_l`, `steep_r` the cosine between
    the surface normal there and the table plane; `support` (module docstring, step 7)."""

    ok: np.ndarray
    a_l: np.ndarray
    a_r: np.ndarray
    mid: np.ndarray
    width: np.ndarray
    h_o: np.ndarray
    depth: np.ndarray
    room: np.ndarray
    inward_l: np.ndarray
    inward_r: np.ndarray
    steep_l: np.ndarray
    steep_r: np.ndarray
    support: np.ndarray


def _chords(scene: _Scene, suv: np.ndarray, d: np.ndarray, cfg: AntipodalConfig, gripper: GripperModel) -> _Chords:
    """The chords through table points suv (N, 2) along unit directions d (N, 2) (module docstring, step 6)."""
    step, finger, palm = scene.cell, gripper.finger_width, gripper.back
    half = int(np.ceil((cfg.max_width / 2 + finger + 2 * step) / step))
    a = (np.arange(-half, half + 1) * step).astype(np.float32)  # sample positions along the closing direction
    centre, last = half, 2 * half
    n = len(suv)
    d = d.astype(np.float32)
    e = np.stack([-d[:, 1], d[:, 0]], axis=1)
    along = suv[:, None, :].astype(np.float32) + a[None, :, None] * d[:, None, :]  # (N, A, 2)
    heights = scene.height.ravel()
    profile = heights[scene.cells(along)]  # the centre line, through the seed
    offsets = np.linspace(-DEFAULT_HEIGHT / 2 + step / 2, DEFAULT_HEIGHT / 2 - step / 2, _SLAB_LINES)
    lines = [heights[scene.cells(along + b * e[:, None, :])] for b in offsets if abs(b) > 1e-9]
    slab = np.maximum.reduce([profile, *lines])  # the highest across the finger height
    lifted = np.where(slab < cfg.min_object_height, 0.0, slab)  # table-high points are the table
    h_seed = profile[:, centre]
    floor = slab.min(axis=1)
    ok = np.isfinite(h_seed) & (h_seed - np.maximum(floor, 0.0) > cfg.min_object_height)

    def fingers(level):
        """The slab's run above `level` around the seed (it goes between the fingers): the centre and width it
        gives, the highest point beside it under the fingers, the highest between their outer faces (under the
        palm), and whether it fits the gripper."""
        first, stop = _runs(lifted > level[:, None], centre)
        s_l, s_r = a[np.clip(first, 0, last)], a[np.clip(stop, 0, last)]  # (a cell holding any object point is
        # the object's: the run's end samples lie about half a cell past the outline, on average)
        mid = (s_l + s_r) / 2
        width = np.maximum(s_r - s_l + 2 * cfg.width_margin, cfg.min_width)
        rel = np.abs(a[None, :] - mid[:, None])
        outer = width[:, None] / 2 + finger + step / 2
        under = _masked_max(lifted, (rel > (s_r - s_l)[:, None] / 2 + step / 2) & (rel < outer))
        top = _masked_max(slab, rel < outer)
        fits = (first > 0) & (stop < last) & (stop >= first) & (s_r - s_l + 2 * cfg.width_margin <= cfg.max_width)
        return mid, width, under, top, fits

    # The run at the seed's mid height, or no lower than the palm lets the origin go below the seed: the top and
    # what lies beside; the origin at their mid height, as high as the palm needs, below the seed.
    _, _, under, top, fits = fingers(np.maximum(floor + 0.5 * (h_seed - floor), h_seed - palm + cfg.palm_clearance))
    ok &= fits & np.isfinite(under) & np.isfinite(top)  # (not next to a blocked cell)
    base, top = np.where(ok, np.maximum(under, 0.0), 0.0), np.where(ok, top, 0.0)
    lower, upper = top - palm + cfg.palm_clearance, np.minimum(h_seed, top) - cfg.finger_clearance
    ok &= lower <= upper
    h_o = np.where(ok, np.clip(base + 0.5 * (top - base), lower, upper), 0.0).astype(np.float32)
    overlap = top - h_o  # of the fingers with the object above the origin
    # The depth: of those whose fingers clear, the one nearest the wanted overlap.
    mid, width, depth, room = (np.zeros(n, dtype=np.float32) for _ in range(4))
    miss = np.full(n, np.inf, dtype=np.float32)
    for dd in np.sort(np.asarray(cfg.depths, dtype=np.float32)):
        level = h_o - dd - cfg.finger_clearance
        m, w, beside, high, fits = fingers(level)
        clear = ok & fits & (level > 0) & (beside <= level) & (high <= h_o + palm - cfg.palm_clearance)
        better = clear & (np.abs(overlap + dd - cfg.grip_overlap) < miss - 1e-6)
        miss = np.where(better, np.abs(overlap + dd - cfg.grip_overlap), miss)
        mid, width, depth = np.where(better, m, mid), np.where(better, w, width), np.where(better, dd, depth)
        room = np.where(better, level + cfg.finger_clearance - np.maximum(beside, 0.0), room)
    ok &= np.isfinite(miss)
    # The contacts: the ends of the centre line's run at the origin height. Nothing else between the fingers: the
    # fingers' run may pass them by a round object's bulge only.
    first, stop = _runs(profile >= h_o[:, None], centre)
    first, stop = np.clip(first, 0, last), np.clip(stop, 0, last)
    a_l, a_r = a[first], a[stop]
    ok &= (stop > first) & (a_l - (mid - width / 2 + cfg.width_margin) <= _BULGE)
    ok &= (mid + width / 2 - cfg.width_margin) - a_r <= _BULGE
    # The surface's slope along the closing direction at each contact: how far the centre line's runs
    # `_SLOPE_RISE` below and above the origin height reach past each other (a wall: within a sample).
    rise_lo = np.maximum(h_o - _SLOPE_RISE, 0.0)
    rise_hi = np.minimum(h_o + _SLOPE_RISE, h_seed - 0.001)
    low_first, low_stop = _runs(profile >= rise_lo[:, None], centre)
    high_first, high_stop = _runs(profile >= rise_hi[:, None], centre)
    rise = np.maximum(rise_hi - rise_lo, 1e-4)
    inward, steep = [], []
    for contact, sign, run in ((a_l, 1.0, (high_first - low_first) * step), (a_r, -1.0, (low_stop - high_stop) * step)):
        at = suv + contact[:, None] * d
        g = np.zeros((n, 2), dtype=np.float32)
        for b in (-step, 0.0, step):  # along the outline
            flat = scene.cells(at + b * e)
            g += np.stack([scene.grad_u.ravel()[flat], scene.grad_v.ravel()[flat]], axis=1)
        inward.append(sign * g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12))
        slope = rise / np.maximum(run, step / 2)
        steep.append(slope / np.sqrt(1.0 + slope * slope))
    # Pad support: the share of the slab's lines on which the object reaches both contacts.
    rows = np.arange(n)
    support = np.ones(n, dtype=np.float32)
    for index in (first, stop):
        reached = sum((line[rows, index] >= h_o - _SLOPE_RISE).astype(np.float32) for line in lines)
        support = np.minimum(support, (1.0 + reached) / (1 + len(lines)))
    return _Chords(ok, a_l, a_r, mid, width, h_o, depth, room, inward[0], inward[1], steep[0], steep[1], support)


def _candidates(scene: _Scene, seeds: np.ndarray, cfg: AntipodalConfig, gripper: GripperModel) -> GraspSet:
    """Scored grasp candidates through the seed voxels (module docstring, steps 6-9), in C."""
    phi = np.pi * np.arange(cfg.n_angles) / cfg.n_angles
    s_i = np.repeat(np.arange(len(seeds)), cfg.n_angles)
    d = np.tile(np.stack([np.cos(phi), np.sin(phi)], axis=1), (len(seeds), 1))
    suv = scene.uvh[seeds, :2].astype(np.float64)
    cos_cone = np.cos(cfg.max_contact_angle)
    chords = _chords(scene, suv[s_i], d, cfg, gripper)
    # Align the jaw with the contacts' outline normals and cut again along that direction.
    keep = np.flatnonzero(chords.ok)
    s_i, d = s_i[keep], d[keep]
    turned = (chords.inward_l[keep] + chords.inward_r[keep]).astype(np.float64)
    length = np.linalg.norm(turned, axis=1)
    aligned = (length > 1.0) & (_rows_dot(turned, d) > cos_cone * length)
    d = np.where(aligned[:, None], turned / np.maximum(length, 1e-12)[:, None], d)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    chords = _chords(scene, suv[s_i], d, cfg, gripper)
    c = {f.name: getattr(chords, f.name).astype(np.float64) for f in dataclasses.fields(_Chords)}
    quality = np.minimum(_rows_dot(c["inward_l"], d) * c["steep_l"], _rows_dot(c["inward_r"], d) * c["steep_r"])
    keep = np.flatnonzero(chords.ok & (quality >= cos_cone) & (chords.support >= _MIN_SUPPORT))
    if len(keep) == 0:
        return GraspSet.empty("C")
    s_i, d, quality = s_i[keep], d[keep], quality[keep]
    c = {name: value[keep] for name, value in c.items()}
    origin_uv = suv[s_i] + c["mid"][:, None] * d
    # Neighbouring seeds often cut the same chord: the best of each (centre to 2 mm, direction to 3 deg).
    key = np.column_stack([np.floor(origin_uv / _SAME_CENTRE), np.floor(c["h_o"] / _SAME_CENTRE),
                           np.floor(np.mod(np.arctan2(d[:, 1], d[:, 0]), np.pi) / _SAME_ANGLE)]).astype(np.int64)
    order = np.lexsort((-quality * c["support"], *key.T[::-1]))
    first = np.r_[True, np.any(key[order][1:] != key[order][:-1], axis=1)]
    keep = np.sort(order[first])
    s_i, d, quality, origin_uv = s_i[keep], d[keep], quality[keep], origin_uv[keep]
    c = {name: value[keep] for name, value in c.items()}

    t = scene.p0 + origin_uv @ scene.basis[:2] + c["h_o"][:, None] * scene.n
    y = d @ scene.basis[:2]  # closing axes in C, parallel to the table
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    x0 = np.tile(-scene.n, (len(t), 1))  # top-down
    z0 = np.cross(x0, y)
    ray = t / np.linalg.norm(t, axis=1, keepdims=True)
    depths = np.sort(np.asarray(cfg.depths, dtype=np.float64))
    sets = []
    for beta in cfg.tilts:
        x = np.cos(beta) * x0 - np.sin(beta) * z0
        z = np.sin(beta) * x0 + np.cos(beta) * z0
        # A tilted finger's lowest corner sits lower by its half height's sine: the deepest depth that clears.
        reach = (c["depth"] + c["room"] - cfg.finger_clearance - DEFAULT_HEIGHT / 2 * abs(np.sin(beta))) / np.cos(beta)
        depth = np.minimum(c["depth"], depths[np.maximum(np.searchsorted(depths, reach + 1e-9) - 1, 0)])
        use = np.flatnonzero((_rows_dot(x, ray) >= np.cos(cfg.max_approach_angle) - 1e-9) & (reach >= depths[0] - 1e-9))
        score = quality**2 * c["support"] * ((1 - cfg.approach_weight) + cfg.approach_weight * np.cos(beta))
        sets.append(GraspSet(np.stack([x, y, z], axis=2)[use], t[use], c["width"][use], depth[use],
                             np.full(len(use), DEFAULT_HEIGHT), score[use], region_id=seeds[s_i[use]]))
    return GraspSet.concatenate(sets, "C")


# ----------------------------------------------------------------------------------------------------------------
# Shared helpers.


def _in_mask(points_C: np.ndarray, intrinsics: Intrinsics, mask: np.ndarray) -> np.ndarray:
    """(N,) bool: the points project (rounded to a pixel) inside the image and into `mask`."""
    inside = np.zeros(len(points_C), dtype=bool)
    front = points_C[:, 2] > 0
    uv = np.round(project(points_C[front], intrinsics)).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < intrinsics.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intrinsics.height)
    hit = np.zeros(len(uv), dtype=bool)
    hit[ok] = mask[uv[ok, 1], uv[ok, 0]]
    inside[np.flatnonzero(front)] = hit
    return inside


class _ObservedPoints:
    """Every valid pixel of the raw depth image, for exact gripper checks of single grasps."""

    def __init__(self, raw_depth: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics):
        k = intrinsics
        self.k = k
        self.z = np.where(valid, raw_depth, 0.0).astype(np.float32)  # 0 = no point
        self.x = ((np.arange(k.width) - k.cx) / k.fx).astype(np.float32)
        self.y = ((np.arange(k.height) - k.cy) / k.fy).astype(np.float32)

    def free(self, grasps: GraspSet, j: int, gripper: GripperModel) -> bool:
        """No observed point inside the boxes of grasp j (`flexlog.gripper.gripper_boxes`, open boxes): only the
        pixels of the image rectangle that the gripper's bounding box projects to are tested, in the grasp frame."""
        boxes = gripper_boxes(grasps.width[j], grasps.depth[j], grasps.height[j], gripper)[0]  # (4, 2, 3) in G
        boxes = boxes[np.all(boxes[:, 1] > boxes[:, 0], axis=1)]
        lo, hi = boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)
        corners = np.array(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij")).reshape(3, -1).T
        R, t = grasps.R[j], grasps.t[j]
        corners_C = corners @ R.T + t
        k = self.k
        u0, v0, u1, v1 = 0, 0, k.width, k.height
        if np.all(corners_C[:, 2] > 1e-3):  # else part of the gripper is behind the camera: test everything
            uv = project(corners_C, k)
            u0, v0 = np.maximum(np.floor(uv.min(axis=0)).astype(int), 0)
            u1, v1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 1, (k.width, k.height))
            if u1 <= u0 or v1 <= v0:
                return True
        z = self.z[v0:v1, u0:u1]
        d = (z * self.x[None, u0:u1] - np.float32(t[0]), z * self.y[v0:v1, None] - np.float32(t[1]),
             z - np.float32(t[2]))
        Rf = R.astype(np.float32)
        q = [Rf[0, i] * d[0] + Rf[1, i] * d[1] + Rf[2, i] * d[2] for i in range(3)]  # R^T (p - t)
        hit = np.zeros(z.shape, dtype=bool)
        for lo_b, hi_b in boxes:
            hit |= ((q[0] > lo_b[0]) & (q[0] < hi_b[0]) & (q[1] > lo_b[1]) & (q[1] < hi_b[1])
                    & (q[2] > lo_b[2]) & (q[2] < hi_b[2]))
        return not np.any(hit & (z > 0))


def _smooth_depth(depth: np.ndarray, valid: np.ndarray, radius: int, tolerance: float) -> np.ndarray:
    """Edge-preserving smoothing: each valid pixel takes the mean of the valid pixels in its (2 radius + 1)^2
    window where that mean is within `tolerance` of it (so flat and gently curved surfaces lose their noise and
    depth jumps keep their raw values); invalid pixels stay invalid (0)."""
    z = np.where(valid, depth, 0.0).astype(np.float32)
    size = 2 * radius + 1
    total = ndimage.uniform_filter(z, size, mode="constant")
    count = ndimage.uniform_filter(valid.astype(np.float32), size, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
        use = valid & (np.abs(mean - z) <= tolerance)
    return np.where(use, mean, z).astype(np.float32)


def _voxelize(points: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-voxel centroids (M, 3) float64, each point's voxel (N,) and the voxel counts (M,); voxels ordered by
    their integer key (deterministic)."""
    ijk = [np.floor(points[:, i] / size).astype(np.int64) for i in range(3)]
    ijk = [c - c.min() for c in ijk]
    key = (ijk[0] * (int(ijk[1].max()) + 1) + ijk[1]) * (int(ijk[2].max()) + 1) + ijk[2]
    order = np.argsort(key, kind="stable")
    key = key[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[start, len(key)])
    centroids = np.add.reduceat(points[order].astype(np.float64), start, axis=0) / counts[:, None]
    voxel_of = np.empty(len(points), dtype=np.int64)
    voxel_of[order] = np.repeat(np.arange(len(start)), counts)
    return centroids, voxel_of, counts


def _rows_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)
