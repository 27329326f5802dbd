"""The Local Grasp model (LoG) of FlexLoG: a light point encoder and the grasp heads, one region at a time.

Input `points_L: (K, N, 3) float32`: K regions of N points each in the local region frame L (origin at the region
centre, z_L along the camera viewing ray, metres), ordered by farthest point sampling, so that every prefix of
the first m points is itself a farthest-point subset. The caller builds the regions.

Pipeline (the FlexLoG paper, Sec. III-C):

    encoder (PointMLP-like or PointNet) -> region feature f (K, 16 * width with three stages)
    collision head  f -> width_log (K, theta_bins)             log(w / width_ref), one width per theta bin
    orientation head f -> theta_logits, theta_residual (K, theta_bins)
    chosen bin b (teacher-forced or argmax) -> theta = (pi / bins) * (b + residual_b + 0.5) - pi/2 and its width
        -> small context MLP -> c (K, 64); fused = [f, c]
    anchor head  fused -> anchor_logits (K, n_gamma * n_beta)   flat index gamma_idx + n_gamma * beta_idx
    offset head  fused -> offset (K, n_gamma * n_beta, 3)      tanh, in [-1, 1]; times max_offset = metres in L

The PointMLP-like encoder keeps PointMLP's ingredients (k-NN grouping, geometric-affine normalisation with learnable
alpha / beta, a shared layer max-pooled over the neighbours, residual MLP blocks, channels doubling per stage) but is
arranged to be cheap on a CPU:
- stage centres are prefixes of the FPS-ordered points (no sampling), and one squared-distance matrix of the
  first-stage centres against all points serves every stage's k-NN (later stages use its upper-left sub-blocks);
- everything is channels-last (`Linear` on (..., C) rows);
- the shared layer over the normalised neighbour differences is linear before its max-pool, and PointMLP's
  normalisation divides by one scalar std per region, so `max_j W (alpha * (f_j - f_c) / sigma + beta)` equals
  `(max_j g_j - g_c) / sigma + W beta` with `g = W (alpha * f)` computed once per point: the per-neighbour work is a
  gather and a max instead of a matrix product. Batch norm and ReLU come after the max-pool.
"""

import math
from dataclasses import asdict, dataclass, field, fields
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from flexlog import compiled
from flexlog.anchors import initial_anchors

ENCODERS = ("pointmlp", "pointnet")
COORD_SCALE = 10.0  # points_L (m) are scaled by this inside the encoder: a 10 cm region becomes a unit ball
CONTEXT_WIDTH = 64  # width of the theta/width context embedding fused with the region feature
_STD_EPS = 1e-5


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass
class LoGConfig:
    """Hyper-parameters of `LocalGraspModel`. Lengths in metres.

    n_points: points per region (N). encoder: "pointmlp" (default) or "pointnet" (the paper's ablation).
    width: embedding width; channels double at every PointMLP stage, so the region feature has
    2 * width * 2**len(stage_points) channels (16 * width with three stages; 16 * width for PointNet).
    blocks: residual blocks per PointMLP stage (PointNet ignores it). stage_points: points kept after each stage
    (prefixes of the FPS order; strictly decreasing). k: neighbours per stage centre. head_hidden / dropout: the
    heads' hidden width and dropout. theta_bins: in-plane angle bins over [-pi/2, pi/2). n_gamma / n_beta: anchors
    per angle. max_offset: offset box half-size (m). width_ref: width scale of `width_log = log(w / width_ref)` (m).
    grasp_depth: the finger depth of the grasps it learned (m; set by training from labels of one depth), which
    decoding gives its grasps; 0 = not one depth (decoded at `DecodeConfig`'s fallback).
    stage_points is a list (Drake's YAML loader has no tuples); tuples are accepted and stored as lists.
    """

    n_points: int = 512
    encoder: str = "pointmlp"
    width: int = 32
    blocks: int = 1
    stage_points: list[int] = field(default_factory=lambda: [128, 32, 8])
    k: int = 16
    head_hidden: int = 256
    dropout: float = 0.2
    theta_bins: int = 6
    n_gamma: int = 7
    n_beta: int = 7
    max_offset: float = 0.02
    width_ref: float = 0.06
    grasp_depth: float = 0.0

    def __post_init__(self):
        if isinstance(self.stage_points, list | tuple):
            self.stage_points = [int(m) if _is_int(m) else m for m in self.stage_points]
        self.validate()

    def validate(self) -> None:
        def fail(name, allowed):
            raise ValueError(f"LoGConfig.{name} = {getattr(self, name)!r}: must be {allowed}")

        for name in ("n_points", "width", "k", "head_hidden", "theta_bins", "n_gamma", "n_beta"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 1:
                fail(name, "an integer >= 1")
        if not _is_int(self.blocks) or self.blocks < 0:
            fail("blocks", "an integer >= 0")
        if not 0 <= self.grasp_depth <= 0.05:
            fail("grasp_depth", "in [0, 0.05] m (0 = not one depth)")
        if self.encoder not in ENCODERS:
            fail("encoder", f"one of {list(ENCODERS)}")
        stages = self.stage_points
        if (not isinstance(stages, list) or not stages or not all(_is_int(m) and m >= 1 for m in stages)
                or any(b >= a for a, b in zip(stages, stages[1:], strict=False)) or stages[0] > self.n_points):
            fail("stage_points", f"a non-empty, strictly decreasing list of integers >= 1, the first <= n_points "
                                 f"({self.n_points})")
        previous = [self.n_points, *stages[:-1]]
        if self.k > min(previous):
            fail("k", f"<= the points each stage groups from ({min(previous)} here)")
        if not isinstance(self.dropout, int | float) or not 0.0 <= self.dropout < 1.0:
            fail("dropout", "in [0, 1)")
        for name in ("max_offset", "width_ref"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                fail(name, "a finite number > 0 (metres)")

    @property
    def n_anchors(self) -> int:
        return self.n_gamma * self.n_beta

    def to_dict(self) -> dict:
        """Plain JSON-like data (stage_points as a list)."""
        data = asdict(self)
        data["stage_points"] = list(self.stage_points)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "LoGConfig":
        """Inverse of `to_dict`; keys left out take their defaults, unknown keys are an error naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"LoGConfig.from_dict: unknown keys {unknown}; known keys are {sorted(known)}")
        return cls(**data)


class LoGOutput(NamedTuple):
    """Outputs for K regions (A = n_gamma * n_beta anchors, B = theta_bins).

    theta_logits: (K, B). theta_residual: (K, B) in [-0.5, 0.5], the position inside each bin.
    width_log: (K, B) predicted log(w / width_ref) per theta bin. theta_bin: (K,) long, the bin that conditioned
    the anchor and offset heads. anchor_logits: (K, A), flat index gamma_idx + n_gamma * beta_idx.
    offset: (K, A, 3) in [-1, 1]; times max_offset = the grasp centre's offset from the region centre (m, frame L).
    """

    theta_logits: torch.Tensor
    theta_residual: torch.Tensor
    width_log: torch.Tensor
    theta_bin: torch.Tensor
    anchor_logits: torch.Tensor
    offset: torch.Tensor


def decode_theta(theta_bin: torch.Tensor, residual: torch.Tensor, theta_bins: int = 6) -> torch.Tensor:
    """theta (rad) in [-pi/2, pi/2) from a bin index and the residual in [-0.5, 0.5] of that bin."""
    step = math.pi / theta_bins
    return step * (theta_bin.to(residual.dtype) + residual + 0.5) - math.pi / 2


def encode_theta(theta: torch.Tensor, theta_bins: int = 6) -> tuple[torch.Tensor, torch.Tensor]:
    """(bin (long), residual in [-0.5, 0.5)) of angles theta (rad), wrapped into [-pi/2, pi/2) first: the inverse
    of `decode_theta`. The wrap by pi alone is only right when the caller handles gamma/beta's sign flip (see
    flexlog.grasp.wrap_angles); pass wrapped angles."""
    step = math.pi / theta_bins
    position = torch.remainder(theta + math.pi / 2, math.pi) / step  # in [0, bins)
    theta_bin = torch.clamp(torch.floor(position), 0, theta_bins - 1)
    return theta_bin.long(), position - theta_bin - 0.5


class _PointLayer(nn.Module):
    """Linear (no bias) + BatchNorm + optional ReLU on channels-last features (..., C_in) -> (..., C_out)."""

    def __init__(self, c_in: int, c_out: int, relu: bool = True):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=False)
        self.norm = nn.BatchNorm1d(c_out)
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape[:-1]
        y = self.norm(self.linear(x.reshape(-1, x.shape[-1])))
        if self.relu:
            y = torch.relu(y)
        return y.reshape(*shape, y.shape[-1])


class _ResidualBlock(nn.Module):
    """PointMLP's residual MLP block, channels-last: relu(x + BN(W2 relu(BN(W1 x))))."""

    def __init__(self, channels: int):
        super().__init__()
        self.first = _PointLayer(channels, channels)
        self.second = _PointLayer(channels, channels, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.second(self.first(x)))


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(K, P, R) squared Euclidean distances between a (K, P, 3) and b (K, R, 3), as one batched matrix product of
    augmented coordinates [-2a, |a|^2, 1] . [b, 1, |b|^2] (faster than torch.cdist here, and no square root)."""
    a2 = (a * a).sum(dim=-1, keepdim=True)
    b2 = (b * b).sum(dim=-1, keepdim=True)
    a_aug = torch.cat([-2.0 * a, a2, torch.ones_like(a2)], dim=-1)
    b_aug = torch.cat([b, torch.ones_like(b2), b2], dim=-1)
    return torch.bmm(a_aug, b_aug.transpose(1, 2))


def _grouped_std(f: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """(K,) std over all (m, k, c) entries of the grouped differences f_j - f_centre (PointMLP's normaliser, unbiased
    like torch.std), plus a small epsilon, without materialising the (K, m, k, c) tensor: the squared differences come
    from |f_j|^2 + |f_c|^2 - 2 <f_c, f_j>, and the inner products summed over a centre's neighbours are
    <f_c, sum_j f_j>, so one gather-sum of the neighbours' features serves them all.
    f: (K, n, c); neighbours: (K, m, k) indices into n of the neighbours of centres 0..m-1."""
    K, m, k = neighbours.shape
    n, c = f.shape[1], f.shape[2]
    f_centre = f[:, :m]
    squares = (f * f).sum(dim=-1)  # (K, n)
    totals = f.sum(dim=-1)  # (K, n)
    flat = neighbours.reshape(K, m * k)
    rows = (flat + (torch.arange(K, device=f.device) * n).view(K, 1)).reshape(-1)
    neighbour_sum = f.reshape(K * n, c).index_select(0, rows).view(K, m, k, c).sum(dim=2)  # (K, m, c)
    edge_dot = (f_centre * neighbour_sum).sum(dim=(1, 2))
    sum_sq = squares.gather(1, flat).sum(1) - 2.0 * edge_dot + k * squares[:, :m].sum(1)
    sum_d = totals.gather(1, flat).sum(1) - k * totals[:, :m].sum(1)
    count = m * k * c
    var = (sum_sq - sum_d * sum_d / count) / max(count - 1, 1)
    return torch.sqrt(var.clamp_min(0.0) + 1e-12) + _STD_EPS


class _GroupStage(nn.Module):
    """One PointMLP stage: k-NN groups around the first m points, geometric-affine normalisation, a shared layer
    max-pooled over the neighbours (factorised, see the module docstring), then residual blocks."""

    def __init__(self, c_in: int, c_out: int, blocks: int):
        super().__init__()
        c = c_in + 3  # features and coordinates, as PointMLP's use_xyz
        self.alpha = nn.Parameter(torch.ones(c))
        self.beta = nn.Parameter(torch.zeros(c))
        self.neighbour = nn.Linear(c, c_out, bias=False)  # W on the normalised differences
        self.centre = nn.Linear(c, c_out)  # on the centre's own feature (PointMLP concatenates it)
        self.norm = nn.BatchNorm1d(c_out)
        self.blocks = nn.ModuleList(_ResidualBlock(c_out) for _ in range(blocks))

    def forward(self, features: torch.Tensor, xyz: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        """features: (K, n, C_in), xyz: (K, n, 3) of the previous stage's points; neighbours: (K, m, k) long indices
        into n of the k nearest points of each centre (the centres are points 0..m-1). Returns (K, m, C_out)."""
        f, g, g_centre, rest = self.prepare(features, xyz, neighbours.shape[1])
        g_max, sigma = group_pool(f, g, neighbours)
        return self.finish(g_max, g_centre, sigma, rest)

    def prepare(self, features: torch.Tensor, xyz: torch.Tensor, m: int) -> tuple[torch.Tensor, ...]:
        """The dense layers before the grouping: f = [features, xyz] (K, n, c), whose grouped spread normalises;
        g = W (alpha f) (K, n, C_out), pooled over each centre's neighbours; g_centre = g[:, :m]; rest = W beta +
        centre(f_centre) (K, m, C_out). `forward` = prepare, `group_pool`, `finish`; `flexlog.runtime` runs the
        dense parts in ONNX Runtime and the pool in the compiled kernel."""
        f = torch.cat([features, xyz], dim=-1)
        g = self.neighbour(f * self.alpha)
        return f, g, g[:, :m], self.neighbour(self.beta) + self.centre(f[:, :m])

    def finish(self, g_max: torch.Tensor, g_centre: torch.Tensor, sigma: torch.Tensor,
               rest: torch.Tensor) -> torch.Tensor:
        """The dense layers after the grouping: the normalised max-pool, batch norm, ReLU, residual blocks.
        sigma: (K,) the grouped spread (`group_pool`)."""
        K, m, c_out = g_max.shape
        y = (g_max - g_centre) / sigma.view(K, 1, 1) + rest
        y = torch.relu(self.norm(y.reshape(K * m, c_out))).view(K, m, c_out)
        for block in self.blocks:
            y = block(y)
        return y


def group_pool(f: torch.Tensor, g: torch.Tensor, neighbours: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(g_max (K, m, C): the max of g over each centre's neighbours, sigma (K,): `_grouped_std` of f) for
    f (K, n, c), g (K, n, C) and neighbours (K, m, k). On the CPU at inference one compiled pass over the
    neighbours does both, without the (K, m, k, C) gather of the plain path (docs/benchmarks.md, "Detection
    speed")."""
    if _compiled_here(g):
        g_max, sigma = compiled.group_pool(np.ascontiguousarray(f.numpy()), np.ascontiguousarray(g.numpy()),
                                           np.ascontiguousarray(neighbours.numpy()), _STD_EPS)
        return torch.from_numpy(g_max), torch.from_numpy(sigma)
    K, n, c_out = g.shape
    _, m, k = neighbours.shape
    flat = (neighbours + (torch.arange(K, device=g.device) * n).view(K, 1, 1)).reshape(-1)
    g_max = g.reshape(K * n, c_out).index_select(0, flat).view(K, m, k, c_out).amax(dim=2)
    return g_max, _grouped_std(f, neighbours)


class PointMLPEncoder(nn.Module):
    """points (K, N, 3) in L (m) -> region feature (K, 16 * width): max and mean pool of the last stage."""

    def __init__(self, config: LoGConfig):
        super().__init__()
        self.stage_points = list(config.stage_points)
        self.k = config.k
        self.embed = _PointLayer(3, config.width)
        channels = [config.width * 2**s for s in range(len(self.stage_points) + 1)]
        self.stages = nn.ModuleList(_GroupStage(channels[s], channels[s + 1], config.blocks)
                                    for s in range(len(self.stage_points)))
        self.out_dim = 2 * channels[-1]  # 16 * width with three stages

    def neighbours(self, points: torch.Tensor) -> list[torch.Tensor]:
        """Each stage's (K, m_s, k) long indices of the k nearest of its centres 0..m_s-1 among the previous
        stage's points 0..m_{s-1}-1 (m_{-1} = N). They depend on the coordinates only, so a runtime that runs the
        layers elsewhere (`flexlog.runtime`) computes them here and passes them in."""
        xyz = points * COORD_SCALE
        previous = [xyz.shape[1], *self.stage_points[:-1]]
        if _compiled_here(xyz):  # the compiled kernel: no (K, m_0, N) distance matrix
            coords = xyz.detach().numpy()
            return [torch.from_numpy(compiled.nearest_first(coords, m, n, self.k))
                    for m, n in zip(self.stage_points, previous, strict=True)]
        distances = squared_distances(xyz[:, :self.stage_points[0]], xyz)  # (K, m_0, N): one matrix for all stages
        return [distances[:, :m, :n].topk(self.k, dim=-1, largest=False, sorted=False).indices
                for m, n in zip(self.stage_points, previous, strict=True)]

    def forward(self, points: torch.Tensor, neighbours: list[torch.Tensor] | None = None) -> torch.Tensor:
        """neighbours: `self.neighbours(points)`, when the caller has them already."""
        if neighbours is None:
            neighbours = self.neighbours(points)
        xyz = points * COORD_SCALE
        features = self.embed(xyz)
        n = xyz.shape[1]
        for m, stage, nb in zip(self.stage_points, self.stages, neighbours, strict=True):
            features = stage(features, xyz[:, :n], nb)
            n = m
        return self.pool(features)

    @staticmethod
    def pool(features: torch.Tensor) -> torch.Tensor:
        """The region feature: max and mean over the last stage's points."""
        return torch.cat([features.amax(dim=1), features.mean(dim=1)], dim=-1)


def _compiled_here(x: torch.Tensor) -> bool:
    """Whether the compiled kernels take this tensor: float32 on the CPU, without autograd, and not while torch
    traces the model for export (the exported graph holds the plain ops)."""
    return (compiled.enabled() and x.device.type == "cpu" and x.dtype == torch.float32 and not x.requires_grad
            and not torch.jit.is_tracing())


class PointNetEncoder(nn.Module):
    """The ablation: a shared per-point MLP 3 -> w -> 2w -> 4w -> 8w, then max and mean pool -> (K, 16 * width)."""

    def __init__(self, config: LoGConfig):
        super().__init__()
        w = config.width
        widths = [3, w, 2 * w, 4 * w, 8 * w]
        self.layers = nn.Sequential(*(_PointLayer(a, b) for a, b in zip(widths, widths[1:], strict=False)))
        self.out_dim = 2 * widths[-1]

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        features = self.layers(points * COORD_SCALE)
        return torch.cat([features.amax(dim=1), features.mean(dim=1)], dim=-1)


def _head(d_in: int, hidden: int, d_out: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Dropout(dropout),
                         nn.Linear(hidden, d_out))


class LocalGraspModel(nn.Module):
    """FlexLoG's Local Grasp model. See the module docstring for the data flow and `LoGOutput` for the outputs.

    Buffers `anchors_gamma (n_gamma,)` and `anchors_beta (n_beta,)` hold the rotation anchors (rad); they start at
    `flexlog.anchors.initial_anchors` and are moved by `flexlog.anchors.AnchorShifter`; they are saved with the
    weights. The model itself never reads them: they travel with it for label assignment and decoding.
    """

    def __init__(self, config: LoGConfig):
        super().__init__()
        config.validate()
        self.config = config
        self.encoder = PointMLPEncoder(config) if config.encoder == "pointmlp" else PointNetEncoder(config)
        d, h, p, bins = self.encoder.out_dim, config.head_hidden, config.dropout, config.theta_bins
        self.width_head = _head(d, h, bins, p)
        self.theta_head = _head(d, h, 2 * bins, p)
        self.context = nn.Sequential(nn.Linear(4, CONTEXT_WIDTH), nn.ReLU(), nn.Linear(CONTEXT_WIDTH, CONTEXT_WIDTH))
        self.anchor_head = _head(d + CONTEXT_WIDTH, h, config.n_anchors, p)
        self.offset_head = _head(d + CONTEXT_WIDTH, h, 3 * config.n_anchors, p)
        self.register_buffer("anchors_gamma", torch.tensor(initial_anchors(config.n_gamma), dtype=torch.float32))
        self.register_buffer("anchors_beta", torch.tensor(initial_anchors(config.n_beta), dtype=torch.float32))

    def _check_points(self, points_L: torch.Tensor) -> None:
        n = self.config.n_points
        if not isinstance(points_L, torch.Tensor) or points_L.dim() != 3 or points_L.shape[1:] != (n, 3):
            shape = tuple(points_L.shape) if isinstance(points_L, torch.Tensor) else type(points_L).__name__
            raise ValueError(f"LocalGraspModel: points_L must be a (K, {n}, 3) tensor, got {shape}")
        if not points_L.is_floating_point():
            raise ValueError(f"LocalGraspModel: points_L must be floating point, got {points_L.dtype}")

    def forward(self, points_L: torch.Tensor, theta_bin: torch.Tensor | None = None,
                neighbours: list[torch.Tensor] | None = None) -> LoGOutput:
        """points_L: (K, n_points, 3) float32, frame L, metres, FPS-ordered.
        theta_bin: optional (K,) long bins to condition the anchor/offset heads on (teacher forcing); entries < 0
        (regions without a label) fall back to the predicted argmax, as does theta_bin=None.
        neighbours: the PointMLP encoder's `neighbours(points_L)`, when the caller has them already."""
        self._check_points(points_L)
        feature = self.encoder(points_L) if neighbours is None else self.encoder(points_L, neighbours)
        return self.heads(feature, theta_bin)

    def heads(self, feature: torch.Tensor, theta_bin: torch.Tensor | None = None) -> LoGOutput:
        """The grasp heads on the region features (K, encoder.out_dim); theta_bin as in `forward`."""
        bins = self.config.theta_bins
        K = feature.shape[0]
        width_log = self.width_head(feature)
        theta_out = self.theta_head(feature)
        theta_logits = theta_out[:, :bins]
        theta_residual = torch.sigmoid(theta_out[:, bins:]) - 0.5
        chosen = theta_logits.argmax(dim=1)
        if theta_bin is not None:
            if theta_bin.shape != (K,) or theta_bin.dtype != torch.long:
                raise ValueError(f"LocalGraspModel: theta_bin must be a (K,) = ({K},) long tensor, got "
                                 f"{tuple(theta_bin.shape)} {theta_bin.dtype}")
            if bool((theta_bin >= bins).any()):
                raise ValueError(f"LocalGraspModel: theta_bin values must be < theta_bins = {bins}")
            chosen = torch.where(theta_bin >= 0, theta_bin, chosen)
        # The conditioning is context, not a target: no gradient flows back through the chosen residual and width.
        residual = theta_residual.gather(1, chosen[:, None]).squeeze(1).detach()
        width = width_log.gather(1, chosen[:, None]).squeeze(1).detach()
        theta = decode_theta(chosen, residual, bins)
        context = self.context(torch.stack([theta / (math.pi / 2), torch.cos(theta), torch.sin(theta), width], -1))
        fused = torch.cat([feature, context], dim=-1)
        anchor_logits = self.anchor_head(fused)
        offset = torch.tanh(self.offset_head(fused)).view(K, self.config.n_anchors, 3)
        return LoGOutput(theta_logits, theta_residual, width_log, chosen, anchor_logits, offset)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
