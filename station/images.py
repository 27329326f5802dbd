"""Converting Drake images to numpy arrays and PNG files (RGB, colour-mapped depth, colour-coded labels)."""

from pathlib import Path

import cv2
import numpy as np


def rgb_array(image) -> np.ndarray:
    """(H, W, 3) uint8 from a Drake ImageRgba8U."""
    return np.array(image.data, copy=True)[:, :, :3]


def depth_array(image) -> np.ndarray:
    """(H, W) float32 metres from a Drake ImageDepth32F (0 = no return, as the station's noise model writes)."""
    return np.array(image.data, copy=True)[:, :, 0].astype(np.float32)


def label_array(image) -> np.ndarray:
    """(H, W) int32 from a Drake ImageLabel16I."""
    return np.array(image.data, copy=True)[:, :, 0].astype(np.int32)


def depth_to_colormap(depth: np.ndarray, near: float | None = None, far: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 BGR: valid depth mapped through TURBO between near and far, invalid pixels black."""
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    near = float(np.percentile(depth[valid], 1)) if near is None else near
    far = float(np.percentile(depth[valid], 99)) if far is None else far
    scaled = np.clip((depth - near) / max(far - near, 1e-6), 0, 1)
    colour = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    colour[~valid] = 0
    return colour


def label_to_colormap(label: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR: a distinct colour per label value, fixed for a value across images."""
    values = np.unique(label)
    out = np.zeros((*label.shape, 3), np.uint8)
    for v in values:
        rng = np.random.default_rng(int(v) & 0xFFFF)
        out[label == v] = rng.integers(40, 256, 3)
    return out


def write_png(path: str | Path, bgr_or_gray: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), bgr_or_gray):
        raise OSError(f"could not write {path}")
    return path


def write_rgb_png(path: str | Path, rgb: np.ndarray) -> Path:
    return write_png(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
