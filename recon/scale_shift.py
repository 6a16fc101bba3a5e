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
2. Refine from the best cell by Newton steps on (log ρ, log f) (only
   log ρ when the focal is known): first on a map subsampled to
   ``fine_size``, then at full resolution (up to ``refine_size``). The
   last stage matters: on a subsampled map a window spans several pixels,
   and on curved surfaces seen near grazing that biases the fitted
   normals enough to move t/s by 1–15 % when the focal is free (a close
   object at 75°: 1.3 % at 192 px, 0.4 % at 384 px, 0.12 % at 768 px).
   A compiled kernel (:mod:`recon._scale_shift_kernels`) evaluates the
   loss with its Gauss-Newton terms in one pass, so a full-resolution
   step costs 20–45 ms for 768×576 on 2 cores.

The objective is the mean robust (Cauchy) loss of the per-pixel difference
between fitted and predicted normals, measured in spherical coordinates
about the viewing axis (``metric="spherical"``): polar angle θ from the
camera-facing axis and azimuth φ, with Δφ wrapped to (-π, π] and weighted by
√(sin θa · sin θb) (the haversine weight) so that, for small differences,
it is the arc length on the sphere, and so that the undefined azimuth of a
normal pointing at the camera has no weight; or the plain angle
(``metric="angle"``). Pixels outside the mask or with an invalid fit are
ignored; the robust loss keeps depth edges and sky from dominating.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal, Optional, Union

import numpy as np

from recon.camera import Intrinsics
from recon._scale_shift_kernels import (
    block_means, fit_errors, gauss_newton_terms, grid_losses, kernel_target, smooth_windows,
)
from recon.checks import ShapeError, as_bool_mask, check_same_hw, check_shape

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
    (on the benchmark scenes with exact normals, t/s errors of 0.00–0.02 % with a
    known focal and up to 0.12 % without, against 0.04 % and 0.33 % for 5); larger
    windows average noise in the depth map."""
    coarse_size: int = 64
    """Long side (pixels) of the map used for the global grid search."""
    fine_size: int = 192
    """Long side (pixels) of the map used for the first continuous refinement."""
    refine_size: int = 1024
    """Long side (pixels) of the map used for the last refinement: the full map when it is smaller."""
    grid_ratios: int = 32
    grid_fovs: int = 21
    edge_rel_depth: float = 0.1
    """The search ignores windows whose depth range exceeds this fraction of the centre depth."""
    crease_deg: float = 20.0
    """The search ignores windows whose predicted normals differ from the centre's by more than this.
    It also ignores windows that reach outside the mask."""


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
    # The fitted normals of unit_depth + ratio are those of `aligned` (a uniform scale).
    error_map = fit_errors(unit_depth, usable, unit_normals, config.window // 2, ratio,
                           camera.fx, camera.fy, camera.cx, camera.cy).astype(np.float32)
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
       that resolution (at coarse resolution windows straddle so many
       edges that the minimum is only located to a few cells).
    3. Newton steps at ``fine_size``, then at full resolution (up to
       ``refine_size``), each on the windows without edges or creases at
       the estimate so far.
    """
    width = unit_depth.shape[1]
    known_focal = intrinsics is not None
    fov_lo, fov_hi = config.fov_range_deg
    ratios = np.geomspace(*config.ratio_range, config.grid_ratios)
    fovs = np.linspace(fov_lo, fov_hi, config.grid_fovs) if not known_focal else np.array([0.0])

    def focals_of(fov: np.ndarray) -> np.ndarray:
        return np.array([intrinsics.fx]) if known_focal else 0.5 * width / np.tan(np.radians(fov) / 2.0)

    def grid(problem: "_Problem", grid_ratios: np.ndarray, grid_fovs: np.ndarray) -> tuple[float, float]:
        losses = problem.losses(grid_ratios, focals_of(grid_fovs))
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
    focal = intrinsics.fx if known_focal else float(focals_of(np.array([fov]))[0])
    focal_bounds = (intrinsics.fx, intrinsics.fx) if known_focal else (
        float(focals_of(np.array([fov_hi]))[0]), float(focals_of(np.array([fov_lo]))[0]))
    ratio, focal = _levenberg_marquardt(fine, ratio, focal, config.ratio_range, focal_bounds)
    full = subsampled(config.refine_size).restricted_to_smooth(ratio)
    return _levenberg_marquardt(full, ratio, focal, config.ratio_range, focal_bounds)


def _levenberg_marquardt(problem: "_Problem", ratio: float, focal: float, ratio_bounds: tuple[float, float],
                         focal_bounds: tuple[float, float], tol: float = 3e-4,
                         max_evaluations: int = 12) -> tuple[float, float]:
    """Minimise the loss over (log ρ, log f) by damped Newton steps (Levenberg-Marquardt).

    The Hessian is the Gauss-Newton one of the reweighted residuals plus the
    change of the Cauchy weights (see :meth:`_Problem.gauss_newton_terms`),
    which converges in one or two steps near the minimum even with noisy
    normals; plain reweighted Gauss-Newton converged linearly (a factor of
    about 5 per step). Equal focal bounds fix the focal length. Stops when
    a step changes ρ and f by less than ``tol`` (relative); such a last
    step is taken without evaluating the loss again.
    """
    lo = np.log([ratio_bounds[0], focal_bounds[0]])
    hi = np.log([ratio_bounds[1], focal_bounds[1]])
    free = hi > lo
    x = np.log([ratio, focal])
    loss, hessian, gradient = problem.gauss_newton_terms(*np.exp(x))
    damping = 1e-3
    for _ in range(max_evaluations - 1):
        system = hessian[np.ix_(free, free)]
        system = system + damping * np.diag(np.diag(system))
        step = np.zeros(2)
        step[free] = -np.linalg.solve(system, gradient[free])
        candidate = np.clip(x + step, lo, hi)
        if np.abs(candidate - x).max() < tol:
            return float(np.exp(candidate[0])), float(np.exp(candidate[1]))  # too small to need checking
        new = problem.gauss_newton_terms(*np.exp(candidate))
        if new[0] <= loss:
            x, (loss, hessian, gradient) = candidate, new
            damping = max(damping / 10, 1e-9)
        else:
            damping *= 10
    return float(np.exp(x[0])), float(np.exp(x[1]))


@dataclass
class _Problem:
    """The objective on one (possibly subsampled) map: depth, target normals, mask and camera."""

    depth: np.ndarray  # (h, w) float64, normalised affine depth
    target: np.ndarray  # (h, w, 3) unit normals
    mask: np.ndarray  # (h, w) bool
    stride: int
    width: int  # of the full-resolution map
    height: int
    intrinsics: Optional[Intrinsics]
    config: ScaleShiftConfig
    _kernel_target: Optional[np.ndarray] = None

    @classmethod
    def subsampled(cls, depth, normals, usable, intrinsics, config, long_side: int) -> "_Problem":
        """Block means over stride × stride blocks (only blocks whose pixels are all usable count).

        Averaging, rather than keeping every stride-th pixel, uses all the
        predicted normals: their noise averages out over the block (4× less
        at stride 4), which is what limits the t/s accuracy on noisy normals.
        """
        height, width = depth.shape
        stride = max(1, math.ceil(max(height, width) / long_side))
        if stride == 1:  # 1×1 block means are the map itself; skip copying it
            return cls(depth, normals, usable, 1, width, height, intrinsics, config)
        means, valid = block_means(np.concatenate([depth[..., None], normals], axis=-1), usable, stride)
        normal_mean = means[..., 1:] / np.maximum(np.linalg.norm(means[..., 1:], axis=-1, keepdims=True), 1e-12)
        return cls(np.ascontiguousarray(means[..., 0]), normal_mean, valid, stride, width, height, intrinsics, config)

    def restricted_to_smooth(self, ratio: float) -> "_Problem":
        """The same problem without pixels whose window leaves the mask or straddles a depth edge or a crease.

        Depth edges: relative depth range over the window above
        ``config.edge_rel_depth`` at the coarse ratio estimate. Creases: a
        predicted normal in the window more than ``config.crease_deg`` from
        the centre's. Both make the window fit meaningless, and fixing the
        set once keeps the refined objective smooth in (ρ, f).
        """
        smooth = smooth_windows(self.depth, self.mask, self.target, self.config.window // 2, ratio,
                                self.config.edge_rel_depth, math.cos(math.radians(self.config.crease_deg)))
        return replace(self, mask=self.mask & smooth)

    def camera(self, focal: float) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in this map's pixels for a full-resolution focal length ``focal``."""
        if self.intrinsics is not None:
            cx, cy = self.intrinsics.cx, self.intrinsics.cy
            fy_over_fx = self.intrinsics.fy / self.intrinsics.fx
        else:
            cx, cy, fy_over_fx = (self.width - 1) / 2.0, (self.height - 1) / 2.0, 1.0
        # Block (i, j) is centred on original pixel stride·(i, j) + (stride - 1) / 2.
        offset = (self.stride - 1) / 2.0
        return (focal / self.stride, focal * fy_over_fx / self.stride, (cx - offset) / self.stride,
                (cy - offset) / self.stride)

    def _kernel_arguments(self) -> tuple:
        if self._kernel_target is None:
            self._kernel_target = kernel_target(self.target)
        return self.depth, self.mask, self._kernel_target, self.config.window // 2

    def _metric_arguments(self) -> tuple[bool, float]:
        return self.config.metric == "spherical", math.radians(self.config.robust_scale_deg) ** 2

    def losses(self, ratios: np.ndarray, focals: np.ndarray) -> np.ndarray:
        """(R, F) mean robust loss (degrees²) for every pair of ratios (R,) and full-resolution focals (F,)."""
        fx, fy, cx, cy = self.camera(1.0)
        rad2 = grid_losses(*self._kernel_arguments(), np.asarray(ratios, dtype=np.float64),
                           np.asarray(focals, dtype=np.float64) * fx, fy / fx, cx, cy, *self._metric_arguments())
        return rad2 * math.degrees(1.0) ** 2

    def gauss_newton_terms(self, ratio: float, focal: float,
                           step: float = 1e-4) -> tuple[float, np.ndarray, np.ndarray]:
        """Mean loss (degrees²) at (ρ, f), and half its Hessian (2, 2) and gradient (2,) in (log ρ, log f).

        The residuals' derivatives are forward differences of ``step``; the
        loss is the same as :meth:`losses`. The Hessian is Gauss-Newton's
        plus the change of the Cauchy weights, or Gauss-Newton's alone where
        that sum is not positive definite (far from the minimum).
        """
        fx, fy, cx, cy = self.camera(focal)
        terms = gauss_newton_terms(*self._kernel_arguments(), np.array([ratio, ratio * math.exp(step)]),
                                   np.array([fx, fx * math.exp(step)]), fy / fx, cx, cy, *self._metric_arguments())
        scale = math.degrees(1.0) ** 2 / max(terms[1], 1.0)
        gauss_newton = np.array([[terms[2], terms[3]], [terms[3], terms[4]]])
        weight_change = np.array([[terms[7], terms[8]], [terms[8], terms[9]]])
        hessian = gauss_newton - 2 * weight_change
        if np.linalg.eigvalsh(hessian)[0] <= 1e-3 * np.linalg.eigvalsh(gauss_newton)[-1]:
            hessian = gauss_newton
        return terms[0] * scale, hessian * scale, terms[5:7] * scale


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
