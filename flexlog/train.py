"""Training of FlexLoG's two networks from `python -m flexlog.data` output: ``python -m flexlog.train``.

    python -m flexlog.train --data DATA --out RUN [--config_file F] [--config_text YAML] [--what both|log|heatmap]
        [--device cpu|cuda]

- The Local Grasp model (LoG) learns from the regions, the heatmap guidance network from the per-view heatmap
  samples of the same shards (flexlog.data.generate's docstring lists the arrays).
- Validation is split by scene: scenes whose index is a multiple of `val_every` go to validation, so no view of a
  validation scene is ever trained on.
- Anchor shifting (the FlexLoG paper): during the first `log.shift_epochs` epochs an `AnchorShifter` collects the
  (gamma, beta) of each batch's labels (the shards' `shift_angles`, an unbiased sample of each region's labels) and
  takes a damped Lloyd step whenever `log.shift_update_every` have accumulated. The anchor targets (soft labels,
  offsets, positive masks) are re-derived for the current anchors at every batch from the regions' label sets
  (`flexlog.anchors.anchor_targets`), so they always match the anchors the model is trained against.
- Resumable: the full training state (weights, optimiser, schedule, shifter, RNG, history) is written atomically to
  ``<out>/<net>_state.pt`` every `checkpoint_every` steps and at each epoch end; rerunning the same command
  continues where it stopped. The finished networks are ``<out>/log.pt`` and ``<out>/heatmap.pt`` (FlexLoG
  checkpoints carrying the config, anchors, data description and history in `extra`), the loss curves
  ``<out>/loss_log.png`` and ``<out>/loss_heatmap.png``, the per-epoch numbers ``<out>/history_<net>.json``.
- `--device cuda` trains on a GPU through the same code: batches are assembled on the CPU and moved, the
  checkpoints hold CPU tensors. A GPU is never required.
"""

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydrake.common.yaml import yaml_dump_typed

from flexlog.anchors import AnchorShifter, anchor_targets
from flexlog.checkpoint import atomic_torch_save, load_log, save_log
from flexlog.config import check_out_folder, load_typed
from flexlog.heatmap_net import HeatmapConfig, HeatmapNet, heatmap_loss, save_heatmap
from flexlog.loss import LOSS_TERMS, LoGLoss, LoGTargets, LossWeights
from flexlog.model import LocalGraspModel, LoGConfig

REGION_ARRAYS = ("points_L", "theta_bin", "theta_residual", "width_log", "label_R", "label_offset", "label_count",
                 "label_theta", "shift_angles", "scene")
VIEW_ARRAYS = ("heatmap_x", "heatmap_target", "heatmap_valid", "view_scene")
WHAT = ("both", "log", "heatmap", "graspness", "all")


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass
class LoGTraining:
    """model: the network; loss: term weights; epochs, batch_size; lr: AdamW peak learning rate (linear warm-up over
    warmup_steps, then cosine decay to lr * final_lr_ratio); weight_decay; grad_clip: max gradient norm (0 = none);
    shift_epochs: epochs during which the anchors move; shift_update_every: labels per Lloyd step;
    max_train_regions: use at most this many training regions (0 = all; a seeded subset);
    mirror, rotate_steps: augmentation (`augment_regions`): each training region is mirrored left-right with
    probability 1/2 and turned about its viewing axis by k theta bins (30 deg), k uniform in [-rotate_steps,
    rotate_steps]; the labels move with the points, so the targets stay exact; anchor_sigma_deg: > 0 makes the
    soft anchor labels a Gaussian of the angle to the closest label (`anchor_targets`), 0 the spec's cos(angle/2);
    init: a LoG checkpoint (`save_log`) whose weights and anchors the training starts from (fine-tuning; its
    model config must equal `model`), "" for fresh weights."""

    model: LoGConfig = field(default_factory=LoGConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    epochs: int = 7
    batch_size: int = 64
    lr: float = 1e-3
    final_lr_ratio: float = 0.02
    warmup_steps: int = 300
    weight_decay: float = 1e-2
    grad_clip: float = 10.0
    shift_epochs: int = 2
    shift_update_every: int = 300_000
    max_train_regions: int = 0
    mirror: bool = True
    rotate_steps: int = 1
    anchor_sigma_deg: float = 0.0
    init: str = ""


    def validate(self) -> None:
        self.model.validate()
        self.loss.validate()
        _check(self.epochs >= 1 and self.batch_size >= 2, "log.epochs must be >= 1 and log.batch_size >= 2")
        _check(self.lr > 0 and 0 < self.final_lr_ratio <= 1, "log.lr must be > 0, log.final_lr_ratio in (0, 1]")
        _check(self.warmup_steps >= 0 and self.weight_decay >= 0 and self.grad_clip >= 0,
               "log.warmup_steps, log.weight_decay and log.grad_clip must be >= 0")
        _check(0 <= self.shift_epochs <= self.epochs, f"log.shift_epochs must be in [0, epochs], got "
               f"{self.shift_epochs}")
        _check(self.shift_update_every >= 1 and self.max_train_regions >= 0,
               "log.shift_update_every must be >= 1 and log.max_train_regions >= 0")
        _check(0 <= self.rotate_steps <= 6, f"log.rotate_steps must be in [0, 6], got {self.rotate_steps}")
        _check(0 <= self.anchor_sigma_deg <= 90,
               f"log.anchor_sigma_deg must be in [0, 90], got {self.anchor_sigma_deg}")
        _check(not self.init or Path(self.init).is_file(), f"log.init: no checkpoint at {self.init!r}")


@dataclass
class HeatmapTraining:
    """model: the network (must match the data's heatmap input: depth only, the generator's resolution); epochs,
    batch_size, lr (AdamW, cosine), weight_decay; focal_gamma of `heatmap_loss`; flip: random horizontal flips."""

    model: HeatmapConfig = field(default_factory=HeatmapConfig)
    epochs: int = 12
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    focal_gamma: float = 2.0
    flip: bool = True

    def validate(self) -> None:
        self.model.__post_init__()
        _check(self.model.in_channels == 1, "heatmap.model.in_channels must be 1: the shards hold depth inputs only")
        _check(self.epochs >= 1 and self.batch_size >= 1 and self.lr > 0 and self.weight_decay >= 0
               and self.focal_gamma >= 0, "heatmap: epochs, batch_size >= 1, lr > 0, weight_decay, focal_gamma >= 0")


@dataclass
class TrainConfig:
    """seed: weights, shuffling, dropout; val_every: scenes with index % val_every == 0 are validation;
    threads: torch CPU threads (0 = torch's default); checkpoint_every: steps between state snapshots."""

    seed: int = 0
    val_every: int = 10
    threads: int = 2
    checkpoint_every: int = 500
    log: LoGTraining = field(default_factory=LoGTraining)
    heatmap: HeatmapTraining = field(default_factory=HeatmapTraining)
    graspness: HeatmapTraining = field(default_factory=HeatmapTraining)  # the graspness network, alike

    def validate(self) -> "TrainConfig":
        _check(self.val_every >= 2, f"val_every must be >= 2, got {self.val_every}")
        _check(self.threads >= 0 and self.checkpoint_every >= 1, "threads must be >= 0, checkpoint_every >= 1")
        self.log.validate()
        self.heatmap.validate()
        self.graspness.validate()
        return self


def load_config(file: str | None = None, text: str | None = None) -> TrainConfig:
    """TrainConfig from defaults, then `file`, then `text` (YAML); validated (unknown keys are an error)."""
    return load_typed(TrainConfig, file=file, text=text, what="training config").validate()


# ----------------------------------------------------------------------------------------------------------- data


class TrainingData:
    """The shards of one `python -m flexlog.data` output folder, in memory (float16 stays float16 until batching)."""

    def __init__(self, folder: str | os.PathLike, need_views: bool = True, view_targets: tuple[str, ...] = ()):
        self.folder = Path(folder)
        shards = sorted(self.folder.glob("shard_*.npz"))
        if not shards:
            raise FileNotFoundError(f"{self.folder}: no shard_*.npz files (run python -m flexlog.data first)")
        config = self.folder / "config.yaml"
        self.config_text = config.read_text() if config.exists() else ""
        names = REGION_ARRAYS + (VIEW_ARRAYS + tuple(view_targets) if need_views else ())
        parts: dict[str, list] = {k: [] for k in names}
        for path in shards:
            try:
                with np.load(path) as data:
                    missing = [k for k in names if k not in data.files]
                    if missing:
                        raise ValueError(f"{path}: missing arrays {missing} (written by an older generator? "
                                         "regenerate the data)")
                    for k in names:
                        parts[k].append(data[k])
            except (OSError, EOFError) as e:
                raise ValueError(f"{path}: unreadable shard ({e}); delete it and rerun python -m flexlog.data") from e
        self.arrays = {k: np.concatenate(v) for k, v in parts.items() if v}
        self.shards = [p.name for p in shards]

    def __len__(self) -> int:
        return len(self.arrays["points_L"])

    def split(self, val_every: int, view_level: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(train, validation) indices of regions (or views): validation = scene % val_every == 0. Data of the
        corpus, whose validation scenes hold the validation shapes, must be split at its own `val_every`."""
        datagen = self.datagen()
        if datagen.get("split") == "corpus":
            data_every = int(datagen.get("val_every", 10))
            _check(val_every == data_every, f"{self.folder}: the data's validation scenes (held-out shapes) are "
                   f"those of index % {data_every} == 0, but val_every is {val_every}; set val_every: {data_every}")
        scene = self.arrays["view_scene" if view_level else "scene"]
        val = scene % val_every == 0
        return np.flatnonzero(~val), np.flatnonzero(val)

    def datagen(self) -> dict:
        """The data's generation config as plain YAML data ({} when the folder has none)."""
        import yaml

        datagen = yaml.safe_load(self.config_text) if self.config_text else None
        return datagen if isinstance(datagen, dict) else {}

    def label_depth(self) -> float:
        """The finger depth of the data's labels when they have one (m), else 0."""
        depths = (self.datagen().get("annotation") or {}).get("depths") or []
        return float(depths[0]) if len(set(depths)) == 1 else 0.0

    def describe(self) -> dict:
        a = self.arrays
        return {"folder": str(self.folder), "shards": len(self.shards), "regions": len(self),
                "views": int(len(a["heatmap_x"])) if "heatmap_x" in a else None,
                "scenes": int(len(np.unique(a["scene"]))),
                "regions_with_labels": int((a["theta_bin"] >= 0).sum()), "datagen_config": self.config_text}

    def region_batch(self, idx: np.ndarray, anchors_gamma: torch.Tensor, anchors_beta: torch.Tensor,
                     mirror: np.ndarray | None = None, turns: np.ndarray | None = None, sigma_deg: float = 0.0):
        """(points (B, N, 3) float32, LoGTargets with anchor targets for the given anchors, shift angles (M, 2)).
        mirror (B,) bool, turns (B,) int: augmentation of the sorted batch (`augment_regions`); sigma_deg: the soft
        labels' kernel (`anchor_targets`)."""
        a = self.arrays
        idx = np.sort(idx)  # contiguous reads
        batch = {k: a[k][idx] for k in ("points_L", "theta_bin", "theta_residual", "width_log", "label_R",
                                         "label_offset", "label_theta", "shift_angles")}
        batch = {k: v.astype(np.float32) if v.dtype == np.float16 else v for k, v in batch.items()}
        if mirror is not None or turns is not None:
            batch = augment_regions(batch, mirror, turns)
        soft, offset, mask = anchor_targets(torch.from_numpy(batch["label_R"]), torch.from_numpy(batch["label_offset"]),
                                            torch.from_numpy(a["label_count"][idx]),
                                            torch.from_numpy(batch["label_theta"].astype(np.float32)),
                                            anchors_gamma, anchors_beta, sigma_deg)
        targets = LoGTargets(torch.from_numpy(batch["theta_bin"]),
                             torch.from_numpy(batch["theta_residual"].astype(np.float32)),
                             torch.from_numpy(batch["width_log"]), soft, offset, mask)
        shift = batch["shift_angles"].reshape(-1, 2).astype(np.float64)
        shift = shift[np.all(np.isfinite(shift), axis=1)]
        return torch.from_numpy(np.ascontiguousarray(batch["points_L"])), targets, shift

    def view_batch(self, idx: np.ndarray, flip: np.ndarray | None = None, target: str = "heatmap_target"):
        """(x (B, C, H, W), target (B, 1, h, w), valid (B, 1, h, w)) float32 tensors; flip: (B,) bool, mirror
        those samples left-right; target: the view array to learn (heatmap_target or graspness_target)."""
        a = self.arrays
        idx = np.sort(idx)
        x = a["heatmap_x"][idx].astype(np.float32)
        y = a[target][idx].astype(np.float32)[:, None]
        v = a["heatmap_valid"][idx].astype(np.float32)[:, None]
        if flip is not None and flip.any():
            x[flip], y[flip], v[flip] = x[flip][..., ::-1], y[flip][..., ::-1], v[flip][..., ::-1]
        return (torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(np.ascontiguousarray(y)),
                torch.from_numpy(np.ascontiguousarray(v)))


# --------------------------------------------------------------------------------------------------- helpers


def augment_regions(batch: dict, mirror: np.ndarray | None, turns: np.ndarray | None) -> dict:
    """The regions of `batch` (TrainingData.region_batch's arrays, float32) mirrored and turned in their frame L,
    labels with them, so every target stays exact (grasp angles as in flexlog.grasp: R = R0(theta) Rz(gamma)
    Ry(beta); theta bins of pi / 6).

    - mirror (B,) bool: x_L -> -x_L (left-right in the image; L's y axis keeps the table's side). A grasp R becomes
      M R D with M = diag(-1, 1, 1), D = diag(1, -1, 1) (the jaws swap, so it stays a rotation), which is
      (-theta, -gamma, beta): theta bin b -> 5 - b, residual r -> -r, the per-bin widths reversed, gamma negated.
    - turns (B,) int k: a rotation Rz(k pi / 6) about L's z (the viewing ray), applied after the mirror. Rz(phi)
      R0(theta) = R0(theta - phi), so theta -> theta - k pi / 6: bin b -> (b - k) mod 6 (the wrap by pi is the
      gripper's symmetry), same residual, widths rolled; gamma and beta unchanged.
    Regions without labels (theta_bin -1) keep -1."""
    out = {k: np.array(v, copy=True) for k, v in batch.items()}
    bins = out["width_log"].shape[1]
    step = math.pi / bins
    valid = out["theta_bin"] >= 0
    if mirror is not None and np.any(mirror):
        m = np.asarray(mirror, dtype=bool)
        out["points_L"][m, :, 0] *= -1
        out["label_offset"][m, :, 0] *= -1
        R = out["label_R"][m]
        R[:, :, 0, :] *= -1  # M R
        R[:, :, :, 1] *= -1  # ... D
        out["label_R"][m] = R
        mv = m & valid
        out["theta_bin"][mv] = bins - 1 - out["theta_bin"][mv]
        out["theta_residual"][mv] = -out["theta_residual"][mv]
        out["width_log"][m] = out["width_log"][m][:, ::-1]
        out["label_theta"][m] = -out["label_theta"][m]
        out["shift_angles"][m, :, 0] = -out["shift_angles"][m, :, 0]
    if turns is not None and np.any(turns):
        k = np.asarray(turns, dtype=np.int64)
        phi = k * step
        c, s = np.cos(phi).astype(np.float32), np.sin(phi).astype(np.float32)
        Rz = np.zeros((len(k), 3, 3), np.float32)
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        out["points_L"] = np.einsum("bij,bnj->bni", Rz, out["points_L"])
        out["label_offset"] = np.einsum("bij,bnj->bni", Rz, out["label_offset"])
        out["label_R"] = np.einsum("bij,bnjk->bnik", Rz, out["label_R"])
        out["theta_bin"][valid] = np.mod(out["theta_bin"][valid] - k[valid], bins)
        rows = np.arange(bins)[None, :] + k[:, None]
        out["width_log"] = np.take_along_axis(out["width_log"], np.mod(rows, bins), axis=1)
    theta = out["label_theta"] - (0.0 if turns is None else np.asarray(turns) * step)
    out["label_theta"] = (np.mod(theta + math.pi / 2, math.pi) - math.pi / 2).astype(np.float32)
    return out


def _batches(indices: np.ndarray, batch_size: int, rng: np.random.Generator, drop_last: bool = True):
    order = rng.permutation(indices)
    n = len(order) // batch_size if drop_last else math.ceil(len(order) / batch_size)
    return [order[i * batch_size:(i + 1) * batch_size] for i in range(n)]


def _lr_factor(step: int, total: int, warmup: int, final_ratio: float) -> float:
    if warmup and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return final_ratio + (1.0 - final_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def _load_state(path: Path) -> dict | None:
    if not path.exists():
        return None
    try:
        # weights_only: tensors, numbers, strings and containers only; a file that holds anything else (a planted
        # pickle) is refused before any of it runs.
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"{path}: unreadable training state ({type(e).__name__}: {e}); delete it to start "
                         "over") from e


def resolve_device(name: str) -> torch.device:
    """The torch device to train on: 'cpu', or 'cuda' / 'cuda:N' when this torch build sees that GPU."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {name!r}") from e
    _check(device.type in ("cpu", "cuda"), f"device must be 'cpu', 'cuda' or 'cuda:N', got {name!r}")
    if device.type == "cuda":
        _check(torch.cuda.is_available(), f"device {name!r}: this torch build ({torch.__version__}) sees no CUDA GPU; "
               "train with --device cpu")
        _check((device.index or 0) < torch.cuda.device_count(),
               f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s)")
    return device


def _to(batch, device: torch.device):
    """A tensor, or a named tuple of tensors, on `device` (a no-op on the CPU)."""
    if device.type == "cpu":
        return batch
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    return type(batch)(*[_to(t, device) if isinstance(t, torch.Tensor) else t for t in batch])


def _rng_state(device: torch.device) -> dict:
    state = {"torch_rng": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda_rng"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch_rng"])
    if device.type == "cuda" and "cuda_rng" in state:
        torch.cuda.set_rng_state(state["cuda_rng"], device)


def _prepare_out(out: Path, config: TrainConfig) -> None:
    out.mkdir(parents=True, exist_ok=True)
    text = yaml_dump_typed(config)
    file = out / "config.yaml"
    if file.exists() and file.read_text() != text:
        raise ValueError(f"{file} was written by a different training config; use another --out, or the same "
                         "config to resume")
    if not file.exists():
        tmp = file.with_name(".config.yaml.tmp")
        tmp.write_text(text)
        os.replace(tmp, file)


def plot_history(history: list[dict], path: Path, title: str) -> None:
    """Loss curves (train per logged interval, validation per epoch), one panel per term, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [h for h in history if h["split"] == "train"]
    val = [h for h in history if h["split"] == "val"]
    terms = [k for k in (train or val)[0]["loss"]] if (train or val) else []
    cols = min(3, max(1, len(terms)))
    rows = max(1, math.ceil(len(terms) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.0 * cols, 3.0 * rows), squeeze=False)
    for ax in axes.flat[len(terms):]:
        ax.set_visible(False)
    for ax, term in zip(axes.flat, terms, strict=False):
        if train:
            ax.plot([h["epoch_float"] for h in train], [h["loss"][term] for h in train], lw=1, label="train")
        if val:
            ax.plot([h["epoch_float"] for h in val], [h["loss"][term] for h in val], "o-", lw=1.5, label="val")
        ax.set_title(term)
        ax.set_xlabel("epoch")
        ax.set_yscale("log" if all(h["loss"][term] > 0 for h in train + val) else "linear")
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------------- LoG


@torch.no_grad()
def evaluate_log(model: LocalGraspModel, data: TrainingData, idx: np.ndarray, loss_fn: LoGLoss,
                 batch_size: int = 256, sigma_deg: float = 0.0, device: torch.device | None = None) -> dict:
    """Validation numbers: mean loss terms (teacher forced), theta-bin accuracy, and for labelled regions the mean
    soft label of the top-scored anchor (1 = the model's best anchor is on a ground-truth grasp)."""
    device = device or torch.device("cpu")
    model.eval()
    sums: dict[str, float] = {}
    n_batches, correct, labelled, top_soft = 0, 0, 0, 0.0
    for start in range(0, len(idx), batch_size):
        points, targets, _ = data.region_batch(idx[start:start + batch_size], model.anchors_gamma.cpu(),
                                               model.anchors_beta.cpu(), sigma_deg=sigma_deg)
        points, targets = _to(points, device), _to(targets, device)
        with torch.no_grad():
            output = model(points, targets.theta_bin)
        _, parts = loss_fn(output, targets)
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v
        n_batches += 1
        valid = targets.theta_bin >= 0
        correct += int((output.theta_logits.argmax(1)[valid] == targets.theta_bin[valid]).sum())
        labelled += int(valid.sum())
        top = output.anchor_logits[valid].argmax(1)
        top_soft += float(targets.anchor_soft[valid].gather(1, top[:, None]).sum())
    model.train()
    return {"loss": {k: v / max(1, n_batches) for k, v in sums.items()},
            "theta_accuracy": correct / max(1, labelled), "top_anchor_soft": top_soft / max(1, labelled)}


def train_log(config: TrainConfig, data: TrainingData, out: Path, show_progress: bool = True,
              device: torch.device | None = None) -> Path:
    """Trains (or resumes) the LoG; returns the path of the finished ``log.pt``."""
    from tqdm import tqdm

    cfg = config.log
    train_idx, val_idx = data.split(config.val_every)
    _check(len(train_idx) >= cfg.batch_size, f"{data.folder}: {len(train_idx)} training regions, fewer than one "
           f"batch ({cfg.batch_size})")
    if cfg.max_train_regions and len(train_idx) > cfg.max_train_regions:
        train_idx = np.sort(np.random.default_rng([config.seed, 5]).choice(train_idx, cfg.max_train_regions,
                                                                            replace=False))
    torch.manual_seed(config.seed)
    model = LocalGraspModel(dataclasses.replace(cfg.model, grasp_depth=cfg.model.grasp_depth or data.label_depth()))
    init_record = None
    if cfg.init:
        start, start_extra = load_log(cfg.init)
        same = dataclasses.replace(start.config, grasp_depth=model.config.grasp_depth) == model.config
        _check(same, f"log.init {cfg.init}: its model config {start.config} differs from "
               f"log.model {model.config}")
        model.load_state_dict(start.state_dict())  # weights and anchors
        init_record = init_provenance(cfg.init, start_extra)
    device = device or torch.device("cpu")
    model.to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    shifter = AnchorShifter(model, update_every=cfg.shift_update_every, active_epochs=cfg.shift_epochs)
    loss_fn = LoGLoss(cfg.loss)
    steps_per_epoch = len(train_idx) // cfg.batch_size
    total = steps_per_epoch * cfg.epochs
    state_path = out / "log_state.pt"
    history: list[dict] = []
    epoch, step_in_epoch, step = 0, 0, 0
    state = _load_state(state_path)
    if state is not None:
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        epoch, step_in_epoch, step, history = state["epoch"], state["step_in_epoch"], state["step"], state["history"]
        shifter.load_state(state["shifter"])
        _set_rng_state(state, device)
        print(f"resuming LoG training at epoch {epoch}, step {step_in_epoch}/{steps_per_epoch}")

    def snapshot():
        atomic_torch_save(state_path, {"model": model.state_dict(), "optimiser": optimiser.state_dict(), "epoch": epoch,
                                 "step_in_epoch": step_in_epoch, "step": step, "history": history,
                                 "shifter": shifter.state(), **_rng_state(device)})

    model.train()
    bar = tqdm(total=total, initial=step, unit="step", disable=not show_progress, desc="LoG")
    while epoch < cfg.epochs:
        batches = _batches(train_idx, cfg.batch_size, np.random.default_rng([config.seed, epoch]))
        running: dict[str, float] = {}
        count = 0
        start = time.perf_counter()
        for b in range(step_in_epoch, len(batches)):
            for group in optimiser.param_groups:
                group["lr"] = cfg.lr * _lr_factor(step, total, cfg.warmup_steps, cfg.final_lr_ratio)
            aug = np.random.default_rng([config.seed, 7, epoch, b])
            n = len(batches[b])
            mirror = aug.random(n) < 0.5 if cfg.mirror else None
            turns = aug.integers(-cfg.rotate_steps, cfg.rotate_steps + 1, n) if cfg.rotate_steps else None
            points, targets, shift = data.region_batch(batches[b], model.anchors_gamma.cpu(),
                                                       model.anchors_beta.cpu(), mirror, turns, cfg.anchor_sigma_deg)
            points, targets = _to(points, device), _to(targets, device)
            output = model(points, targets.theta_bin)
            loss, parts = loss_fn(output, targets)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"LoG loss is {float(loss)} at epoch {epoch}, step {b}: {parts}")
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimiser.step()
            if shifter.active(epoch) and len(shift):
                if shifter.add(shift[:, 0], shift[:, 1], epoch):
                    bar.write(f"anchors moved (update {shifter.updates}): gamma "
                              f"{np.degrees(model.anchors_gamma.cpu().numpy()).round(1).tolist()} beta "
                              f"{np.degrees(model.anchors_beta.cpu().numpy()).round(1).tolist()}")
            for k, v in parts.items():
                running[k] = running.get(k, 0.0) + v
            count += 1
            step += 1
            step_in_epoch = b + 1
            bar.update(1)
            if count == 100 or step_in_epoch == len(batches):
                history.append({"split": "train", "epoch_float": epoch + step_in_epoch / len(batches),
                                "loss": {k: v / count for k, v in running.items()}})
                bar.set_postfix(loss=f"{history[-1]['loss']['total']:.3f}")
                running, count = {}, 0
            if step % config.checkpoint_every == 0:
                snapshot()
        if shifter.active(epoch) and epoch + 1 == cfg.shift_epochs:
            shifter.step()  # the last partial accumulation still counts
        metrics = (evaluate_log(model, data, val_idx, loss_fn, sigma_deg=cfg.anchor_sigma_deg, device=device)
                   if len(val_idx)
                   else {"loss": {}})
        history.append({"split": "val", "epoch_float": epoch + 1.0, **metrics,
                        "seconds": round(time.perf_counter() - start, 1)})
        bar.write(f"epoch {epoch}: val {json.dumps({k: round(v, 4) for k, v in metrics['loss'].items()})} "
                  f"theta acc {metrics.get('theta_accuracy', 0):.3f} "
                  f"top anchor {metrics.get('top_anchor_soft', 0):.3f}")
        epoch, step_in_epoch = epoch + 1, 0
        snapshot()
        plot_history([h for h in history if h["loss"]], out / "loss_log.png", "LoG loss")
        (out / "history_log.json").write_text(json.dumps(history, indent=1))
    bar.close()
    model.cpu()  # checkpoints hold CPU tensors, whatever trained them
    extra = {"train_config": yaml_dump_typed(config), "data": data.describe(),
             "train_regions": int(len(train_idx)), "val_regions": int(len(val_idx)),
             "anchors_deg": {"gamma": np.degrees(model.anchors_gamma.numpy()).tolist(),
                             "beta": np.degrees(model.anchors_beta.numpy()).tolist()},
             "anchor_updates": shifter.updates, "final_val": history[-1] if history else {},
             "loss_terms": list(LOSS_TERMS)}
    if init_record is not None:
        extra["init"] = init_record
    return save_log(out / "log.pt", model.eval(), extra)


def init_provenance(path: str | os.PathLike, extra: dict) -> dict:
    """What a fine-tuned checkpoint records of the one it started from (`log.init`): its path and its own training
    record (config, data, anchor updates, final validation, and its own `init`, if it was fine-tuned too)."""
    keys = ("train_config", "data", "train_regions", "val_regions", "anchors_deg", "anchor_updates", "final_val",
            "init")
    return {"checkpoint": str(path), **{k: extra[k] for k in keys if k in extra}}


# --------------------------------------------------------------------------------------------------- heatmap


@torch.no_grad()
def evaluate_heatmap(model: HeatmapNet, data: TrainingData, idx: np.ndarray, gamma: float,
                     device: torch.device | None = None, kind: str = "heatmap") -> dict:
    """Validation loss and, per view, whether the arg-max of the prediction lies on the target (target > 0.5)."""
    device = device or torch.device("cpu")
    model.eval()
    total, hits, n = 0.0, 0, 0
    for start in range(0, len(idx), 16):
        x, y, v = (_to(t, device) for t in data.view_batch(idx[start:start + 16], target=f"{kind}_target"))
        with torch.no_grad():
            logits = model(x)
        loss, _ = heatmap_loss(logits, y, v, gamma)
        total += float(loss) * len(x)
        flat = (torch.sigmoid(logits) * v).flatten(1)
        on = y.flatten(1).gather(1, flat.argmax(1, keepdim=True))[:, 0] > 0.5
        has = y.flatten(1).amax(1) > 0.5
        hits += int((on & has).sum())
        n += int(has.sum())
    model.train()
    return {"loss": {kind: total / max(1, len(idx))}, "peak_on_target": hits / max(1, n)}


def train_heatmap(config: TrainConfig, data: TrainingData, out: Path, show_progress: bool = True,
                  device: torch.device | None = None, kind: str = "heatmap") -> Path:
    """Trains (or resumes) the heatmap network, or with kind "graspness" the graspness network (the same
    architecture on the same inputs, learning the views' graspness_target); returns the path of the finished
    ``<kind>.pt``."""
    from tqdm import tqdm

    cfg = getattr(config, kind)
    target = f"{kind}_target"
    train_idx, val_idx = data.split(config.val_every, view_level=True)
    _check(len(train_idx) >= 1, f"{data.folder}: no training views")
    expected = data.arrays["heatmap_x"].shape[1:]
    torch.manual_seed(config.seed)
    model = HeatmapNet(dataclasses.replace(cfg.model))
    H, W = expected[1:]
    m = 2**cfg.model.levels
    _check(expected[0] == cfg.model.input_channels and H % m == 0 and W % m == 0,
           f"heatmap data input {expected} does not fit heatmap.model {cfg.model}")
    device = device or torch.device("cpu")
    model.to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(train_idx) / cfg.batch_size)
    total = steps_per_epoch * cfg.epochs
    state_path = out / f"{kind}_state.pt"
    history: list[dict] = []
    epoch, step = 0, 0
    state = _load_state(state_path)
    if state is not None:
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        epoch, step, history = state["epoch"], state["step"], state["history"]
        _set_rng_state(state, device)
        print(f"resuming heatmap training at epoch {epoch}")
    model.train()
    bar = tqdm(total=total, initial=step, unit="step", disable=not show_progress, desc=kind)
    while epoch < cfg.epochs:
        rng = np.random.default_rng([config.seed, epoch, 77])
        running, count = 0.0, 0
        for batch in _batches(train_idx, cfg.batch_size, rng, drop_last=False):
            for group in optimiser.param_groups:
                group["lr"] = cfg.lr * _lr_factor(step, total, min(100, total // 10), 0.02)
            flip = rng.random(len(batch)) < 0.5 if cfg.flip else None
            x, y, v = (_to(t, device) for t in data.view_batch(batch, flip, target))
            loss, _ = heatmap_loss(model(x), y, v, cfg.focal_gamma)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"{kind} loss is {float(loss)} at epoch {epoch}")
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            running += float(loss.detach())
            count += 1
            step += 1
            bar.update(1)
        history.append({"split": "train", "epoch_float": epoch + 1.0, "loss": {kind: running / max(1, count)}})
        if len(val_idx):
            metrics = evaluate_heatmap(model, data, val_idx, cfg.focal_gamma, device=device, kind=kind)
            history.append({"split": "val", "epoch_float": epoch + 1.0, **metrics})
            bar.set_postfix(val=f"{metrics['loss'][kind]:.3f}", peak=f"{metrics['peak_on_target']:.2f}")
        epoch += 1
        atomic_torch_save(state_path, {"model": model.state_dict(), "optimiser": optimiser.state_dict(), "epoch": epoch,
                                 "step": step, "history": history, **_rng_state(device)})
        plot_history(history, out / f"loss_{kind}.png", f"{kind} loss")
        (out / f"history_{kind}.json").write_text(json.dumps(history, indent=1))
    bar.close()
    model.cpu()
    extra = {"train_config": yaml_dump_typed(config), "data": data.describe(), "train_views": int(len(train_idx)),
             "val_views": int(len(val_idx)), "final_val": history[-1] if history else {}}
    return save_heatmap(out / f"{kind}.pt", model.eval(), extra, kind=kind)


def run(config: TrainConfig, data_folder: str | os.PathLike, out: str | os.PathLike, what: str = "both",
        show_progress: bool = True, device: str = "cpu") -> dict[str, Path]:
    """Trains the networks named by `what` on `device` ('cpu', or 'cuda' when a GPU is there: the same code path);
    returns their checkpoint paths. what: 'both' (the LoG and the heatmap network), 'log', 'heatmap', 'graspness'
    or 'all' (the three)."""
    _check(what in WHAT, f"what must be one of {list(WHAT)}, got {what!r}")
    torch_device = resolve_device(device)
    out = check_out_folder(out)
    if not Path(data_folder).is_dir():
        raise FileNotFoundError(f"--data {data_folder}: folder not found (python -m flexlog.data writes one)")
    # Read before anything is written to `out`.
    data = TrainingData(data_folder, need_views=what != "log",
                        view_targets=("graspness_target",) if what in ("graspness", "all") else ())
    _prepare_out(out, config)
    if config.threads:
        torch.set_num_threads(config.threads)
    print(f"{data.folder}: {len(data)} regions in {len(data.shards)} shards")
    paths = {}
    if what in ("both", "log", "all"):
        paths["log"] = train_log(config, data, out, show_progress, torch_device)
    if what in ("both", "heatmap", "all"):
        paths["heatmap"] = train_heatmap(config, data, out, show_progress, torch_device)
    if what in ("graspness", "all"):
        paths["graspness"] = train_heatmap(config, data, out, show_progress, torch_device, kind="graspness")
    return paths


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m flexlog.train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="folder written by python -m flexlog.data")
    parser.add_argument("--out", required=True, help="run folder (checkpoints, states, loss PNGs)")
    parser.add_argument("--config_file", help="YAML file of a TrainConfig")
    parser.add_argument("--config_text", help="YAML overrides on top, e.g. '{log: {epochs: 2}}'")
    parser.add_argument("--what", default="both", choices=WHAT)
    parser.add_argument("--device", default="cpu", help="cpu (default), or cuda / cuda:N to train on a GPU")
    parser.add_argument("--no_progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        paths = run(load_config(args.config_file, args.config_text), args.data, args.out, args.what,
                    show_progress=not args.no_progress, device=args.device)
    except (ValueError, FileNotFoundError) as e:  # configs, data, device, --out, a training state: named inside
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    except FloatingPointError as e:  # the loss diverged: the checkpoints written so far stay
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from e
    for name, path in paths.items():
        print(f"{name}: {path}")


if __name__ == "__main__":
    main()
