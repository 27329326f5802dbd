"""Rotation anchors of the Local Grasp model: initial values, nearest-anchor lookup, soft labels, anchor shifting.

The LoG head scores `n_gamma * n_beta` (7 x 7 = 49) rotation anchors per region; anchor (gamma_idx, beta_idx) has
the flat index `gamma_idx + n_gamma * beta_idx` and the rotation `rotation_from_angles(theta, gamma, beta)` of
`flexlog.grasp` (R0(theta) @ Rz(gamma) @ Ry(beta), in the region frame L), theta being the region's in-plane angle.
Angles are radians throughout.

Anchors start at the bin centres of `linspace(-1, 1, n + 1) * pi/2` and are made non-uniform during the first
training epochs by `AnchorShifter` (damped 1-D Lloyd steps on the matched ground-truth angles, as in the FlexLoG paper).
"""

import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from flexlog.grasp import FLIP, rotation_from_angles

POSITIVE_THRESHOLD = 0.99  # soft label at or above which an anchor counts as positive (offset supervision)


def initial_anchors(n: int = 7) -> np.ndarray:
    """(n,) float64 anchors (rad): the centres of n equal bins over [-pi/2, pi/2]; for n = 7: 0, +-25.7, +-51.4,
    +-77.1 degrees."""
    if n < 1:
        raise ValueError(f"initial_anchors: n must be >= 1, got {n}")
    edges = np.linspace(-1.0, 1.0, n + 1) * (np.pi / 2)
    return 0.5 * (edges[1:] + edges[:-1])


def _as_numpy(values) -> np.ndarray:
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    return np.asarray(values, dtype=np.float64)


def anchor_index(gamma, beta, anchors_gamma, anchors_beta) -> tuple[np.ndarray, np.ndarray]:
    """Indices (int64 arrays shaped like the broadcast of gamma and beta) of the nearest gamma and beta anchors.
    The flat anchor index is `gamma_idx + len(anchors_gamma) * beta_idx`."""
    gamma, beta = np.broadcast_arrays(_as_numpy(gamma), _as_numpy(beta))
    ag, ab = _as_numpy(anchors_gamma).reshape(-1), _as_numpy(anchors_beta).reshape(-1)
    gamma_idx = np.abs(gamma[..., None] - ag).argmin(axis=-1)
    beta_idx = np.abs(beta[..., None] - ab).argmin(axis=-1)
    return gamma_idx.astype(np.int64), beta_idx.astype(np.int64)


def anchor_rotations(theta: float, anchors_gamma, anchors_beta) -> np.ndarray:
    """(n_gamma * n_beta, 3, 3) anchor rotations in frame L at in-plane angle theta, in flat-index order."""
    ag, ab = _as_numpy(anchors_gamma).reshape(-1), _as_numpy(anchors_beta).reshape(-1)
    gamma = np.tile(ag, len(ab))  # flat index gamma_idx + n_gamma * beta_idx
    beta = np.repeat(ab, len(ag))
    return rotation_from_angles(float(theta), gamma, beta).reshape(-1, 3, 3)


def soft_anchor_labels(R_gt_L, theta: float, anchors_gamma, anchors_beta) -> np.ndarray:
    """(n_gamma * n_beta,) float32 soft labels in [0, 1] for one region.

    R_gt_L: (M, 3, 3) rotations of the region's ground-truth grasps in frame L (M may be 0: all labels 0).
    theta: the region's in-plane angle (rad) at which the anchors are placed.
    The distance between an anchor rotation A (and its jaw-swapped twin A @ diag(1, -1, -1)) and a ground truth G is
    `1 - max(|<q_A, q_G>|, |<q_A_sym, q_G>|)` on unit quaternions; the label is `1 - min` of it over the ground
    truths, i.e. cos(angle / 2) of the closest one (1 at the anchor itself, >= 0.99 within about 16 degrees).
    """
    R_gt = _as_numpy(R_gt_L).reshape(-1, 3, 3)
    R_a = anchor_rotations(theta, anchors_gamma, anchors_beta)
    if len(R_gt) == 0:
        return np.zeros(len(R_a), dtype=np.float32)
    q_gt = Rotation.from_matrix(R_gt).as_quat()  # (M, 4)
    q_a = Rotation.from_matrix(R_a).as_quat()  # (A, 4)
    q_a_sym = Rotation.from_matrix(R_a @ FLIP).as_quat()
    similarity = np.maximum(np.abs(q_a @ q_gt.T), np.abs(q_a_sym @ q_gt.T))  # (A, M)
    return np.clip(similarity.max(axis=1), 0.0, 1.0).astype(np.float32)


def lloyd_step(labels, anchors, mix: float = 0.5) -> np.ndarray:
    """One damped 1-D Lloyd step: (n,) float64 anchors `mix * old + (1 - mix) * mean of the labels in the bin`.

    Bin edges are the midpoints between neighbouring (sorted) anchors; a bin without labels keeps its anchor.
    The anchors come back in their input order.
    """
    labels = _as_numpy(labels).reshape(-1)
    anchors = _as_numpy(anchors).reshape(-1)
    order = np.argsort(anchors, kind="stable")
    current = anchors[order]
    edges = 0.5 * (current[1:] + current[:-1])
    bins = np.searchsorted(edges, labels)
    counts = np.bincount(bins, minlength=len(current))
    sums = np.bincount(bins, weights=labels, minlength=len(current))
    means = np.where(counts > 0, sums / np.maximum(counts, 1), current)
    updated = np.empty_like(anchors)
    updated[order] = mix * current + (1.0 - mix) * means
    return updated


class AnchorShifter:
    """Moves a model's `anchors_gamma` / `anchors_beta` buffers toward the distribution of the matched labels.

    The trainer calls `add(gamma, beta, epoch)` with the (gamma, beta) angles (rad) of the ground-truth grasps that
    were matched to regions in a batch. Once `update_every` labels have accumulated, one damped Lloyd step per angle
    (`lloyd_step`, new = 0.5 * old + 0.5 * Lloyd) is written into the buffers and the accumulator is emptied.
    Only epochs `epoch < active_epochs` (0-based) count; later calls do nothing and drop what was pending.
    """

    def __init__(self, model: torch.nn.Module, update_every: int = 1_000_000, active_epochs: int = 5):
        if update_every < 1:
            raise ValueError(f"AnchorShifter: update_every must be >= 1, got {update_every}")
        if active_epochs < 0:
            raise ValueError(f"AnchorShifter: active_epochs must be >= 0, got {active_epochs}")
        for name in ("anchors_gamma", "anchors_beta"):
            if not isinstance(getattr(model, name, None), torch.Tensor):
                raise ValueError(f"AnchorShifter: the model has no tensor buffer {name!r}")
        self.model = model
        self.update_every = int(update_every)
        self.active_epochs = int(active_epochs)
        self.updates = 0  # Lloyd steps done so far
        self._gamma: list[np.ndarray] = []
        self._beta: list[np.ndarray] = []
        self._pending = 0

    @property
    def pending(self) -> int:
        """Labels accumulated since the last update."""
        return self._pending

    def active(self, epoch: int) -> bool:
        return epoch < self.active_epochs

    def add(self, gamma, beta, epoch: int) -> bool:
        """Accumulates matched labels (equal-length 1-D arrays, rad); True when this call moved the anchors."""
        if not self.active(epoch):
            self._clear()
            return False
        gamma, beta = _as_numpy(gamma).reshape(-1), _as_numpy(beta).reshape(-1)
        if gamma.shape != beta.shape:
            raise ValueError(f"AnchorShifter.add: gamma {gamma.shape} and beta {beta.shape} differ in length")
        if len(gamma) == 0:
            return False
        self._gamma.append(gamma)
        self._beta.append(beta)
        self._pending += len(gamma)
        if self._pending < self.update_every:
            return False
        self.step()
        return True

    def step(self) -> None:
        """Applies one Lloyd step to both angles with whatever is pending (nothing happens when nothing is)."""
        if self._pending == 0:
            return
        gamma, beta = np.concatenate(self._gamma), np.concatenate(self._beta)
        with torch.no_grad():
            for name, labels in (("anchors_gamma", gamma), ("anchors_beta", beta)):
                buffer = getattr(self.model, name)
                updated = lloyd_step(labels, buffer)
                buffer.copy_(torch.as_tensor(updated, dtype=buffer.dtype).to(buffer.device))
        self.updates += 1
        self._clear()

    def state(self) -> dict:
        """What a resumed training needs: the number of updates and the pending (gamma, beta) labels (M, 2)."""
        pending = (np.column_stack([np.concatenate(self._gamma), np.concatenate(self._beta)]) if self._pending
                   else np.zeros((0, 2)))
        # A tensor, not an array: the training state loads with torch.load(weights_only=True).
        return {"updates": self.updates, "pending": torch.from_numpy(np.ascontiguousarray(pending))}

    def load_state(self, state: dict) -> None:
        """Restores `state()` (the anchors themselves live in the model's buffers)."""
        self.updates = int(state["updates"])
        pending = np.asarray(state["pending"], dtype=np.float64).reshape(-1, 2)
        self._gamma, self._beta, self._pending = [pending[:, 0]], [pending[:, 1]], len(pending)
        if not self._pending:
            self._clear()

    def _clear(self) -> None:
        self._gamma, self._beta, self._pending = [], [], 0


def rotations_from_angles_torch(theta: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) R0(theta) @ Rz(gamma) @ Ry(beta) (flexlog.grasp.rotation_from_angles) for broadcastable tensors."""
    theta, gamma, beta = torch.broadcast_tensors(theta, gamma, beta)
    ct, st, cg, sg, cb, sb = theta.cos(), theta.sin(), gamma.cos(), gamma.sin(), beta.cos(), beta.sin()
    zero, one = torch.zeros_like(ct), torch.ones_like(ct)
    R0 = torch.stack([torch.stack([zero, -ct, -st], -1), torch.stack([zero, st, -ct], -1),
                      torch.stack([one, zero, zero], -1)], -2)
    Rz = torch.stack([torch.stack([cg, -sg, zero], -1), torch.stack([sg, cg, zero], -1),
                      torch.stack([zero, zero, one], -1)], -2)
    Ry = torch.stack([torch.stack([cb, zero, sb], -1), torch.stack([zero, one, zero], -1),
                      torch.stack([-sb, zero, cb], -1)], -2)
    return R0 @ Rz @ Ry


def anchor_targets(label_R: torch.Tensor, label_offset: torch.Tensor, label_count: torch.Tensor,
                   theta: torch.Tensor, anchors_gamma: torch.Tensor, anchors_beta: torch.Tensor,
                   sigma_deg: float = 0.0):
    """Soft anchor labels, offsets and positive masks of K regions for the current anchors, from their label sets
    (`flexlog.data.regional.RegionLabelSets`): the torch twin of `soft_anchor_labels` plus the nearest-label offsets.

    label_R (K, M, 3, 3), label_offset (K, M, 3), label_count (K,) (labels m >= count are ignored), theta (K,).
    Returns anchor_soft (K, A), offset (K, A, 3), offset_mask (K, A) (similarity >= POSITIVE_THRESHOLD); regions
    with count 0 get 0, 0, False. Uses |<q_A, q_G>| = sqrt((1 + tr(A^T G)) / 4), the same similarity as the
    quaternion form. sigma_deg > 0 replaces the soft label cos(angle / 2) of the closest ground truth (0.975 one
    anchor step, about 25 deg, away: hardly a preference among neighbouring anchors) by a Gaussian of that angle,
    exp(-angle^2 / (2 sigma^2)) (0.12 at 25 deg for sigma 12 deg); the offsets and the positive mask stay those of
    the similarity."""
    ag, ab = anchors_gamma.reshape(-1), anchors_beta.reshape(-1)
    gamma = ag.repeat(len(ab))  # flat index gamma_idx + n_gamma * beta_idx
    beta = ab.repeat_interleave(len(ag))
    dtype = label_R.dtype
    R_a = rotations_from_angles_torch(theta.to(dtype)[:, None], gamma.to(dtype)[None], beta.to(dtype)[None])
    products = R_a[:, :, None] * label_R[:, None]  # (K, A, M, 3, 3): entries of A^T G summed per column
    columns = products.sum(dim=-2)  # (K, A, M, 3): per column j, <A[:, j], G[:, j]>
    trace = columns.sum(-1)
    trace_sym = columns[..., 0] - columns[..., 1] - columns[..., 2]  # (A @ diag(1, -1, -1))^T G
    similarity = torch.sqrt(((1.0 + torch.maximum(trace, trace_sym)) / 4.0).clamp(0.0, 1.0))
    present = torch.arange(label_R.shape[1], device=label_R.device)[None] < label_count.reshape(-1, 1)
    similarity = similarity.masked_fill(~present[:, None, :], -1.0)
    similarity, nearest = similarity.max(dim=-1)  # (K, A)
    similarity = similarity.clamp(min=0.0)
    offset = torch.gather(label_offset, 1, nearest[..., None].expand(-1, -1, 3))
    has = (label_count > 0)[:, None]
    similarity = torch.where(has, similarity, torch.zeros_like(similarity))
    offset = torch.where(has[..., None], offset, torch.zeros_like(offset))
    positive = similarity >= POSITIVE_THRESHOLD
    if sigma_deg > 0:
        angle = 2.0 * torch.acos(similarity.clamp(max=1.0))  # rad; pi where there is no label
        soft = torch.exp(-0.5 * (angle / math.radians(sigma_deg)) ** 2)
        soft = torch.where(has, soft, torch.zeros_like(soft))
    else:
        soft = similarity
    return soft, offset, positive
