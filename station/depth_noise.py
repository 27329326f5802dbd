"""Depth camera noise model: makes an ideal rendered depth image look like an Intel RealSense D435i.

Drake's ``RgbdSensor`` renders a perfect depth image (float32 metres; too-close pixels are 0, too-far
pixels are +inf). A D435i is an active stereo camera and its depth differs from the ideal one in a few
characteristic ways, each modelled by parameters of :class:`DepthNoiseConfig`:

- axial noise that grows with the square of the depth (stereo triangulation with a fixed sub-pixel
  disparity error): ``sigma_z = z**2 * subpixel_rms / (focal_x * baseline)`` (:func:`noise_sigma`);
- a limited working range (``min_depth``, ``max_depth``);
- a stereo shadow: points that the second imager cannot see have no depth (the band of holes on the left
  side of foreground objects);
- holes and "flying pixels" (depths between foreground and background) along depth discontinuities;
- a few isolated random holes;
- quantisation to ``depth_unit``, as the z16 stream.

Output convention: invalid pixels are exactly ``0.0`` ("0 = no return"); NaN, +/-inf, zero, negative,
too-close and too-far inputs all become 0 and never receive noise.

:func:`apply_depth_noise` is plain vectorised numpy and knows nothing of Drake; :class:`DepthNoiseSystem`
is the thin Drake adapter around it.
"""

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F

__all__ = [
    "DepthNoiseConfig",
    "DepthNoiseSystem",
    "apply_depth_noise",
    "noise_rng",
    "noise_sigma",
]


@dataclass
class DepthNoiseConfig:
    """Parameters of the D435i-like depth noise model (loadable with ``yaml_load_typed``).

    Defaults follow Intel's published D435/D435i behaviour (D400 series datasheet and the "Tuning depth
    cameras for best performance" white paper) at the 848x480 depth resolution.

    The constructor validates the fields. ``yaml_load_typed`` sets fields after construction and so skips
    that check; :func:`apply_depth_noise` and :class:`DepthNoiseSystem` therefore call :meth:`validate`
    again, and so can any other user of a loaded config.
    """

    enabled: bool = True
    """False: the ideal depth passes through; only non-finite and non-positive values are turned into 0."""

    baseline: float = 0.050
    """Distance between the left and right imagers, metres (D435/D435i: 50 mm). Must be > 0."""

    subpixel_rms: float = 0.08
    """RMS disparity (sub-pixel matching) error, pixels (Intel quotes 0.05-0.1 for a well-textured scene).
    The axial depth noise is ``sigma_z = z**2 * subpixel_rms / (focal_x * baseline)``. Must be >= 0."""

    lateral_sigma_px: float = 0.0
    """Std of a random lateral (in-image) displacement of each depth sample, pixels; it jitters silhouettes.
    0 disables it (default). Must be in [0, 10]."""

    min_depth: float = 0.2
    """Shortest depth the camera returns, metres (D435i MinZ at 848x480 is about 0.2 m). Must be > 0."""

    max_depth: float = 3.0
    """Longest depth returned, metres (beyond ~3 m the D435i error exceeds 2 %). Must be > min_depth."""

    depth_unit: float = 0.001
    """Quantisation step of the output, metres (the z16 stream's default depth unit, 1 mm). 0 disables.
    Must be >= 0."""

    edge_threshold: float = 0.02
    """Depth jump between two 4-neighbouring pixels that counts as an edge, metres. Must be > 0."""

    edge_dropout: float = 0.6
    """Probability that a pixel within ``edge_width_px`` of an edge is a hole. Must be in [0, 1]."""

    edge_width_px: int = 1
    """Half-width of the band around an edge that is affected, pixels: the pixels on either side of a jump
    that are within this many pixels of it (1 = just the two pixels adjacent to the jump). 0 disables edge
    effects. Must be in [0, 20]."""

    flying_pixel_prob: float = 0.2
    """Probability that an edge-band pixel that is not dropped gets a depth drawn uniformly between the
    nearest and farthest surface in its (2 * edge_width_px + 1)^2 neighbourhood (a flying pixel). Must be
    in [0, 1]."""

    random_dropout: float = 0.002
    """Fraction of pixels, anywhere, that become isolated holes. Must be in [0, 1]."""

    stereo_shadow: bool = True
    """Invalidate the pixels that the second imager, at +baseline along the camera x axis, cannot see."""

    seed: int = 0
    """Seed of the noise. Must be >= 0. :class:`DepthNoiseSystem` combines it with the context time."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError, naming the field and its allowed range, when a field is out of range."""
        for name in ("enabled", "stereo_shadow"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"DepthNoiseConfig.{name} must be a bool, got {getattr(self, name)!r}")
        for name in ("edge_width_px", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ValueError(f"DepthNoiseConfig.{name} must be an int, got {value!r}")

        def check(name: str, ok: bool, allowed: str) -> None:
            if not ok:
                raise ValueError(f"DepthNoiseConfig.{name} must be {allowed}, got {getattr(self, name)!r}")

        def finite(name: str) -> bool:
            value = getattr(self, name)
            return (not isinstance(value, bool) and isinstance(value, int | float | np.floating | np.integer)
                    and math.isfinite(value))

        check("baseline", finite("baseline") and self.baseline > 0, "> 0 (metres)")
        check("subpixel_rms", finite("subpixel_rms") and self.subpixel_rms >= 0, ">= 0 (pixels)")
        check("lateral_sigma_px", finite("lateral_sigma_px") and 0 <= self.lateral_sigma_px <= 10,
              "in [0, 10] (pixels)")
        check("min_depth", finite("min_depth") and self.min_depth > 0, "> 0 (metres)")
        check("max_depth", isinstance(self.max_depth, int | float | np.floating | np.integer)
              and self.max_depth > self.min_depth, f"> min_depth = {self.min_depth} (metres; inf allowed)")
        check("depth_unit", finite("depth_unit") and self.depth_unit >= 0, ">= 0 (metres; 0 disables)")
        check("edge_threshold", finite("edge_threshold") and self.edge_threshold > 0, "> 0 (metres)")
        check("edge_dropout", finite("edge_dropout") and 0 <= self.edge_dropout <= 1, "in [0, 1]")
        check("edge_width_px", 0 <= self.edge_width_px <= 20, "in [0, 20] (pixels)")
        check("flying_pixel_prob", finite("flying_pixel_prob") and 0 <= self.flying_pixel_prob <= 1,
              "in [0, 1]")
        check("random_dropout", finite("random_dropout") and 0 <= self.random_dropout <= 1, "in [0, 1]")
        check("seed", self.seed >= 0, ">= 0")


def noise_sigma(z, focal_x: float, config: DepthNoiseConfig):
    """Axial (along the optical axis) depth noise standard deviation, metres.

    ``sigma_z = z**2 * subpixel_rms / (focal_x * baseline)``: a disparity error of ``subpixel_rms``
    pixels, with disparity ``d = focal_x * baseline / z``, moves the depth by ``|dz/dd| * subpixel_rms``.

    Args:
        z: depth(s), metres; a float or an array of any shape.
        focal_x: horizontal focal length of the depth image, pixels.
        config: the noise parameters (``baseline``, ``subpixel_rms``).
    Returns:
        sigma with the shape of ``z`` (a float for a float), metres.
    """
    return np.square(z) * (config.subpixel_rms / (focal_x * config.baseline))


def noise_rng(config: DepthNoiseConfig, time: float) -> np.random.Generator:
    """The generator :class:`DepthNoiseSystem` uses at context time ``time`` (seconds):
    ``np.random.default_rng([config.seed, round(time * 1e6)])``, so that the noise is a function of the
    seed and the time (to the microsecond) only."""
    return np.random.default_rng([config.seed, round(time * 1e6)])


@functools.cache
def _gaussian_table() -> np.ndarray:
    """65536 equiprobable quantiles of N(0, 1), rescaled to unit variance, float32 (tails cut at ~4.3).

    Indexing it with uniform 16-bit integers draws (discretised) standard normal samples about 4x faster than
    ``Generator.standard_normal``, which matters for a full depth image every frame.
    """
    from scipy.special import ndtri

    table = ndtri((np.arange(65536) + 0.5) / 65536)
    return (table / np.sqrt(np.mean(table**2))).astype(np.float32)


def _standard_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal float32 samples of ``shape`` by inverse-CDF table lookup (see ``_gaussian_table``)."""
    return np.take(_gaussian_table(), rng.integers(0, 65536, shape, dtype=np.uint16))


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    """Binary dilation of a (H, W) bool mask with a (2r+1) x (2r+1) square."""
    if r <= 0:
        return mask
    out = mask.copy()
    for s in range(1, r + 1):  # rows
        out[s:, :] |= mask[:-s, :]
        out[:-s, :] |= mask[s:, :]
    rows = out.copy()
    for s in range(1, r + 1):  # columns
        out[:, s:] |= rows[:, :-s]
        out[:, :-s] |= rows[:, s:]
    return out


def _stereo_shadow(z: np.ndarray, surface: np.ndarray, fb: float) -> np.ndarray:
    """Pixels of the left (reference) imager that the right imager, at +baseline along x, cannot see.

    A surface point at column x with disparity ``d = fb / z`` projects to column ``u = x - d`` in the second
    imager. Along a row, a point is hidden when some point to its right has ``u' <= u`` (it lies in front
    of it on the second imager's ray). Computed exactly per row with a reversed cumulative minimum.

    Args:
        z: (H, W) depth, metres (any value where ``surface`` is False).
        surface: (H, W) bool, pixels that see a surface (their points can hide others).
        fb: focal_x * baseline, pixel metres.
    Returns:
        (H, W) bool, True where occluded.
    """
    # Pixels without a surface get disparity 0 (a point at infinity, u = x), which hides nothing.
    u = np.divide(np.float32(fb), z, out=np.zeros(z.shape, np.float32), where=surface)
    np.subtract(np.arange(z.shape[1], dtype=np.float32), u, out=u)
    # Minimum of u over the columns strictly to the right of each pixel.
    right_min = np.empty_like(u)
    right_min[:, -1] = np.inf
    np.minimum.accumulate(u[:, :0:-1], axis=1, out=right_min[:, -2::-1])
    return surface & (right_min <= u)


def apply_depth_noise(depth: np.ndarray, focal_x: float, config: DepthNoiseConfig,
                      rng: np.random.Generator) -> np.ndarray:
    """Turns an ideal depth image into a D435i-like measured one.

    Steps, in this order (``rng`` is used in a fixed order, so the result is a function of the inputs and
    the generator state):

    1. Inputs that are not finite or not > 0 have no surface and give 0; surfaces whose ideal depth is
       outside ``[min_depth, max_depth]`` give 0 too (but still cast shadows and make edges).
    2. Stereo shadow (``stereo_shadow``): occluded pixels become holes (computed on every surface, also
       those out of range, which still hide what is behind them).
    3. Edges: an edge lies between two 4-neighbours whose depths differ by more than ``edge_threshold`` or
       of which only one sees a surface. Pixels within ``edge_width_px`` of an edge are dropped with
       probability ``edge_dropout``; of the others a fraction ``flying_pixel_prob`` take a depth drawn
       uniformly between the smallest and largest surface depth in their (2 * edge_width_px + 1)^2 window.
    4. Lateral jitter (``lateral_sigma_px`` > 0): every pixel takes its value from a neighbour offset by a
       rounded Gaussian (x, y) displacement.
    5. Random holes: about ``random_dropout`` of all pixels.
    6. Axial noise, additive in depth with the z^2 law: ``z + noise_sigma(z) * N(0, 1)`` (unbiased; its std
       is :func:`noise_sigma` of the depth before noise). N(0, 1) is drawn by inverse-CDF lookup on 16-bit
       uniform integers (65536 equiprobable quantiles rescaled to unit variance, tails cut at 4.3 sigma),
       about 4x faster than ``Generator.standard_normal``.
    7. Quantisation to a multiple of ``depth_unit`` (when > 0), then the range check: measured depths outside
       ``[min_depth, max_depth]`` become 0.

    With ``config.enabled`` False only step 1 is done.

    Args:
        depth: (H, W) ideal depth, float32 metres (Drake's convention: 0 too close, +inf too far).
        focal_x: horizontal focal length of the image, pixels (> 0).
        config: noise parameters.
        rng: the source of randomness (see :func:`noise_rng`).
    Returns:
        (H, W) float32 measured depth, metres; 0 = no return.
    Raises:
        ValueError: ``depth`` is not 2-D, ``focal_x`` is not a positive finite number, or ``config`` is
            invalid.
    """
    config.validate()
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a (H, W) array, got shape {depth.shape}")
    if not (isinstance(focal_x, int | float | np.floating | np.integer) and math.isfinite(focal_x)
            and focal_x > 0):
        raise ValueError(f"focal_x must be a positive finite number of pixels, got {focal_x!r}")
    z = depth.astype(np.float32, copy=True)
    with np.errstate(invalid="ignore"):
        surface = np.isfinite(z) & (z > 0)
    z[~surface] = 0.0
    if not config.enabled:
        return z
    h, w = z.shape
    fb = float(focal_x) * config.baseline

    # 2. Stereo shadow.
    valid = surface & (z >= config.min_depth) & (z <= config.max_depth)
    if config.stereo_shadow:
        valid &= ~_stereo_shadow(z, surface, fb)

    # 3. Edge holes and flying pixels.
    r = config.edge_width_px
    if r > 0 and (config.edge_dropout > 0 or config.flying_pixel_prob > 0):
        thr = np.float32(config.edge_threshold)
        jump_x = (np.abs(z[:, 1:] - z[:, :-1]) > thr) | (surface[:, 1:] != surface[:, :-1])
        jump_y = (np.abs(z[1:, :] - z[:-1, :]) > thr) | (surface[1:, :] != surface[:-1, :])
        near_edge = np.zeros((h, w), dtype=bool)
        near_edge[:, 1:] |= jump_x
        near_edge[:, :-1] |= jump_x
        near_edge[1:, :] |= jump_y
        near_edge[:-1, :] |= jump_y
        band = _dilate(near_edge, r - 1) & valid
        rows, cols = np.nonzero(band)
        draw = rng.random(rows.size)
        drop = draw < config.edge_dropout
        fly = ~drop & (draw < config.edge_dropout + (1.0 - config.edge_dropout) * config.flying_pixel_prob)
        valid[rows[drop], cols[drop]] = False
        fr, fc = rows[fly], cols[fly]
        if fr.size:
            offsets = np.arange(-r, r + 1)
            wr = np.clip(fr[:, None, None] + offsets[None, :, None], 0, h - 1)
            wc = np.clip(fc[:, None, None] + offsets[None, None, :], 0, w - 1)
            window = z[wr, wc].reshape(fr.size, -1)
            window_surface = surface[wr, wc].reshape(fr.size, -1)
            near = np.where(window_surface, window, np.inf).min(axis=1)
            far = np.where(window_surface, window, -np.inf).max(axis=1)
            t = rng.random(fr.size)
            z[fr, fc] = (near + t * (far - near)).astype(np.float32)

    # 4. Lateral jitter.
    if config.lateral_sigma_px > 0:
        dy = np.rint(_standard_normal(rng, (h, w)) * config.lateral_sigma_px).astype(np.intp)
        dx = np.rint(_standard_normal(rng, (h, w)) * config.lateral_sigma_px).astype(np.intp)
        src_r = np.clip(np.arange(h)[:, None] + dy, 0, h - 1)
        src_c = np.clip(np.arange(w)[None, :] + dx, 0, w - 1)
        z = z[src_r, src_c]
        valid = valid[src_r, src_c]

    # 5. Random holes.
    if config.random_dropout > 0:
        n = rng.binomial(h * w, config.random_dropout)
        valid.reshape(-1)[rng.integers(0, h * w, n)] = False

    # 6. Axial noise, drawn for every pixel (holes included; they are masked below).
    if config.subpixel_rms > 0:
        noise = _standard_normal(rng, (h, w))
        noise *= noise_sigma(z, float(focal_x), config)
        z += noise

    # 7. Quantisation and range.
    if config.depth_unit > 0:
        unit = np.float32(config.depth_unit)
        z /= unit
        np.rint(z, out=z)
        z *= unit
    valid &= (z >= config.min_depth) & (z <= config.max_depth)
    return np.where(valid, z, np.float32(0.0)).astype(np.float32, copy=False)


class DepthNoiseSystem(LeafSystem):
    """Applies :func:`apply_depth_noise` to a rendered depth image (a D435i-like camera model).

    The noise is deterministic for a context: it is drawn from
    :func:`noise_rng` ``(config, context.get_time())``, so the same time gives the same image and different
    times (to the microsecond) give different noise. The output is cached on the input image and the time.

    @system{
      @input_port{depth_image_ideal}
      @output_port{depth_image}
    }

    - ``depth_image_ideal``: ImageDepth32F (width x height), metres, as from Drake's RgbdSensor.
    - ``depth_image``: ImageDepth32F (width x height), metres, 0 = no return.
    """

    def __init__(self, width: int, height: int, focal_x: float, config: DepthNoiseConfig):
        """
        Args:
            width, height: image size, pixels (from the camera config).
            focal_x: horizontal focal length, pixels (from the camera config).
            config: noise parameters.
        """
        super().__init__()
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"width and height must be > 0, got {width} x {height}")
        if not (math.isfinite(focal_x) and focal_x > 0):
            raise ValueError(f"focal_x must be a positive finite number of pixels, got {focal_x!r}")
        self._width = int(width)
        self._height = int(height)
        self._focal_x = float(focal_x)
        self._config = dataclasses.replace(config)  # a validated private copy
        self._depth_ideal_port = self.DeclareAbstractInputPort(
            "depth_image_ideal", AbstractValue.Make(ImageDepth32F(self._width, self._height)))
        self._depth_port = self.DeclareAbstractOutputPort(
            "depth_image",
            lambda: AbstractValue.Make(ImageDepth32F(self._width, self._height)),
            self._CalcDepthImage,
            prerequisites_of_calc={self._depth_ideal_port.ticket(), self.time_ticket()})

    @property
    def config(self) -> DepthNoiseConfig:
        """A copy of the noise parameters."""
        return dataclasses.replace(self._config)

    def _CalcDepthImage(self, context, output):
        ideal = self._depth_ideal_port.Eval(context)
        if ideal.width() != self._width or ideal.height() != self._height:
            raise ValueError(f"DepthNoiseSystem expects a {self._width} x {self._height} depth image, got "
                             f"{ideal.width()} x {ideal.height()}")
        noisy = apply_depth_noise(ideal.data[:, :, 0], self._focal_x, self._config,
                                  noise_rng(self._config, context.get_time()))
        image = output.get_mutable_value()
        image.mutable_data[:, :, 0] = noisy
