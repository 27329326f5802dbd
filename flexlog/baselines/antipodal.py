"""Analytic antipodal grasp sampler: the no-learning baseline that FlexLoG is compared against.

    detector = AntipodalDetector()
    grasps_W = detector.detect(depth, intrinsics, X_WC=X_WC)   # ranked GraspSet; detector.last_timings per stage

The classic hand-written sampler (as in the MIT manipulation course's clutter clearing: sample points on the
objects, close the jaws across them, turn the gripper about the closing axis, reject collisions, score
antipodality), made to work on what one oblique depth image of a pile on a table shows. Geometry is computed in
the camera frame C (x right, y down, z forward, metres) and in a table frame T fitted to the image (below); every
random choice comes from `seed`. Nothing but the depth image (and the intrinsics) is used: no labels, no poses.

1. Cloud. An edge-preserving mean over (2 `smoothing_px` + 1)^2 valid pixels takes the sensor noise off surfaces
   (a pixel keeps its raw depth where the mean differs by more than `smoothing_tolerance`, i.e. at depth jumps).
   The smoothed pixels are back-projected and averaged per `voxel` cube.
2. Table. The dominant plane of the voxels (RANSAC, `plane_iterations` hypotheses from three voxels each,
   inliers within `plane_threshold`, refitted by least squares), its normal n turned toward the camera. T has
   axes (e1, e2, n) with e1 the camera's x axis in the plane; height = distance above the plane. Without such a
   plane (it must hold `min_plane_share` of the voxels) the heights are measured toward the camera from the
   farthest voxel (the image itself is the height map).
3. Objects. Voxels higher than `min_object_height` are grouped into connected clusters (`cluster_link` cells,
   26-neighbours). Clusters wider than `max_cluster_width` across (the smaller principal extent of their
   footprint) or rising above `max_cluster_height` are fixtures, not things to pick (a bin, the robot's base);
   clusters of fewer than `min_cluster_voxels` are specks of noise. Seeds are drawn on the remaining voxels.
4. Height map. The pixels' heights rasterised into `cell` squares of the table plane (the highest point per
   cell), small holes filled from their lowest known neighbours, unseen cells at table height, cells that the
   camera does not see at all (outside the image) blocked. Its gradient (Gaussian-smoothed, one cell) points
   uphill, across the footprint's outline: the outward normal of a side face is minus the gradient there.
5. Seeds: at most `n_samples` object voxels, at most one per `seed_spacing` square of the table plane (spread
   evenly over all objects, large ones do not take every seed), in random order; with target-oriented guidance
   only voxels on the target mask.
6. Chords. Through each seed, `n_angles` closing directions y (a half turn in the table plane) and a top-down
   approach x = -n. The height profile along y through the seed (the highest of a few parallel lines across the
   finger height) gives the cross-section the jaws would close on: the run of the profile above a level around
   the seed is the object's chord, its middle the grasp centre. The origin height h (where the jaws meet the
   object) is the chord's mid height, kept at least `finger_clearance` + depth above what lies under the fingers
   (the deepest of `depths` that fits), at most 2 cm - `palm_clearance` below the top (the palm sits 2 cm behind
   the origin) and below the seed. The chord at h gives the contacts; width = chord + 2 `width_margin`
   (at most `max_width`, at least `min_width`); the fingers' columns beside the chord must be clear down to
   their tips.
7. Antipodal quality. At each contact, the surface normal: the PCA normal (`normal_radius`, at most
   `normal_knn` neighbours) of the observed voxels there when the camera sees that side, else the height
   map's outline normal (a wall hidden behind the object is taken as vertical). antipodal = min over both
   contacts of cos(normal, closing line), kept when >= cos(`max_contact_angle`) (the grasp holds for friction
   >= tan(acos(antipodal))).
8. Approaches. The top-down grasp and its copies turned about the closing axis by each of `tilts` (other
   approaches into the same contacts, for clutter around the object); kept when the approach comes from the
   camera side, x . ray >= cos(`max_approach_angle`).
9. Score = antipodal x ((1 - approach_weight) + approach_weight cos(tilt)) x (0.8 + 0.2 depth / max(depths))
   x clearance, where clearance (in (0.5, 1]) prefers fingers with room beside them.
10. Collisions, with the GraspNet gripper boxes of `flexlog.gripper`: every candidate against the voxels, boxes
   grown by `collision_clearance` (`check_grasps`; also rejects grasps with fewer than `min_points_between` voxels
   between the fingers) and against the fitted table plane; then, inside the NMS walk, each grasp that would be
   kept against every observed pixel of the raw depth image under it. With target-oriented guidance, only
   origins that project into the target mask. Greedy NMS (GraspNet's 3 cm / 30 deg) and the `max_grasps` best.

Not modelled: occluded space (a finger may go where the camera cannot see; behind an object the table is
assumed), overhangs (the height map is 2.5-D: a flared bowl's wall below its rim is invisible from above), side
approaches and grasps whose closing axis is not parallel to the table, and the friction coefficient itself (the
score is the cone angle).
"""

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from flexlog.geometry import DepthError, Intrinsics, check_depth, project, valid_depth_mask
from flexlog.grasp import DEFAULT_HEIGHT, GraspSet, rotation_angle_between
from flexlog.gripper import GripperModel, check_grasps, collides_with_plane, gripper_boxes
from flexlog.guidance import GuidanceRequest, Heatmap, Uniform, select_centres

_DEBUG = None  # TEMP
_SLAB_LINES = 5
_BULGE = 0.015  # the fingers' run may reach this far (m) past a contact (the object widening below the contacts)
_SLOPE_RISE = 0.005  # height step (m) over which a contact's surface slope is measured  # parallel profile lines across the finger height
_STEEP = 0.7  # an observed normal this far from the table normal (|cos|) is a side face's
_PALM_BACK = 0.02  # the palm starts this far behind the grasp origin (GraspNet's gripper, GripperModel.back)


@dataclass
class AntipodalConfig:
    """Settings of the antipodal sampler (SI units: metres, radians). See the module docstring for the algorithm."""

    n_samples: int = 800  # seed points per detection
    voxel: float = 0.004  # voxel edge of the downsampled cloud
    seed_spacing: float = 0.006  # at most one seed per square of this edge in the table plane
    cell: float = 0.0025  # height-map cell edge
    normal_radius: float = 0.01  # PCA neighbourhood radius of the contact normals
    normal_knn: int = 30  # at most this many neighbours per normal
    n_angles: int = 12  # closing directions over a half turn in the table plane
    tilts: list[float] = field(default_factory=lambda: [0.0, 0.55, -0.55, 1.05, -1.05])  # approach turns (rad)
    # about the closing axis, away from top-down
    depths: list[float] = field(default_factory=lambda: [0.01, 0.02, 0.03])  # fingertip reach past the origin
    min_width: float = 0.01
    max_width: float = 0.085  # the 2F-85's stroke
    width_margin: float = 0.003  # clearance added on each side of the contacts
    max_contact_angle: float = float(np.deg2rad(47.0))  # contact normals within this of the closing line
    max_approach_angle: float = float(np.deg2rad(75.0))  # approach within this of the viewing ray
    approach_weight: float = 0.2  # score factor (1 - a) + a cos(tilt): a small preference for top-down
    plane_threshold: float = 0.006  # RANSAC inlier distance of the table plane
    plane_iterations: int = 100
    min_plane_share: float = 0.1  # the plane must hold this share of the voxels
    min_object_height: float = 0.008  # voxels higher than this above the table belong to objects
    cluster_link: float = 0.012  # cell edge of the object clustering grid
    min_cluster_voxels: int = 15  # smaller clusters are noise
    max_cluster_width: float = 0.33  # wider clusters (smaller principal extent) are fixtures such as a bin
    max_cluster_height: float = 0.18  # taller clusters are fixtures such as the robot's base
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

        for name in ("n_samples", "normal_knn", "n_angles", "plane_iterations", "min_cluster_voxels"):
            check(name, integer(name) and getattr(self, name) >= 1, "an integer >= 1")
        check("normal_knn", self.normal_knn >= 3, ">= 3 (a plane needs three points)")
        check("smoothing_px", integer("smoothing_px") and 0 <= self.smoothing_px <= 10, "an integer in [0, 10] (pixels)")
        check("min_points_between", integer("min_points_between") and self.min_points_between >= 0, "an integer >= 0")
        for name in ("voxel", "seed_spacing", "cell", "normal_radius", "min_width", "max_width", "nms_distance",
                     "plane_threshold", "min_object_height", "cluster_link", "max_cluster_width",
                     "max_cluster_height"):
            check(name, finite(name) and getattr(self, name) > 0, "> 0 (metres)")
        check("cell", self.cell <= 0.02, "<= 0.02 m (a height-map cell)")
        check("max_width", self.max_width > self.min_width, "> min_width")
        for name in ("width_margin", "smoothing_tolerance", "collision_clearance", "finger_clearance",
                     "palm_clearance"):
            check(name, finite(name) and getattr(self, name) >= 0, ">= 0 (metres)")
        check("width_margin", self.min_width + 2 * self.width_margin < self.max_width,
              "small enough that min_width + 2 x width_margin < max_width")
        check("palm_clearance", self.palm_clearance < _PALM_BACK, f"< {_PALM_BACK} m (the palm's distance)")
        depths = self.depths
        check("depths", isinstance(depths, list | tuple) and len(depths) > 0
              and all(isinstance(d, int | float) and np.isfinite(d) and 0 < d <= 0.1 for d in depths),
              "a non-empty list of depths in (0, 0.1] m")
        tilts = self.tilts
        check("tilts", isinstance(tilts, list | tuple) and len(tilts) > 0
              and all(isinstance(b, int | float) and np.isfinite(b) and abs(b) < np.pi / 2 for b in tilts),
              "a non-empty list of angles in (-pi/2, pi/2) rad")
        check("max_contact_angle", finite("max_contact_angle") and 0 < self.max_contact_angle < np.pi / 2,
              "in (0, pi/2) rad")
        check("max_approach_angle", finite("max_approach_angle") and 0 <= self.max_approach_angle <= np.pi / 2,
              "in [0, pi/2] rad")
        check("nms_angle", finite("nms_angle") and 0 <= self.nms_angle <= np.pi, "in [0, pi] rad")
        check("approach_weight", finite("approach_weight") and 0 <= self.approach_weight <= 1, "in [0, 1]")
        check("min_plane_share", finite("min_plane_share") and 0 < self.min_plane_share <= 1, "in (0, 1]")


class AntipodalDetector:
    """Ranked antipodal grasps from one depth image (plain Python; no learning, no Drake).

    `last_timings`: seconds per stage of the latest `detect` (guidance, cloud, normals, sampling, collision, nms,
    total); `last_reason`: why it returned no grasp ("" otherwise).
    """

    def __init__(self, config: AntipodalConfig | None = None, gripper: GripperModel | None = None):
        self.config = config if config is not None else AntipodalConfig()
        self.config.validate()
        self.gripper = gripper if gripper is not None else GripperModel()
        self.last_timings: dict[str, float] = {}
        self.last_reason = ""

    def detect(self, depth: np.ndarray, intrinsics: Intrinsics, guidance: GuidanceRequest | None = None,
               X_WC: np.ndarray | None = None, seed: int = 0, max_grasps: int = 100) -> GraspSet:
        """Grasps ranked by descending score, in the camera frame, or the world frame when `X_WC` (4x4, the camera
        pose in the world) is given.

        depth: (H, W) float32 metres (0 / NaN / inf = no return), matching `intrinsics`. guidance: Uniform() by
        default; Heatmap behaves like Uniform here; Click / Box / Mask (target-oriented) restrict seeds and results
        to the request's target mask. Raises DepthError for an unusable image; guidance errors pass through.
        """
        cfg = self.config
        timings: dict[str, float] = {}
        self.last_timings, self.last_reason = timings, ""
        start = clock = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timings[name] = now - clock
            clock = now

        frame = "W" if X_WC is not None else "C"
        if X_WC is not None:
            X_WC = np.asarray(X_WC, dtype=np.float64)
            if X_WC.shape != (4, 4) or not np.all(np.isfinite(X_WC)):
                raise ValueError(f"X_WC must be a finite 4x4 pose, got shape {X_WC.shape}")
        if int(max_grasps) < 0:
            raise ValueError(f"max_grasps must be >= 0, got {max_grasps}")
        depth = check_depth(depth, intrinsics)
        valid = valid_depth_mask(depth)
        if not valid.any():
            raise DepthError("depth image has no valid pixel (all 0, NaN or inf)")
        target_mask, target_reason = self._target_mask(guidance, depth, intrinsics, seed)
        lap("guidance")

        def finish(grasps: GraspSet, reason: str = "") -> GraspSet:
            self.last_reason = reason
            for name in ("cloud", "normals", "sampling", "collision", "nms"):
                timings.setdefault(name, 0.0)
            timings["total"] = time.perf_counter() - start
            return grasps.transformed(X_WC, "W") if X_WC is not None else grasps

        raw = depth
        if cfg.smoothing_px > 0:
            depth = _smooth_depth(depth, valid, cfg.smoothing_px, cfg.smoothing_tolerance)
        rng = np.random.default_rng(seed)
        scene = _Scene(depth, valid, intrinsics, cfg, rng)
        lap("cloud")
        eligible = scene.find_objects(cfg)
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
        grasps = _candidates(scene, seeds, cfg)
        lap("sampling")
        if len(grasps) == 0:
            return finish(GraspSet.empty(frame), "no antipodal chord fits the gripper")
        free = self._voxel_free(scene.points[scene.off_table], grasps)
        free &= ~collides_with_plane(grasps, scene.p0, scene.n, self.gripper)
        grasps = grasps.take(np.flatnonzero(free))
        if target_mask is not None:
            grasps = grasps.take(np.flatnonzero(_in_mask(grasps.t, intrinsics, target_mask)))
        lap("collision")
        if len(grasps) == 0:
            return finish(GraspSet.empty(frame), "every candidate collides with the observed points or is empty"
                          if target_mask is None else "no collision-free grasp on the target")
        exact_time = 0.0
        observed = _ObservedPoints(raw, valid & ~scene.table_pixels(raw, cfg), intrinsics)

        def observed_free(candidates: GraspSet, j: int) -> bool:
            nonlocal exact_time
            tic = time.perf_counter()
            free = observed.free(candidates, j, self.gripper)
            exact_time += time.perf_counter() - tic
            return free

        grasps = _top_after_nms(grasps, cfg.nms_distance, cfg.nms_angle, int(max_grasps), observed_free)
        lap("nms")
        timings["collision"] += exact_time
        timings["nms"] -= exact_time
        return finish(grasps, "" if len(grasps) or max_grasps == 0 else
                      "every candidate collides with the observed points")

    def _voxel_free(self, points: np.ndarray, grasps: GraspSet) -> np.ndarray:
        """(K,) bool: no voxel point in the gripper boxes grown by `collision_clearance`, fingertips shortened by
        half a voxel, and not empty. Near an object's foot a voxel mixes side and table points and its centroid
        stands off the side face: the fingertips there are left to the exact pixel check of the NMS walk."""
        cfg, g = self.config, self.gripper
        grown = dataclasses.replace(g, finger_width=g.finger_width + cfg.collision_clearance,
                                    palm_depth=g.palm_depth + cfg.collision_clearance)
        padded = grasps.take(np.arange(len(grasps)))
        padded.depth = grasps.depth - cfg.voxel / 2
        padded.height = grasps.height + 2 * cfg.collision_clearance
        check = check_grasps(points, padded, grown, min_between=cfg.min_points_between)
        return ~check.collides & ~check.empty

    @staticmethod
    def _target_mask(guidance, depth, intrinsics, seed) -> tuple[np.ndarray | None, str]:
        """(H, W) bool target of a target-oriented request (None for Uniform / Heatmap: the whole image) and the
        guidance's reason when it found no target."""
        if guidance is None or isinstance(guidance, Uniform | Heatmap):
            return None, ""
        centres = select_centres(guidance, depth, intrinsics, heatmap_model=None, seed=seed)
        if centres.target_mask is None:
            return None, centres.reason
        return np.asarray(centres.target_mask, dtype=bool).reshape(intrinsics.shape), centres.reason


# ----------------------------------------------------------------------------------------------------------------
# The observed scene: cloud, table, objects, height map.


class _Scene:
    """One depth image seen from the table: voxels `points` (M, 3) in C, the table plane (point `p0`, unit normal
    `n` toward the camera), `basis` (rows e1, e2, n in C) and every voxel's table coordinates `uvh` (M, 3)."""

    def __init__(self, depth: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics, cfg: AntipodalConfig,
                 rng: np.random.Generator):
        k = self.intrinsics = intrinsics
        self.v, self.u = np.nonzero(valid)
        z = depth[self.v, self.u]
        pixels = np.column_stack([(self.u.astype(np.float32) - np.float32(k.cx)) * (z / np.float32(k.fx)),
                                  (self.v.astype(np.float32) - np.float32(k.cy)) * (z / np.float32(k.fy)), z])
        self.points, self.voxel_of, self.voxel_count = _voxelize(pixels, cfg.voxel)
        plane = _fit_plane(self.points, cfg, rng)
        if plane is None:  # no table: heights toward the camera from the farthest voxel
            n, p0 = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, float(self.points[:, 2].max())])
        else:
            n, p0 = plane
        e1 = np.array([1.0, 0.0, 0.0]) - n[0] * n
        if np.linalg.norm(e1) < 0.3:
            e1 = np.array([0.0, 1.0, 0.0]) - n[1] * n
        e1 /= np.linalg.norm(e1)
        self.n, self.p0, self.has_plane = n, p0, plane is not None
        self.basis = np.stack([e1, np.cross(n, e1), n])
        self.uvh = _to_table(self.points, p0, self.basis)
        self.pixel_uvh = _to_table(pixels, p0, self.basis)
        self.tree: cKDTree | None = None
        # On the table: left to the exact plane test (raw table points scatter by the sensor noise around it).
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
        """(M,) bool: the voxels of graspable objects (module docstring, step 3); sets `objects`."""
        above = np.flatnonzero(self.uvh[:, 2] > cfg.min_object_height)
        self.objects = np.zeros(len(self.points), dtype=bool)
        if len(above) == 0:
            return self.objects
        uvh = self.uvh[above]
        cells = np.floor(uvh / cfg.cluster_link).astype(np.int64)
        cells -= cells.min(axis=0)
        grid = np.zeros(cells.max(axis=0) + 1, dtype=bool)
        grid[cells[:, 0], cells[:, 1], cells[:, 2]] = True
        labels, count = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
        label = labels[cells[:, 0], cells[:, 1], cells[:, 2]] - 1
        size = np.bincount(label, minlength=count)
        top = np.zeros(count)
        np.maximum.at(top, label, uvh[:, 2])
        # Smaller principal extent of each cluster's footprint, from its 2-D covariance.
        moments = [np.bincount(label, weights=w, minlength=count) for w in
                   (uvh[:, 0], uvh[:, 1], uvh[:, 0] ** 2, uvh[:, 1] ** 2, uvh[:, 0] * uvh[:, 1])]
        mu, mv = moments[0] / np.maximum(size, 1), moments[1] / np.maximum(size, 1)
        cuu = moments[2] / np.maximum(size, 1) - mu * mu
        cvv = moments[3] / np.maximum(size, 1) - mv * mv
        cuv = moments[4] / np.maximum(size, 1) - mu * mv
        angle = 0.5 * np.arctan2(2 * cuv, cuu - cvv)  # major axis
        minor_u, minor_v = -np.sin(angle), np.cos(angle)
        across = (uvh[:, 0] - mu[label]) * minor_u[label] + (uvh[:, 1] - mv[label]) * minor_v[label]
        lo, hi = np.full(count, np.inf), np.full(count, -np.inf)
        np.minimum.at(lo, label, across)
        np.maximum.at(hi, label, across)
        good = (size >= cfg.min_cluster_voxels) & (hi - lo <= cfg.max_cluster_width) & (top <= cfg.max_cluster_height)
        self.objects[above] = good[label]
        return self.objects.copy()

    def build_height_map(self, cfg: AntipodalConfig) -> None:
        """The height map over the objects' footprint (module docstring, step 4): `height` (I, J), `blocked`
        (I, J) bool, gradients `grad_u`, `grad_v` (I, J) in metres per metre, `origin` (2,) of cell (0, 0)."""
        c = cfg.cell
        reach = cfg.max_width / 2 + 0.03  # a profile's half length, beyond the outermost seed
        lo = self.uvh[self.objects, :2].min(axis=0) - reach
        hi = self.uvh[self.objects, :2].max(axis=0) + reach
        shape = (np.ceil((hi - lo) / c).astype(np.int64) + 1)
        self.origin, self.cell = lo, c
        ij = np.floor((self.pixel_uvh[:, :2] - lo) / c).astype(np.int64)
        inside = np.all((ij >= 0) & (ij < shape), axis=1)
        flat = ij[inside, 0] * shape[1] + ij[inside, 1]
        height = np.full(int(shape[0] * shape[1]), -np.inf, dtype=np.float32)
        np.maximum.at(height, flat, self.pixel_uvh[inside, 2].astype(np.float32))
        height = height.reshape(shape)
        self.observed = np.isfinite(height)
        for _ in range(2):  # holes: the lowest known neighbour (does not grow objects into their shadows)
            known = np.isfinite(height)
            lowest = -ndimage.maximum_filter(np.where(known, -height, -np.inf), size=3)
            height = np.where(known, height, lowest)
        height = np.where(np.isfinite(height), height, 0.0).astype(np.float32)
        # Cells the camera cannot see (their table point projects outside the image) hold anything.
        gi, gj = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
        centres = np.stack([lo[0] + (gi.ravel() + 0.5) * c, lo[1] + (gj.ravel() + 0.5) * c], axis=1)
        p = self.p0 + centres @ self.basis[:2]
        k = self.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            pu = k.fx * p[:, 0] / p[:, 2] + k.cx
            pv = k.fy * p[:, 1] / p[:, 2] + k.cy
        seen = (p[:, 2] > 0) & (pu >= -0.5) & (pu < k.width - 0.5) & (pv >= -0.5) & (pv < k.height - 0.5)
        self.blocked = ~seen.reshape(shape)
        self.height = height
        smooth = ndimage.gaussian_filter(height, 1.0)
        self.grad_u = np.gradient(smooth, axis=0) / np.float32(c)
        self.grad_v = np.gradient(smooth, axis=1) / np.float32(c)
        self.profile_height = np.where(self.blocked, np.float32(np.inf), height)

    def cells(self, uv: np.ndarray) -> np.ndarray:
        """Flat height-map indices of table-plane points uv (..., 2), clipped to the map."""
        shape = self.height.shape
        i = np.clip(np.floor((uv[..., 0] - self.origin[0]) / self.cell).astype(np.int64), 0, shape[0] - 1)
        j = np.clip(np.floor((uv[..., 1] - self.origin[1]) / self.cell).astype(np.int64), 0, shape[1] - 1)
        return i * shape[1] + j

    def contact_normals(self, contacts: np.ndarray, cfg: AntipodalConfig) -> tuple[np.ndarray, np.ndarray]:
        """PCA normals (N, 3), in C and oriented toward the camera, of the object voxels near contact points
        (N, 3) in C, and (N,) bool: a voxel lies within one voxel edge of the contact (that side is seen)."""
        if self.tree is None:
            self.object_index = np.flatnonzero(self.objects)
            self.tree = cKDTree(self.points[self.object_index])
        dist, nearest = self.tree.query(contacts, k=1, distance_upper_bound=1.5 * cfg.voxel, workers=-1)
        seen = np.isfinite(dist)
        normals = np.zeros((len(contacts), 3))
        if seen.any():
            unique, inverse = np.unique(nearest[seen], return_inverse=True)
            query = self.points[self.object_index[unique]]
            n, ok = _pca_normals(self.points[self.object_index], self.tree, query, cfg.normal_radius,
                                 cfg.normal_knn)
            normals[seen] = n[inverse]
            seen[np.flatnonzero(seen)[~ok[inverse]]] = False
        return normals, seen


def _to_table(points: np.ndarray, p0: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(N, 3) float32 table coordinates (u, v, height) of points (N, 3) in C (column by column: a strided (N, 3)
    matrix product is slow)."""
    d = [points[:, i].astype(np.float32) - np.float32(p0[i]) for i in range(3)]
    b = basis.astype(np.float32)
    return np.stack([d[0] * b[r, 0] + d[1] * b[r, 1] + d[2] * b[r, 2] for r in range(3)], axis=1)


def _fit_plane(points: np.ndarray, cfg: AntipodalConfig, rng: np.random.Generator):
    """The dominant plane of the points (module docstring, step 2): (unit normal toward the camera, a point on
    it), or None when no plane holds `min_plane_share` of them."""
    m = len(points)
    if m < 3:
        return None
    sub = points if m <= 8000 else points[rng.choice(m, 8000, replace=False)]
    sub = sub.astype(np.float64)
    idx = rng.integers(0, len(sub), (cfg.plane_iterations, 3))
    a, b, c = sub[idx[:, 0]], sub[idx[:, 1]], sub[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-12
    if not ok.any():
        return None
    normals, a = normals[ok] / length[ok, None], a[ok]
    offsets = np.einsum("hj,hj->h", normals, a)
    counts = (np.abs(sub @ normals.T - offsets) < cfg.plane_threshold).sum(axis=0)
    best = int(np.argmax(counts))
    if counts[best] < cfg.min_plane_share * len(sub):
        return None
    normal, point = normals[best], a[best]
    for _ in range(2):  # least squares on the inliers
        inliers = points[np.abs((points - point) @ normal) < cfg.plane_threshold].astype(np.float64)
        if len(inliers) < 3:
            return None
        point = inliers.mean(axis=0)
        normal = np.linalg.svd(inliers - point, full_matrices=False)[2][2]
    if normal @ point > 0:  # toward the camera at the origin
        normal = -normal
    return normal, point


def _spread(uv: np.ndarray, spacing: float, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most `count` of the points uv (N, 2), at most one per `spacing` square (a random one), in
    random order."""
    order = rng.permutation(len(uv))
    cells = np.floor(uv[order] / spacing).astype(np.int64)
    cells -= cells.min(axis=0)
    key = cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1]
    _, first = np.unique(key, return_index=True)
    pick = order[np.sort(first)]
    return pick[rng.permutation(len(pick))[:count]]


# ----------------------------------------------------------------------------------------------------------------
# Chords and candidate grasps.


def _runs(above: np.ndarray, centre: int) -> tuple[np.ndarray, np.ndarray]:
    """First and last index (...,) of the run of True around `centre` along the last axis of `above` (...,
    A); where above[..., centre] is False both are centre with last < first."""
    left = np.cumprod(above[..., centre::-1], axis=-1).sum(axis=-1)
    right = np.cumprod(above[..., centre:], axis=-1).sum(axis=-1)
    return centre - left + 1, centre + right - 1


def _masked_max(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return np.where(mask, values, -np.inf).max(axis=-1)


@dataclass
class _Chords:
    """Cross-sections of N (seed, closing direction) pairs in the table plane (module docstring, step 6): `ok`
    (N,) bool, contacts at a_l < a_r along the direction from the seed, grasp centre `mid`, `width`, origin
    height `h_o`, `depth`, the free height under the fingertips `room`, and the height map's inward outline
    normals at the two contacts `inward_l`, `inward_r` (N, 2) (each points into the chord)."""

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
    top: np.ndarray = None


def _chords(scene: _Scene, suv: np.ndarray, d: np.ndarray, cfg: AntipodalConfig) -> _Chords:
    """The chords through table points suv (N, 2) along unit directions d (N, 2)."""
    step = scene.cell
    finger = 0.01  # GraspNet finger width (GripperModel.finger_width)
    half = int(np.ceil((cfg.max_width / 2 + finger + 2 * step) / step))
    a = (np.arange(-half, half + 1) * step).astype(np.float32)  # positions along the closing direction
    centre, last = half, 2 * half
    b = np.linspace(-DEFAULT_HEIGHT / 2 + step / 2, DEFAULT_HEIGHT / 2 - step / 2, _SLAB_LINES).astype(np.float32)
    d = d.astype(np.float32)
    e = np.stack([-d[:, 1], d[:, 0]], axis=1)
    along = suv[:, None, :].astype(np.float32) + a[None, :, None] * d[:, None, :]  # (N, A, 2)
    heights = scene.profile_height.ravel()
    profile = heights[scene.cells(along)]
    lines = [heights[scene.cells(along + offset * e[:, None, :])] for offset in b if offset != 0]
    slab = np.maximum.reduce([profile, *lines])  # the highest across the finger height
    h_seed = profile[:, centre]
    floor = slab.min(axis=1)
    ok = np.isfinite(h_seed) & (h_seed - np.maximum(floor, 0.0) > cfg.min_object_height)
    depths = np.sort(np.asarray(cfg.depths, dtype=np.float32))

    lifted = np.where(slab < cfg.min_object_height, 0.0, slab)  # table-high points are the table

    def fingers(level):
        """The run of the slab above `level` around the seed (it must lie between the fingers), the centre and
        width it gives, the highest point beside it under the fingers and the highest point between the
        fingers' outer faces (under the palm)."""
        first, stop = _runs(lifted > level[:, None], centre)
        s_l = a[np.clip(first, 0, last)]  # (a cell holding any object point counts: the run's end samples
        s_r = a[np.clip(stop, 0, last)]  # lie about half a cell beyond the outline on average)
        mid = (s_l + s_r) / 2
        width = np.maximum(s_r - s_l + 2 * cfg.width_margin, cfg.min_width)
        rel = np.abs(a[None, :] - mid[:, None])
        outer = width[:, None] / 2 + finger + step / 2
        under = _masked_max(lifted, (rel > (s_r - s_l)[:, None] / 2 + step / 2) & (rel < outer))
        top = _masked_max(slab, rel < outer)
        fits = (first > 0) & (stop < last) & (stop >= first) & (s_r - s_l + 2 * cfg.width_margin <= cfg.max_width)
        return mid, width, under, top, fits

    # The run at the seed's mid height, or as low as the palm lets it be below the seed, finds the object's top
    # and what lies beside it; the origin goes to mid height between them, as low as the palm allows.
    _, _, under, top, fits = fingers(np.maximum(floor + 0.5 * (h_seed - floor),
                                                h_seed - _PALM_BACK + cfg.palm_clearance))
    base = np.maximum(under, 0.0)
    lower = top - _PALM_BACK + cfg.palm_clearance
    upper = np.minimum(h_seed, top) - cfg.finger_clearance
    ok &= fits & (lower <= upper)
    h_o = np.where(ok, np.clip(base + 0.5 * (top - base), lower, upper), 0.0).astype(np.float32)
    # The shallowest depth whose fingers clear: everything higher than the fingertips (less the clearance) lies
    # between the fingers (a round object's bulge below the contacts included), nothing that high beside them.
    mid = width = np.zeros(len(suv), dtype=np.float32)
    depth = np.zeros(len(suv), dtype=np.float32)
    room = np.zeros(len(suv), dtype=np.float32)
    found = np.zeros(len(suv), dtype=bool)
    for dd in depths:
        level = h_o - dd - cfg.finger_clearance
        m, w, under, top, fits = fingers(level)
        new = ok & ~found & fits & (level > 0) & (under <= level) & (top <= h_o + _PALM_BACK - cfg.palm_clearance)
        mid, width, depth = np.where(new, m, mid), np.where(new, w, width), np.where(new, dd, depth)
        room = np.where(new, h_o - dd - np.maximum(under, 0.0), room)
        found |= new
    ok &= found
    # The contacts: the centre line's run at the origin height.
    first, stop = _runs(profile >= h_o[:, None], centre)
    a_l, a_r = a[np.clip(first, 0, last)], a[np.clip(stop, 0, last)]
    # Nothing else between the fingers: the fingers' run may pass the contacts by a round object's bulge only.
    inner_l, inner_r = mid - width / 2 + cfg.width_margin, mid + width / 2 - cfg.width_margin
    ok &= (stop > first) & (a_l - inner_l <= _BULGE) & (inner_r - a_r <= _BULGE)
    # The surface's slope along the closing direction at each contact: how far the centre line's runs at
    # `_SLOPE_RISE` below and above the origin height reach beyond each other (a wall: within a sample).
    rise_lo = np.maximum(h_o - _SLOPE_RISE, 0.0)
    rise_hi = np.minimum(h_o + _SLOPE_RISE, h_seed - 0.001)
    low_first, low_stop = _runs(profile >= rise_lo[:, None], centre)
    high_first, high_stop = _runs(profile >= rise_hi[:, None], centre)
    rise = np.maximum(rise_hi - rise_lo, 1e-4)
    inward, steepness = [], []
    for contact, sign, run in ((a_l, 1.0, (high_first - low_first) * step),
                               (a_r, -1.0, (low_stop - high_stop) * step)):
        at = suv + contact[:, None] * d
        g = np.zeros((len(suv), 2), dtype=np.float32)
        for offset in (-step, 0.0, step):
            flat = scene.cells(at + offset * e)
            g += np.stack([scene.grad_u.ravel()[flat], scene.grad_v.ravel()[flat]], axis=1)
        inward.append(sign * g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12))
        slope = rise / np.maximum(run, step / 2)
        steepness.append(slope / np.sqrt(1.0 + slope * slope))  # cos(normal, horizontal) of the surface h(a)
    # Pad support: the share of the lines across the finger height on which the object reaches both contacts
    # (a contact at a corner or at the end of a ridge is held by part of the pad only).
    rows = np.arange(len(suv))
    support = np.ones(len(suv), dtype=np.float32)
    for index in (np.clip(first, 0, last), np.clip(stop, 0, last)):
        reached = sum((line[rows, index] >= h_o - _SLOPE_RISE).astype(np.float32) for line in lines)
        support = np.minimum(support, (1.0 + reached) / (1 + len(lines)))
    return _Chords(ok, a_l, a_r, mid, width, h_o, depth, room, inward[0], inward[1], steepness[0], steepness[1],
                   support, top)


def _candidates(scene: _Scene, seeds: np.ndarray, cfg: AntipodalConfig) -> GraspSet:
    """Scored grasp candidates through the seed voxels (module docstring, steps 6-9), in C."""
    phi = np.pi * np.arange(cfg.n_angles) / cfg.n_angles
    dirs = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    s_i = np.repeat(np.arange(len(seeds)), len(dirs))
    d = np.tile(dirs, (len(seeds), 1))
    suv = scene.uvh[seeds, :2].astype(np.float64)
    chords = _chords(scene, suv[s_i], d, cfg)
    # Align the jaw with the outline normals of the first chords and cut again along that direction.
    keep = np.flatnonzero(chords.ok)
    s_i, d = s_i[keep], d[keep]
    turned = chords.inward_l[keep] + chords.inward_r[keep]
    length = np.linalg.norm(turned, axis=1)
    aligned = (length > 1.0) & (_rows_dot(turned, d) > np.cos(cfg.max_contact_angle) * length)
    d = np.where(aligned[:, None], turned / np.maximum(length, 1e-12)[:, None], d)
    chords = _chords(scene, suv[s_i], d, cfg)
    keep = np.flatnonzero(chords.ok)
    if len(keep) == 0:
        return GraspSet.empty("C")
    s_i, d = s_i[keep], d[keep]
    c = {name: getattr(chords, name)[keep].astype(np.float64) for name in
         ("a_l", "a_r", "mid", "width", "h_o", "depth", "room", "inward_l", "inward_r", "steep_l", "steep_r",
          "support")}
    origin_uv = suv[s_i] + c["mid"][:, None] * d

    # Antipodality: the outline normal of the height map, or the observed surface's PCA normal where the camera
    # sees that side (module docstring, step 7).
    d = d.astype(np.float64) / np.linalg.norm(d, axis=1, keepdims=True).astype(np.float64)
    y = d @ scene.basis[:2]  # (N, 3) closing axes in C
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    quality = np.ones(len(s_i))
    for pos, inward, steep_hm in (("a_l", "inward_l", "steep_l"), ("a_r", "inward_r", "steep_r")):
        outline = _rows_dot(c[inward], d) * c[steep_hm]
        at = suv[s_i] + c[pos][:, None] * d
        contact = scene.p0 + at @ scene.basis[:2] + c["h_o"][:, None] * scene.n
        normal, seen = scene.contact_normals(contact, cfg)
        steep = np.abs(normal @ scene.n) < _STEEP  # a side face, not the top face's edge
        if _DEBUG is not None:
            _DEBUG.setdefault("seen", []).append((seen & steep).astype(float))
            fz = suv[s_i] + (c[pos] + np.sign(c[pos] - c["mid"]) * 0.008)[:, None] * d
            _DEBUG.setdefault("unk", []).append((~scene.observed.ravel()[scene.cells(fz)]).astype(float))
        quality = np.minimum(quality, np.where(seen & steep, np.abs(_rows_dot(normal, y)), outline))
    keep = np.flatnonzero(quality >= np.cos(cfg.max_contact_angle))
    if _DEBUG is not None:
        _DEBUG["top"] = chords.top[chords.ok]
    if len(keep) == 0:
        return GraspSet.empty("C")
    s_i, y, origin_uv, quality = s_i[keep], y[keep], origin_uv[keep], quality[keep]
    c = {name: value[keep] for name, value in c.items()}
    t = scene.p0 + origin_uv @ scene.basis[:2] + c["h_o"][:, None] * scene.n
    x0 = np.tile(-scene.n, (len(t), 1))
    z0 = np.cross(x0, y)
    ray = t / np.linalg.norm(t, axis=1, keepdims=True)
    depths = np.sort(np.asarray(cfg.depths, dtype=np.float64))
    sets = []
    for beta in cfg.tilts:
        x = np.cos(beta) * x0 - np.sin(beta) * z0
        z = np.sin(beta) * x0 + np.cos(beta) * z0
        # A tilted finger reaches lower by its half height's sine: the deepest depth that still clears.
        reach = (c["depth"] + c["room"] - cfg.finger_clearance - DEFAULT_HEIGHT / 2 * abs(np.sin(beta))) / np.cos(beta)
        fit = np.minimum(c["depth"], depths[np.maximum(np.searchsorted(depths, reach + 1e-9) - 1, 0)])
        facing = (_rows_dot(x, ray) >= np.cos(cfg.max_approach_angle) - 1e-9) & (reach >= depths[0] - 1e-9)
        score = quality * c["support"] * (0.8 + 0.2 * fit / depths[-1]) * ((1 - cfg.approach_weight)
                                                             + cfg.approach_weight * np.cos(beta))
        oid = None
        if _DEBUG is not None:
            feats = dict(quality=quality, sup=c["support"], beta=np.full(len(t), beta), fit=fit, **{k: v for k, v in c.items() if v.ndim == 1},
                         seen_l=_DEBUG["seen"][0][keep], seen_r=_DEBUG["seen"][1][keep],
                         unk_l=_DEBUG["unk"][0][keep], unk_r=_DEBUG["unk"][1][keep], top=_DEBUG["top"][keep])
            base_i = len(_DEBUG["rows"])
            for i in np.flatnonzero(facing):
                _DEBUG["rows"].append({k: float(v[i]) for k, v in feats.items()})
            oid = np.arange(base_i, base_i + int(facing.sum()))
        sets.append(GraspSet(np.stack([x, y, z], axis=2)[facing], t[facing], c["width"][facing], fit[facing],
                             np.full(int(facing.sum()), DEFAULT_HEIGHT), score[facing], object_id=oid,
                             region_id=seeds[s_i[facing]]))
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


def _top_after_nms(grasps: GraspSet, distance: float, angle: float, k: int, keep_fn) -> GraspSet:
    """The first k grasps of `flexlog.grasp.nms` applied to the grasps that pass `keep_fn(grasps, index) -> bool`,
    sorted by score, computed without running `keep_fn` (the exact collision check) on every grasp.

    Greedy NMS walks the grasps by descending score and keeps each one that no kept grasp suppresses (centres
    closer than `distance` and rotations, gripper symmetry included, closer than `angle`). A grasp that a kept one
    suppresses is never needed, so `keep_fn` runs only on the grasps still alive at their turn; one that fails it
    is dropped and suppresses nothing, exactly as if it had been filtered out first."""
    grasps = grasps.sorted()
    alive = np.ones(len(grasps), dtype=bool)
    kept: list[int] = []
    for j in range(len(grasps)):
        if len(kept) >= k:
            break
        if not alive[j] or not keep_fn(grasps, j):
            continue
        kept.append(j)
        rest = np.flatnonzero(alive[j + 1:]) + j + 1
        near = rest[np.linalg.norm(grasps.t[rest] - grasps.t[j], axis=1) < distance]
        if len(near):
            alive[near[rotation_angle_between(grasps.R[near], grasps.R[j][None]) < angle]] = False
    return grasps.take(np.asarray(kept, dtype=np.int64))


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


def _pca_normals(points: np.ndarray, tree: cKDTree, query: np.ndarray, radius: float, knn: int):
    """Unit normals (Q, 3) at `query` (smallest principal axis of the neighbours within `radius`, at most `knn`),
    oriented toward the camera at the origin, and a (Q,) bool: at least 3 neighbours."""
    knn = min(knn, len(points))
    dist, idx = tree.query(query, k=knn, distance_upper_bound=radius, workers=-1)
    dist, idx = dist.reshape(len(query), knn), idx.reshape(len(query), knn)
    found = np.isfinite(dist)
    count = found.sum(axis=1)
    neighbours = points[np.where(found, idx, 0)]
    weight = found[:, :, None].astype(np.float64)
    mean = (neighbours * weight).sum(axis=1) / np.maximum(count, 1)[:, None]
    centred = (neighbours - mean[:, None]) * weight
    cov = np.matmul(centred.transpose(0, 2, 1), centred)
    _, vectors = np.linalg.eigh(cov)
    normals = vectors[:, :, 0]
    normals *= np.where(np.einsum("ij,ij->i", normals, query) > 0, -1.0, 1.0)[:, None]
    return normals, count >= 3


def _rows_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)
