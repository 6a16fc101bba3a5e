"""Pseudo-metric depth: shift/scale (and focal length) from depth–normal consistency.

GeoWizard (section 3.3) turns its affine-invariant depth d̂ into s·d̂ + t by
making the normals fitted to s·d̂ + t agree with the predicted normals n̂.
Back-projected points scale uniformly with s, so the fitted normals depend
only on the ratio t/s and on the intrinsics; the absolute scale is a gauge,
fixed separately (per-domain median depth, or a metric hint).

Method (:func:`fit_depth_geometry`):

1. Crop the maps to the mask's bounding box and normalise d̂ to [0, 1]
   over the mask. Search the near-plane ratio ρ = t/s of the normalised
   map (log-spaced in ``ratio_range``) and, when the focal length is
   unknown, the focal length (log-spaced over the horizontal fields of view
   ``fov_range_deg``, by default every plausible lens from 3° telephoto to
   160° wide angle) on a grid, on a map subsampled to ``coarse_size``.
   One plane fit per ρ serves every focal (the fit is K-independent, see
   :func:`recon.core.normals_torch.depth_planes_torch`).
2. Refine from the best cell: a local grid at twice the resolution, then
   Newton steps on (log ρ, log f) (only log ρ when the focal is known),
   first on a map subsampled to ``fine_size``, then at full resolution (up
   to ``refine_size``). The last stage matters: on a subsampled map a
   window spans several pixels, and on curved surfaces seen near grazing
   that biases the fitted normals enough to move t/s by 1–15 % when the
   focal is free (a close object at 75°: 1.3 % at 192 px, 0.4 % at 384 px,
   0.12 % at 768 px). A compiled kernel (:mod:`recon.core._plane_kernels`)
   evaluates the loss with its Gauss-Newton terms in one pass, so a
   full-resolution step costs 20–45 ms for 768×576 on 2 cores.
3. Every level is made finer when it leaves fewer than ``min_level_pixels``
   pixels with a usable window (a small object in a large frame, a thin
   strip), down to full resolution.
4. How well the data determine the result: the 95 % intervals of log f and
   log ρ from the cluster-robust ("sandwich") covariance of the estimate,
   H⁻¹ (Σ_tiles g gᵀ) H⁻¹, with the gradient g summed over tiles of the
   map so that spatially correlated errors of the cues count as such. The
   focal length counts as determined when its interval stays within
   ``max_focal_uncertainty`` (in log) of the estimate and off the search
   bounds. The intervals describe the random part of the cues' errors, not
   their bias: on DiLiGenT (real photometric-stereo normals, exact depth),
   the estimates lie within 1° of the true 9.3° field of view while the
   intervals are 0.4–5° wide.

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
from dataclasses import dataclass
from typing import Literal

import numpy as np

from recon.core._scale_shift_search import kernels, search_ratio_and_focal
from recon.core.camera import PLAUSIBLE_FOV_DEG, Intrinsics
from recon.core.checks import as_bool_mask, check_intrinsics, check_same_hw, check_shape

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
    fov_range_deg: tuple[float, float] = PLAUSIBLE_FOV_DEG
    """Horizontal fields of view searched when the intrinsics are unknown (3° telephoto to 160° wide angle)."""
    ratio_range: tuple[float, float] = (0.01, 1000.0)
    """Near-plane ratio t/s of the [0, 1]-normalised depth searched (far/near depth 101 to 1.001)."""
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
    min_level_pixels: int = 1000
    """A level with fewer pixels than this whose window is usable is made finer (down to full resolution)."""
    grid_ratios: int = 32
    """Ratios of the coarse grid (log-spaced over ``ratio_range``: steps of 1.35×)."""
    grid_fovs: int = 24
    """Focal lengths of the coarse grid (log-spaced over ``fov_range_deg``: steps of 1.26×)."""
    edge_rel_depth: float = 0.1
    """The search ignores windows whose depth range exceeds this fraction of the centre depth."""
    crease_deg: float = 20.0
    """The search ignores windows whose predicted normals differ from the centre's by more than this.
    It also ignores windows that reach outside the mask."""
    uncertainty_tiles: int = 6
    """The map is cut into this many × this many tiles for the cluster-robust intervals."""
    max_focal_uncertainty: float = 0.25
    """The focal length is determined when its 95 % interval lies within a factor exp(±this) of the estimate."""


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
    shift_over_scale_interval : (float, float)
        95 % interval of ``shift_over_scale`` (see the module notes).
    fov_interval_deg : (float, float) or None
        95 % interval of the horizontal field of view, within the search
        range; None when the focal length was given.
    focal_determined : bool
        Whether the data determine the focal length: its interval lies
        within ``max_focal_uncertainty`` of the estimate and off the search
        bounds (always True when the focal length was given).
    at_bound : bool
        Whether the estimate lies on a bound of the search (focal length or ratio).
    loss_deg2 : float
        Final mean robust loss (degrees²) at full resolution.
    evaluations : int
        Loss evaluations made (grid cells and Newton steps, at all resolutions).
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
    shift_over_scale_interval: tuple[float, float] = (math.nan, math.nan)
    fov_interval_deg: tuple[float, float] | None = None
    focal_determined: bool = True
    at_bound: bool = False
    loss_deg2: float = math.nan
    evaluations: int = 0

    def __repr__(self) -> str:
        fov = f"{self.intrinsics.fov_x_deg:.2f}°"
        if self.fov_interval_deg is not None:
            fov += f" [{self.fov_interval_deg[0]:.2f}, {self.fov_interval_deg[1]:.2f}]"
        flags = ("" if self.focal_determined else ", focal not determined") + (", at a bound" if self.at_bound else "")
        return (
            f"GeometryFit(t/s={self.shift_over_scale:.4g}, fov={fov}{'' if self.focal_estimated else ' (given)'}, "
            f"error={self.error_deg:.2f}°{flags}, {self.gauge})"
        )


def fit_depth_geometry(
    depth: np.ndarray,
    normals: np.ndarray,
    intrinsics: Intrinsics | None = None,
    mask: np.ndarray | None = None,
    *,
    domain: str = "indoor",
    median_depth: float | None = None,
    anchor: tuple[tuple[int, int] | np.ndarray, float] | None = None,
    reference_depth: np.ndarray | None = None,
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

    Raises
    ------
    ValueError
        Too few usable pixels (finite depth, unit normals, in the mask, with
        a usable window at full resolution), or a constant depth.
    """
    depth = np.asarray(depth, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    check_shape(depth, "H W", name="depth")
    check_shape(normals, "H W 3", name="normals")
    check_same_hw(depth, normals, names=("depth", "normals"))
    height, width = depth.shape
    if intrinsics is not None:
        check_intrinsics(intrinsics, depth.shape, name="depth")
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

    search = search_ratio_and_focal(unit_depth, unit_normals, usable, intrinsics, config)
    ratio, focal = search.ratio, search.focal
    camera = intrinsics if intrinsics is not None else Intrinsics.from_focal(width, height, focal)

    relative = unit_depth + ratio  # proportional to metric depth
    gain, gauge = _gauge(relative, usable, domain, median_depth, anchor, reference_depth)
    scale = gain / (hi - lo)
    shift = gain * ratio - gain * lo / (hi - lo)
    aligned = scale * depth + shift
    # The fitted normals of unit_depth + ratio are those of `aligned` (a uniform scale).
    error_map = (
        kernels()
        .fit_errors(
            unit_depth, usable, unit_normals, config.window // 2, ratio, camera.fx, camera.fy, camera.cx, camera.cy
        )
        .astype(np.float32)
    )
    if not np.isfinite(error_map).any():
        raise ValueError("no pixel has a usable depth window (the mask is too thin or too fragmented)")
    to_shift_over_scale = lambda rho: rho * (hi - lo) - lo
    fov_interval = None
    if intrinsics is None:
        # A longer focal length is a narrower field of view: the interval's ends swap.
        ends = [Intrinsics.from_focal(width, height, f).fov_x_deg for f in search.focal_interval[::-1]]
        fov_interval = (min(ends[0], camera.fov_x_deg), max(ends[1], camera.fov_x_deg))  # exact at a bound too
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
        shift_over_scale_interval=(
            min(to_shift_over_scale(search.ratio_interval[0]), shift / scale),
            max(to_shift_over_scale(search.ratio_interval[1]), shift / scale),
        ),
        fov_interval_deg=fov_interval,
        focal_determined=search.focal_determined,
        at_bound=search.at_bound,
        loss_deg2=search.loss,
        evaluations=search.evaluations,
    )


# --------------------------------------------------------------------------- gauge


def _gauge(
    relative: np.ndarray,
    usable: np.ndarray,
    domain: str,
    median_depth: float | None,
    anchor,
    reference_depth: np.ndarray | None,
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
