"""Depth–normal fusion: how much the depth cue constrains the surface integrated from the normals.

BiNI with a per-pixel depth prior of one global weight follows whichever
cue the weight favours at every spatial frequency: a weight large enough
to keep thin parts and disconnected pieces in place also passes a smooth
error of the depth cue straight into the surface, and a small one gives
up what the cue determines well. Measured on DiLiGenT (real
photometric-stereo normals; the ground-truth depth made affine, warped by 2 %
of its range and given 0.5 % noise), the old default weight 1e-2 gave the
depth cue's error (bear 0.84 mm against 0.33 mm for the normals alone).

:func:`fuse` instead picks one of two regimes from the data:

``normals``
    The depth cue is noisier than the normals (``cue_noise_ratio`` above
    :data:`NOISY_CUE_RATIO`): start BiNI's iteration from the cue (its
    discontinuities and the offsets of the pieces they separate) and let
    the normals shape the surface, with a prior weight of
    :data:`NORMALS_PRIOR_WEIGHT` (about 1/1000²: the cue only fixes what the
    normals leave undetermined over a thousand pixels, the global gauge and
    the pieces BiNI's weights cut apart). Better than the normals alone on
    8 of the 9 DiLiGenT objects (goblet 3.2 mm against 9.0; bear 0.36
    against 0.33), and far better than the cue.
``cue``
    The depth cue is as clean as the normals or cleaner (exact or sensor
    depth, or noisy normals): a strong prior, :data:`CUE_PRIOR_WEIGHT`,
    so the surface follows the cue and the normals refine it locally.

The decision rests on how the two cues disagree pixel by pixel. Normals
imply the gradient of (log-)depth; the gradient implied by a depth map has
no curl, a noisy normal map has as much curl as divergence. So the curl of
the normals' gradient field measures the normals' own noise, and the
divergence of the difference between the cue's gradient and the normals'
measures both; their ratio says whose noise dominates. On the benchmark
regimes it is 110-650 for a noisy cue with accurate normals, 2-5.3 for an
exact cue with accurate normals, 0.7 for an exact cue with noisy normals,
and 14 for GeoWizard's own crab prediction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.core.bini import BiniResult, integrate
from recon.core.camera import Intrinsics
from recon.core.checks import as_bool_mask, check_shape
from recon.core.config import FUSIONS, RECOMMENDED_PRIOR_WEIGHT, Fusion

#: Above this divergence/curl ratio the depth cue counts as noisier than the normals.
NOISY_CUE_RATIO = 8.0
#: Scale-free prior weight of the ``normals`` regime (see :func:`recon.core.bini.integrate`).
NORMALS_PRIOR_WEIGHT = 1e-6
#: Scale-free prior weight of the ``cue`` regime.
CUE_PRIOR_WEIGHT = 10.0
#: Relative floor of both noise measures (of the median implied gradient): exact cues and
#: exact normals compare as equals instead of as a ratio of rounding errors.
_NOISE_FLOOR = 1e-3


@dataclass(frozen=True)
class FusionReport:
    """How :func:`fuse` combined the cues.

    Attributes
    ----------
    fusion : str
        The regime used: 'normals', 'cue', 'prior' or 'none'.
    prior_weight : float
        The scale-free BiNI prior weight used.
    warm_start : bool
        Whether BiNI started from the depth cue.
    cue_noise_ratio : float
        Divergence/curl ratio (see :func:`cue_noise_ratio`); NaN when not measured.
    """

    fusion: str
    prior_weight: float
    warm_start: bool
    cue_noise_ratio: float = float("nan")

    def __repr__(self) -> str:
        ratio = "" if np.isnan(self.cue_noise_ratio) else f", cue noise ratio {self.cue_noise_ratio:.3g}"
        start = ", warm start" if self.warm_start else ""
        return f"FusionReport({self.fusion}, prior weight {self.prior_weight:g}{start}{ratio})"


def cue_noise_ratio(
    normals_cv: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
) -> float:
    """How much noisier the depth cue is than the normals, pixel by pixel (scale-free).

    Parameters
    ----------
    normals_cv : (H, W, 3) float
        Unit normals, OpenCV frame, facing the camera.
    depth : (H, W) float
        z-depth cue (> 0 in perspective); any scale.
    mask : (H, W) bool, optional
    intrinsics : Intrinsics, optional
        Perspective camera (log-depth gradients); None: orthographic.

    Returns
    -------
    float
        s_div / s_curl, robust (MAD) scales of the divergence of the
        difference between the cue's and the normals' gradient fields, and
        of the curl of the normals' gradient field, each floored at
        1e-3 of the median gradient. About 0.7 when only the normals are
        noisy (white noise has equal curl and divergence), large when the
        cue adds noise of its own. NaN with fewer than 100 measurable cells.
    """
    check_shape(normals_cv, "H W 3", name="normals_cv")
    check_shape(depth, "H W", name="depth")
    mask = as_bool_mask(mask, depth.shape)
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size < 2 or cols.size < 2:
        return float("nan")
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))  # the work is on the mask's box only
    if intrinsics is not None:
        intrinsics = intrinsics.crop(cols[0], rows[0], cols[-1] + 1 - cols[0], rows[-1] + 1 - rows[0])
    normals = np.asarray(normals_cv[box], np.float64)
    gu, gv, facing = _implied_gradients(normals, intrinsics)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.log(depth[box]) if intrinsics is not None else np.asarray(depth[box], np.float64)
    mask = mask[box] & facing & np.isfinite(z) & np.isfinite(gu) & np.isfinite(gv)
    z = np.where(mask, z, 0.0)  # the cue outside the mask (0, NaN) never meets arithmetic
    # Edge-centred gradients implied by the normals, and which edges have both ends in the mask.
    edge_u, edge_v = 0.5 * (gu[:, :-1] + gu[:, 1:]), 0.5 * (gv[:-1] + gv[1:])
    ok_u, ok_v = mask[:, :-1] & mask[:, 1:], mask[:-1] & mask[1:]
    cells = ok_u[:-1] & ok_u[1:] & ok_v[:, :-1] & ok_v[:, 1:]
    curl = edge_u[:-1] + edge_v[:, 1:] - edge_u[1:] - edge_v[:, :-1]
    res_u = np.where(ok_u, np.diff(z, axis=1) - edge_u, 0.0)
    res_v = np.where(ok_v, np.diff(z, axis=0) - edge_v, 0.0)
    inner = ok_u[1:-1, 1:] & ok_u[1:-1, :-1] & ok_v[1:, 1:-1] & ok_v[:-1, 1:-1]
    divergence = res_u[1:-1, 1:] - res_u[1:-1, :-1] + res_v[1:, 1:-1] - res_v[:-1, 1:-1]
    if cells.sum() < 100 or inner.sum() < 100:
        return float("nan")
    scale = float(np.median(np.hypot(edge_u[:-1][cells], edge_v[:, :-1][cells]))) * _NOISE_FLOOR + 1e-300
    return max(_mad(divergence[inner]), scale) / max(_mad(curl[cells]), scale)


def fuse(
    normals_cv: np.ndarray,
    mask: np.ndarray,
    intrinsics: Intrinsics | None,
    depth_prior: np.ndarray,
    *,
    fusion: Fusion = "auto",
    prior_weight: float | None = None,
    tol: float | None = None,
    **bini_options,
) -> tuple[BiniResult, FusionReport]:
    """Integrate the normals with the depth cue, in the regime ``fusion`` names.

    Parameters
    ----------
    normals_cv : (H, W, 3) float
        OpenCV frame, facing the camera.
    mask : (H, W) bool
        Pixels to integrate (the prior must be usable on them).
    intrinsics : Intrinsics or None
        None: orthographic.
    depth_prior : (H, W) float
        The (pseudo-)metric depth cue; fixes the gauge of the result.
    fusion : {'auto', 'normals', 'cue', 'prior', 'none'}
        'auto' picks 'normals' or 'cue' by :func:`cue_noise_ratio` (see the
        module notes); 'prior' is BiNI from its reference start with the
        prior weight ``prior_weight`` (the toolkit's former default, 1e-2);
        'none' integrates the normals alone and scales the result to the
        cue's median (GeoWizard's reference reconstruction).
    prior_weight : float, optional
        Overrides the regime's prior weight.
    tol : float, optional
        BiNI's relative-energy tolerance; default 1e-3 in the ``normals``
        regime (a warm start settles in fewer steps, and the looser rule
        changes the DiLiGenT MADE by less than 0.01 mm while halving the
        iterations), 1e-4 (the reference's) otherwise. The ``normals``
        regime also solves each step to ``cg_rtol=2e-3`` instead of 1e-3:
        over two warp draws of regime A the mean MADE is the same (0.63
        against 0.63 mm) with 30 % fewer CG iterations.
    **bini_options
        Passed to :func:`recon.core.bini.integrate` (k, max_iter, tol, ...).
    """
    if fusion not in FUSIONS:
        raise ValueError(f"fusion must be one of {', '.join(FUSIONS)}, got {fusion!r}")
    ratio = float("nan")
    if fusion == "auto":
        ratio = cue_noise_ratio(normals_cv, depth_prior, mask, intrinsics)
        fusion = "cue" if ratio <= NOISY_CUE_RATIO else "normals"  # NaN (unmeasurable): the normals
    if tol is None:
        tol = 1e-3 if fusion == "normals" else 1e-4
    if fusion == "none":
        result = integrate(normals_cv, mask, intrinsics, tol=tol, **bini_options)
        return _to_gauge(result, depth_prior, intrinsics), FusionReport("none", 0.0, False, ratio)
    default = {"normals": NORMALS_PRIOR_WEIGHT, "cue": CUE_PRIOR_WEIGHT, "prior": RECOMMENDED_PRIOR_WEIGHT}[fusion]
    weight = default if prior_weight is None else prior_weight
    warm = fusion != "prior"
    if fusion == "normals":
        bini_options.setdefault("cg_rtol", 2e-3)
    result = integrate(
        normals_cv,
        mask,
        intrinsics,
        depth_prior=depth_prior,
        prior_weight=weight,
        tol=tol,
        initial_depth=depth_prior if warm else None,
        **bini_options,
    )
    return result, FusionReport(fusion, weight, warm, ratio)


def _implied_gradients(normals: np.ndarray, intrinsics: Intrinsics | None):
    """(d z/du, d z/dv, where defined) implied by the normals: z = log-depth (perspective) or depth.

    A plane n·X = c seen through pixel (u, v) has depth c / (n·ray), so
    log z = log c - log(n·ray) and d log z/du = -(n_x / f_x) / (n·ray).
    Orthographic: dz/du = -n_x / n_z. Near-grazing normals (|n·ray| below
    0.1 of |ray|) are left out: their implied slopes are unbounded.
    """
    nx, ny, nz = normals[..., 0], normals[..., 1], normals[..., 2]
    if intrinsics is None:
        denominator, ray_length, fx, fy = nz, 1.0, 1.0, 1.0
    else:
        x = ((np.arange(normals.shape[1]) - intrinsics.cx) / intrinsics.fx)[None, :]
        y = ((np.arange(normals.shape[0]) - intrinsics.cy) / intrinsics.fy)[:, None]
        denominator = nx * x + ny * y + nz  # n · ray, with ray = (x, y, 1)
        ray_length = np.sqrt(x * x + y * y + 1.0)
        fx, fy = intrinsics.fx, intrinsics.fy
    with np.errstate(invalid="ignore"):
        facing = denominator < -0.1 * ray_length
    safe = np.where(facing, denominator, -1.0)
    return -(nx / fx) / safe, -(ny / fy) / safe, facing


def _mad(values: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


def _to_gauge(result: BiniResult, depth_prior: np.ndarray, intrinsics: Intrinsics | None) -> BiniResult:
    """The normals-only result put in the cue's gauge: scaled (perspective) or shifted (orthographic) to its median."""
    from dataclasses import replace

    both = np.isfinite(result.depth) & np.isfinite(depth_prior) & (depth_prior > 0)
    if not both.any():
        return result
    if intrinsics is None:
        return replace(result, depth=result.depth + float(np.median(depth_prior[both] - result.depth[both])))
    return replace(result, depth=result.depth * float(np.median(depth_prior[both] / result.depth[both])))
