"""The Flexible Guidance Module: where to look for grasps. One interface, six kinds of request.

`select_centres(request, depth, intrinsics, ...)` returns `Centres`: region centres in the camera frame with the
pixels they came from. Scene-level requests: `Uniform` (a pixel grid, no learning), `Heatmap` (peaks of a
learned grasp heatmap) and `Graspness` (points of high learned graspness). Target-oriented requests: `Click`,
`Box`, `Mask`; their `Centres.target_mask` tells the detector which pixels belong to the target, so that it can
keep only grasps on it.

Pixels are (u, v) = (column, row), integer pixel centres, as in `flexlog.geometry`. Depth is float32 metres with
0 / NaN / inf meaning no return. Where a chosen pixel has no depth, the median of the valid depth in its 3x3, then
5x5 neighbourhood is used (back-projected at the pixel itself); a pixel without any is skipped.

Modes:
- Uniform(grid_px): pixels u = grid_px // 2 + i * grid_px, v = grid_px // 2 + j * grid_px (the centres of a grid
  of grid_px cells), row-major; with `max_centres`, a seeded random subset of that many, still row-major.
- Heatmap(k, cell_px): the model's heatmap is blurred (Gaussian, sigma 2 px), split into cell_px x cell_px cells;
  each cell's arg-max is a candidate ranked by its value; candidates closer than 8 px to a better accepted one are
  suppressed (the angle test of HGGD's suppression does not apply: our heatmap has no angle); the best k
  (or max_centres) with depth are kept, best first. With an `allowed` mask, only allowed pixels with depth
  compete.
- Graspness(k, threshold): the model's (H, W) graspness (GSNet's point-wise graspability, learned from the labels;
  `flexlog.data.regional.label_graspness`); among the pixels with depth (and allowed) whose graspness reaches
  threshold (evenly thinned to GRASPNESS_POOL), k (or max_centres) back-projected points by farthest point
  sampling in 3-D, starting at the most graspable one: spread over every graspable surface, not only its peaks.
- Click(pixels, radius_px, per_click, colour_step): for each click, the target is the disc of radius_px around it
  intersected with the segment under it: pixels inside the disc connected (4-neighbours) to the click through steps
  in depth below max(5 mm, 1 % of the click's depth) and, with an RGB image, steps in colour below colour_step
  (CIELAB a* and b*, each; None: depth only), leaving out the support plane (the dominant plane of the depth image,
  the table: pixels within 6 mm of it) unless the click lies on it (a click on the table, or on a large flat face
  that is the dominant plane, keeps it). A flood fill inside the disc, so it stops at object boundaries with a
  depth jump or a change of colour, and does not run down a rounded side and over the table into a neighbour. The
  first centre of a click is the click itself when it has depth (else the nearest valid pixel of the disc, which
  then stands for the click and seeds the segment); the other per_click - 1 are drawn (seeded) from the segment
  and spread by a farthest-point pass in pixel space. Clicks are interleaved (first centres of all clicks, then
  second ones, ...), so `max_centres` trims every click evenly.
- Box(box) (u0, v0, u1, v1), half-open: u0 <= u < u1, v0 <= v < v1; clipped to the image. Mask(mask) (H, W).
  Both sample a pixel grid over the target pixels with valid depth, with the smallest step that yields at most
  max_centres (default 48) centres, row-major.

Bad requests raise `GuidanceError` (a ValueError) naming what is wrong; a target without valid depth gives an
empty `Centres` whose `reason` says so; an image without any valid depth raises `geometry.DepthError`.
Everything is deterministic for a given seed (only Uniform with max_centres and Click draw random numbers).
"""

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from flexlog import compiled
from flexlog.geometry import DepthError, Intrinsics, backproject, check_depth, valid_depth_mask
from flexlog.pointops import fit_support_plane

DEFAULT_TARGET_CENTRES = 48  # centres for box / mask guidance when max_centres is not given
HEATMAP_BLUR_SIGMA_PX = 2.0
HEATMAP_SUPPRESS_PX = 8.0
CLICK_DEPTH_STEP_MIN = 0.005  # m: largest depth step between neighbouring pixels of one click segment ...
CLICK_DEPTH_STEP_REL = 0.01  # ... or this fraction of the click's depth, whichever is larger
CLICK_POOL = 256  # segment pixels drawn per click before the pixel-space farthest-point pass
# A click segment leaves out pixels this close to the support plane (m), the detector's RANSAC inlier distance: a
# depth flood fill otherwise runs down a rounded object's side onto the table and over it into a neighbour. The
# plane is fitted to every CLICK_PLANE_STRIDE-th pixel in both directions.
CLICK_PLANE_MARGIN = 0.006
CLICK_PLANE_STRIDE = 4


class GuidanceError(ValueError):
    """A guidance request is malformed or does not fit the image."""


def _positive_int(value, name: str) -> int:
    try:
        ok = not isinstance(value, bool | str) and int(value) == value and int(value) >= 1
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise GuidanceError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class Uniform:
    """Scene-level guidance without learning: a pixel grid of step grid_px."""

    grid_px: int = 12

    def __post_init__(self):
        object.__setattr__(self, "grid_px", _positive_int(self.grid_px, "Uniform.grid_px"))


@dataclass(frozen=True)
class Heatmap:
    """Scene-level learned guidance: the top-k peaks of a grasp heatmap, one per cell of cell_px pixels."""

    k: int = 48
    cell_px: int = 8

    def __post_init__(self):
        object.__setattr__(self, "k", _positive_int(self.k, "Heatmap.k"))
        object.__setattr__(self, "cell_px", _positive_int(self.cell_px, "Heatmap.cell_px"))


@dataclass(frozen=True)
class Graspness:
    """Scene-level learned guidance (GSNet's point-wise graspness, Wang et al. 2021): the points whose predicted
    graspness reaches `threshold`, k of them spread by farthest point sampling."""

    k: int = 48
    threshold: float = 0.1

    def __post_init__(self):
        object.__setattr__(self, "k", _positive_int(self.k, "Graspness.k"))
        t = self.threshold
        if isinstance(t, bool) or not isinstance(t, int | float) or not 0.0 <= t < 1.0:
            raise GuidanceError(f"Graspness.threshold must be a number in [0, 1), got {t!r}")
        object.__setattr__(self, "threshold", float(t))


@dataclass(frozen=True)
class Click:
    """Target-oriented guidance: pixels (u, v) clicked on the target; per_click centres within radius_px of each."""

    pixels: tuple[tuple[int, int], ...]
    # Many centres spread over 40 px: flat objects whose few grasps near the click all touch the table or a
    # neighbour still get one further out (docs/decisions.md, "Click guidance").
    radius_px: int = 40
    per_click: int = 48
    # CIELAB a* / b* step between neighbours that ends the segment, when an RGB image comes with the depth (None:
    # depth only). Chroma, not lightness: shading changes lightness across one object. Depth alone lets the
    # segment run into a touching neighbour (docs/decisions.md, "A click's segment stops at colour edges").
    colour_step: float | None = 8.0

    def __post_init__(self):
        try:
            pixels = tuple((u, v) for u, v in np.asarray(self.pixels, dtype=np.float64).reshape(-1, 2))
        except (TypeError, ValueError) as e:
            raise GuidanceError(f"Click.pixels must be (u, v) pairs, got {self.pixels!r}") from e
        if not pixels:
            raise GuidanceError("Click.pixels is empty: give at least one (u, v) pixel")
        if not all(np.isfinite(u) and np.isfinite(v) for u, v in pixels):
            raise GuidanceError(f"Click.pixels must be finite, got {self.pixels!r}")
        object.__setattr__(self, "pixels", tuple((int(round(u)), int(round(v))) for u, v in pixels))
        object.__setattr__(self, "radius_px", _positive_int(self.radius_px, "Click.radius_px"))
        object.__setattr__(self, "per_click", _positive_int(self.per_click, "Click.per_click"))
        if self.colour_step is not None:
            try:
                ok = not isinstance(self.colour_step, bool | str) and float(self.colour_step) > 0 \
                    and np.isfinite(float(self.colour_step))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise GuidanceError(f"Click.colour_step must be a number > 0 or None, got {self.colour_step!r}")
            object.__setattr__(self, "colour_step", float(self.colour_step))


@dataclass(frozen=True)
class Box:
    """Target-oriented guidance: a bounding box (u0, v0, u1, v1) of pixels u0 <= u < u1, v0 <= v < v1."""

    box: tuple[int, int, int, int]

    def __post_init__(self):
        try:
            values = [float(x) for x in self.box]
        except (TypeError, ValueError) as e:
            raise GuidanceError(f"Box.box must be four integers (u0, v0, u1, v1), got {self.box!r}") from e
        if len(values) != 4 or not all(np.isfinite(values)) or any(int(x) != x for x in values):
            raise GuidanceError(f"Box.box must be four integers (u0, v0, u1, v1), got {self.box!r}")
        u0, v0, u1, v1 = (int(x) for x in values)
        if u1 <= u0 or v1 <= v0:
            raise GuidanceError(f"Box.box {(u0, v0, u1, v1)} is inverted or empty: need u0 < u1 and v0 < v1")
        object.__setattr__(self, "box", (u0, v0, u1, v1))


@dataclass(frozen=True, eq=False)
class Mask:
    """Target-oriented guidance: an (H, W) segmentation mask of the target (nonzero = target)."""

    mask: np.ndarray

    def __post_init__(self):
        mask = np.asarray(self.mask)
        if mask.ndim != 2:
            raise GuidanceError(f"Mask.mask must be an (H, W) image, got shape {mask.shape}")
        if mask.dtype != bool:
            if not (np.issubdtype(mask.dtype, np.integer) or np.issubdtype(mask.dtype, np.floating)):
                raise GuidanceError(f"Mask.mask must be a bool (or 0/1) array, got dtype {mask.dtype}")
            if not np.all(np.isfinite(mask)):
                raise GuidanceError("Mask.mask holds NaN or inf: a mask is bool, or numbers whose nonzero pixels "
                                    "are the target")
            mask = mask != 0
        mask = mask.copy()
        mask.flags.writeable = False
        object.__setattr__(self, "mask", mask)

    def __repr__(self) -> str:  # the pixel count and bounding box, not the image
        v, u = np.nonzero(self.mask)
        box = f", box=({u.min()}, {v.min()}, {u.max() + 1}, {v.max() + 1})" if len(u) else ""
        return f"Mask({len(u)} px of {self.mask.shape[1]}x{self.mask.shape[0]}{box})"


GuidanceRequest = Uniform | Heatmap | Graspness | Click | Box | Mask


@dataclass
class Centres:
    """K region centres. points_C: (K, 3) float32, camera frame, metres; pixels: (K, 2) int64 (u, v) they came
    from; target_mask: (H, W) bool pixels of the target (box / mask / click guidance) or None; heatmap: (H, W)
    float32 predicted heatmap (heatmap guidance) or None; reason: "" when K > 0, else why there is none."""

    points_C: np.ndarray
    pixels: np.ndarray
    target_mask: np.ndarray | None = None
    heatmap: np.ndarray | None = None
    reason: str = ""

    def __len__(self) -> int:
        return len(self.points_C)

    @staticmethod
    def empty(reason: str, target_mask: np.ndarray | None = None, heatmap: np.ndarray | None = None) -> "Centres":
        return Centres(np.zeros((0, 3), np.float32), np.zeros((0, 2), np.int64), target_mask, heatmap, reason)


HeatmapModel = Callable[..., np.ndarray]  # (depth, intrinsics[, rgb=...]) -> (H, W) heatmap, or a HeatmapNet


# The requests that choose their centres among `select_centres`' allowed pixels (Uniform and Click ignore them).
MASKABLE = (Heatmap, Graspness, Box, Mask)
# The target-oriented requests: they name one object, and grasps are kept on it only.
TARGETED = (Click, Box, Mask)


def select_centres(request: GuidanceRequest, depth: np.ndarray, intrinsics: Intrinsics, heatmap_model=None,
                   max_centres: int | None = None, seed: int = 0, *, rgb: np.ndarray | None = None,
                   allowed: np.ndarray | None = None, plane=None, graspness_model=None) -> Centres:
    """Region centres for a guidance request (see the module docstring for each mode).

    depth: (H, W) float32 metres; heatmap_model: for Heatmap requests, a `heatmap_net.HeatmapNet` or any callable
    `(depth, intrinsics) -> (H, W)` array (called with `rgb=` too when rgb is given); max_centres: at most this
    many centres (None: the request decides); seed: for the modes that draw random numbers; rgb: optional
    (H, W, 3) uint8 image for an RGB-D heatmap network; allowed: optional (H, W) bool, the pixels a centre may
    come from (the detector passes those whose point lies inside its workspace). Heatmap peaks and Box / Mask
    samples are chosen among them, so that their budget of centres is not spent elsewhere (on objects already in
    the drop bin, say); Uniform and Click ignore it. plane: the support plane as (unit normal, point) in the camera
    frame, when the caller has fitted it already (the detector does, for its collision filter); a Click then uses
    it instead of fitting its own, and None means the Click fits one (`pointops.fit_support_plane`).
    graspness_model: for Graspness requests, as heatmap_model (a HeatmapNet trained on graspness, or a callable
    returning an (H, W) graspness in [0, 1]).
    """
    depth = check_depth(depth, intrinsics)
    valid = valid_depth_mask(depth)
    if not valid.any():
        raise DepthError("depth image has no valid pixel (all 0, NaN or inf)")
    if max_centres is not None:
        max_centres = _positive_int(max_centres, "max_centres")
    if allowed is not None:
        allowed = np.asarray(allowed)
        if allowed.shape != intrinsics.shape or allowed.dtype != bool:
            raise GuidanceError(f"allowed must be a bool array of the image's shape {intrinsics.shape}, got "
                                f"{allowed.dtype} {allowed.shape}")
    # Heatmap, Box and Mask choose among `usable` pixels (valid and allowed); Uniform and Click see all valid ones.
    usable = valid if allowed is None else valid & allowed
    if isinstance(request, Uniform):
        return _uniform(request, depth, valid, intrinsics, max_centres, seed)
    if isinstance(request, Heatmap):
        return _heatmap(request, depth, usable, intrinsics, heatmap_model, max_centres, rgb, allowed is not None)
    if isinstance(request, Graspness):
        return _graspness(request, depth, usable, intrinsics, graspness_model, max_centres, rgb)
    if isinstance(request, Click):
        return _click(request, depth, valid, intrinsics, max_centres, seed, rgb, _checked_plane(plane))
    if isinstance(request, Box):
        W, H = intrinsics.width, intrinsics.height
        u0, v0, u1, v1 = request.box
        cu0, cv0, cu1, cv1 = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
        if cu1 <= cu0 or cv1 <= cv0:
            raise GuidanceError(f"box {request.box} lies outside the {W} x {H} image")
        target = np.zeros((H, W), dtype=bool)
        target[cv0:cv1, cu0:cu1] = True
        return _in_target(target, depth, usable, intrinsics, max_centres, f"box {request.box} covers no valid depth"
                          + ("" if allowed is None else " among the allowed pixels"))
    if isinstance(request, Mask):
        if request.mask.shape != intrinsics.shape:
            raise GuidanceError(f"mask has shape {request.mask.shape} but the image is {intrinsics.height} x "
                                f"{intrinsics.width} (H x W): expected ({intrinsics.height}, {intrinsics.width})")
        if not request.mask.any():
            return Centres.empty("mask is empty", target_mask=request.mask.copy())
        return _in_target(request.mask.copy(), depth, usable, intrinsics, max_centres, "mask covers no valid depth"
                          + ("" if allowed is None else " among the allowed pixels"))
    raise GuidanceError(f"unknown guidance request {type(request).__name__}: expected one of Uniform, Heatmap, "
                        f"Graspness, Click, Box, Mask")


# ----------------------------------------------------------------------------------------------------------------


def _depth_at(depth: np.ndarray, valid: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Depth (float64) at pixels (u, v); the median valid depth of the 3x3, then 5x5 neighbourhood where the pixel
    has none; NaN where neither has any."""
    H, W = depth.shape
    z = np.where(valid[v, u], depth[v, u], np.nan).astype(np.float64)
    for r in (1, 2):
        missing = np.nonzero(np.isnan(z))[0]
        if len(missing) == 0:
            break
        d = np.arange(-r, r + 1)
        uu = u[missing, None, None] + d[None, None, :]
        vv = v[missing, None, None] + d[None, :, None]
        inside = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
        uc, vc = np.clip(uu, 0, W - 1), np.clip(vv, 0, H - 1)
        patch = np.where(inside & valid[vc, uc], depth[vc, uc], np.nan).reshape(len(missing), -1)
        has = np.isfinite(patch).any(axis=1)
        if has.any():
            z[missing[has]] = np.nanmedian(patch[has], axis=1)
    return z


def _centres_at(u: np.ndarray, v: np.ndarray, depth, valid, intrinsics: Intrinsics, **kwargs) -> Centres:
    """Centres at the pixels (u, v) that have (neighbourhood) depth, in the given order."""
    u, v = np.asarray(u, np.int64), np.asarray(v, np.int64)
    z = _depth_at(depth, valid, u, v)
    ok = np.isfinite(z)
    u, v, z = u[ok], v[ok], z[ok]
    points = backproject(u, v, z, intrinsics).astype(np.float32).reshape(-1, 3)
    return Centres(points, np.column_stack([u, v]).astype(np.int64).reshape(-1, 2), **kwargs)


def _uniform(request: Uniform, depth, valid, intrinsics: Intrinsics, max_centres, seed) -> Centres:
    g = request.grid_px
    us = np.arange(g // 2, intrinsics.width, g)
    vs = np.arange(g // 2, intrinsics.height, g)
    vv, uu = np.meshgrid(vs, us, indexing="ij")
    centres = _centres_at(uu.ravel(), vv.ravel(), depth, valid, intrinsics)
    if max_centres is not None and len(centres) > max_centres:
        pick = np.sort(np.random.default_rng(seed).choice(len(centres), max_centres, replace=False))
        centres = Centres(centres.points_C[pick], centres.pixels[pick])
    if len(centres) == 0:
        centres.reason = f"no pixel of the {g} px grid has valid depth nearby"
    return centres


def _run_heatmap_model(model, depth, intrinsics: Intrinsics, rgb) -> np.ndarray:
    from flexlog.heatmap_net import HeatmapNet, predict_heatmap  # torch only when heatmap guidance is used

    if isinstance(model, HeatmapNet):
        heatmap = predict_heatmap(model, depth, intrinsics, rgb=rgb)
    elif callable(model):
        heatmap = model(depth, intrinsics) if rgb is None else model(depth, intrinsics, rgb=rgb)
    else:
        raise GuidanceError(f"heatmap_model must be a HeatmapNet or a callable (depth, intrinsics) -> (H, W), got "
                            f"{type(model).__name__}")
    heatmap = np.asarray(heatmap, dtype=np.float32)
    if heatmap.shape != intrinsics.shape:
        raise GuidanceError(f"heatmap_model returned shape {heatmap.shape}, expected {intrinsics.shape}")
    if not np.all(np.isfinite(heatmap)):
        raise GuidanceError("heatmap_model returned non-finite values")
    return heatmap


def _heatmap(request: Heatmap, depth, valid, intrinsics: Intrinsics, model, max_centres, rgb,
             restricted: bool) -> Centres:
    """restricted: peaks only at `valid` pixels (valid already holds the caller's allowed mask); otherwise a peak
    without depth takes its neighbourhood's."""
    if model is None:
        raise GuidanceError("Heatmap guidance needs a heatmap_model (a HeatmapNet or a callable returning an (H, W) "
                            "heatmap); got None")
    heatmap = _run_heatmap_model(model, depth, intrinsics, rgb)
    k = request.k if max_centres is None else min(request.k, max_centres)
    blurred = cv2.GaussianBlur(heatmap, (0, 0), HEATMAP_BLUR_SIGMA_PX, borderType=cv2.BORDER_REPLICATE)
    c = request.cell_px
    H, W = heatmap.shape
    Hc, Wc = -(-H // c), -(-W // c)
    if compiled.enabled():  # one pass (the plain path below copies the image twice)
        arg, best = (a.ravel() for a in compiled.cell_argmax(blurred, valid if restricted else None, c))
    else:
        if restricted:
            blurred[~valid] = -np.inf
        padded = np.full((Hc * c, Wc * c), -np.inf, dtype=np.float32)
        padded[:H, :W] = blurred
        cells = padded.reshape(Hc, c, Wc, c).transpose(0, 2, 1, 3).reshape(Hc * Wc, c * c)
        arg = cells.argmax(axis=1)
        best = cells[np.arange(len(cells)), arg]
    order = np.argsort(-best, kind="stable")
    order = order[np.isfinite(best[order])]  # cells without an allowed pixel
    cell_v, cell_u = np.divmod(order, Wc)
    u = cell_u * c + arg[order] % c
    v = cell_v * c + arg[order] // c
    z = _depth_at(depth, valid, u, v)
    has = np.isfinite(z)
    u, v, z = u[has], v[has], z[has]
    accepted: list[int] = []
    min_d2 = HEATMAP_SUPPRESS_PX**2
    for i in range(len(u)):
        if accepted:
            a = np.asarray(accepted)
            if np.min((u[a] - u[i]) ** 2 + (v[a] - v[i]) ** 2) < min_d2:
                continue
        accepted.append(i)
        if len(accepted) == k:
            break
    a = np.asarray(accepted, dtype=np.int64)
    if len(a) == 0:
        reason = "no allowed pixel has depth" if restricted else "no heatmap peak has valid depth nearby"
        return Centres.empty(reason, heatmap=heatmap)
    points = backproject(u[a], v[a], z[a], intrinsics).astype(np.float32)
    return Centres(points, np.column_stack([u[a], v[a]]).astype(np.int64), heatmap=heatmap)


GRASPNESS_POOL = 16384  # graspable pixels the farthest point sampling starts from (evenly thinned beyond this)


def _graspness(request: Graspness, depth, usable, intrinsics: Intrinsics, model, max_centres, rgb) -> Centres:
    """Farthest point sampling (3-D, camera frame) over the usable pixels whose graspness reaches the threshold,
    starting at the most graspable one."""
    from flexlog.pointops import farthest_point_sample

    if model is None:
        raise GuidanceError("Graspness guidance needs a graspness_model (a HeatmapNet trained on graspness, or a "
                            "callable returning an (H, W) graspness); got None")
    graspness = _run_heatmap_model(model, depth, intrinsics, rgb)
    k = request.k if max_centres is None else min(request.k, max_centres)
    v, u = np.nonzero(usable & (graspness >= request.threshold))
    if len(u) == 0:
        return Centres.empty(f"no point's graspness reaches {request.threshold:g}", heatmap=graspness)
    if len(u) > GRASPNESS_POOL:
        pick = np.linspace(0, len(u) - 1, GRASPNESS_POOL).round().astype(np.int64)
        u, v = u[pick], v[pick]
    points = backproject(u, v, depth[v, u].astype(np.float64), intrinsics).astype(np.float32)
    start = int(np.argmax(graspness[v, u]))
    order = farthest_point_sample(_tensor(points[None]), min(k, len(u)), _tensor(np.array([start])),
                                  _tensor(np.array([len(u)]))).numpy()[0]
    return Centres(points[order], np.column_stack([u[order], v[order]]).astype(np.int64), heatmap=graspness)


def _tensor(a: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(a))


def _support_plane(depth, valid, intrinsics: Intrinsics, seed: int):
    """(unit normal, point) of the support plane in the camera frame (`pointops.fit_support_plane`, seeded, on every
    CLICK_PLANE_STRIDE-th pixel each way), or None when the image has no dominant plane."""
    s = CLICK_PLANE_STRIDE
    vs, us = np.nonzero(valid[::s, ::s])
    vs, us = vs * s, us * s
    points = backproject(us, vs, depth[vs, us].astype(np.float64), intrinsics)
    return fit_support_plane(points, CLICK_PLANE_MARGIN, rng=np.random.default_rng(seed))


def _click_segment(depth, valid, u: int, v: int, r: int, intrinsics: Intrinsics | None = None, plane=None,
                   rgb: np.ndarray | None = None, colour_step: float | None = None):
    """(target window mask, window origin (u0, v0), seed (u, v)) for one click, or None without valid depth.

    plane: `_support_plane`'s (normal, point) or None (then intrinsics may be None); rgb: (H, W, 3) uint8
    (checked) or None."""
    H, W = depth.shape
    u0, v0, u1, v1 = max(u - r, 0), max(v - r, 0), min(u + r + 1, W), min(v + r + 1, H)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    disc = (uu - u) ** 2 + (vv - v) ** 2 <= r * r
    usable = disc & valid[v0:v1, u0:u1]
    if not usable.any():
        return None
    if usable[v - v0, u - u0]:
        su, sv = u, v
    else:
        d2 = np.where(usable, (uu - u) ** 2 + (vv - v) ** 2, np.iinfo(np.int64).max)
        i = int(np.argmin(d2))
        sv, su = int(vv.flat[i]), int(uu.flat[i])
    if plane is not None:
        normal, point = plane
        p = backproject(uu, vv, depth[v0:v1, u0:u1].astype(np.float64), intrinsics)
        with np.errstate(invalid="ignore"):  # no-return pixels: never on the plane, and not usable anyway
            on_plane = np.abs((p - point) @ normal) < CLICK_PLANE_MARGIN
        if not on_plane[sv - v0, su - u0]:  # a click on the plane itself (the table, a large flat face) keeps it
            usable &= ~on_plane
    step = max(CLICK_DEPTH_STEP_MIN, CLICK_DEPTH_STEP_REL * float(depth[sv, su]))
    # Depth in units of the step (a neighbour joins within 1), unusable pixels far below anything reachable.
    window = np.where(usable, depth[v0:v1, u0:u1] / np.float32(step), np.float32(-1e6)).astype(np.float32)
    tolerance: float | tuple = 1.0
    if rgb is not None and colour_step is not None:
        # 8-bit CIELAB: a* and b* offset by 128, unscaled.
        chroma = cv2.cvtColor(np.ascontiguousarray(rgb[v0:v1, u0:u1]), cv2.COLOR_RGB2LAB)[:, :, 1:]
        window = np.dstack([window, chroma.astype(np.float32) / np.float32(colour_step)]).astype(np.float32)
        tolerance = (1.0, 1.0, 1.0)
    fill = np.zeros((window.shape[0] + 2, window.shape[1] + 2), dtype=np.uint8)
    cv2.floodFill(window, fill, (su - u0, sv - v0), 0.0, tolerance, tolerance,
                  4 | cv2.FLOODFILL_MASK_ONLY | (1 << 8))
    segment = fill[1:-1, 1:-1].astype(bool) & usable
    return segment, (u0, v0), (su, sv)


def _checked_plane(plane):
    """`plane` as (unit normal, point) float64 arrays, or None; GuidanceError when it is neither."""
    if plane is None:
        return None
    try:
        normal, point = (np.asarray(a, dtype=np.float64) for a in plane)
    except (TypeError, ValueError) as e:
        raise GuidanceError(f"plane must be a (normal, point) pair of 3-vectors, got {plane!r}") from e
    if normal.shape != (3,) or point.shape != (3,) or not (np.all(np.isfinite(normal)) and np.all(np.isfinite(point))):
        raise GuidanceError(f"plane must be a (normal, point) pair of finite 3-vectors, got {plane!r}")
    length = np.linalg.norm(normal)
    if not abs(length - 1.0) < 1e-6:
        raise GuidanceError(f"plane's normal must be a unit vector, got length {length:.6g}")
    return normal, point


def _click(request: Click, depth, valid, intrinsics: Intrinsics, max_centres, seed, rgb=None,
           plane=None) -> Centres:
    W, H = intrinsics.width, intrinsics.height
    for u, v in request.pixels:
        if not (0 <= u < W and 0 <= v < H):
            raise GuidanceError(f"click pixel (u={u}, v={v}) is outside the {W} x {H} image (need 0 <= u < {W}, "
                                f"0 <= v < {H})")
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (H, W, 3) or rgb.dtype != np.uint8:
            raise GuidanceError(f"rgb must be a uint8 array of the image's shape ({H}, {W}, 3), got {rgb.dtype} "
                                f"{rgb.shape}")
    if plane is None:
        plane = _support_plane(depth, valid, intrinsics, seed)
    rng = np.random.default_rng(seed)
    target = np.zeros((H, W), dtype=bool)
    per_click: list[np.ndarray] = []  # (n, 2) (u, v) per click, in rank order
    for u, v in request.pixels:
        found = _click_segment(depth, valid, u, v, request.radius_px, intrinsics, plane, rgb,
                               request.colour_step)
        if found is None:
            continue
        segment, (u0, v0), (su, sv) = found
        target[v0:v0 + segment.shape[0], u0:u0 + segment.shape[1]] |= segment
        sv_all, su_all = np.nonzero(segment)
        pix = np.column_stack([su_all + u0, sv_all + v0])
        others = pix[(pix[:, 0] != su) | (pix[:, 1] != sv)]
        pool = others[rng.choice(len(others), min(len(others), CLICK_POOL), replace=False)] if len(others) else others
        chosen = [np.array([su, sv])]
        if len(pool) and request.per_click > 1:
            d = np.sum((pool - chosen[0]) ** 2, axis=1).astype(np.float64)
            for _ in range(min(request.per_click - 1, len(pool))):
                i = int(np.argmax(d))
                chosen.append(pool[i])
                d = np.minimum(d, np.sum((pool - pool[i]) ** 2, axis=1))
                d[i] = -1.0
        per_click.append(np.array(chosen, dtype=np.int64))
    if not per_click:
        return Centres.empty(f"no valid depth within {request.radius_px} px of the clicks {list(request.pixels)}",
                             target_mask=target)
    rank_major = [c[r] for r in range(max(len(c) for c in per_click)) for c in per_click if r < len(c)]
    pix = np.array(rank_major, dtype=np.int64)
    if max_centres is not None:
        pix = pix[:max_centres]
    z = depth[pix[:, 1], pix[:, 0]].astype(np.float64)
    points = backproject(pix[:, 0], pix[:, 1], z, intrinsics).astype(np.float32)
    return Centres(points, pix, target_mask=target)


def _in_target(target: np.ndarray, depth, valid, intrinsics: Intrinsics, max_centres, empty_reason: str) -> Centres:
    """Grid sampling over the target's pixels with valid depth: the smallest step giving <= cap centres."""
    cap = max_centres if max_centres is not None else DEFAULT_TARGET_CENTRES
    usable = target & valid
    vs, us = np.nonzero(usable)
    n = len(us)
    if n == 0:
        return Centres.empty(empty_reason, target_mask=target)
    umin, umax, vmin, vmax = us.min(), us.max(), vs.min(), vs.max()
    step = max(1, int(np.sqrt(n / cap)))
    while True:
        gu = np.arange(umin + ((umax - umin) % step) // 2, umax + 1, step)
        gv = np.arange(vmin + ((vmax - vmin) % step) // 2, vmax + 1, step)
        vv, uu = np.meshgrid(gv, gu, indexing="ij")
        hit = usable[vv, uu]
        if hit.sum() <= cap:
            break
        step += 1
    u, v = uu[hit], vv[hit]
    if len(u) == 0:  # a sparse target between the grid lines: evenly spaced target pixels instead
        pick = np.unique(np.linspace(0, n - 1, min(n, cap)).round().astype(np.int64))
        u, v = us[pick], vs[pick]
    z = depth[v, u].astype(np.float64)
    points = backproject(u, v, z, intrinsics).astype(np.float32)
    return Centres(points, np.column_stack([u, v]).astype(np.int64), target_mask=target)
