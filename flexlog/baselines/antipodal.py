"""Analytic antipodal grasp sampler: the no-learning baseline that FlexLoG is compared against.

    detector = AntipodalDetector()
    grasps_W = detector.detect(depth, intrinsics, X_WC=X_WC)   # ranked GraspSet; detector.last_timings per stage

The classic hand-written sampler (as in the MIT manipulation course's clutter clearing: sample a point, close the
jaws along its normal, turn the gripper about that axis, reject collisions, score antipodality), adapted to what a
single depth image shows. Geometry is in the camera frame C (x right, y down, z forward, metres); every random
choice comes from `seed`.

1. Cloud. An edge-preserving mean over (2 `smoothing_px` + 1)^2 valid pixels takes the sensor noise off surfaces
   (a pixel keeps its raw depth where the mean differs by more than `smoothing_tolerance`, i.e. at depth jumps).
   The smoothed pixels are back-projected and averaged per `voxel` cube.
2. Occluding contours. A pixel lies on one when, in at least two of the 8 image directions, the first two valid
   pixels within `contour_search_px` (+1) steps are farther by more than `contour_jump` (or none is valid: a hole,
   a stereo shadow), and no direction's first valid pixel is nearer by that much (that drops the background side
   of a jump and flying pixels). There the surface turns away from the camera: the normal is perpendicular to the
   viewing ray and points, in the image, to the far side. Contour pixels are voxelised on their own; where the
   contour is locally straight the normal is ray x (contour tangent), else the mean far-side direction. The hidden
   face behind a contour may turn further away, so a contour normal is taken as "n tilted away from the camera by
   any angle in [0, 90 deg]", the tilt that best fits the grasp counting.
3. Normals. PCA over the voxel neighbours within `normal_radius` (at most `normal_knn`), oriented toward the camera,
   for the voxels that a quick normal from the depth gradient calls steep or uncertain (the others face the camera
   and cannot be contacts, step 4).
4. Contact candidates. One view sees both contacts of an antipodal grasp only where the normals are nearly
   perpendicular to the viewing ray (two opposite normals cannot both face the camera): the contour points and the
   voxels with |n . ray| <= `max_normal_view_cos`. A bare table seen from above has none.
5. Seeds: `n_samples` candidates drawn without replacement (with target-oriented guidance, only those on the
   target mask).
6. Partner. The jaw closes along y = -n (against the seed's normal). Partner candidates lie ahead along y, at most
   max_width - 2 width_margin away, and the line between the two contacts lies inside both friction cones
   (half-angle `max_contact_angle`); of those met first along y (within `partner_cluster`), the most antipodal.
   (A cylinder around y would miss most partners in one view: a hidden face is seen only at its contour, off the
   axis.)
7. Closing axis and support. The axis starts as the mean of the two opposite normals (or a seen face's normal when
   the other side is a contour), then is fitted to the supporting contacts of both sides (candidates in each
   contact's plane whose normals oppose the jaw, near the contacts): the direction of least spread of the pooled
   within-side covariance, or, when the supports are two parallel lines (two contour edges), the step between
   them made perpendicular to the lines. distance = the step between the sides' planes along the axis. The pair's
   centre c (the contacts' midpoint) slides along the finger-height axis to the middle of the stretch supported on
   both sides; support = the smaller side's share of a fully covered finger pad there (keeps grasps off corners and
   edge ends). antipodal = min over both contacts of cos(axis, normal), 1 = perfect, >= cos(max_contact_angle) (the
   grasp holds for friction >= tan(acos(antipodal))). Pairs within 2 voxels and 15 deg of a better one are dropped.
8. Approaches. `n_angles` approach directions x perpendicular to y (rotations about y, starting from the one
   closest to the viewing ray), kept when x . ray >= cos(max_approach_angle): the gripper comes from the camera
   side. The origin moves back along -x to the observed point nearest the camera between the jaws (at most
   `max_front_offset`; GraspNet puts the origin on the visible surface); the fingertips reach each of `depths` past
   the contacts (GraspNet depth = that offset + the reach). width = distance, widened to the voxels between the
   jaws up to half a voxel beyond the contacts (ragged edges), + 2 `width_margin`; wider than `max_width` is
   dropped, narrower than `min_width` widened.
9. Score = antipodal x support x ((1 - approach_weight) + approach_weight x (x . ray)).
10. Collisions, with the GraspNet gripper boxes of `flexlog.gripper`: first every candidate against the voxels,
   boxes grown by `collision_clearance` (`check_grasps`; also rejects grasps with fewer than `min_points_between`
   voxels between the fingers), then, inside the NMS walk, each grasp that would be kept against every observed
   pixel of the raw depth image under it. With target-oriented guidance, only origins that project into the target
   mask. Greedy NMS (GraspNet's 3 cm / 30 deg) and the `max_grasps` best.

Not modelled: occluded space (a finger may go where the camera cannot see), contacts on faces neither seen edge-on
nor on a contour, and the friction coefficient itself (the score is the cone angle).
"""

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from flexlog.geometry import DepthError, Intrinsics, check_depth, project, valid_depth_mask
from flexlog.grasp import DEFAULT_HEIGHT, GraspSet, rotation_angle_between
from flexlog.gripper import GripperModel, check_grasps, gripper_boxes
from flexlog.guidance import GuidanceRequest, Heatmap, Uniform, select_centres

_DIRECTIONS = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))  # (du, dv) image steps
_OUTSIDE = -1.0  # depth sentinel for pixels beyond the image border (never a contour's far side)
_PAIR_ANGLE = float(np.deg2rad(15.0))  # contact pairs closer than 2 voxels and this are one pair


@dataclass
class AntipodalConfig:
    """Settings of the antipodal sampler (SI units: metres, radians). See the module docstring for the algorithm."""

    n_samples: int = 300  # seed points per detection
    voxel: float = 0.004  # voxel edge of the downsampled cloud
    normal_radius: float = 0.01  # PCA neighbourhood radius
    normal_knn: int = 30  # at most this many neighbours per normal
    n_angles: int = 12  # approach directions swept about the closing axis (full turn)
    depths: list[float] = field(default_factory=lambda: [0.01, 0.02, 0.03])  # fingertip reach past the contacts
    min_width: float = 0.01
    max_width: float = 0.085  # the 2F-85's stroke
    width_margin: float = 0.003  # clearance added on each side of the contacts
    partner_cluster: float = 0.01  # candidates this far past the first partner still compete on antipodality
    max_contact_angle: float = float(np.deg2rad(30.0))  # contact normals within this of the closing line
    max_normal_view_cos: float = 0.5  # contact candidates: |normal . viewing ray| <= this
    max_approach_angle: float = float(np.deg2rad(75.0))  # approach within this of the viewing ray
    approach_weight: float = 0.2  # score factor (1 - a) + a (x . ray): a small preference for head-on approaches
    max_front_offset: float = 0.04  # how far the origin may move back from the contacts toward the camera
    smoothing_px: int = 2  # edge-preserving mean over (2 s + 1)^2 valid pixels before anything else (0 = off)
    smoothing_tolerance: float = 0.006  # ... applied where the mean differs from the pixel by at most this
    contour_jump: float = 0.01  # depth step that makes an occluding contour
    contour_search_px: int = 3  # pixels looked along each direction (bridges holes at edges)
    min_points_between: int = 5  # fewer voxel points between the fingers = an empty grasp
    collision_clearance: float = 0.002  # the boxes are checked grown by this (fingertips, outer faces, height,
    # palm back), since voxel centroids stand for points up to half a voxel away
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

        for name in ("n_samples", "normal_knn", "n_angles", "contour_search_px"):
            value = getattr(self, name)
            check(name, isinstance(value, int) and not isinstance(value, bool) and value >= 1, "an integer >= 1")
        check("normal_knn", self.normal_knn >= 3, ">= 3 (a plane needs three points)")
        check("contour_search_px", self.contour_search_px <= 20, "in [1, 20] (pixels)")
        check("smoothing_px", isinstance(self.smoothing_px, int) and not isinstance(self.smoothing_px, bool)
              and 0 <= self.smoothing_px <= 10, "an integer in [0, 10] (pixels)")
        check("min_points_between", isinstance(self.min_points_between, int) and self.min_points_between >= 0,
              "an integer >= 0")
        for name in ("voxel", "normal_radius", "min_width", "max_width", "contour_jump",
                     "nms_distance"):
            check(name, finite(name) and getattr(self, name) > 0, "> 0 (metres)")
        check("max_width", self.max_width > self.min_width, "> min_width")
        for name in ("width_margin", "partner_cluster", "max_front_offset", "smoothing_tolerance",
                     "collision_clearance"):
            check(name, finite(name) and getattr(self, name) >= 0, ">= 0 (metres)")
        check("width_margin", self.min_width + 2 * self.width_margin < self.max_width,
              "small enough that min_width + 2 x width_margin < max_width")
        depths = self.depths
        check("depths", isinstance(depths, list | tuple) and len(depths) > 0
              and all(isinstance(d, int | float) and np.isfinite(d) and 0 < d <= 0.1 for d in depths),
              "a non-empty list of depths in (0, 0.1] m")
        check("max_contact_angle", finite("max_contact_angle") and 0 < self.max_contact_angle < np.pi / 2,
              "in (0, pi/2) rad")
        check("max_approach_angle", finite("max_approach_angle") and 0 <= self.max_approach_angle <= np.pi / 2,
              "in [0, pi/2] rad")
        check("nms_angle", finite("nms_angle") and 0 <= self.nms_angle <= np.pi, "in [0, pi] rad")
        check("max_normal_view_cos", finite("max_normal_view_cos") and 0 < self.max_normal_view_cos <= 1, "in (0, 1]")
        check("approach_weight", finite("approach_weight") and 0 <= self.approach_weight <= 1, "in [0, 1]")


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
        cloud = _Cloud(depth, valid, intrinsics, cfg, target_mask)
        lap("cloud")
        contacts = cloud.contacts(cfg)
        lap("normals")
        rng = np.random.default_rng(seed)
        eligible = np.flatnonzero(contacts.in_target)
        if len(eligible) == 0:
            lap("sampling")
            return finish(GraspSet.empty(frame), target_reason or ("no contact candidate (no surface seen edge-on)"
                          if target_mask is None else "no contact candidate on the target"))
        seeds = rng.choice(eligible, size=min(cfg.n_samples, len(eligible)), replace=False)
        pairs = _find_partners(contacts, seeds, cfg)
        if len(pairs.c) == 0:
            lap("sampling")
            return finish(GraspSet.empty(frame), "no antipodal pair")
        grasps = _candidates(pairs, contacts, cloud, cfg, DEFAULT_HEIGHT)
        lap("sampling")
        if len(grasps) == 0:
            return finish(GraspSet.empty(frame), "no approach from the camera side fits an antipodal pair")
        grasps = grasps.take(np.flatnonzero(self._voxel_free(cloud.points, grasps)))
        if target_mask is not None:
            grasps = grasps.take(np.flatnonzero(_in_mask(grasps.t, intrinsics, target_mask)))
        lap("collision")
        if len(grasps) == 0:
            return finish(GraspSet.empty(frame), "every candidate collides with the observed points or is empty"
                          if target_mask is None else "no collision-free grasp on the target")
        exact_time = 0.0
        observed = _ObservedPoints(raw, valid, intrinsics)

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
        """(K,) bool: no voxel point in the gripper boxes grown by `collision_clearance`, and not empty."""
        cfg, g = self.config, self.gripper
        grown = dataclasses.replace(g, finger_width=g.finger_width + cfg.collision_clearance,
                                    palm_depth=g.palm_depth + cfg.collision_clearance)
        padded = grasps.take(np.arange(len(grasps)))
        padded.depth = grasps.depth + cfg.collision_clearance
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


def _occluding_contours(depth: np.ndarray, valid: np.ndarray, jump: float, search_px: int):
    """Occluding-contour pixels (module docstring, step 2) and their unit image directions toward the far side.

    Returns (v, u, du, dv): (N,) rows, columns and directions. In a direction, the far side is "farther" when the
    first valid pixel within `search_px` steps and the valid pixel after it (if any within one more step) are both
    farther by more than `jump` (two pixels, so that a noise spike is no contour), or when no pixel within
    `search_px` steps is valid (a hole or a shadow). Pixels off the image never count. A contour pixel has at least
    two farther directions, no direction whose first valid pixel is nearer by more than `jump`, and a clear mean
    direction. Only pixels near a depth jump or a large hole are examined (a cheap image filter finds them)."""
    h, w = depth.shape
    r = search_px
    z = np.where(valid, depth, np.nan).astype(np.float32)
    size = 2 * (r + 1) + 1
    farther = ndimage.maximum_filter(np.where(valid, depth, -np.inf).astype(np.float32), size=size) - z > jump
    big_hole = ndimage.binary_erosion(~valid, structure=np.ones((3, 3), dtype=bool), border_value=0)
    near_hole = ndimage.maximum_filter(big_hole, size=size) if big_hole.any() else big_hole
    with np.errstate(invalid="ignore"):
        v, u = np.nonzero(valid & (farther | near_hole))
    zc = z[v, u]
    pad = r + 1
    padded = np.full((h + 2 * pad, w + 2 * pad), _OUTSIDE, dtype=np.float32)
    padded[pad:pad + h, pad:pad + w] = z
    steps = np.arange(1, r + 2)
    far_u = np.zeros(len(v), dtype=np.float32)
    far_v = np.zeros(len(v), dtype=np.float32)
    n_far = np.zeros(len(v), dtype=np.int64)
    near = np.zeros(len(v), dtype=bool)
    rows_index = np.arange(len(v))
    for du, dv in _DIRECTIONS:
        vals = padded[v[:, None] + pad + dv * steps, u[:, None] + pad + du * steps]  # (N, r + 1)
        seen = ~np.isnan(vals)
        seen_early = seen[:, :r]
        any_seen = seen_early.any(axis=1)
        k1 = np.argmax(seen_early, axis=1)
        f1 = vals[rows_index, k1]
        later = seen & (steps[None, :] - 1 > k1[:, None])
        has2 = later.any(axis=1)
        f2 = vals[rows_index, np.argmax(later, axis=1)]
        inside1 = any_seen & (f1 != _OUTSIDE)
        second_ok = ~has2 | (f2 == _OUTSIDE) | (f2 - zc > jump)
        far = ~any_seen | (inside1 & (f1 - zc > jump) & second_ok)
        near |= inside1 & (f1 - zc < -jump)
        norm = np.hypot(du, dv)
        far_u += far * np.float32(du / norm)
        far_v += far * np.float32(dv / norm)
        n_far += far
    magnitude = np.hypot(far_u, far_v)
    keep = ~near & (n_far >= 2) & (magnitude > 0.5)
    return v[keep], u[keep], far_u[keep] / magnitude[keep], far_v[keep] / magnitude[keep]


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


@dataclass
class _Contacts:
    """Contact candidates: points (M, 3), unit normals (M, 3), whether each lies on the target and whether it is an
    occluding-contour point (M,) bool; `ray` (M, 3): the unit viewing rays."""

    points: np.ndarray
    normals: np.ndarray
    in_target: np.ndarray
    contour: np.ndarray

    def __post_init__(self):
        self.ray = self.points / np.maximum(np.linalg.norm(self.points, axis=1, keepdims=True), 1e-12)
        self.tree = cKDTree(self.points) if len(self.points) else None

    def cos_to(self, index: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """(N,) cosine between unit `direction` (N, 3) and the normal of contacts `index` (N,). A contour point's
        normal is known only up to a tilt away from the camera (the hidden face behind a silhouette may turn
        further back): it may be any cos(a) n + sin(a) ray, a in [0, pi/2], and the best one counts."""
        a = _rows_dot(self.normals[index], direction)
        b = _rows_dot(self.ray[index], direction)
        tilted = np.where(b <= 0, a, np.where(a >= 0, np.minimum(np.hypot(a, b), 1.0), b))
        return np.where(self.contour[index], tilted, a)


class _Cloud:
    """The observed cloud of one depth image: pixel points, voxels, occluding contours."""

    def __init__(self, depth: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics, cfg: AntipodalConfig,
                 target_mask: np.ndarray | None):
        self.intrinsics, self.depth, self.valid, self.target = intrinsics, depth, valid, target_mask
        self.v, self.u = np.nonzero(valid)
        self.points, self.voxel_of, self.voxel_count = _voxelize(self._backproject(self.v, self.u), cfg.voxel)
        self.tree = cKDTree(self.points)
        self.contour = _occluding_contours(depth, valid, cfg.contour_jump, cfg.contour_search_px)

    def _backproject(self, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        k = self.intrinsics
        z = self.depth[v, u]
        return np.column_stack([(u.astype(np.float32) - np.float32(k.cx)) * (z / np.float32(k.fx)),
                                (v.astype(np.float32) - np.float32(k.cy)) * (z / np.float32(k.fy)), z])

    def _voxel_share(self, pixel_flags: np.ndarray) -> np.ndarray:
        """(M,) share of each voxel's pixels for which the (H, W) bool `pixel_flags` holds."""
        flags = pixel_flags[self.v, self.u]
        return np.bincount(self.voxel_of, weights=flags, minlength=len(self.points)) / self.voxel_count

    def _steep_pixels(self, cfg: AntipodalConfig) -> np.ndarray:
        """(H, W) bool: valid pixels whose quick normal is steep to the viewing ray (|cos| <= max_normal_view_cos
        + 0.2), or unknown; the others surely face the camera.

        The quick normal comes from the depth gradient (z_u, z_v), central differences over s pixels (about
        normal_radius), one-sided where a side is missing or across a depth jump, unknown where both are. For
        P = z (x, y, 1) with x = (u - cx) / fx, y = (v - cy) / fy, the normal is parallel to
        (-fx z_u, -fy z_v, fx z_u x + fy z_v y + z) and its dot product with (x, y, 1) is z."""
        k, valid = self.intrinsics, self.valid
        h, w = valid.shape
        z = np.where(valid, self.depth, np.nan).astype(np.float32)
        s = int(np.clip(round(cfg.normal_radius * k.fx / float(np.median(self.depth[valid]))), 1, 12))
        padded = np.pad(z, s, constant_values=np.nan)
        jump = np.float32(cfg.contour_jump)

        def derivative(dv: int, du: int) -> np.ndarray:
            plus = padded[s + dv:s + dv + h, s + du:s + du + w]
            minus = padded[s - dv:s - dv + h, s - du:s - du + w]
            with np.errstate(invalid="ignore"):
                has_p, has_m = np.abs(plus - z) <= jump, np.abs(minus - z) <= jump
            both = (plus - minus) / np.float32(2 * s)
            return np.where(has_p & has_m, both, np.where(has_p, (plus - z) / np.float32(s),
                                                          np.where(has_m, (z - minus) / np.float32(s), np.nan)))

        a = derivative(0, s) * np.float32(k.fx)
        b = derivative(s, 0) * np.float32(k.fy)
        x = ((np.arange(w, dtype=np.float32) - np.float32(k.cx)) / np.float32(k.fx))[None, :]
        y = ((np.arange(h, dtype=np.float32) - np.float32(k.cy)) / np.float32(k.fy))[:, None]
        nz = a * x + b * y + z
        loose = np.float32(min(1.0, cfg.max_normal_view_cos + 0.2))
        with np.errstate(invalid="ignore"):
            facing = z * z > loose * loose * (a * a + b * b + nz * nz) * (x * x + y * y + 1)
        return valid & ~facing

    def contacts(self, cfg: AntipodalConfig) -> _Contacts:
        """Contact candidates: voxels seen edge-on (PCA normals) and occluding-contour points (contour normals)."""
        in_target = (self._voxel_share(self.target) >= 0.5 if self.target is not None
                     else np.ones(len(self.points), dtype=bool))
        steep = np.flatnonzero(self._voxel_share(self._steep_pixels(cfg)) >= 0.5)
        points, normals, targets, kinds = [], [], [], []
        if len(steep):
            query = self.points[steep]
            n, ok = _pca_normals(self.points, self.tree, query, cfg.normal_radius, cfg.normal_knn)
            ray = query / np.linalg.norm(query, axis=1, keepdims=True)
            edge_on = ok & (np.abs(np.einsum("ij,ij->i", n, ray)) <= cfg.max_normal_view_cos)
            points.append(query[edge_on])
            normals.append(n[edge_on])
            targets.append(in_target[steep[edge_on]])
            kinds.append(np.zeros(int(edge_on.sum()), dtype=bool))
        cp, cn, ct = self._contour_points(cfg)
        points.append(cp)
        normals.append(cn)
        targets.append(ct)
        kinds.append(np.ones(len(cp), dtype=bool))
        return _Contacts(np.concatenate(points), np.concatenate(normals), np.concatenate(targets),
                         np.concatenate(kinds))

    def _contour_points(self, cfg: AntipodalConfig):
        """Voxelised contour pixels: centroids, normals (perpendicular to the ray, toward the far side), target."""
        k = self.intrinsics
        v, u, du, dv = self.contour
        if len(u) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=bool)
        p = self._backproject(v, u).astype(np.float64)
        e = np.column_stack([du / k.fx, dv / k.fy, np.zeros(len(u))])
        ray = p / np.linalg.norm(p, axis=1, keepdims=True)
        n = e - np.einsum("ij,ij->i", e, ray)[:, None] * ray
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        centroids, voxel_of, counts = _voxelize(p, cfg.voxel)
        normals = np.stack([np.bincount(voxel_of, weights=n[:, i], minlength=len(counts)) for i in range(3)], 1)
        length = np.linalg.norm(normals, axis=1)
        ok = length > 0.5 * counts  # the pixels of a voxel roughly agree
        normals = _refine_contour_normals(centroids, normals / np.maximum(length, 1e-12)[:, None], cfg.normal_radius)
        if self.target is not None:
            share = np.bincount(voxel_of, weights=self.target[v, u], minlength=len(counts)) / counts
            in_target = share >= 0.5
        else:
            in_target = np.ones(len(counts), dtype=bool)
        return centroids[ok], normals[ok], in_target[ok]


def _refine_contour_normals(points: np.ndarray, normals: np.ndarray, radius: float) -> np.ndarray:
    """Contour normals from the contour's own direction: where the contour points within `radius` of a point form a
    line (largest principal axis t, clearly elongated), the normal is ray x t, signed like the pixel-direction
    normal (8 image directions are too coarse for slanted edges); elsewhere (corners, short pieces) it stays."""
    if len(points) < 3:
        return normals
    tree = cKDTree(points)
    dist, idx = tree.query(points, k=min(12, len(points)), distance_upper_bound=radius)
    found = np.isfinite(dist)
    count = found.sum(axis=1)
    neighbours = points[np.where(found, idx, 0)]
    weight = found[:, :, None].astype(np.float64)
    mean = (neighbours * weight).sum(axis=1) / count[:, None]
    centred = (neighbours - mean[:, None]) * weight
    values, vectors = np.linalg.eigh(np.matmul(centred.transpose(0, 2, 1), centred))
    tangent = vectors[:, :, 2]
    ray = points / np.linalg.norm(points, axis=1, keepdims=True)
    refined = np.cross(ray, tangent)
    length = np.linalg.norm(refined, axis=1)
    refined /= np.maximum(length, 1e-12)[:, None]
    refined *= np.where(_rows_dot(refined, normals) < 0, -1.0, 1.0)[:, None]
    line = (count >= 3) & (values[:, 1] < 0.1 * values[:, 2]) & (length > 0.5) & (_rows_dot(refined, normals) > 0.5)
    return np.where(line[:, None], refined, normals)


@dataclass
class _Pairs:
    """P antipodal contact pairs: contacts p, q (P, 3), unit closing axis y (P, 3; the mean of the two opposite
    normals, pointing from p's side to q's), midpoint c (P, 3), distance (q - p) . y (P,), antipodal quality (P,),
    the contact indices of the seed p (P,) and of the partner q (P,)."""

    p: np.ndarray
    q: np.ndarray
    y: np.ndarray
    c: np.ndarray
    distance: np.ndarray
    quality: np.ndarray
    seed: np.ndarray
    partner: np.ndarray


def _flatten(lists) -> tuple[np.ndarray, np.ndarray]:
    """A sequence of index lists -> (owner, index) arrays."""
    lengths = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
    if lengths.sum() == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    flat = np.concatenate([np.asarray(x, dtype=np.int64) for x in lists if len(x)])
    return np.repeat(np.arange(len(lists)), lengths), flat


def _rows_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _find_partners(contacts: _Contacts, seeds: np.ndarray, cfg: AntipodalConfig) -> _Pairs:
    """For each seed, the antipodal partner on the other side of y = -normal (module docstring, step 6)."""
    cos_cone = np.cos(cfg.max_contact_angle)
    reach = cfg.max_width - 2 * cfg.width_margin  # the longest contact distance that still fits the opening
    p, n_p = contacts.points[seeds], contacts.normals[seeds]
    owner, other = _flatten(contacts.tree.query_ball_point(p, reach, workers=-1, return_sorted=True))
    d = contacts.points[other] - p[owner]
    distance = np.linalg.norm(d, axis=1)
    t = -_rows_dot(d, n_p[owner])  # how far along the seed's closing axis
    ok = (distance > cfg.voxel) & (t > 0)
    owner, other, d, distance, t = owner[ok], other[ok], d[ok], distance[ok], t[ok]
    line = d / distance[:, None]
    quality = np.minimum(contacts.cos_to(seeds[owner], -line), contacts.cos_to(other, line))
    ok = quality >= cos_cone
    owner, other, t, quality = owner[ok], other[ok], t[ok], quality[ok]
    first = np.full(len(seeds), np.inf)
    np.minimum.at(first, owner, t)
    ok = t <= first[owner] + cfg.partner_cluster  # the first surface met, not one behind it
    owner, other, t, quality = owner[ok], other[ok], t[ok], quality[ok]
    # Best quality per seed (ties: the nearer partner, then the lower index).
    order = np.lexsort((other, t, -quality, owner))
    owner_sorted = owner[order]
    best = order[np.flatnonzero(np.r_[True, owner_sorted[1:] != owner_sorted[:-1]])] if len(order) else order
    i, j = seeds[owner[best]], other[best]
    p_pts, q_pts = contacts.points[i], contacts.points[j]
    axis = _closing_axis(contacts, i, j, cos_cone)
    quality = np.minimum(contacts.cos_to(i, -axis), contacts.cos_to(j, axis))
    return _Pairs(p_pts, q_pts, axis, (p_pts + q_pts) / 2, _rows_dot(q_pts - p_pts, axis), quality, i, j)


def _closing_axis(contacts: _Contacts, i: np.ndarray, j: np.ndarray, cos_cone: float) -> np.ndarray:
    """(P, 3) unit closing axes of the pairs (i, j), pointing from i to j: the mean of the two opposite normals
    (flat pads meet both faces squarely, wherever on them the two points lie), or a seen surface's normal when the
    other side is a contour that admits it (a silhouette tells only that the hidden face turns away)."""
    mean = contacts.normals[j] - contacts.normals[i]
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    ci, cj = contacts.contour[i], contacts.contour[j]
    from_i, from_j = -contacts.normals[i], contacts.normals[j]
    use_i = ~ci & cj & (contacts.cos_to(j, from_i) >= cos_cone)
    use_j = ci & ~cj & (contacts.cos_to(i, -from_j) >= cos_cone)
    axis = np.where(use_i[:, None], from_i, mean)
    return np.where(use_j[:, None], from_j, axis)


def _frames(c: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The head-on approach a0 (the viewing ray at c made perpendicular to y), b0 = y x a0, z0 = a0 x y, and
    whether a0 exists (y not along the ray)."""
    ray = c / np.linalg.norm(c, axis=1, keepdims=True)
    a0 = ray - _rows_dot(ray, y)[:, None] * y
    a0_norm = np.linalg.norm(a0, axis=1)
    a0 = a0 / np.maximum(a0_norm, 1e-12)[:, None]
    return a0, np.cross(y, a0), np.cross(a0, y), a0_norm > 1e-6


def _supporting(pairs: _Pairs, contacts: _Contacts, y: np.ndarray, a0: np.ndarray, z0: np.ndarray,
                cfg: AntipodalConfig, height: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per side (the p side, then the q side): (pair, contact) index arrays of the supporting contacts, candidates
    within `voxel` of that contact's plane (along y) whose normals oppose the jaw within the friction cone, within
    1.5 finger heights of c along z0 and one finger height along a0 (near the contacts)."""
    cos_cone = np.cos(cfg.max_contact_angle)
    x_lo, x_hi = -height, height
    radius = float(np.linalg.norm([cfg.voxel, 1.5 * height, height]))
    sides = []
    for contact, sign in ((pairs.p, -1.0), (pairs.q, 1.0)):
        owner, other = _flatten(contacts.tree.query_ball_point(contact, radius, workers=-1, return_sorted=True))
        rel = contacts.points[other] - pairs.c[owner]
        along_x = _rows_dot(rel, a0[owner])
        ok = ((np.abs(_rows_dot(contacts.points[other] - contact[owner], y[owner])) <= cfg.voxel)
              & (np.abs(_rows_dot(rel, z0[owner])) <= 1.5 * height) & (along_x >= x_lo) & (along_x <= x_hi)
              & (contacts.cos_to(other, sign * y[owner]) >= cos_cone))
        sides.append((owner[ok], other[ok]))
    return sides


def _refine_axis(pairs: _Pairs, contacts: _Contacts, sides, cos_cone: float) -> tuple[np.ndarray, np.ndarray]:
    """Closing axes fitted to the supporting contacts of both sides (P, 3), and the distance between the two sides'
    planes along them (P,).

    The two sides lie in parallel planes: the axis is the direction of least spread of the pooled within-side
    covariance. When the supports are (nearly) two parallel lines (two contour edges), that leaves the axis free
    about them; it is then the step between the sides' centroids made perpendicular to the lines. Pairs whose fit
    leaves a contact's friction cone (or has no support) keep the axis they came with."""
    n = len(pairs.c)
    means, cov, counts = [], np.zeros((n, 3, 3)), []
    for owner, other in sides:
        count = np.bincount(owner, minlength=n).astype(np.float64)
        points = contacts.points[other]
        mean = np.stack([np.bincount(owner, weights=points[:, i], minlength=n) for i in range(3)], 1)
        mean /= np.maximum(count, 1)[:, None]
        d = points - mean[owner]
        for i in range(3):
            for j in range(i, 3):
                cov[:, i, j] += np.bincount(owner, weights=d[:, i] * d[:, j], minlength=n)
        means.append(mean)
        counts.append(count)
    cov = np.triu(cov) + np.triu(cov, 1).transpose(0, 2, 1)
    values, vectors = np.linalg.eigh(cov)
    step = means[1] - means[0]
    along = vectors[:, :, 2]
    across = step - _rows_dot(step, along)[:, None] * along
    across /= np.maximum(np.linalg.norm(across, axis=1, keepdims=True), 1e-12)
    lines = values[:, 1] < 0.05 * values[:, 2]
    axis = np.where(lines[:, None], across, vectors[:, :, 0])
    axis *= np.where(_rows_dot(axis, pairs.y) < 0, -1.0, 1.0)[:, None]
    ok = ((counts[0] >= 2) & (counts[1] >= 2) & (_rows_dot(axis, pairs.y) > cos_cone)
          & np.all(np.isfinite(axis), axis=1))
    axis = np.where(ok[:, None], axis, pairs.y)
    distance = np.where(ok, _rows_dot(step, axis), pairs.distance)
    return axis, distance


def _candidates(pairs: _Pairs, contacts: _Contacts, cloud: _Cloud, cfg: AntipodalConfig, height: float) -> GraspSet:
    """Grasp candidates of every pair x kept approach x depth, scored (module docstring, steps 7-8, 10)."""
    a0, b0, z0, good = _frames(pairs.c, pairs.y)
    y, distance = _refine_axis(pairs, contacts, _supporting(pairs, contacts, pairs.y, a0, z0, cfg, height),
                               np.cos(cfg.max_contact_angle))
    quality = np.minimum(contacts.cos_to(pairs.seed, -y), contacts.cos_to(pairs.partner, y))
    a0, b0, z0, good = _frames(pairs.c, y)
    sides = _supporting(pairs, contacts, y, a0, z0, cfg, height)
    # Slide c along z0 to the middle of the stretch that both sides support (at most one finger height), then
    # count the support within the pads there.
    n = len(pairs.c)
    along_z = [_rows_dot(contacts.points[other] - pairs.c[owner], z0[owner]) for owner, other in sides]
    lo, hi = np.full((2, n), np.inf), np.full((2, n), -np.inf)
    for k, (owner, _) in enumerate(sides):
        np.minimum.at(lo[k], owner, along_z[k])
        np.maximum.at(hi[k], owner, along_z[k])
    lo, hi = lo.max(axis=0), hi.min(axis=0)
    with np.errstate(invalid="ignore"):
        shift = np.where(lo <= hi, np.clip((lo + hi) / 2, -height, height), 0.0)
    full = max(1, int(round(0.8 * height / cfg.voxel)))
    count = [np.bincount(owner[np.abs(az - shift[owner]) <= height / 2], minlength=n)
             for (owner, _), az in zip(sides, along_z, strict=True)]
    support = np.minimum(1.0, np.minimum(count[0], count[1]) / full)
    c = pairs.c + shift[:, None] * z0
    # Neighbouring seeds often slide to the same pair: keep the best of each such cluster (they would only give
    # near-copies of the same grasps for NMS to remove).
    pick = _distinct_pairs(c, y, quality * support, 2 * cfg.voxel, _PAIR_ANGLE)
    c, y, distance, quality, support = c[pick], y[pick], distance[pick], quality[pick], support[pick]
    a0, b0, good, seed = a0[pick], b0[pick], good[pick], pairs.seed[pick]
    ray = c / np.linalg.norm(c, axis=1, keepdims=True)

    phi = 2 * np.pi * np.arange(cfg.n_angles) / cfg.n_angles
    x = np.cos(phi)[None, :, None] * a0[:, None, :] + np.sin(phi)[None, :, None] * b0[:, None, :]  # (P, A, 3)
    facing = np.einsum("pai,pi->pa", x, ray)
    keep = (facing >= np.cos(cfg.max_approach_angle) - 1e-9) & good[:, None] & (support > 0)[:, None]

    # Per kept (pair, approach): the voxel points near c, in that grasp frame.
    pc, ac = np.nonzero(keep)
    reach = np.sort(np.asarray(cfg.depths, dtype=np.float64))[::-1]  # deeper first: wins score ties
    radius = float(np.linalg.norm([cfg.max_width / 2, height / 2 + cfg.collision_clearance,
                                   max(cfg.max_front_offset, reach[0])]))
    owner, other = _flatten(cloud.tree.query_ball_point(c, radius, workers=-1, return_sorted=True))
    rel = cloud.points[other] - c[owner]
    ay = np.abs(_rows_dot(rel, y[owner]))
    near = ay < cfg.max_width / 2
    owner, rel, ay = owner[near], rel[near], ay[near]
    count = np.bincount(owner, minlength=len(c))
    start = np.cumsum(count) - count
    idx = _flat_ranges(start[pc], count[pc])
    combo = np.repeat(np.arange(len(pc)), count[pc])
    xk = x[pc, ac]
    px = _rows_dot(rel[idx], xk[combo])
    in_z = np.abs(_rows_dot(rel[idx], np.cross(xk, y[pc])[combo])) < height / 2 + cfg.collision_clearance
    ay = ay[idx]
    # Front offset s: the observed point nearest the camera between the jaws moves the origin back to it.
    half = (distance / 2 + cfg.width_margin)[pc]
    front = in_z & (ay < half[combo]) & (px <= 0) & (px >= -cfg.max_front_offset)
    s = np.zeros(len(pc))
    np.maximum.at(s, combo[front], -px[front])
    # Width: the contacts' distance, widened to the points between the jaws up to one voxel past the contacts (a
    # ragged or slanted edge), plus the margins.
    spread = in_z & (px >= -cfg.max_front_offset) & (ay <= half[combo] + cfg.voxel / 2)
    extent = np.zeros((len(pc), len(reach)))
    for r, d in enumerate(reach):
        sel = spread & (px <= d)
        np.maximum.at(extent[:, r], combo[sel], ay[sel])
    width = np.maximum(distance[pc][:, None], 2 * extent) + 2 * cfg.width_margin  # (combos, reaches)
    origin = c[pc] - s[:, None] * xk
    facing_origin = _rows_dot(xk, origin / np.linalg.norm(origin, axis=1, keepdims=True))
    fits = (width <= cfg.max_width + 1e-9) & (facing_origin >= np.cos(cfg.max_approach_angle))[:, None]
    ci, ri = np.nonzero(fits)  # row-major: deeper reaches first within each (pair, approach)
    pi = pc[ci]
    xs = xk[ci]
    R = np.stack([xs, y[pi], np.cross(xs, y[pi])], axis=2)
    score = quality[pi] * support[pi] * ((1 - cfg.approach_weight) + cfg.approach_weight * facing_origin[ci])
    return GraspSet(R, origin[ci], np.maximum(width[ci, ri], cfg.min_width), s[ci] + reach[ri],
                    np.full(len(pi), height), score, region_id=seed[pi])


def _distinct_pairs(c: np.ndarray, y: np.ndarray, score: np.ndarray, distance: float, angle: float) -> np.ndarray:
    """Sorted indices of the pairs kept by a greedy suppression (best score first) of pairs whose centres are closer
    than `distance` and whose closing axes (either sign) differ by less than `angle`; pairs with score 0 go."""
    order = np.argsort(-score, kind="stable")
    order = order[score[order] > 0]
    alive = np.ones(len(c), dtype=bool)
    kept = []
    cos_angle = np.cos(angle)
    for i in order:
        if not alive[i]:
            continue
        kept.append(i)
        alive[(np.linalg.norm(c - c[i], axis=1) < distance) & (np.abs(y @ y[i]) > cos_angle)] = False
    return np.sort(np.asarray(kept, dtype=np.int64))


def _flat_ranges(start: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Concatenation of arange(start[i], start[i] + count[i])."""
    offsets = np.repeat(np.cumsum(count) - count, count)
    return np.repeat(start, count) + (np.arange(int(count.sum())) - offsets)
