"""Camera geometry: intrinsics, depth image -> point cloud, projection, camera <-> world.

Camera frame C as Drake's RgbdSensor: x right, y down, z forward (metres). Pixel (u, v) = (column, row), pixel
centres at integer coordinates. Depth images are float32 metres; 0, NaN, inf (and negatives) mean no return.
`check_depth` refuses images that are not: millimetres (a median of tens or more), integer sensor units, finite
values beyond MAX_DEPTH.
"""

from dataclasses import dataclass

import numpy as np

from flexlog import compiled

# Beyond this a finite depth is no camera's (the D435i's range ends near 10 m); a median beyond MM_MEDIAN says
# millimetres.
MAX_DEPTH = 100.0
MM_MEDIAN = 20.0


class DepthError(ValueError):
    """The depth image is unusable (wrong type, shape or units, no valid pixel, ...)."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of `width` x `height` pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        if not all(isinstance(n, int | np.integer) and not isinstance(n, bool) for n in (self.width, self.height)) \
                or self.width <= 0 or self.height <= 0:
            raise ValueError(f"Intrinsics: width and height must be integers > 0, got {self.width!r} x "
                             f"{self.height!r}")
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(isinstance(x, int | float | np.number) and not isinstance(x, bool) and np.isfinite(x)
                   for x in values):
            raise ValueError(f"Intrinsics: fx, fy, cx, cy must be finite numbers, got {values}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"Intrinsics: fx and fy must be > 0, got {self.fx}, {self.fy}")
        if self.fx < 1 or self.fy < 1:
            raise ValueError(f"Intrinsics: fx and fy are in pixels, got {self.fx}, {self.fy} (a focal length in "
                             "metres? multiply by pixels per metre)")
        if not (-1 <= self.cx <= self.width and -1 <= self.cy <= self.height):
            raise ValueError(f"Intrinsics: the principal point ({self.cx}, {self.cy}) must lie in the {self.width} x "
                             f"{self.height} image")

    @staticmethod
    def from_matrix(K: np.ndarray, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        return Intrinsics(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width), the shape of an image."""
        return self.height, self.width

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the image resized by `factor` (pixel centres stay centres)."""
        return Intrinsics(int(round(self.width * factor)), int(round(self.height * factor)), self.fx * factor,
                          self.fy * factor, (self.cx + 0.5) * factor - 0.5, (self.cy + 0.5) * factor - 0.5)


def valid_depth_mask(depth: np.ndarray) -> np.ndarray:
    return np.isfinite(depth) & (depth > 0)


def check_depth(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """float32 (H, W) view of `depth`, or a DepthError naming what is wrong."""
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise DepthError(f"depth must be an (H, W) image, got shape {depth.shape}")
    if depth.shape != intrinsics.shape:
        raise DepthError(f"depth image is {depth.shape[1]} x {depth.shape[0]} but the intrinsics are for "
                         f"{intrinsics.width} x {intrinsics.height}")
    if not np.issubdtype(depth.dtype, np.floating):
        hint = " (integer sensor units, millimetres on a RealSense: depth.astype(np.float32) * depth_scale)" \
            if np.issubdtype(depth.dtype, np.integer) else ""
        raise DepthError(f"depth must be float metres, got dtype {depth.dtype}{hint}")
    depth = depth.astype(np.float32, copy=False)
    # A strided sample for the median: the check costs well under a millisecond on 848 x 480.
    sample = depth[::4, ::4]
    sample = sample[valid_depth_mask(sample)]
    if len(sample) and float(np.median(sample)) > MM_MEDIAN:
        raise DepthError(f"depth's median is {float(np.median(sample)):.4g}, which says millimetres: depth must be "
                         "in metres (divide by 1000)")
    far = np.count_nonzero(np.isfinite(depth) & (depth > MAX_DEPTH))
    if far:
        raise DepthError(f"depth has {far} finite pixel(s) beyond {MAX_DEPTH:g} m (largest "
                         f"{float(depth[np.isfinite(depth)].max()):.3g}): depth must be in metres, and a pixel "
                         "without a return 0, NaN or inf")
    return depth


def backproject(u: np.ndarray, v: np.ndarray, z: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 3) points in C of pixels (u, v) at depths z."""
    u, v, z = (np.asarray(a, dtype=np.float64) for a in (u, v, z))
    return np.stack([(u - intrinsics.cx) * z / intrinsics.fx, (v - intrinsics.cy) * z / intrinsics.fy, z], axis=-1)


def valid_row_counts(depth: np.ndarray) -> np.ndarray:
    """(H,) the valid pixels of each row of a checked depth image, or a DepthError when it has none."""
    row_counts = np.count_nonzero(valid_depth_mask(depth), axis=1)
    if row_counts.sum() == 0:
        raise DepthError("depth image has no valid pixel (all 0, NaN or inf)")
    return row_counts


def pixel_factors(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """((W,), (H,)) float32 (u - cx) / fx and (v - cy) / fy: a pixel's point is (x_factor[u] z, y_factor[v] z, z),
    `backproject` in float32 (within 1e-7 m of it)."""
    k = intrinsics
    return (((np.arange(k.width) - k.cx) / k.fx).astype(np.float32),
            ((np.arange(k.height) - k.cy) / k.fy).astype(np.float32))


def depth_to_points(depth: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Valid pixels of `depth` as points.

    Returns points_C: (N, 3) float32 camera frame, metres; pixels: (N, 2) int64 (u, v) of each point, row-major
    order. Raises DepthError when no pixel is valid.
    """
    depth = check_depth(depth, intrinsics)
    row_counts = valid_row_counts(depth)
    x_factor, y_factor = pixel_factors(intrinsics)
    if compiled.enabled():  # the same numbers in one pass
        return compiled.backproject_valid(np.ascontiguousarray(depth), x_factor, y_factor, row_counts)
    v, u = np.nonzero(valid_depth_mask(depth))
    z = depth[v, u]
    points = np.empty((len(z), 3), dtype=np.float32)
    points[:, 0] = x_factor[u] * z
    points[:, 1] = y_factor[v] * z
    points[:, 2] = z
    return points, np.column_stack([u, v]).astype(np.int64)


def project(points_C: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 2) float pixel coordinates (u, v) of camera-frame points (z > 0 assumed)."""
    p = np.asarray(points_C, dtype=np.float64)
    return np.column_stack([intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.cx,
                            intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy])


def transform_points(X_AB: np.ndarray, points_B: np.ndarray) -> np.ndarray:
    """Points expressed in B -> expressed in A, given the 4x4 pose X_AB."""
    X_AB = np.asarray(X_AB, dtype=np.float64)
    return np.asarray(points_B) @ X_AB[:3, :3].T + X_AB[:3, 3]


def invert(X_AB: np.ndarray) -> np.ndarray:
    X_AB = np.asarray(X_AB, dtype=np.float64)
    X_BA = np.eye(4)
    X_BA[:3, :3] = X_AB[:3, :3].T
    X_BA[:3, 3] = -X_AB[:3, :3].T @ X_AB[:3, 3]
    return X_BA
