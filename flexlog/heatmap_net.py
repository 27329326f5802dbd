"""The learned heatmap guidance: a small 2-D encoder-decoder that predicts where grasps are, from depth (or RGB-D).

Network input (`heatmap_input`), for an (H, W) depth image:
- resized (cv2 INTER_AREA, validity-weighted) so that its long side is `input_long_side` pixels; a resized pixel
  is valid when more than half of the pixels it averages had depth;
- channel 0: (depth - median valid depth) / 0.1 m, clipped to [-10, 10], 0 where invalid: robust to the camera's
  distance to the table, metres still meaningful;
- channels 1-3 (in_channels = 4): RGB as (x / 255 - 0.5) / 0.25, 0 where invalid;
- the last channel: validity (1 valid, 0 not), so "no return" is not confused with "at the median depth";
- zero-padded at the bottom and right to a multiple of 2**levels.
So the network sees `config.input_channels = in_channels + 1` channels.

Network (`HeatmapNet`): `levels` encoder stages, each a stride-2 3x3 conv and a 3x3 conv (BatchNorm, ReLU),
widths base, 2 base, 4 base, 4 base, ... (strides 2, 4, 8, ...); a decoder that upsamples (bilinear x2), concatenates
the skip of the same stride, mixes it with a 1x1 then a 3x3 conv, up to `output_stride`; a 1x1 head giving one
logit per output pixel (bias initialised to a prior of 0.01, as for focal losses).

Output geometry (`HeatmapGrid`): output pixel (i, j) covers resized pixels [s*i, s*i + s) x [s*j, s*j + s),
s = output_stride; `to_output` maps image pixels there and `to_image` resamples an output map back to the image
(bilinear, an exact affine map of pixel centres). `predict_heatmap` returns sigmoid probabilities in [0, 1] at the
full image size.

The default config (3 levels, 85k parameters) keeps `predict_heatmap` at 848 x 480 within a few ms on a CPU.

Training target (`gaussian_heatmap`): one Gaussian per grasp centre (the spec: std 3.5 px, radius ~10 px at
640 x 360; scale both to the target's resolution), merged with max, blurred again, normalised so that an isolated
centre at a pixel peaks at exactly 1. Loss (`heatmap_loss`): quality focal loss (Li et al. 2020, "Generalized Focal
Loss"): BCE with logits on the soft target, weighted by |target - p|^gamma (gamma = 0: plain BCE), summed over
valid pixels and divided by the target's mass there (at least 1).
"""

from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from flexlog.geometry import Intrinsics, check_depth, valid_depth_mask

HEATMAP_KIND = "heatmap"
GRASPNESS_KIND = "graspness"  # the same network learning point-wise graspness (flexlog.data.regional)
DEPTH_SCALE_M = 0.1
DEPTH_CLIP = 10.0
PRIOR = 0.01


@dataclass
class HeatmapConfig:
    """in_channels: 1 (depth) or 4 (RGB-D), not counting the validity channel; base_channels: width of the first
    stage; levels: encoder stages (the deepest has stride 2**levels); input_long_side: the long side of the
    network's input, pixels; output_stride: 1, 2, 4, ... <= 2**levels."""

    in_channels: int = 1
    base_channels: int = 16
    levels: int = 3
    input_long_side: int = 320
    output_stride: int = 4

    def __post_init__(self):
        if self.in_channels not in (1, 4):
            raise ValueError(f"HeatmapConfig.in_channels must be 1 (depth) or 4 (RGB-D), got {self.in_channels}")
        if not 4 <= self.base_channels <= 256:
            raise ValueError(f"HeatmapConfig.base_channels must be in [4, 256], got {self.base_channels}")
        if not 1 <= self.levels <= 6:
            raise ValueError(f"HeatmapConfig.levels must be in [1, 6], got {self.levels}")
        if not 32 <= self.input_long_side <= 4096:
            raise ValueError(f"HeatmapConfig.input_long_side must be in [32, 4096], got {self.input_long_side}")
        s = self.output_stride
        if s < 1 or s & (s - 1) or s > 2**self.levels:
            raise ValueError(f"HeatmapConfig.output_stride must be a power of 2 in [1, 2**levels = "
                             f"{2**self.levels}], got {s}")

    @property
    def input_channels(self) -> int:
        return self.in_channels + 1

    def widths(self) -> list[int]:
        return [self.base_channels * min(2**i, 4) for i in range(self.levels)]


def _conv(c_in: int, c_out: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=False), nn.BatchNorm2d(c_out),
                         nn.ReLU(inplace=True))


class HeatmapNet(nn.Module):
    """x: (B, config.input_channels, H, W) with H, W multiples of 2**levels -> logits (B, 1, H / s, W / s),
    s = output_stride."""

    def __init__(self, config: HeatmapConfig | None = None):
        super().__init__()
        self.config = config if config is not None else HeatmapConfig()
        widths = self.config.widths()
        c_prev = self.config.input_channels
        self.encoder = nn.ModuleList()
        for c in widths:
            self.encoder.append(nn.Sequential(_conv(c_prev, c, 3, 2), _conv(c, c)))
            c_prev = c
        # Decoder: from the deepest stride (2**levels) up to output_stride; stage i ends at stride 2**i.
        out_level = int(np.log2(self.config.output_stride))
        self.decoder = nn.ModuleList()
        for i in range(self.config.levels - 1, out_level - 1, -1):
            skip = widths[i - 1] if i >= 1 else self.config.input_channels
            c_out = widths[i - 1] if i >= 1 else widths[0]
            self.decoder.append(nn.Sequential(_conv(c_prev + skip, c_out, 1), _conv(c_out, c_out)))
            c_prev = c_out
        self.head = nn.Conv2d(c_prev, 1, 1)
        nn.init.constant_(self.head.bias, float(np.log(PRIOR / (1 - PRIOR))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m = 2**self.config.levels
        if x.ndim != 4 or x.shape[1] != self.config.input_channels or x.shape[2] % m or x.shape[3] % m:
            raise ValueError(f"HeatmapNet: expected (B, {self.config.input_channels}, H, W) with H, W multiples of "
                             f"{m}, got {tuple(x.shape)}")
        skips = [x]
        for stage in self.encoder:
            x = stage(x)
            skips.append(x)
        # skips[i] has stride 2**i; the decoder walks from the deepest back to output_stride.
        level = self.config.levels
        for stage in self.decoder:
            level -= 1
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = stage(torch.cat([x, skips[level]], dim=1))
        return self.head(x)


@dataclass(frozen=True)
class HeatmapGrid:
    """Pixel geometry between an image, the network input and its output. Shapes are (rows, cols)."""

    image_shape: tuple[int, int]
    resized_shape: tuple[int, int]
    padded_shape: tuple[int, int]
    stride: int

    @staticmethod
    def for_image(image_shape: tuple[int, int], config: HeatmapConfig) -> "HeatmapGrid":
        H, W = image_shape
        scale = config.input_long_side / max(H, W)
        h, w = max(1, int(round(H * scale))), max(1, int(round(W * scale)))
        m = 2**config.levels
        return HeatmapGrid((H, W), (h, w), (-(-h // m) * m, -(-w // m) * m), config.output_stride)

    @property
    def output_shape(self) -> tuple[int, int]:
        return self.padded_shape[0] // self.stride, self.padded_shape[1] // self.stride

    def _affine(self) -> tuple[float, float, float, float]:
        """(ax, bx, ay, by): output coordinate = a * image coordinate + b (pixel centres, per axis)."""
        (H, W), (h, w), s = self.image_shape, self.resized_shape, self.stride
        ax, ay = w / W / s, h / H / s
        return ax, 0.5 * ax - 0.5, ay, 0.5 * ay - 0.5

    def to_output(self, pixels: np.ndarray) -> np.ndarray:
        """(M, 2) float (u, v) in output pixels of image pixels (M, 2) (u, v)."""
        ax, bx, ay, by = self._affine()
        p = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        return np.column_stack([ax * p[:, 0] + bx, ay * p[:, 1] + by])

    def to_image(self, output: np.ndarray) -> np.ndarray:
        """An (rows, cols) output-resolution map resampled to the image (bilinear, edges replicated), float32."""
        ax, bx, ay, by = self._affine()
        M = np.array([[ax, 0.0, bx], [0.0, ay, by]])
        H, W = self.image_shape
        return cv2.warpAffine(np.asarray(output, dtype=np.float32), M, (W, H),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)

    def output_mask(self, mask: np.ndarray) -> np.ndarray:
        """(rows, cols) bool at the output resolution: output pixels mostly covered by `mask` (H, W); False in the
        padding. Use it as the loss's `valid` with the image's valid-depth mask."""
        h, w = self.resized_shape
        small = cv2.resize(np.asarray(mask, dtype=np.float32), (w, h), interpolation=cv2.INTER_AREA)
        padded = np.zeros(self.padded_shape, dtype=np.float32)
        padded[:h, :w] = small
        s = self.stride
        rows, cols = self.output_shape
        return padded.reshape(rows, s, cols, s).mean(axis=(1, 3)) > 0.5


def heatmap_input(depth: np.ndarray, intrinsics: Intrinsics, config: HeatmapConfig,
                  rgb: np.ndarray | None = None) -> tuple[torch.Tensor, HeatmapGrid]:
    """The network input (config.input_channels, rows, cols) float32 tensor of one image and its HeatmapGrid."""
    depth = check_depth(depth, intrinsics)
    grid = HeatmapGrid.for_image(depth.shape, config)
    h, w = grid.resized_shape
    valid = valid_depth_mask(depth)
    weight = cv2.resize(valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    total = cv2.resize(np.where(valid, depth, 0.0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    ok = weight > 0.5
    small = np.where(ok, total / np.maximum(weight, 1e-6), 0.0)
    median = float(np.median(small[ok])) if ok.any() else 0.0
    channels = [np.where(ok, np.clip((small - median) / DEPTH_SCALE_M, -DEPTH_CLIP, DEPTH_CLIP), 0.0)]
    if config.in_channels == 4:
        if rgb is None:
            raise ValueError("heatmap_input: this network takes RGB-D (in_channels=4) but no rgb image was given")
        rgb = np.asarray(rgb)
        if rgb.shape[:2] != depth.shape or rgb.ndim != 3 or rgb.shape[2] < 3:
            raise ValueError(f"heatmap_input: rgb must be (H, W, 3) matching the depth {depth.shape}, got {rgb.shape}")
        colour = cv2.resize(rgb[:, :, :3].astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
        colour = (colour / 255.0 - 0.5) / 0.25
        channels += [np.where(ok, colour[:, :, i], 0.0) for i in range(3)]
    channels.append(ok.astype(np.float32))
    x = np.zeros((config.input_channels, *grid.padded_shape), dtype=np.float32)
    x[:, :h, :w] = np.stack(channels)
    return torch.from_numpy(x), grid


def predict_heatmap(model: HeatmapNet, depth: np.ndarray, intrinsics: Intrinsics,
                    rgb: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 grasp heatmap in [0, 1] at the image's size (the model runs in eval mode, no gradients)."""
    x, grid = heatmap_input(depth, intrinsics, model.config, rgb)
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            p = torch.sigmoid(model(x[None].to(next(model.parameters()).device)))[0, 0].float().cpu().numpy()
    finally:
        model.train(was_training)
    return np.clip(grid.to_image(p), 0.0, 1.0)


def gaussian_heatmap(pixels: np.ndarray, shape: tuple[int, int], sigma_px: float = 3.5,
                     radius_px: float | None = None, blur_sigma_px: float | None = None) -> np.ndarray:
    """(rows, cols) float32 label in [0, 1]: a Gaussian of std sigma_px (truncated at radius_px, default
    3 sigma_px) at each (u, v) of pixels (M, 2) (sub-pixel allowed), merged with max, blurred by a Gaussian of std
    blur_sigma_px (default sigma_px / 2; 0 = none), divided by the peak an isolated centre reaches, clipped to 1:
    an isolated centre at an integer pixel, away from the border, peaks at exactly 1."""
    rows, cols = shape
    sigma = float(sigma_px)
    if not sigma > 0:
        raise ValueError(f"gaussian_heatmap: sigma_px must be > 0, got {sigma_px}")
    r = int(np.ceil(3.0 * sigma if radius_px is None else radius_px))
    blur = 0.5 * sigma if blur_sigma_px is None else float(blur_sigma_px)
    out = np.zeros((rows, cols), dtype=np.float32)
    p = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p):
        d = np.arange(-r, r + 1)
        cu, cv = np.round(p[:, 0]).astype(np.int64), np.round(p[:, 1]).astype(np.int64)
        uu = cu[:, None, None] + d[None, None, :]
        vv = cv[:, None, None] + d[None, :, None]
        g = np.exp(-((uu - p[:, 0, None, None]) ** 2 + (vv - p[:, 1, None, None]) ** 2) / (2 * sigma * sigma))
        g = np.where((uu - cu[:, None, None]) ** 2 + (vv - cv[:, None, None]) ** 2 <= r * r, g, 0.0)
        inside = (uu >= 0) & (uu < cols) & (vv >= 0) & (vv < rows)
        uu, vv, g = np.broadcast_arrays(uu, vv, g)
        np.maximum.at(out, (vv[inside], uu[inside]), g[inside].astype(np.float32))
    if blur > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur, borderType=cv2.BORDER_CONSTANT)
        peak = _isolated_peak(sigma, r, blur)
        out = np.minimum(out / peak, 1.0)
    return out.astype(np.float32)


def _isolated_peak(sigma: float, r: int, blur: float) -> float:
    """The value an isolated integer-pixel centre reaches after the blur (computed the same way)."""
    half = r + int(np.ceil(4 * blur)) + 2
    d = np.arange(-half, half + 1)
    g = np.exp(-(d[None, :] ** 2 + d[:, None] ** 2) / (2 * sigma * sigma))
    g = np.where(d[None, :] ** 2 + d[:, None] ** 2 <= r * r, g, 0.0).astype(np.float32)
    return float(cv2.GaussianBlur(g, (0, 0), blur, borderType=cv2.BORDER_CONSTANT)[half, half])


def heatmap_loss(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None,
                 gamma: float = 2.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Quality focal loss on a soft heatmap target. logits, target, valid: broadcastable to (B, 1, rows, cols)
    (valid: bool / 0-1, None = everywhere). Returns (total, {"heatmap": float})."""
    target = target.to(logits.dtype).reshape(logits.shape)
    weight = torch.ones_like(logits) if valid is None else valid.to(logits.dtype).reshape(logits.shape)
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    if gamma:
        bce = bce * (target - torch.sigmoid(logits)).abs().pow(gamma)
    total = (bce * weight).sum() / (target * weight).sum().clamp(min=1.0)
    return total, {"heatmap": float(total.detach())}


def save_heatmap(path: str | Path, model: HeatmapNet, extra: dict | None = None, kind: str = HEATMAP_KIND) -> Path:
    """Writes the heatmap network (config, weights) as a checkpoint of kind "heatmap" (or "graspness")."""
    from flexlog.checkpoint import CheckpointError, save_checkpoint

    if not isinstance(model, HeatmapNet):
        raise CheckpointError(f"{path}: save_heatmap takes a HeatmapNet, got {type(model).__name__}")
    return save_checkpoint(path, kind, asdict(model.config), model.state_dict(), extra)


def load_heatmap(path: str | Path, kind: str = HEATMAP_KIND) -> tuple[HeatmapNet, dict]:
    """(model in eval mode on the CPU, extra) from a checkpoint written by `save_heatmap` with this kind."""
    from flexlog.checkpoint import CheckpointError, load_checkpoint, load_model_state

    checkpoint = load_checkpoint(path, kind)
    try:
        config = HeatmapConfig(**checkpoint.config)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad heatmap config: {e}") from e
    model = HeatmapNet(config)
    load_model_state(model, checkpoint.state_dict, source=path)
    return model.eval(), checkpoint.extra
