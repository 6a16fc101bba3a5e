"""The metrics, once: depth errors, normal angular errors and their aggregations, geometric consistency, F-score.

``recon-eval``, training validation and the toolkit's own checks all score with
these definitions. They follow the public references (Marigold's ``metric.py``
for depth and per-image normals, DSINE's for pooled normals) and are computed in
float64. Depth metrics are per image; a dataset value is the unweighted mean
of the per-image values. Normal statistics come in two aggregations, which
differ by more than the margins between methods, so every output names its
own:

``per-image``  statistics per image, then averaged (Marigold; each per-image
               value rounded to 4 decimals, as Marigold does, when asked)
``pooled``     the errors of all images together, then the statistics (DSINE)

A benchmark aligns and clips a prediction by its protocol first
(:mod:`recon.evaluation.alignment`); :func:`depth_metrics` and
:func:`normal_metrics` are the quick scores of one prediction against its
ground truth: least-squares (or median) alignment, no range clipping, and
normals of zero length left out rather than counted as 90°.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from recon.core.camera import Intrinsics
from recon.core.checks import as_bool_mask, check_same_hw, check_shape

DEPTH_METRICS: tuple[str, ...] = (
    "abs_rel",
    "sq_rel",
    "rmse",
    "rmse_log",
    "log10",
    "delta1",
    "delta2",
    "delta3",
    "i_rmse",
    "silog",
)
#: Angular thresholds (degrees) of the "% within" columns, and their column names.
NORMAL_THRESHOLDS: tuple[tuple[str, float], ...] = (
    ("a5", 5.0),
    ("a7_5", 7.5),
    ("a11_25", 11.25),
    ("a22_5", 22.5),
    ("a30", 30.0),
)
NORMAL_METRICS: tuple[str, ...] = ("mean", "median", "rmse", *(name for name, _ in NORMAL_THRESHOLDS))
_THRESHOLDS = np.array([threshold for _, threshold in NORMAL_THRESHOLDS])
_NO_HISTOGRAM = np.zeros(0, dtype=np.int64)
AGGREGATIONS: tuple[str, ...] = ("per-image", "pooled")
#: Errors given to pixels whose predicted normal has zero length or is not finite (the references' 90°).
UNDEFINED_ERROR_DEG = 90.0


@dataclass(frozen=True)
class DepthMetrics:
    """Depth errors after alignment; units of the ground truth where dimensional."""

    abs_rel: float
    delta1: float
    delta2: float
    delta3: float
    rmse: float
    scale: float
    shift: float
    count: int


@dataclass(frozen=True)
class NormalMetrics:
    """Angular errors in degrees and the share of pixels under each threshold (0–1)."""

    mean: float
    median: float
    within_11_25: float
    within_22_5: float
    within_30: float
    count: int


def least_squares_fit(pred: np.ndarray, target: np.ndarray, fit_mask: np.ndarray) -> tuple[float, float]:
    """(s, t) minimising Σ (s·pred + t − target)² over ``fit_mask``, in float64.

    The closed form on mean-centred values (as accurate as ``np.linalg.lstsq``,
    which Marigold calls), summed by a compiled kernel without masked copies;
    a single pixel or a constant prediction (an underdetermined fit) gets
    ``lstsq``'s minimum-norm solution, as Marigold does.

    Raises
    ------
    ValueError
        No pixel to fit.
    """
    from recon.core._metric_kernels import moments

    pred, target = np.asarray(pred, dtype=np.float64), np.asarray(target, dtype=np.float64)
    count, p_mean, g_mean, spread, cross = moments(pred, target, np.asarray(fit_mask, dtype=np.bool_))
    if count == 0:
        raise ValueError("alignment needs at least 1 valid pixel, got none")
    if count < 2 or spread == 0.0:
        p, g = pred[fit_mask], target[fit_mask]
        (scale, shift), *_ = np.linalg.lstsq(np.stack([p, np.ones_like(p)], axis=1), g, rcond=None)
        return float(scale), float(shift)
    scale = cross / spread
    return scale, float(g_mean - scale * p_mean)


def align_median_ratio(pred: np.ndarray, target: np.ndarray, valid: np.ndarray) -> float:
    """Scale s = median(target / pred) over ``valid`` (the BiNI / DiLiGenT protocol)."""
    ratio = target[valid].astype(np.float64) / pred[valid].astype(np.float64)
    if ratio.size == 0:
        raise ValueError("alignment needs at least 1 valid pixel")
    return float(np.median(ratio))


def depth_errors(depth: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """Every depth metric of one image, on the pixels of ``valid``.

    Parameters
    ----------
    depth : (H, W) float
        The aligned, clipped prediction (strictly positive on ``valid``), metres.
    gt : (H, W) float
        Ground-truth z-depth, metres, positive on ``valid``.
    valid : (H, W) bool
        At least one pixel.

    Returns
    -------
    dict
        :data:`DEPTH_METRICS` → value: ``abs_rel``, ``sq_rel``, ``delta1..3``
        as fractions (×100 for the paper's tables), ``rmse`` in metres,
        ``rmse_log`` and ``log10`` in log units, ``i_rmse`` in 1/m, ``silog`` ×100.
    """
    from recon.core._metric_kernels import SUMS, depth_sums

    sums = dict(
        zip(SUMS, depth_sums(np.asarray(depth, np.float64), np.asarray(gt, np.float64), np.asarray(valid, np.bool_)))
    )
    n = sums["n"]
    if n == 0:
        raise ValueError("no valid pixel to score")
    mean = {name: value / n for name, value in sums.items()}
    return {
        "abs_rel": mean["abs_rel"],
        "sq_rel": mean["sq_rel"],
        "rmse": math.sqrt(mean["sq"]),
        "rmse_log": math.sqrt(mean["log_sq"]),
        "log10": mean["log10"],
        # δ compares max(d/g, g/d) with 1.25ᵏ, not |log d − log g| with log 1.25ᵏ, so that exactly the
        # references' boundary pixels count
        "delta1": mean["delta1"],
        "delta2": mean["delta2"],
        "delta3": mean["delta3"],
        "i_rmse": math.sqrt(mean["inv_sq"]),
        "silog": 100.0 * math.sqrt(max(mean["log_sq"] - mean["log"] ** 2, 0.0)),
    }


def normal_error_map(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Angle between predicted and ground-truth normals, degrees, float64.

    θ = arccos(clamp(p·g / (‖p‖‖g‖), −1, 1)), the references' formula (arccos,
    not atan2, so that values agree with theirs to float64 precision). A
    prediction of zero length or with a non-finite component scores 90°,
    as the references' cosine similarity of a zero vector does.

    Parameters
    ----------
    pred, gt : (..., 3) float
        In the same frame; need not be unit length. ``gt`` must be valid (nonzero).

    Returns
    -------
    (...,) float64 degrees in [0, 180].
    """
    from recon.core._metric_kernels import angular_errors

    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    shape = np.broadcast_shapes(p.shape, g.shape)[:-1]
    p = np.ascontiguousarray(np.broadcast_to(p, (*shape, 3))).reshape(-1, 3)
    g = np.ascontiguousarray(np.broadcast_to(g, (*shape, 3))).reshape(-1, 3)
    return angular_errors(p, g, UNDEFINED_ERROR_DEG).reshape(shape)


def normal_stats(errors: np.ndarray, *, decimals: int | None = None) -> dict[str, float]:
    """Mean, median, RMSE (degrees) and % of errors under each threshold (×100) of a set of errors.

    Parameters
    ----------
    errors : (N,) float
        Angular errors in degrees, N ≥ 1.
    decimals : int, optional
        Round each value (Marigold rounds its per-image values to 4).
    """
    from recon.core._metric_kernels import error_moments

    errors = np.ascontiguousarray(errors, dtype=np.float64).ravel()
    if errors.size == 0:
        raise ValueError("no valid pixel to score")
    total, total_sq, below = error_moments(errors, _THRESHOLDS, _NO_HISTOGRAM, 1.0)
    stats = {
        "mean": total / errors.size,
        "median": float(np.median(errors)),
        "rmse": math.sqrt(total_sq / errors.size),
    }
    for (name, _), count in zip(NORMAL_THRESHOLDS, below):
        stats[name] = float(100.0 * count / errors.size)
    if decimals is not None:
        stats = {name: round(value, decimals) for name, value in stats.items()}
    return stats


class PooledNormalErrors:
    """Pooled (DSINE) normal statistics over many images, without holding every error.

    Sums, squared sums and threshold counts are exact; the median comes from a
    histogram of 0.01° bins, interpolated within its bin (within 0.005° of the
    exact median). Instances merge (``+``) so shards and resumed runs combine.
    """

    BIN_DEG = 0.01
    BINS = 18_000

    def __init__(self) -> None:
        self.count = 0
        self.total = 0.0
        self.total_sq = 0.0
        self.below = np.zeros(len(NORMAL_THRESHOLDS), dtype=np.int64)
        self.histogram = np.zeros(self.BINS, dtype=np.int64)

    def __repr__(self) -> str:
        return f"PooledNormalErrors(count={self.count})"

    def add(self, errors: np.ndarray) -> None:
        """Add one image's errors (degrees)."""
        from recon.core._metric_kernels import error_moments

        errors = np.ascontiguousarray(errors, dtype=np.float64).ravel()
        total, total_sq, below = error_moments(errors, _THRESHOLDS, self.histogram, self.BIN_DEG)
        self.count += errors.size
        self.total += total
        self.total_sq += total_sq
        self.below += below

    def __add__(self, other: "PooledNormalErrors") -> "PooledNormalErrors":
        merged = PooledNormalErrors()
        for acc in (self, other):
            merged.count += acc.count
            merged.total += acc.total
            merged.total_sq += acc.total_sq
            merged.below += acc.below
            merged.histogram += acc.histogram
        return merged

    def median(self) -> float:
        """The median error, linearly interpolated inside its 0.01° bin."""
        cumulative = np.cumsum(self.histogram)
        rank = (self.count - 1) / 2  # 0-based rank of the median (between two values when the count is even)
        index = int(np.searchsorted(cumulative, rank, side="right"))
        before = cumulative[index - 1] if index > 0 else 0
        fraction = (rank - before + 0.5) / self.histogram[index]
        return float((index + fraction) * self.BIN_DEG)

    def stats(self) -> dict[str, float]:
        """The pooled statistics, as :func:`normal_stats` names them."""
        if self.count == 0:
            raise ValueError("no valid pixel to score")
        stats = {
            "mean": self.total / self.count,
            "median": self.median(),
            "rmse": float(np.sqrt(self.total_sq / self.count)),
        }
        for (name, _), below in zip(NORMAL_THRESHOLDS, self.below):
            stats[name] = float(100.0 * below / self.count)
        return stats

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The state as arrays, for ``np.savez``."""
        return {
            "count": np.int64(self.count),
            "total": np.float64(self.total),
            "total_sq": np.float64(self.total_sq),
            "below": self.below,
            "histogram": self.histogram,
        }

    @classmethod
    def from_arrays(cls, arrays) -> "PooledNormalErrors":
        """The inverse of :meth:`to_arrays`."""
        acc = cls()
        acc.count = int(arrays["count"])
        acc.total = float(arrays["total"])
        acc.total_sq = float(arrays["total_sq"])
        acc.below = np.asarray(arrays["below"], dtype=np.int64).copy()
        acc.histogram = np.asarray(arrays["histogram"], dtype=np.int64).copy()
        return acc


#: Where :func:`depth_metrics` puts an aligned depth <= 0: this fraction of the nearest true depth.
BEHIND_CAMERA = 1e-6


def depth_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    alignment: Literal["scale_shift", "median", "none"] = "scale_shift",
) -> DepthMetrics:
    """AbsRel, δ<1.25ⁱ and RMSE (:func:`depth_errors`) of ``pred`` against metric ``gt`` after alignment.

    Parameters
    ----------
    pred : (H, W) float
        Predicted z-depth (affine-invariant or metric).
    gt : (H, W) float
        Ground-truth z-depth; pixels <= 0 or non-finite are ignored.
    mask : (H, W) bool, optional
    alignment : {'scale_shift', 'median', 'none'}
        Least-squares scale and shift (:func:`least_squares_fit`), median ratio (scale only), or none.

    An aligned depth at or behind the camera (<= 0) is scored at :data:`BEHIND_CAMERA` of the
    nearest true depth, so that it fails every δ and counts fully in AbsRel.
    """
    check_shape(pred, "H W", name="pred")
    check_same_hw(pred, gt, names=("pred", "gt"))
    valid = as_bool_mask(mask, pred.shape) & np.isfinite(pred) & np.isfinite(gt) & (gt > 0)
    if alignment == "scale_shift":
        if valid.sum() < 2:
            raise ValueError("alignment needs at least 2 valid pixels")
        scale, shift = least_squares_fit(pred, gt, valid)
    elif alignment == "median":
        scale, shift = align_median_ratio(pred, gt, valid & (pred > 0)), 0.0
    elif alignment == "none":
        scale, shift = 1.0, 0.0
    else:
        raise ValueError(f"alignment must be 'scale_shift', 'median' or 'none', got {alignment!r}")
    aligned = scale * pred.astype(np.float64) + shift
    floor = BEHIND_CAMERA * float(gt[valid].min()) if valid.any() else 0.0
    errors = depth_errors(np.where(aligned > 0, aligned, floor), gt, valid)
    return DepthMetrics(
        abs_rel=errors["abs_rel"],
        delta1=errors["delta1"],
        delta2=errors["delta2"],
        delta3=errors["delta3"],
        rmse=errors["rmse"],
        scale=scale,
        shift=shift,
        count=int(valid.sum()),
    )


def normal_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> NormalMetrics:
    """Angular error statistics (:func:`normal_error_map`) between two (H, W, 3) normal maps in the same frame.

    Pixels where either map has zero length or is non-finite are ignored.
    """
    check_shape(pred, "H W 3", name="pred")
    check_same_hw(pred, gt, names=("pred", "gt"))
    valid = as_bool_mask(mask, pred.shape[:2])
    for normals in (pred, gt):
        valid = valid & np.all(np.isfinite(normals), axis=-1) & (np.linalg.norm(normals, axis=-1) > 0)
    if not valid.any():
        raise ValueError("no pixel has valid normals in both maps")
    stats = normal_stats(normal_error_map(pred[valid], gt[valid]))
    return NormalMetrics(
        mean=stats["mean"],
        median=stats["median"],
        within_11_25=stats["a11_25"] / 100.0,
        within_22_5=stats["a22_5"] / 100.0,
        within_30=stats["a30"] / 100.0,
        count=int(valid.sum()),
    )


def geometric_consistency(
    depth_aligned: np.ndarray,
    normals_pred: np.ndarray,
    intrinsics: Intrinsics,
    valid: np.ndarray,
    *,
    window: int = 5,
) -> float:
    """GeoWizard's geometric consistency (GC) of a depth + normal prediction, degrees.

    Normals are fitted to the aligned depth (:func:`recon.core.normals.normals_from_depth`,
    ``window``, the benchmark's intrinsics and valid mask), and GC is the mean
    angle to ``normals_pred`` over the pixels where the fit succeeded. The
    paper never gave its focal, window or pixel set, so GC compares only
    within this toolkit.

    Parameters
    ----------
    depth_aligned : (H, W) float
        The prediction after alignment (:func:`least_squares_fit`, or a benchmark's
        :func:`recon.evaluation.alignment.align_depth`), metres.
    normals_pred : (H, W, 3) float
        Predicted normals, canonical OpenCV frame.
    intrinsics : Intrinsics
    valid : (H, W) bool

    Returns
    -------
    float
        NaN when no pixel could be fitted.
    """
    from recon.core.normals import normals_from_depth

    fitted, fit_ok = normals_from_depth(depth_aligned, intrinsics, window, mask=valid)
    if not fit_ok.any():
        return float("nan")
    return float(np.mean(normal_error_map(normals_pred[fit_ok], fitted[fit_ok])))


@dataclass(frozen=True)
class FScore:
    """Surface reconstruction quality at distance ``tau``: precision, recall and their harmonic mean."""

    precision: float
    recall: float
    fscore: float
    tau: float


def surface_fscore(pred_points: np.ndarray, gt_points: np.ndarray, tau: float) -> FScore:
    """F-score of two point samples of surfaces (Knapitsch et al., Tanks and Temples).

    Precision: fraction of ``pred_points`` within ``tau`` of ``gt_points``;
    recall: the converse. Both (N, 3) in the same frame and units.
    """
    from scipy.spatial import cKDTree

    check_shape(pred_points, "N 3", name="pred_points")
    check_shape(gt_points, "M 3", name="gt_points")
    precision = float(np.mean(cKDTree(gt_points).query(pred_points)[0] < tau))
    recall = float(np.mean(cKDTree(pred_points).query(gt_points)[0] < tau))
    f = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return FScore(precision, recall, f, tau)
