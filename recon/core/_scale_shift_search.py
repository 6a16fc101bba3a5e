"""The search behind :func:`recon.core.scale_shift.fit_depth_geometry`: a grid over (ρ, f), then Levenberg–Marquardt.

Split from :mod:`recon.core.scale_shift`, which holds the method's description,
its options and its result; this module holds the cropping, the coarse grid,
the refinement and the loss terms the compiled kernels
(:mod:`recon.core._plane_kernels`) sum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from recon.core.camera import Intrinsics

if TYPE_CHECKING:  # pragma: no cover
    from recon.core.scale_shift import ScaleShiftConfig

#: The two-sided 95 % quantile of the normal distribution, for the reported intervals.
_Z95 = 1.959964


@dataclass(frozen=True)
class _Camera:
    """What is known of the camera, in the pixels of the (cropped) full-resolution map.

    ``fx`` is None when the focal length is estimated; ``width`` is the full
    image's, which defines the field of view.
    """

    cx: float
    cy: float
    fy_over_fx: float
    fx: float | None
    width: int

    def focal_of(self, fov_deg: np.ndarray) -> np.ndarray:
        """Focal lengths (pixels) of horizontal fields of view (degrees) across the full image width."""
        return 0.5 * self.width / np.tan(np.radians(fov_deg) / 2.0)


@dataclass(frozen=True)
class _SearchResult:
    ratio: float
    focal: float
    ratio_interval: tuple[float, float]
    focal_interval: tuple[float, float]
    focal_determined: bool
    at_bound: bool
    loss: float
    evaluations: int


def _crop(unit_depth, unit_normals, usable, intrinsics, config):
    """The maps cut to the mask's bounding box (plus a window of margin) and the camera in its pixels."""
    rows, cols = np.flatnonzero(usable.any(axis=1)), np.flatnonzero(usable.any(axis=0))
    margin = config.window // 2
    top, bottom = max(rows[0] - margin, 0), min(rows[-1] + margin + 1, usable.shape[0])
    left, right = max(cols[0] - margin, 0), min(cols[-1] + margin + 1, usable.shape[1])
    height, width = usable.shape
    if intrinsics is not None:
        cx, cy, fy_over_fx, fx = intrinsics.cx, intrinsics.cy, intrinsics.fy / intrinsics.fx, intrinsics.fx
    else:
        cx, cy, fy_over_fx, fx = (width - 1) / 2.0, (height - 1) / 2.0, 1.0, None
    window = (slice(top, bottom), slice(left, right))
    camera = _Camera(cx - left, cy - top, fy_over_fx, fx, width)
    return (
        np.ascontiguousarray(unit_depth[window]),
        np.ascontiguousarray(unit_normals[window]),
        np.ascontiguousarray(usable[window]),
        camera,
    )


def search_ratio_and_focal(
    unit_depth: np.ndarray,
    unit_normals: np.ndarray,
    usable: np.ndarray,
    intrinsics: Intrinsics | None,
    config: ScaleShiftConfig,
) -> _SearchResult:
    """Coarse-to-fine search for (ρ of the normalised depth, focal in pixels), and how well they are determined.

    1. Full grid over (ρ, focal) at ``coarse_size``, with 3×3 windows.
    2. A 7×7 grid spanning ±3 coarse cells around the best cell at twice
       that resolution (at coarse resolution windows straddle so many
       edges that the minimum is only located to a few cells).
    3. Newton steps at ``fine_size``, then at full resolution (up to
       ``refine_size``), each on the windows without edges or creases at
       the estimate so far.

    Each level's stride comes from the image's long side (so a full-frame
    scene is fitted at the sizes named above) and is halved while the level
    leaves fewer than ``min_level_pixels`` usable windows.
    """
    long_side = max(usable.shape)
    depth, normals, mask, camera = _crop(unit_depth, unit_normals, usable, intrinsics, config)
    known_focal = camera.fx is not None
    fov_lo, fov_hi = config.fov_range_deg
    focal_bounds = (
        (camera.fx, camera.fx) if known_focal else (float(camera.focal_of(fov_hi)), float(camera.focal_of(fov_lo)))
    )
    ratios = np.geomspace(*config.ratio_range, config.grid_ratios)
    focals = np.array([camera.fx]) if known_focal else np.geomspace(*focal_bounds, config.grid_fovs)
    evaluations = 0

    def level(size: int, ratio: float, window: int = config.window, finest: int = 0) -> _Problem:
        stride = max(1, math.ceil(long_side / size))
        if finest:
            stride = min(stride, finest)
        options = replace(config, window=window)
        while True:
            problem = _Problem.subsampled(depth, normals, mask, camera, options, stride).restricted_to_smooth(ratio)
            if stride == 1 or problem.mask.sum() >= config.min_level_pixels:
                return problem
            stride //= 2

    def grid(problem: _Problem, grid_ratios: np.ndarray, grid_focals: np.ndarray) -> tuple[float, float]:
        nonlocal evaluations
        losses = problem.losses(grid_ratios, grid_focals)
        evaluations += losses.size
        if not np.isfinite(losses).any():
            raise ValueError("no pixel has a usable depth window (the mask is too thin or too fragmented)")
        i, j = np.unravel_index(np.nanargmin(losses), losses.shape)
        return float(grid_ratios[i]), float(grid_focals[j])

    # At coarse resolution a window spans many pixels, so use the smallest window and
    # drop edge and crease windows (depth edges judged at the neutral ratio 1).
    coarse = level(config.coarse_size, 1.0, window=3)
    ratio, focal = grid(coarse, ratios, focals)
    ratio_step = (ratios[1] / ratios[0]) ** np.linspace(-3, 3, 7)
    local_focals = (
        focals if known_focal else np.clip(focal * (focals[1] / focals[0]) ** np.linspace(-3, 3, 7), *focal_bounds)
    )
    medium = level(2 * config.coarse_size, ratio, finest=max(1, coarse.stride // 2))
    ratio, focal = grid(medium, np.clip(ratio * ratio_step, *config.ratio_range), local_focals)

    fine = level(config.fine_size, ratio, finest=medium.stride)
    ratio, focal, steps = _levenberg_marquardt(fine, ratio, focal, config.ratio_range, focal_bounds)
    evaluations += steps
    full = level(config.refine_size, ratio, finest=fine.stride)
    ratio, focal, steps = _levenberg_marquardt(full, ratio, focal, config.ratio_range, focal_bounds)
    evaluations += steps

    loss, std = full.uncertainty(ratio, focal)
    evaluations += 1
    at_bound = _on_bound(ratio, config.ratio_range) or (not known_focal and _on_bound(focal, focal_bounds))
    ratio_interval = _interval(ratio, std[0], config.ratio_range)
    focal_interval = (focal, focal) if known_focal else _interval(focal, std[1], focal_bounds)
    determined = known_focal or (
        not at_bound
        and _Z95 * std[1] <= config.max_focal_uncertainty
        and not any(_on_bound(f, focal_bounds) for f in focal_interval)
    )
    return _SearchResult(
        ratio, focal, ratio_interval, focal_interval, bool(determined), bool(at_bound), loss, evaluations
    )


def _on_bound(value: float, bounds: tuple[float, float], tol: float = 1e-3) -> bool:
    return bool(abs(math.log(value / bounds[0])) < tol or abs(math.log(value / bounds[1])) < tol)


def _interval(value: float, log_std: float, bounds: tuple[float, float]) -> tuple[float, float]:
    """value · exp(±z·σ) within ``bounds`` (the whole range when σ is not finite)."""
    if not _Z95 * log_std < 50:  # infinite, NaN or beyond any range
        return bounds
    lo, hi = value * math.exp(-_Z95 * log_std), value * math.exp(_Z95 * log_std)
    return max(lo, bounds[0]), min(hi, bounds[1])


def _levenberg_marquardt(
    problem: "_Problem",
    ratio: float,
    focal: float,
    ratio_bounds: tuple[float, float],
    focal_bounds: tuple[float, float],
    tol: float = 3e-4,
    max_evaluations: int = 12,
) -> tuple[float, float, int]:
    """Minimise the loss over (log ρ, log f) by damped Newton steps (Levenberg-Marquardt).

    The Hessian is the Gauss-Newton one of the reweighted residuals plus the
    change of the Cauchy weights (see :meth:`_Problem.gauss_newton_terms`),
    which converges in one or two steps near the minimum even with noisy
    normals; plain reweighted Gauss-Newton converged linearly (a factor of
    about 5 per step). Equal focal bounds fix the focal length. Stops when
    a step changes ρ and f by less than ``tol`` (relative); such a last
    step is taken without evaluating the loss again. Returns (ρ, f, loss
    evaluations).
    """
    lo = np.log([ratio_bounds[0], focal_bounds[0]])
    hi = np.log([ratio_bounds[1], focal_bounds[1]])
    free = hi > lo
    x = np.clip(np.log([ratio, focal]), lo, hi)
    loss, hessian, gradient = problem.gauss_newton_terms(*np.exp(x))
    evaluations = 1
    damping = 1e-3
    while evaluations < max_evaluations:
        system = hessian[np.ix_(free, free)]
        system = system + damping * np.diag(np.diag(system))
        step = np.zeros(2)
        step[free] = -np.linalg.solve(system, gradient[free])
        candidate = np.clip(x + step, lo, hi)
        if np.abs(candidate - x).max() < tol:
            return float(np.exp(candidate[0])), float(np.exp(candidate[1])), evaluations  # too small to check
        new = problem.gauss_newton_terms(*np.exp(candidate))
        evaluations += 1
        if new[0] <= loss:
            x, (loss, hessian, gradient) = candidate, new
            damping = max(damping / 10, 1e-9)
        else:
            damping *= 10
    return float(np.exp(x[0])), float(np.exp(x[1])), evaluations


@dataclass
class _Problem:
    """The objective on one (possibly subsampled) map: depth, target normals, mask and camera."""

    depth: np.ndarray  # (h, w) float64, normalised affine depth
    target: np.ndarray  # (h, w, 3) unit normals
    mask: np.ndarray  # (h, w) bool
    stride: int
    camera_model: _Camera  # in the pixels of the full-resolution (cropped) map
    config: ScaleShiftConfig
    _kernel_target: np.ndarray | None = None

    @classmethod
    def subsampled(cls, depth, normals, usable, camera: _Camera, config, stride: int) -> "_Problem":
        """Block means over stride × stride blocks (only blocks whose pixels are all usable count).

        Averaging, rather than keeping every stride-th pixel, uses all the
        predicted normals: their noise averages out over the block (4× less
        at stride 4), which is what limits the t/s accuracy on noisy normals.
        """
        if stride == 1:  # 1×1 block means are the map itself; skip copying it
            return cls(depth, normals, usable, 1, camera, config)
        means, valid = kernels().block_means(np.concatenate([depth[..., None], normals], axis=-1), usable, stride)
        normal_mean = means[..., 1:] / np.maximum(np.linalg.norm(means[..., 1:], axis=-1, keepdims=True), 1e-12)
        return cls(np.ascontiguousarray(means[..., 0]), normal_mean, valid, stride, camera, config)

    def restricted_to_smooth(self, ratio: float) -> "_Problem":
        """The same problem without pixels whose window leaves the mask or straddles a depth edge or a crease.

        Depth edges: relative depth range over the window above
        ``config.edge_rel_depth`` at the coarse ratio estimate. Creases: a
        predicted normal in the window more than ``config.crease_deg`` from
        the centre's. Both make the window fit meaningless, and fixing the
        set once keeps the refined objective smooth in (ρ, f).
        """
        smooth = kernels().smooth_windows(
            self.depth,
            self.mask,
            self.target,
            self.config.window // 2,
            ratio,
            self.config.edge_rel_depth,
            math.cos(math.radians(self.config.crease_deg)),
        )
        return replace(self, mask=self.mask & smooth)

    def camera(self, focal: float) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in this map's pixels for a full-resolution focal length ``focal``."""
        model = self.camera_model
        # Block (i, j) is centred on original pixel stride·(i, j) + (stride - 1) / 2.
        offset = (self.stride - 1) / 2.0
        return (
            focal / self.stride,
            focal * model.fy_over_fx / self.stride,
            (model.cx - offset) / self.stride,
            (model.cy - offset) / self.stride,
        )

    def _kernel_arguments(self) -> tuple:
        if self._kernel_target is None:
            self._kernel_target = kernels().kernel_target(self.target)
        return self.depth, self.mask, self._kernel_target, self.config.window // 2

    def _metric_arguments(self) -> tuple[bool, float]:
        return self.config.metric == "spherical", math.radians(self.config.robust_scale_deg) ** 2

    def losses(self, ratios: np.ndarray, focals: np.ndarray) -> np.ndarray:
        """(R, F) mean robust loss (degrees²) for every pair of ratios (R,) and full-resolution focals (F,)."""
        fx, fy, cx, cy = self.camera(1.0)
        rad2 = kernels().grid_losses(
            *self._kernel_arguments(),
            np.asarray(ratios, dtype=np.float64),
            np.asarray(focals, dtype=np.float64) * fx,
            fy / fx,
            cx,
            cy,
            *self._metric_arguments(),
        )
        return rad2 * math.degrees(1.0) ** 2

    def _terms(self, ratio: float, focal: float, step: float = 1e-4, tiles: int = 1) -> np.ndarray:
        """(rows, tiles, 10) sums at (ρ, f); see :func:`~recon.core._plane_kernels.gauss_newton_terms`."""
        fx, fy, cx, cy = self.camera(focal)
        return kernels().gauss_newton_terms(
            *self._kernel_arguments(),
            np.array([ratio, ratio * math.exp(step)]),
            np.array([fx, fx * math.exp(step)]),
            fy / fx,
            cx,
            cy,
            *self._metric_arguments(),
            tiles,
        )

    def gauss_newton_terms(
        self, ratio: float, focal: float, step: float = 1e-4
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """Mean loss (degrees²) at (ρ, f), and half its Hessian (2, 2) and gradient (2,) in (log ρ, log f).

        The residuals' derivatives are forward differences of ``step``; the
        loss is the same as :meth:`losses`. The Hessian is Gauss-Newton's
        plus the change of the Cauchy weights, or Gauss-Newton's alone where
        that sum is not positive definite (far from the minimum).
        """
        terms = self._terms(ratio, focal, step).sum(axis=(0, 1))
        scale = math.degrees(1.0) ** 2 / max(terms[1], 1.0)
        return terms[0] * scale, _hessian(terms) * scale, terms[5:7] * scale

    def uncertainty(self, ratio: float, focal: float) -> tuple[float, np.ndarray]:
        """Mean loss (degrees²) and the cluster-robust standard deviations (2,) of (log ρ, log f) at the estimate.

        Sandwich covariance H⁻¹ (Σ_t g_t g_tᵀ) H⁻¹ of the M-estimate, with
        g_t the gradient summed over tile t of a ``uncertainty_tiles`` ×
        ``uncertainty_tiles`` grid; with the focal length fixed, only log ρ
        (the focal's deviation is 0). Infinite where the loss is flat.
        """
        tiles = self.config.uncertainty_tiles
        per_row = self._terms(ratio, focal, tiles=tiles)  # (h, tiles, 10)
        rows = np.flatnonzero(self.mask.any(axis=1))
        bands = np.array_split(np.arange(rows[0], rows[-1] + 1), tiles) if rows.size else []
        gradients = np.array([per_row[band].sum(axis=0)[:, 5:7] for band in bands if band.size]).reshape(-1, 2)
        terms = per_row.sum(axis=(0, 1))
        loss = terms[0] * math.degrees(1.0) ** 2 / max(terms[1], 1.0)
        hessian = _hessian(terms)
        known_focal = self.camera_model.fx is not None
        free = [0] if known_focal else [0, 1]
        h = hessian[np.ix_(free, free)]
        if not np.all(np.linalg.eigvalsh(h) > 0):
            return loss, np.array([np.inf, 0.0 if known_focal else np.inf])
        inverse = np.linalg.inv(h)
        g = gradients[:, free]
        covariance = inverse @ (g.T @ g) @ inverse
        std = np.zeros(2)
        std[free] = np.sqrt(np.maximum(np.diag(covariance), 0.0))
        return loss, std


def kernels():
    """The compiled kernels, imported on first use: importing this module costs no numba start-up."""
    from recon.core import _plane_kernels

    return _plane_kernels


def _hessian(terms: np.ndarray) -> np.ndarray:
    """Half the Hessian in (log ρ, log f) from summed kernel terms: Gauss-Newton plus the change of the
    Cauchy weights, or Gauss-Newton alone where that sum is not positive definite."""
    gauss_newton = np.array([[terms[2], terms[3]], [terms[3], terms[4]]])
    weight_change = np.array([[terms[7], terms[8]], [terms[8], terms[9]]])
    hessian = gauss_newton - 2 * weight_change
    if np.linalg.eigvalsh(hessian)[0] <= 1e-3 * np.linalg.eigvalsh(gauss_newton)[-1]:
        return gauss_newton
    return hessian
