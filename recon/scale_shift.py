"""Pseudo-metric depth: shift/scale (and focal length) from depth–normal consistency.

GeoWizard (section 3.3) turns its affine-invariant depth d̂ into s·d̂ + t by
making the normals fitted to s·d̂ + t agree with the predicted normals n̂.
Back-projected points scale uniformly with s, so the fitted normals depend
only on the ratio t/s and on the intrinsics; the absolute scale is a gauge,
fixed separately (per-domain median depth, or a metric hint).

Method (:func:`fit_depth_geometry`):

1. Normalise d̂ to [0, 1] over the mask and search the near-plane ratio
   ρ = t/s of the normalised map (log-spaced in ``ratio_range``) and, when
   the focal length is unknown, the horizontal field of view (in
   ``fov_range_deg``) on a grid, on a map subsampled to ``coarse_size``.
   One plane fit per ρ serves every focal (the fit is K-independent, see
   :func:`recon.normals.depth_planes_torch`).
2. Refine from the best cell on a map subsampled to ``fine_size``: a
   bounded 1-D search over log ρ when the focal is known, Nelder-Mead over
   (log ρ, log f) otherwise. Each evaluation is cheap because the window
   sums of the plane fit are computed once for all ρ
   (:class:`recon.normals.ShiftedPlaneFit`).

The objective is the mean robust (Cauchy) loss of the per-pixel difference
between fitted and predicted normals, measured in spherical coordinates
about the viewing axis (``metric="spherical"``): polar angle θ from the
camera-facing axis and azimuth φ, with Δφ wrapped to (-π, π] and weighted by
sin θ so that it is the local arc length on the sphere; or the plain angle
(``metric="angle"``). Pixels outside the mask or with an invalid fit are
ignored; the robust loss keeps depth edges and sky from dominating.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal, Optional, Union

import numpy as np
import torch
from scipy.optimize import minimize

from recon.camera import Intrinsics
from recon.checks import ShapeError, as_bool_mask, check_same_hw, check_shape
from recon.normals import ShiftedPlaneFit, angular_error_deg, normals_from_depth, planes_to_normals_torch

#: Default median depth (metres) of the masked scene per domain, used as the
#: scale gauge when no metric hint is given: a room seen from inside, a
#: street or landscape, an object photographed at arm's length.
DOMAIN_MEDIAN_DEPTH_M: dict[str, float] = {"indoor": 3.0, "outdoor": 15.0, "object": 1.0}


@dataclass(frozen=True)
class ScaleShiftConfig:
    """Options of :func:`fit_depth_geometry`."""

    metric: Literal["spherical", "angle"] = "spherical"
    """How a normal difference is measured: spherical coordinates or the plain angle."""
    robust_scale_deg: float = 10.0
    """Cauchy loss scale c: loss = c²·log(1 + (e/c)²) for an error e in degrees."""
    fov_range_deg: tuple[float, float] = (20.0, 120.0)
    """Horizontal field of view searched when the intrinsics are unknown."""
    ratio_range: tuple[float, float] = (0.02, 50.0)
    """Near-plane ratio t/s of the [0, 1]-normalised depth searched (far/near depth 51 to 1.02)."""
    window: int = 3
    """Window of the least-squares depth→normal fit. 3 has the least curvature bias
    (t/s errors 0.00–0.07 % against 0.2–0.5 % for 5 on the test scenes); larger
    windows average noise in the depth map."""
    coarse_size: int = 64
    """Long side (pixels) of the map used for the global grid search."""
    fine_size: int = 192
    """Long side (pixels) of the map used for the continuous refinement."""
    grid_ratios: int = 32
    grid_fovs: int = 21
    edge_rel_depth: float = 0.1
    """Refinement ignores windows whose depth range exceeds this fraction of the centre depth."""
    crease_deg: float = 20.0
    """Refinement ignores windows whose predicted normals differ from the centre's by more than this."""


@dataclass(frozen=True)
class GeometryFit:
    """Result of :func:`fit_depth_geometry`.

    Attributes
    ----------
    shift_over_scale : float
        t/s for the input depth map, i.e. depth ∝ depth_in + shift_over_scale.
    scale, shift : float
        depth = scale · depth_in + shift, in metres under the chosen gauge.
    intrinsics : Intrinsics
        Given, or estimated (square pixels, centred principal point).
    focal_estimated : bool
    depth : (H, W) float32
        The aligned z-depth (pseudo-metric); NaN where the input is not finite.
    error_deg : float
        Mean angle (degrees) between normals fitted to ``depth`` and the
        predicted normals, over the masked pixels with a valid fit.
    error_map_deg : (H, W) float32
        Per-pixel angle; NaN outside the mask or where the fit is invalid.
    gauge : str
        How the absolute scale was fixed.
    """

    shift_over_scale: float
    scale: float
    shift: float
    intrinsics: Intrinsics
    focal_estimated: bool
    depth: np.ndarray
    error_deg: float
    error_map_deg: np.ndarray
    gauge: str


def fit_depth_geometry(
    depth: np.ndarray,
    normals: np.ndarray,
    intrinsics: Optional[Intrinsics] = None,
    mask: Optional[np.ndarray] = None,
    *,
    domain: str = "indoor",
    median_depth: Optional[float] = None,
    anchor: Optional[tuple[Union[tuple[int, int], np.ndarray], float]] = None,
    reference_depth: Optional[np.ndarray] = None,
    config: ScaleShiftConfig = ScaleShiftConfig(),
) -> GeometryFit:
    """Recover shift/scale (and focal length) of an affine depth map from its normals.

    Parameters
    ----------
    depth : (H, W) float
        Affine-invariant z-depth, larger = farther (GeoWizard: [0, 1], 0 near).
    normals : (H, W, 3) float
        Predicted normals, canonical (OpenCV frame, facing the camera).
    intrinsics : Intrinsics, optional
        Known camera (from a FOV, focal or EXIF). When None, the focal
        length is estimated with square pixels and a centred principal point.
    mask : (H, W) bool, optional
        Pixels to use (e.g. foreground, no sky).
    domain : {'indoor', 'outdoor', 'object'}
        Picks the default gauge, :data:`DOMAIN_MEDIAN_DEPTH_M`.
    median_depth : float, optional
        Gauge: the median masked depth in metres.
    anchor : ((row, col) or (H, W) bool, float), optional
        Gauge: known depth in metres at a pixel, or the median depth of a region.
    reference_depth : (H, W) float, optional
        Gauge: a metric depth map (e.g. sparse LiDAR, NaN/0 = unknown); the
        scale is the median ratio over its valid masked pixels.
    config : ScaleShiftConfig

    Returns
    -------
    GeometryFit
    """
    depth = np.asarray(depth, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    check_shape(depth, "H W", name="depth")
    check_shape(normals, "H W 3", name="normals")
    check_same_hw(depth, normals, names=("depth", "normals"))
    height, width = depth.shape
    if intrinsics is not None and intrinsics.size != (width, height):
        raise ShapeError(f"intrinsics are {intrinsics.width}x{intrinsics.height} but depth is {width}x{height}")
    if domain not in DOMAIN_MEDIAN_DEPTH_M:
        raise ValueError(f"domain must be one of {', '.join(DOMAIN_MEDIAN_DEPTH_M)}, got {domain!r}")
    if sum(hint is not None for hint in (median_depth, anchor, reference_depth)) > 1:
        raise ValueError("give at most one of median_depth, anchor and reference_depth")
    if config.metric not in ("spherical", "angle"):
        raise ValueError(f"metric must be 'spherical' or 'angle', got {config.metric!r}")

    length = np.linalg.norm(normals, axis=-1)
    usable = as_bool_mask(mask, depth.shape) & np.isfinite(depth) & np.all(np.isfinite(normals), -1) & (length > 0.5)
    if usable.sum() < 100:
        raise ValueError(f"only {int(usable.sum())} usable pixels (finite depth, unit normals, in the mask); need 100")
    lo, hi = float(depth[usable].min()), float(depth[usable].max())
    if not hi > lo:
        raise ValueError("depth is constant over the mask; its shift and scale cannot be recovered")
    unit_depth = (depth - lo) / (hi - lo)  # [0, 1] over the mask
    unit_normals = normals / np.where(length > 0, length, 1.0)[..., None]
    # Unusable pixels never enter a loss; a fixed camera-facing placeholder keeps them finite.
    unit_normals = np.where(usable[..., None], unit_normals, [0.0, 0.0, -1.0])

    ratio, focal = _search(unit_depth, unit_normals, usable, intrinsics, config)
    camera = intrinsics if intrinsics is not None else Intrinsics.from_focal(width, height, focal)

    relative = unit_depth + ratio  # proportional to metric depth
    gain, gauge = _gauge(relative, usable, domain, median_depth, anchor, reference_depth)
    scale = gain / (hi - lo)
    shift = gain * ratio - gain * lo / (hi - lo)
    aligned = scale * depth + shift
    fitted, fit_ok = normals_from_depth(aligned, camera, config.window, mask=usable)
    error_map = np.where(fit_ok, angular_error_deg(fitted, unit_normals), np.nan).astype(np.float32)
    return GeometryFit(
        shift_over_scale=shift / scale,
        scale=scale,
        shift=shift,
        intrinsics=camera,
        focal_estimated=intrinsics is None,
        depth=aligned.astype(np.float32),
        error_deg=float(np.nanmean(error_map)),
        error_map_deg=error_map,
        gauge=gauge,
    )


# --------------------------------------------------------------------------- search


def _search(
    unit_depth: np.ndarray,
    unit_normals: np.ndarray,
    usable: np.ndarray,
    intrinsics: Optional[Intrinsics],
    config: ScaleShiftConfig,
) -> tuple[float, float]:
    """Coarse-to-fine search; returns (ρ of the normalised depth, focal in pixels).

    1. Full grid over (ρ, FOV) at ``coarse_size``, with 3×3 windows.
    2. A 7×7 grid spanning ±3 coarse cells around the best cell at twice
       that resolution, without edge and crease windows (at coarse
       resolution windows straddle so many edges that the minimum is only
       located to a few cells).
    3. Bounded 1-D search (known focal) or Nelder-Mead (unknown) at
       ``fine_size``, again without edges.
    """
    width = unit_depth.shape[1]
    known_focal = intrinsics is not None
    fov_lo, fov_hi = config.fov_range_deg
    ratios = np.geomspace(*config.ratio_range, config.grid_ratios)
    fovs = np.linspace(fov_lo, fov_hi, config.grid_fovs) if not known_focal else np.array([0.0])

    def focals_of(fov: np.ndarray) -> np.ndarray:
        return np.array([intrinsics.fx]) if known_focal else 0.5 * width / np.tan(np.radians(fov) / 2.0)

    def grid(problem: "_Problem", grid_ratios: np.ndarray, grid_fovs: np.ndarray) -> tuple[float, float]:
        with torch.no_grad():
            losses = problem.loss(torch.tensor(grid_ratios), torch.tensor(focals_of(grid_fovs))).numpy()
        i, j = np.unravel_index(np.nanargmin(losses), losses.shape)
        return float(grid_ratios[i]), float(grid_fovs[j])

    def subsampled(long_side: int, window: int = config.window) -> "_Problem":
        options = replace(config, window=window)
        return _Problem.subsampled(unit_depth, unit_normals, usable, intrinsics, options, long_side)

    # At coarse resolution a window spans many pixels, so use the smallest window and
    # drop edge and crease windows (depth edges judged at the neutral ratio 1).
    ratio, fov = grid(subsampled(config.coarse_size, window=3).restricted_to_smooth(1.0), ratios, fovs)
    ratio_step = (ratios[1] / ratios[0]) ** np.linspace(-3, 3, 7)
    local_fovs = fovs if known_focal else np.clip(fov + (fovs[1] - fovs[0]) * np.linspace(-3, 3, 7), fov_lo, fov_hi)
    medium = subsampled(2 * config.coarse_size).restricted_to_smooth(ratio)
    ratio, fov = grid(medium, np.clip(ratio * ratio_step, *config.ratio_range), local_fovs)

    fine = subsampled(config.fine_size).restricted_to_smooth(ratio)
    log_step = math.log(ratios[1] / ratios[0])
    if known_focal:
        return _refine_ratio(fine, ratio, log_step, intrinsics.fx, config), intrinsics.fx
    return _refine_ratio_and_focal(fine, ratio, focals_of(np.array([fov]))[0], log_step,
                                   focals_of(np.array([fov_hi]))[0], focals_of(np.array([fov_lo]))[0])


def _refine_ratio(problem: "_Problem", ratio: float, log_step: float, focal: float,
                  config: ScaleShiftConfig) -> float:
    """Bounded 1-D minimisation of the loss over log ρ within one grid step of ``ratio`` (no gradients)."""
    from scipy.optimize import minimize_scalar

    focal_t = torch.tensor([focal], dtype=torch.float64)

    def objective(log_ratio: float) -> float:
        with torch.no_grad():
            return float(problem.loss(torch.tensor([math.exp(log_ratio)]), focal_t)[0, 0])

    centre = math.log(ratio)
    lo = max(centre - log_step, math.log(config.ratio_range[0]))
    hi = min(centre + log_step, math.log(config.ratio_range[1]))
    result = minimize_scalar(objective, bounds=(lo, hi), method="bounded", options={"xatol": 1e-4})
    return math.exp(result.x)


def _refine_ratio_and_focal(problem: "_Problem", ratio: float, focal: float, log_step: float, focal_lo: float,
                            focal_hi: float) -> tuple[float, float]:
    """Nelder-Mead on (log ρ, log f) from a simplex of one grid step (no gradients).

    Forward evaluations only: about three times cheaper than a loss with its
    gradient, and the simplex does not stall on the odd pixel whose fitted
    plane turns edge-on (a kink that stops gradient line searches early).
    """

    def objective(x: np.ndarray) -> float:
        with torch.no_grad():
            value = problem.loss(torch.tensor([math.exp(x[0])]), torch.tensor([math.exp(x[1])]))[0, 0]
        return float(value)

    x0 = np.array([math.log(ratio), math.log(focal)])
    simplex = np.array([x0, x0 + [log_step, 0.0], x0 + [0.0, log_step]])
    bounds = [(-np.inf, np.inf), (math.log(focal_lo), math.log(focal_hi))]
    result = minimize(objective, x0, method="Nelder-Mead", bounds=bounds,
                      options={"initial_simplex": simplex, "xatol": 5e-4, "fatol": 1e-5, "maxfev": 60})
    return math.exp(result.x[0]), math.exp(result.x[1])


@dataclass
class _Problem:
    """The objective on one subsampled map: depth (h, w), target normals, mask, camera geometry."""

    depth: torch.Tensor  # (h, w) float64, normalised affine depth
    target: torch.Tensor  # (3, h, w) unit normals
    mask: torch.Tensor  # (h, w) bool
    stride: int
    width: int
    height: int
    intrinsics: Optional[Intrinsics]
    config: ScaleShiftConfig
    _fit: Optional[ShiftedPlaneFit] = None

    @classmethod
    def subsampled(cls, depth, normals, usable, intrinsics, config, long_side: int) -> "_Problem":
        """Block means over stride × stride blocks (only blocks whose pixels are all usable count).

        Averaging, rather than keeping every stride-th pixel, uses all the
        predicted normals: their noise averages out over the block (4× less
        at stride 4), which is what limits the t/s accuracy on noisy normals.
        """
        height, width = depth.shape
        stride = max(1, math.ceil(max(height, width) / long_side))
        depth_mean, valid = _block_mean(depth, usable, stride)
        normal_mean, _ = _block_mean(normals, usable, stride)
        normal_mean /= np.maximum(np.linalg.norm(normal_mean, axis=-1, keepdims=True), 1e-12)
        return cls(
            torch.from_numpy(depth_mean),
            torch.from_numpy(np.ascontiguousarray(normal_mean.transpose(2, 0, 1))),
            torch.from_numpy(valid),
            stride,
            width,
            height,
            intrinsics,
            config,
        )

    def restricted_to_smooth(self, ratio: float) -> "_Problem":
        """The same problem without pixels whose window straddles a depth edge or a crease.

        Depth edges: relative depth range over the window above
        ``config.edge_rel_depth`` at the coarse ratio estimate. Creases: a
        predicted normal in the window more than ``config.crease_deg`` from
        the centre's. Both make the window fit meaningless, and fixing the
        set once keeps the refined objective smooth in (ρ, f).
        """
        from scipy.ndimage import maximum_filter, minimum_filter

        size = self.config.window
        depth = self.depth.numpy() + ratio
        masked = self.mask.numpy()
        hi = maximum_filter(np.where(masked, depth, -np.inf), size=size, mode="nearest")
        lo = minimum_filter(np.where(masked, depth, np.inf), size=size, mode="nearest")
        smooth = (hi - lo) <= self.config.edge_rel_depth * depth
        target = self.target.numpy()
        cos_min = np.ones(depth.shape)
        radius = size // 2
        padded = np.pad(target, ((0, 0), (radius, radius), (radius, radius)), mode="edge")
        h, w = depth.shape
        for dv in range(size):
            for du in range(size):
                cos_min = np.minimum(cos_min, (padded[:, dv : dv + h, du : du + w] * target).sum(0))
        smooth &= cos_min >= math.cos(math.radians(self.config.crease_deg))
        return _Problem(
            self.depth, self.target, self.mask & torch.from_numpy(smooth), self.stride, self.width, self.height,
            self.intrinsics, self.config,
        )

    def camera(self, focal: torch.Tensor) -> torch.Tensor:
        """(F, 3, 3) subsampled K for full-resolution focal lengths ``focal`` (F,)."""
        if self.intrinsics is not None:
            cx, cy = self.intrinsics.cx, self.intrinsics.cy
            fy_over_fx = self.intrinsics.fy / self.intrinsics.fx
        else:
            cx, cy, fy_over_fx = (self.width - 1) / 2.0, (self.height - 1) / 2.0, 1.0
        K = torch.zeros(focal.shape[0], 3, 3, dtype=torch.float64)
        # Block (i, j) is centred on original pixel stride·(i, j) + (stride - 1) / 2.
        offset = (self.stride - 1) / 2.0
        K[:, 0, 0] = focal / self.stride
        K[:, 1, 1] = focal * fy_over_fx / self.stride
        K[:, 0, 2] = (cx - offset) / self.stride
        K[:, 1, 2] = (cy - offset) / self.stride
        K[:, 2, 2] = 1.0
        return K

    def planes(self, ratio: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self._fit is None:  # one set of window sums serves every ratio
            self._fit = ShiftedPlaneFit(self.depth, self.config.window, self.mask)
        return self._fit.planes(ratio)

    def loss(self, ratio: torch.Tensor, focal: torch.Tensor) -> torch.Tensor:
        """(R, F) mean robust loss for every pair of ratios (R,) and focal lengths (F,)."""
        planes, valid = self.planes(ratio)
        K = self.camera(focal)
        rows = []
        for f in range(K.shape[0]):
            fitted = planes_to_normals_torch(planes, K[f])
            rows.append(_mean_robust_loss(fitted, self.target, valid, self.config))
        return torch.stack(rows, dim=1)


def _block_mean(values: np.ndarray, valid: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Means of (H, W[, C]) ``values`` over stride × stride blocks, and which blocks are fully valid.

    Trailing rows/columns that do not fill a block are dropped; invalid
    pixels (whose values may be placeholders) do not enter the means.
    """
    h, w = valid.shape[0] // stride, valid.shape[1] // stride
    weights = valid[:h * stride, :w * stride].reshape(h, stride, w, stride).astype(np.float64)
    block = values[:h * stride, :w * stride].reshape(h, stride, w, stride, *values.shape[2:])
    weights_b = weights.reshape(weights.shape + (1,) * (block.ndim - 4))
    count = weights.sum(axis=(1, 3))
    total = (block * weights_b).sum(axis=(1, 3))
    mean = total / np.maximum(count, 1).reshape(count.shape + (1,) * (total.ndim - 2))
    return np.ascontiguousarray(mean), count == stride * stride


def _mean_robust_loss(
    fitted: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, config: ScaleShiftConfig
) -> torch.Tensor:
    """(R,) mean Cauchy loss of the normal difference over valid pixels, in degrees²."""
    # Invalid pixels compare the target with itself: a where() after the error would
    # still back-propagate NaN from atan2(0, 0) at zero-length fitted normals.
    fitted = torch.where(valid[:, None], fitted, target[None])
    err2 = _spherical_error2(fitted, target) if config.metric == "spherical" else _angle_error2(fitted, target)
    c2 = math.radians(config.robust_scale_deg) ** 2
    per_pixel = c2 * torch.log1p(err2 / c2) * math.degrees(1.0) ** 2
    count = valid.sum(dim=(1, 2)).clamp(min=1)
    return torch.where(valid, per_pixel, torch.zeros_like(per_pixel)).sum(dim=(1, 2)) / count


def _spherical_error2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared spherical-coordinate difference (rad²) of (R, 3, h, w) and (3, h, w) normals.

    θ is the polar angle from the camera-facing axis (0, 0, -1), φ the azimuth
    atan2(y, x); Δφ is wrapped to (-π, π] and weighted by sin of the mean θ.
    """
    theta_a, phi_a = _spherical(a)
    theta_b, phi_b = _spherical(b[None])
    d_phi = torch.remainder(phi_a - phi_b + math.pi, 2 * math.pi) - math.pi
    d_theta = theta_a - theta_b
    return d_theta**2 + (torch.sin(0.5 * (theta_a + theta_b)) * d_phi) ** 2


def _spherical(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x, y, z = n.unbind(-3)
    radial = torch.sqrt(x * x + y * y + 1e-24)
    return torch.atan2(radial, -z), torch.atan2(y, x)


def _angle_error2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared angle (rad²) between (R, 3, h, w) and (3, h, w) normals, via the stable atan2 form."""
    b = b[None]
    cross = torch.linalg.cross(a, b.expand_as(a), dim=-3)
    sin = torch.sqrt((cross * cross).sum(-3) + 1e-24)
    return torch.atan2(sin, (a * b).sum(-3)) ** 2


# --------------------------------------------------------------------------- gauge


def _gauge(
    relative: np.ndarray,
    usable: np.ndarray,
    domain: str,
    median_depth: Optional[float],
    anchor,
    reference_depth: Optional[np.ndarray],
) -> tuple[float, str]:
    """Factor k such that k·relative is metric depth, and a description of the rule used."""
    if reference_depth is not None:
        reference_depth = np.asarray(reference_depth, dtype=np.float64)
        check_same_hw(relative, reference_depth, names=("depth", "reference_depth"))
        known = usable & np.isfinite(reference_depth) & (reference_depth > 0)
        if not known.any():
            raise ValueError("reference_depth has no valid pixel inside the mask")
        return float(np.median(reference_depth[known] / relative[known])), "median ratio to reference_depth"
    if anchor is not None:
        where, value = anchor
        if not value > 0:
            raise ValueError(f"anchor depth must be positive, got {value}")
        if isinstance(where, np.ndarray):
            region = as_bool_mask(where, relative.shape, name="anchor region") & np.isfinite(relative)
            if not region.any():
                raise ValueError("anchor region is empty")
            return value / float(np.median(relative[region])), f"median depth {value:g} m in the anchor region"
        row, col = where
        if not (0 <= row < relative.shape[0] and 0 <= col < relative.shape[1]) or not np.isfinite(relative[row, col]):
            raise ValueError(f"anchor pixel (row {row}, col {col}) is outside the image or has no depth")
        return value / float(relative[row, col]), f"depth {value:g} m at pixel (row {row}, col {col})"
    target = median_depth if median_depth is not None else DOMAIN_MEDIAN_DEPTH_M[domain]
    if not target > 0:
        raise ValueError(f"median_depth must be positive, got {target}")
    source = "given" if median_depth is not None else f"{domain} default"
    return target / float(np.median(relative[usable])), f"median depth {target:g} m ({source})"
