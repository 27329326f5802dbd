"""Checks of what a caller hands a grasp detector: every `detect` (FlexLoG's, the baseline's) and the Drake block
run them first, so that a wrong input fails at the door with an error naming it, not deep inside numpy or torch.

    depth, intrinsics, guidance, X_WC, seed, rgb = check_detect_inputs(depth, intrinsics, guidance, X_WC, seed, rgb)

`InputError` (a ValueError) for intrinsics, poses, seeds and RGB images; `geometry.DepthError` for the depth image
(its type, shape, units and range); `guidance.GuidanceError` for a request that is not one.
"""

import numbers

import numpy as np

from flexlog.geometry import DepthError, Intrinsics, check_depth
from flexlog.guidance import Box, Click, Graspness, GuidanceError, GuidanceRequest, Heatmap, Mask, Uniform

GUIDANCE_TYPES = (Uniform, Heatmap, Graspness, Click, Box, Mask)
# A rigid transform's rotation is orthonormal to this (float32 poses pass), and a camera stands within this many
# metres of the world origin (further says millimetres, or an uninitialised pose).
ROTATION_TOLERANCE = 1e-4
MAX_TRANSLATION = 100.0


class InputError(ValueError):
    """A detector's input of the wrong type, shape or range; the message names the input."""


def check_seed(seed, name: str = "seed") -> int:
    """`seed` as an int, or InputError unless it is an integer >= 0 (numpy integers too; not bool)."""
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or int(seed) < 0:
        raise InputError(f"{name} must be an integer >= 0, got {seed!r}")
    return int(seed)


def check_count(value, name: str, minimum: int = 0) -> int:
    """`value` as an int, or InputError unless it is an integer >= minimum."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < minimum:
        raise InputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_intrinsics(intrinsics) -> Intrinsics:
    """`intrinsics` if it is an `Intrinsics` of finite pixel values with the principal point in the image."""
    if not isinstance(intrinsics, Intrinsics):
        raise InputError(f"intrinsics must be a flexlog.geometry.Intrinsics (Intrinsics.from_matrix(K, width, "
                         f"height) builds one from a 3x3 K), got {type(intrinsics).__name__}")
    return intrinsics


def check_pose(X, name: str = "X_WC") -> np.ndarray:
    """(4, 4) float64 of a rigid transform given as a 4x4 array or a pydrake RigidTransform; InputError naming
    `name` for a wrong shape, non-finite entries, a bottom row other than [0, 0, 0, 1], a rotation that is not
    orthonormal with determinant +1, or a translation beyond MAX_TRANSLATION metres."""
    if hasattr(X, "GetAsMatrix4"):
        X = X.GetAsMatrix4()
    try:
        X = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name} must be a 4x4 rigid transform (array or RigidTransform), got "
                         f"{type(X).__name__}") from e
    if X.shape != (4, 4):
        hint = " (a 3x3 is a rotation alone: give the 4x4 pose)" if X.shape == (3, 3) else ""
        raise InputError(f"{name} must be a 4x4 rigid transform, got shape {X.shape}{hint}")
    if not np.all(np.isfinite(X)):
        raise InputError(f"{name} has non-finite entries")
    if not np.allclose(X[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputError(f"{name}'s bottom row must be [0, 0, 0, 1], got {X[3].tolist()}")
    R = X[:3, :3]
    error = float(np.abs(R.T @ R - np.eye(3)).max())
    if error > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise InputError(f"{name}'s rotation is not a rotation (R^T R differs from I by {error:.3g}, det "
                         f"{np.linalg.det(R):.3g}): a rigid transform has an orthonormal R with det +1")
    distance = float(np.linalg.norm(X[:3, 3]))
    if distance > MAX_TRANSLATION:
        raise InputError(f"{name}'s translation is {distance:.4g} m from the origin (more than {MAX_TRANSLATION} m): "
                         "poses are in metres")
    return X


def check_rgb(rgb, intrinsics: Intrinsics, name: str = "rgb") -> np.ndarray | None:
    """None, or `rgb` as an (H, W, 3) uint8 array matching `intrinsics` (an RGBA image loses its alpha)."""
    if rgb is None:
        return None
    if not isinstance(rgb, np.ndarray):
        raise InputError(f"{name} must be a numpy array (H, W, 3) uint8, got {type(rgb).__name__}")
    if rgb.ndim == 3 and rgb.shape[2] == 4:
        rgb = rgb[:, :, :3]
    H, W = intrinsics.shape
    if rgb.shape != (H, W, 3):
        raise InputError(f"{name} must have the image's shape ({H}, {W}, 3), got {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise InputError(f"{name} must be uint8 (0-255), got dtype {rgb.dtype}")
    return rgb


def check_guidance(guidance) -> GuidanceRequest:
    """Uniform() for None, else `guidance` when it is one of the guidance requests."""
    if guidance is None:
        return Uniform()
    if not isinstance(guidance, GUIDANCE_TYPES):
        raise GuidanceError(f"guidance must be one of {[t.__name__ for t in GUIDANCE_TYPES]} (flexlog.guidance) or "
                            f"None, got {type(guidance).__name__}")
    return guidance


def check_detect_inputs(depth, intrinsics, guidance=None, X_WC=None, seed=0, rgb=None):
    """(depth float32 (H, W), intrinsics, guidance, X_WC (4, 4) or None, seed, rgb or None), each checked:
    see the module's docstring for the errors."""
    intrinsics = check_intrinsics(intrinsics)
    depth = check_depth(depth, intrinsics)
    return (depth, intrinsics, check_guidance(guidance), None if X_WC is None else check_pose(X_WC, "X_WC"),
            check_seed(seed), check_rgb(rgb, intrinsics))


__all__ = ["InputError", "DepthError", "GuidanceError", "check_seed", "check_count", "check_intrinsics",
           "check_pose", "check_rgb", "check_guidance", "check_detect_inputs"]
