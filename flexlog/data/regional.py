"""Regional grasp-centric training data (the FlexLoG paper's steps 3-5; docs/training.md).

From one rendered view and its camera-frame labels (`flexlog.data.labels.scene_labels`):

3. `label_heatmap`: every label centre t (frame C) is projected to a pixel and drawn as a Gaussian
   (`heatmap_net.gaussian_heatmap`: std 3.5 px and truncation radius 3 std at 640 px image width, both scaled with
   the width; merged with max, blurred by std/2, normalised so an isolated centre peaks at 1). This is also the
   training target of the heatmap network. Labels behind the camera (t_z <= 0) are ignored.
4. `grid_centres`: the heatmap is cut into grid_px x grid_px cells. In each cell the candidate pixel is the arg-max
   of the heatmap over the cell's pixels with valid depth (cells without valid depth are skipped). Cells whose
   value is >= `high` are "high" cells, the others "low" cells. We take the best high cells (descending heatmap
   value), at most k - round(invalid_share * k) of them, and then low cells at random (seeded) on purpose - they
   mostly give regions without labels, which teach the anchor head to say "no grasp" - as many as make them
   invalid_share of all centres taken. There is no fill-up with low cells: a view with few labels gives fewer than
   k centres rather than a majority of invalid regions; a view without any high cell gives round(invalid_share * k)
   low cells. The chosen pixels are back-projected with their own depth. Order: high cells best first, then low
   cells in cell order.
   The ball query and FPS (`regions.make_regions`) then cut regions around those centres.
5. `region_targets`: labels within `radius` (2 cm) of a region centre belong to it; they move into the region frame
   L (`R_LG = R_CL^T R_CG`, `t_L = R_CL^T (t - c)`) and become `LoGTargets` (see `region_targets` for each field).

`make_samples` runs 3-5 on one view. Everything is numpy; deterministic for a given seed.
"""

import math
from typing import NamedTuple

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from flexlog.anchors import POSITIVE_THRESHOLD, anchor_rotations, soft_anchor_labels
from flexlog.geometry import Intrinsics, backproject, check_depth, depth_to_points, project, valid_depth_mask
from flexlog.grasp import FLIP, GraspSet, angles_from_rotation
from flexlog.guidance import Centres
from flexlog.heatmap_net import HeatmapConfig, HeatmapGrid, gaussian_heatmap, heatmap_input
from flexlog.loss import LoGTargets
from flexlog.model import encode_theta
from flexlog.regions import RegionConfig, Regions, make_regions

LABEL_RADIUS = 0.02  # m: labels within this distance of a region centre belong to the region (spec step 5)
MAX_OFFSET = 0.02  # m: LoGConfig.max_offset, the normalisation of the offset targets
WIDTH_REF = 0.06  # m: LoGConfig.width_ref, width_log = log(w / WIDTH_REF)
THETA_BINS = 6  # LoGConfig.theta_bins


def _sigma_px(intrinsics: Intrinsics) -> float:
    return 3.5 * intrinsics.width / 640.0


def label_heatmap(labels: GraspSet, intrinsics: Intrinsics, sigma_px: float | None = None) -> np.ndarray:
    """(H, W) float32 heatmap in [0, 1] of the projected label centres (camera frame C). sigma_px default:
    3.5 * width / 640; truncation radius 3 sigma (about 10 px at 640 px), blur sigma / 2 (gaussian_heatmap)."""
    sigma = _sigma_px(intrinsics) if sigma_px is None else float(sigma_px)
    t = np.asarray(labels.t, dtype=np.float64).reshape(-1, 3)
    t = t[t[:, 2] > 1e-6]
    pixels = project(t, intrinsics) if len(t) else np.zeros((0, 2))
    return gaussian_heatmap(pixels, intrinsics.shape, sigma_px=sigma)


def grid_centres(heatmap: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, grid_px: int | None = None,
                 k: int = 128, invalid_share: float = 0.1, high: float = 0.5, seed: int = 0) -> Centres:
    """Up to k region centres grid-sampled on the heatmap (module docstring, step 4). grid_px default:
    round(8 * width / 640) (8 px at 640, 11 px at 848); high: threshold of a high cell. Returns Centres with
    points_C (camera frame, the pixels' own depth), pixels (u, v) and heatmap set."""
    depth = check_depth(depth, intrinsics)
    heatmap = np.asarray(heatmap, dtype=np.float32)
    if heatmap.shape != depth.shape:
        raise ValueError(f"grid_centres: heatmap {heatmap.shape} and depth {depth.shape} differ")
    if not 0 <= invalid_share <= 1:
        raise ValueError(f"grid_centres: invalid_share must be in [0, 1], got {invalid_share}")
    g = max(1, int(round(8 * intrinsics.width / 640))) if grid_px is None else int(grid_px)
    H, W = depth.shape
    nv, nu = -(-H // g), -(-W // g)
    valid = valid_depth_mask(depth)
    masked = np.full((nv * g, nu * g), -np.inf, dtype=np.float32)
    masked[:H, :W] = np.where(valid, heatmap, -np.inf)
    cells = masked.reshape(nv, g, nu, g).transpose(0, 2, 1, 3).reshape(nv * nu, g * g)
    arg = cells.argmax(axis=1)
    value = cells[np.arange(len(cells)), arg]
    has = np.isfinite(value)
    cv, cu = np.divmod(np.arange(nv * nu), nu)
    u = cu * g + arg % g
    v = cv * g + arg // g
    hi = np.flatnonzero(has & (value >= high))
    lo = np.flatnonzero(has & (value < high))
    hi = hi[np.argsort(-value[hi], kind="stable")]
    n_hi = min(len(hi), k - int(round(invalid_share * k)))
    if n_hi:  # low cells make up invalid_share of the centres taken (no fill-up: the share stays small)
        n_lo = int(round(n_hi * invalid_share / (1.0 - invalid_share))) if invalid_share < 1 else k - n_hi
    else:  # no label in view: only the low share (regions that teach "no grasp here")
        n_lo = int(round(invalid_share * k))
    n_lo = min(len(lo), n_lo, k - n_hi)
    rng = np.random.default_rng(seed)
    lo_pick = np.sort(rng.choice(lo, n_lo, replace=False)) if n_lo else np.zeros(0, np.int64)
    pick = np.concatenate([hi[:n_hi], lo_pick]).astype(np.int64)
    pu, pv = u[pick], v[pick]
    points = backproject(pu, pv, depth[pv, pu], intrinsics).astype(np.float32).reshape(-1, 3)
    reason = "" if len(pick) else "no grid cell has valid depth"
    return Centres(points, np.column_stack([pu, pv]).astype(np.int64).reshape(-1, 2), heatmap=heatmap,
                   reason=reason)


class RegionLabelSets(NamedTuple):
    """The labels behind each region's anchor targets, so training can re-derive the targets when the anchors move
    (`flexlog.anchors.anchor_targets`). A = number of anchors, S = `SHIFT_SAMPLES`.

    R_LG: (K, A, 3, 3) rotations (frame L) of the chosen-bin labels that are the nearest (symmetric quaternion
    similarity) to at least one anchor, unique, padded with identities; offset: (K, A, 3) their normalised offsets;
    count: (K,) how many are set (0 for a region without labels); theta: (K,) the best label's in-plane angle (where
    the anchors are placed); shift_angles: (K, S, 2) (gamma, beta) of up to S chosen-bin labels drawn at random
    (seeded) without replacement, NaN padded: an unbiased sample of the label distribution for the anchor shifter.
    """

    R_LG: np.ndarray
    offset: np.ndarray
    count: np.ndarray
    theta: np.ndarray
    shift_angles: np.ndarray


SHIFT_SAMPLES = 16  # labels per region kept for the anchor shifter


def region_targets(regions: Regions, labels: GraspSet, anchors_gamma, anchors_beta,
                   radius: float = LABEL_RADIUS, with_label_sets: bool = False, seed: int = 0):
    """LoGTargets (numpy arrays) of K regions from camera-frame labels.

    Per region (centre c, frame L): the labels with |t - c| <= radius, in L: R_LG = R_CL^T R_CG, offset
    R_CL^T (t - c) / MAX_OFFSET (inside [-1, 1] since radius <= MAX_OFFSET; clipped anyway), theta from
    angles_from_rotation(R_LG) (wrapped into [-pi/2, pi/2) with the gripper symmetry).
    - theta_bin, theta_residual: encode_theta of the best label's theta (highest score; ties: the first label).
      A region learns one in-plane angle; the best label is the one the detector should output there.
    - width_log (B,): per theta bin, log(width / WIDTH_REF) of the best-scoring label in that bin; NaN if none.
    - anchor_soft (A,): soft_anchor_labels of the region's labels in the chosen bin, anchors placed at the best
      label's theta (what the model's anchor head is conditioned on with teacher forcing: bin + residual).
      Labels of other bins are left out: their in-plane angle differs by more than a bin from the anchors'.
    - offset (A, 3): for each anchor, the offset of the chosen-bin label nearest to it in rotation (the same
      symmetric quaternion similarity as soft_anchor_labels, so it is the label that set the soft label);
      offset_mask = anchor_soft >= POSITIVE_THRESHOLD.
    - a region without a label: theta_bin -1, residual 0, width_log NaN, anchor_soft 0, offset 0, mask False.
    Shapes: theta_bin (K,) int64, theta_residual (K,) float32, width_log (K, 6) float32, anchor_soft (K, A) float32,
    offset (K, A, 3) float32, offset_mask (K, A) bool.
    with_label_sets: return (LoGTargets, RegionLabelSets) instead (seed: the shifter's label sample).
    """
    ag = np.asarray(anchors_gamma, dtype=np.float64).reshape(-1)
    ab = np.asarray(anchors_beta, dtype=np.float64).reshape(-1)
    K, A, B = len(regions.centres_C), len(ag) * len(ab), THETA_BINS
    theta_bin = np.full(K, -1, np.int64)
    residual = np.zeros(K, np.float32)
    width_log = np.full((K, B), np.nan, np.float32)
    soft = np.zeros((K, A), np.float32)
    offset = np.zeros((K, A, 3), np.float32)
    mask = np.zeros((K, A), bool)
    sets = RegionLabelSets(np.tile(np.eye(3, dtype=np.float32), (K, A, 1, 1)), np.zeros((K, A, 3), np.float32),
                           np.zeros(K, np.int64), np.zeros(K, np.float32),
                           np.full((K, SHIFT_SAMPLES, 2), np.nan, np.float32))
    rng = np.random.default_rng([seed, 4242])
    t = np.asarray(labels.t, dtype=np.float64).reshape(-1, 3)
    if len(t) and K:
        centres = np.asarray(regions.centres_C, dtype=np.float64)
        d2 = ((centres[:, None, :] - t[None, :, :]) ** 2).sum(-1)  # (K, M)
        for r in np.flatnonzero((d2 <= radius * radius).any(axis=1)):
            idx = np.flatnonzero(d2[r] <= radius * radius)
            R_CL = regions.R_CL[r]
            R_LG = np.einsum("ji,mjk->mik", R_CL, labels.R[idx])
            off = np.clip(((t[idx] - centres[r]) @ R_CL) / MAX_OFFSET, -1.0, 1.0)
            theta = angles_from_rotation(R_LG)[0]
            b, res = encode_theta(torch.from_numpy(theta), B)
            b, res = b.numpy(), res.numpy()
            score = labels.score[idx]
            best = int(np.argmax(score))
            theta_bin[r], residual[r] = b[best], res[best]
            for j in np.unique(b):
                in_bin = np.flatnonzero(b == j)
                width_log[r, j] = math.log(labels.width[idx[in_bin[np.argmax(score[in_bin])]]] / WIDTH_REF)
            chosen = np.flatnonzero(b == b[best])
            soft[r] = soft_anchor_labels(R_LG[chosen], float(theta[best]), ag, ab)
            R_a = anchor_rotations(float(theta[best]), ag, ab)
            q_gt = Rotation.from_matrix(R_LG[chosen]).as_quat()
            sim = np.maximum(np.abs(Rotation.from_matrix(R_a).as_quat() @ q_gt.T),
                             np.abs(Rotation.from_matrix(R_a @ FLIP).as_quat() @ q_gt.T))  # (A, M')
            nearest = sim.argmax(axis=1)
            offset[r] = off[chosen[nearest]]
            mask[r] = soft[r] >= POSITIVE_THRESHOLD
            if with_label_sets:
                kept = np.unique(nearest)
                n = len(kept)
                sets.R_LG[r, :n] = R_LG[chosen[kept]]
                sets.offset[r, :n] = off[chosen[kept]]
                sets.count[r], sets.theta[r] = n, theta[best]
                sample = rng.choice(len(chosen), min(len(chosen), SHIFT_SAMPLES), replace=False)
                _, g, b_ = angles_from_rotation(R_LG[chosen[sample]])
                sets.shift_angles[r, :len(sample)] = np.column_stack([g, b_])
    targets = LoGTargets(theta_bin, residual, width_log, soft, offset, mask)
    return (targets, sets) if with_label_sets else targets


def make_samples(view, labels: GraspSet, anchors_gamma, anchors_beta, region_config: RegionConfig | None = None,
                 k: int = 128, seed: int = 0, invalid_share: float = 0.1, with_label_sets: bool = False):
    """Training regions of one rendered view: (points_L (K', N, 3) float32, LoGTargets of numpy arrays), plus
    their RegionLabelSets as a third value when with_label_sets.

    The heatmap comes from the labels (ground truth), the centres from `grid_centres` on the view's noisy depth
    (what the detector sees), the regions from `make_regions` on the noisy cloud; regions with keep=False (too few
    points) are dropped, so K' <= k."""
    depth = np.asarray(view.depth, dtype=np.float32)
    intrinsics = Intrinsics.from_matrix(view.K, depth.shape[1], depth.shape[0])
    heatmap = label_heatmap(labels, intrinsics)
    centres = grid_centres(heatmap, depth, intrinsics, k=k, invalid_share=invalid_share, seed=seed)
    points_C, _ = depth_to_points(depth, intrinsics)
    regions = make_regions(points_C, centres, region_config)
    out = region_targets(regions, labels, anchors_gamma, anchors_beta, with_label_sets=True, seed=seed)
    keep = np.flatnonzero(regions.keep)
    targets, sets = (type(o)(*(np.ascontiguousarray(a[keep]) for a in o)) for o in out)
    return (regions.points_L[keep], targets, sets) if with_label_sets else (regions.points_L[keep], targets)


def heatmap_sample(view, labels: GraspSet, config: HeatmapConfig | None = None):
    """Training pair of the heatmap network from one view: (x (C, rows, cols) float32 network input of the noisy
    depth, target (r, c) float32, valid (r, c) bool) at the network's output resolution. The target is the
    `label_heatmap` resized to the network input (bilinear) and max-pooled over each output cell, so an isolated
    label still peaks at about 1; valid: output cells mostly covered by valid depth."""
    config = config if config is not None else HeatmapConfig()
    depth = np.asarray(view.depth, dtype=np.float32)
    intrinsics = Intrinsics.from_matrix(view.K, depth.shape[1], depth.shape[0])
    x, grid = heatmap_input(depth, intrinsics, config)
    target = _at_output(label_heatmap(labels, intrinsics), grid, cv2.INTER_LINEAR, np.max)
    return x.numpy(), target, grid.output_mask(valid_depth_mask(depth))


def _at_output(full: np.ndarray, grid: HeatmapGrid, interpolation: int, reduce) -> np.ndarray:
    """An image-size target resized to the network input (zero padding) and reduced (np.max, np.mean) over each
    output cell."""
    h, w = grid.resized_shape
    padded = np.zeros(grid.padded_shape, np.float32)
    padded[:h, :w] = cv2.resize(full, (w, h), interpolation=interpolation)
    s = grid.stride
    rows, cols = grid.output_shape
    return reduce(padded.reshape(rows, s, cols, s), axis=(1, 3))


GRASPNESS_MU = 0.8  # a label counts toward its point's graspness when in force closure at this friction or less


def point_graspness(labels: GraspSet, object_grasps: dict, object_names: list[str],
                    mu_max: float = GRASPNESS_MU) -> dict[int, np.ndarray]:
    """Graspness of each annotated surface point (GSNet's point-wise graspness, Wang et al. 2021): the share of
    the point's grasp configurations (approach views x in-plane angles x depths, `annotate.ObjectGrasps`) that
    are labels of this view (`labels.scene_labels`: valid, on the camera's side, observed, clear of the table and
    the scene) and in force closure at mu <= mu_max. Returns {object index in the view: (n_points,) float32}.
    labels: a `scene_labels` result (its meta holds mu, point_index and object_index)."""
    meta = labels.meta
    out = {}
    mu = np.asarray(meta["mu"])
    good = (mu > 0) & (mu <= mu_max)  # 0: no force closure at any friction tried
    for i, name in enumerate(object_names):
        og = object_grasps.get(name)
        if og is None:
            continue
        tried = np.bincount(og.point_index, minlength=len(og.points)).astype(np.float64)
        mine = good & (np.asarray(meta["object_index"]) == i)
        held = np.bincount(np.asarray(meta["point_index"])[mine], minlength=len(og.points)).astype(np.float64)
        out[i] = (held / np.maximum(tried, 1.0)).astype(np.float32)
    return out


def label_graspness(view, labels: GraspSet, object_grasps: dict, mu_max: float = GRASPNESS_MU) -> np.ndarray:
    """(H, W) float32 graspness image in [0, 1]: each pixel of an object (the view's label image) takes the
    `point_graspness` of its object's nearest annotated surface point (its ideal-depth point moved into the object
    frame), the table and the background 0; divided by the image's maximum, as GSNet normalises per scene."""
    from scipy.spatial import cKDTree

    depth = np.asarray(view.depth_ideal, dtype=np.float64)
    H, W = depth.shape
    intrinsics = Intrinsics.from_matrix(view.K, W, H)
    names = [o.name for o in view.objects]
    per_point = point_graspness(labels, object_grasps, names, mu_max)
    out = np.zeros((H, W), dtype=np.float32)
    label_image = np.asarray(view.label)
    for i, obj in enumerate(view.objects):
        if i not in per_point or not per_point[i].any():
            continue
        v, u = np.nonzero((label_image == obj.label) & np.isfinite(depth) & (depth > 0))
        if len(u) == 0:
            continue
        p_C = backproject(u, v, depth[v, u], intrinsics)
        X_OC = np.linalg.inv(np.asarray(obj.X_CO, dtype=np.float64))
        p_O = p_C @ X_OC[:3, :3].T + X_OC[:3, 3]
        nearest = cKDTree(object_grasps[obj.name].points).query(p_O)[1]
        out[v, u] = per_point[i][nearest]
    peak = float(out.max())
    return out / peak if peak > 0 else out


def graspness_sample(view, labels: GraspSet, object_grasps: dict, config: HeatmapConfig | None = None):
    """Training target of the graspness network from one view: (target (r, c) float32, valid (r, c) bool) at the
    network's output resolution, beside `heatmap_sample`'s input (the same x). The target is `label_graspness`
    area-averaged into each output cell (a dense field, not peaks); valid as for the heatmap."""
    config = config if config is not None else HeatmapConfig()
    depth = np.asarray(view.depth, dtype=np.float32)
    grid = HeatmapGrid.for_image(depth.shape, config)
    target = _at_output(label_graspness(view, labels, object_grasps), grid, cv2.INTER_AREA, np.mean)
    return target, grid.output_mask(valid_depth_mask(depth))
