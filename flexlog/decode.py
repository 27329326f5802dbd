"""From Local Grasp model outputs to 6-DoF grasps in the camera frame.

Per region: the theta bin chosen by the model plus its residual gives theta = (pi/6)(bin + residual + 0.5) - pi/2,
its width w = width_ref * exp(width_log[bin]); the top anchors (gamma_j, beta_i) with |gamma| < max_gamma give
rotations R_LG = R0(theta) Rz(gamma) Ry(beta) in the region frame L, with centres at the region centre plus the
anchor's offset (max_offset x prediction, in L). Both go to the camera frame through R_CL. Score = the anchor's
probability times the probability of the chosen theta bin. The centre is the row's t, GraspNet's grasp point; with
the fixed depth the jaws close `depth` past it (docs/metric.md).
"""

from dataclasses import dataclass

import numpy as np
import torch

from flexlog.grasp import GraspSet, rotation_from_angles
from flexlog.model import LoGConfig, LoGOutput, decode_theta


@dataclass
class DecodeConfig:
    top_anchors: int = 20
    max_gamma: float = np.pi / 3
    min_score: float = 0.0
    # Decoded grasps close `beyond_learned` deeper than the finger depth the model learned (`LoGConfig.grasp_depth`):
    # the pads then cover more of the faces the labels found; `depth` > 0 overrides both, and `fallback_depth`
    # serves a model trained on labels of several depths. 2 cm more width than predicted, from the 20 best anchors
    # of each region. All tuned on held-out tuning scenes (docs/decisions.md).
    depth: float = 0.0
    beyond_learned: float = 0.005
    fallback_depth: float = 0.01
    max_width: float = 0.085  # the 2F-85's stroke
    min_width: float = 0.005
    width_margin: float = 0.02  # m added to every predicted width (more clearance for the fingers)

    def __post_init__(self):
        if not (0 <= self.depth <= 0.05 and 0 < self.fallback_depth <= 0.05):
            raise ValueError(f"DecodeConfig: depth must be in [0, 0.05] m (0 = the model's) and fallback_depth in "
                             f"(0, 0.05] m, got {self.depth} and {self.fallback_depth}")
        if not 0 <= self.beyond_learned <= 0.02:
            raise ValueError(f"DecodeConfig: beyond_learned must be in [0, 0.02] m, got {self.beyond_learned}")


def grasp_depth(model_config: LoGConfig, config: DecodeConfig) -> float:
    """The finger depth decoded grasps get (m): the override, else the model's learned depth plus
    `beyond_learned`, else the fallback."""
    if config.depth:
        return float(config.depth)
    if model_config.grasp_depth:
        return float(model_config.grasp_depth + config.beyond_learned)
    return float(config.fallback_depth)


def decode(output: LoGOutput, centres_C: np.ndarray, R_CL: np.ndarray, region_ids: np.ndarray,
           anchors_gamma: np.ndarray, anchors_beta: np.ndarray, model_config: LoGConfig,
           config: DecodeConfig | None = None) -> GraspSet:
    """Grasps (camera frame, unsorted) from the model's `output` for K regions.

    centres_C: (K, 3) region centres, camera frame (m); R_CL: (K, 3, 3) region frames; region_ids: (K,) ids kept
    in `GraspSet.region_id`.
    """
    config = config or DecodeConfig()
    k = output.theta_logits.shape[0]
    if k == 0:
        return GraspSet.empty("C")
    with torch.no_grad():
        theta_prob = torch.softmax(output.theta_logits, dim=1)
        bins = output.theta_bin.long()
        rows = torch.arange(k)
        bin_prob = theta_prob[rows, bins].numpy()
        theta = decode_theta(bins, output.theta_residual[rows, bins], model_config.theta_bins).double().numpy()
        width = model_config.width_ref * np.exp(output.width_log[rows, bins].numpy().astype(np.float64))
        anchor_prob = torch.sigmoid(output.anchor_logits).numpy()
        offsets = output.offset.numpy() * model_config.max_offset
    n_gamma = len(anchors_gamma)
    gamma_of_anchor = np.asarray(anchors_gamma)[np.arange(anchor_prob.shape[1]) % n_gamma]
    beta_of_anchor = np.asarray(anchors_beta)[np.arange(anchor_prob.shape[1]) // n_gamma]
    allowed = np.abs(gamma_of_anchor) < config.max_gamma
    masked = np.where(allowed[None, :], anchor_prob, -1.0)
    top = np.argsort(-masked, axis=1, kind="stable")[:, :config.top_anchors]  # (K, A)
    region = np.repeat(np.arange(k), top.shape[1])
    anchor = top.reshape(-1)
    score = (masked[region, anchor] * bin_prob[region])
    keep = (masked[region, anchor] >= 0) & (score > config.min_score)
    region, anchor, score = region[keep], anchor[keep], score[keep]
    R_LG = rotation_from_angles(theta[region], gamma_of_anchor[anchor], beta_of_anchor[anchor])
    R_CL_g = np.asarray(R_CL)[region]
    R_CG = R_CL_g @ R_LG
    t_CG = np.asarray(centres_C)[region] + np.einsum("kij,kj->ki", R_CL_g, offsets[region, anchor])
    w = np.clip(width[region] + config.width_margin, config.min_width, config.max_width)
    return GraspSet(R_CG, t_CG, w, np.full(len(region), grasp_depth(model_config, config)), score=score,
                    region_id=np.asarray(region_ids)[region], frame="C")
