"""Checkpoints of FlexLoG's networks: one file per network, loadable with `torch.load(weights_only=True)`.

A checkpoint is a dict `{"format": "flexlog-checkpoint", "version": FORMAT_VERSION, "kind": str, "config": dict,
"state_dict": {name: Tensor}, "extra": dict, "torch_version": str}`. `kind` names the network ("log" for the
Local Grasp model; the heatmap guidance net picks its own), `config` is the network's resolved config as plain
data, `extra` carries plain JSON-like data (a data description, training metrics, the seed, the git revision).
Tensors are stored on the CPU. Every failure to read a checkpoint raises `CheckpointError` naming the file.
"""

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flexlog.model import LocalGraspModel, LoGConfig

FORMAT = "flexlog-checkpoint"
FORMAT_VERSION = 1
LOG_KIND = "log"


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, of another kind or version, or does not match the model."""


@dataclass
class Checkpoint:
    config: dict
    state_dict: dict[str, torch.Tensor]
    extra: dict = field(default_factory=dict)
    kind: str = ""
    version: int = FORMAT_VERSION


def _plain(value, where: str):
    """A copy of value made of None/bool/int/float/str/list/dict (numpy scalars become Python ones, tuples lists)."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, np.generic) and isinstance(value.item(), bool | int | float | str):
        return value.item()
    if isinstance(value, list | tuple):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        out = {}
        for key, v in value.items():
            if not isinstance(key, str):
                raise CheckpointError(f"{where}: keys must be strings, got {key!r}")
            out[key] = _plain(v, f"{where}.{key}")
        return out
    raise CheckpointError(f"{where}: {type(value).__name__} is not plain data (None, bool, int, float, str, list, "
                          f"dict); convert it before saving")


def save_checkpoint(path: str | Path, kind: str, config: dict, state_dict: Mapping[str, torch.Tensor],
                    extra: dict | None = None) -> Path:
    """Writes a checkpoint atomically (a temporary file renamed into place); creates missing parent folders."""
    path = Path(path)
    if not isinstance(kind, str) or not kind:
        raise CheckpointError(f"{path}: kind must be a non-empty string, got {kind!r}")
    tensors = {}
    for name, tensor in state_dict.items():
        if not isinstance(name, str) or not isinstance(tensor, torch.Tensor):
            raise CheckpointError(f"{path}: state_dict entries must be str -> Tensor, got {name!r}")
        tensors[name] = tensor.detach().cpu().clone()
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "kind": kind,
        "config": _plain(dict(config), "config"),
        "state_dict": tensors,
        "extra": _plain(dict(extra or {}), "extra"),
        "torch_version": str(torch.__version__),
    }
    return atomic_torch_save(path, payload)


def atomic_torch_save(path: str | Path, payload) -> Path:
    """`torch.save` to a temporary file renamed into place (an interrupted write leaves the old file intact);
    creates missing parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path, kind: str) -> Checkpoint:
    """Reads a checkpoint of the given kind (tensors on the CPU) with `weights_only=True`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location=lambda storage, _location: storage, weights_only=True)
    except Exception as e:  # torch raises many types for truncated, foreign or pickled-object files
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a FlexLoG checkpoint (no '{FORMAT}' marker)")
    version = payload.get("version")
    if not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version!r} is not supported "
                              f"(this code reads 1..{FORMAT_VERSION})")
    if payload.get("kind") != kind:
        raise CheckpointError(f"{path}: a {payload.get('kind')!r} checkpoint, expected {kind!r}")
    config, state_dict, extra = payload.get("config"), payload.get("state_dict"), payload.get("extra", {})
    if not isinstance(config, dict) or not isinstance(extra, dict) or not isinstance(state_dict, dict):
        raise CheckpointError(f"{path}: malformed checkpoint (config, state_dict and extra must be dicts)")
    if not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state_dict.items()):
        raise CheckpointError(f"{path}: malformed checkpoint (state_dict must map names to tensors)")
    broken = [k for k, v in state_dict.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if broken:
        raise CheckpointError(f"{path}: weights hold NaN or inf in {len(broken)} tensor(s), first {broken[:3]}: "
                              "the training that wrote them diverged")
    return Checkpoint(config=config, state_dict=state_dict, extra=extra, kind=kind, version=version)


def load_model_state(model: nn.Module, state_dict: Mapping[str, torch.Tensor],
                     source: str | Path | None = None) -> None:
    """Loads state_dict into model (in place, strict), first checking names and shapes; a mismatch raises
    CheckpointError listing the missing, unexpected and mis-shaped entries (and naming `source`, e.g. the file)."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    misshaped = [f"{name}: checkpoint {tuple(state_dict[name].shape)} vs model {tuple(expected[name].shape)}"
                 for name in sorted(set(expected) & set(state_dict))
                 if tuple(state_dict[name].shape) != tuple(expected[name].shape)]
    if missing or unexpected or misshaped:
        problems = []
        for label, names in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if names:
                problems.append(f"{label} {names}")
        where = source if source is not None else "state_dict"
        raise CheckpointError(f"{where}: does not match {type(model).__name__}: " + "; ".join(problems))
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{source if source is not None else 'state_dict'}: {e}") from e


def save_log(path: str | Path, model: LocalGraspModel, extra: dict | None = None) -> Path:
    """Saves a Local Grasp model: its config, its weights and its anchors (buffers of the state_dict)."""
    if not isinstance(model, LocalGraspModel):
        raise CheckpointError(f"{path}: save_log takes a LocalGraspModel, got {type(model).__name__}")
    return save_checkpoint(path, LOG_KIND, model.config.to_dict(), model.state_dict(), extra)


def load_log(path: str | Path) -> tuple[LocalGraspModel, dict]:
    """(model in eval mode on the CPU, extra) from a checkpoint written by `save_log`."""
    checkpoint = load_checkpoint(path, LOG_KIND)
    try:
        config = LoGConfig.from_dict(checkpoint.config)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad LoG config: {e}") from e
    model = LocalGraspModel(config)
    load_model_state(model, checkpoint.state_dict, source=path)
    for name in ("anchors_gamma", "anchors_beta"):
        if not bool(torch.isfinite(getattr(model, name)).all()):
            raise CheckpointError(f"{path}: non-finite {name}")
    return model.eval(), checkpoint.extra
