"""Scoring one sample by a benchmark's protocol, and the normal frame self-check.

Pure functions of the decoded ground truth and prediction: align, clip and
measure depth; measure normals; GC when asked. The run loop
(:mod:`recon.evaluation.runs`) calls them and writes what they return.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.core._metric_kernels import count_undefined
from recon.core.conventions import CONVENTIONS, convert_normals, encodes_unit_range
from recon.core.metrics import depth_errors, geometric_consistency, normal_error_map, normal_stats
from recon.errors import InputError
from recon.evaluation.alignment import ALIGNMENTS, align_depth
from recon.evaluation.predictions import ALIGNMENT_OF_KIND, Maps, PredictionInfo
from recon.evaluation.protocols import Benchmark
from recon.evaluation.resize import resize_depth, resize_normals
from recon.evaluation.samples import Sample

#: Samples the normal frame self-check looks at, pixels it takes from each, and the margin (degrees) a sign
#: pattern must win by.
FRAME_CHECK_SAMPLES, FRAME_CHECK_PIXELS, FRAME_CHECK_MARGIN = 20, 20_000, 10.0


@dataclass(frozen=True)
class EvalSettings:
    """How predictions are scored (everything that changes a number goes into the run's hash).

    Attributes
    ----------
    alignment : str or None
        One of :data:`~recon.evaluation.alignment.ALIGNMENTS`; None: from the prediction's depth kind.
    resize_predictions : {'bilinear', 'nearest'} or None
        Resize predictions whose shape differs from the ground truth (None: refuse them).
        Depth uses this mode; normals always nearest, then renormalised.
    aggregation : {'per-image', 'pooled'} or None
        Normal aggregation reported first; None: the benchmark's.
    frame_check : bool
        Run the normal frame self-check before scoring.
    decimals : int, False or None
        Per-image rounding of normal statistics: None the benchmark's, False none (Marigold rounds to 4).
    gc : bool
        Also score geometric consistency (needs depth and normal predictions and intrinsics).
    gc_window : int
    """

    alignment: str | None = None
    resize_predictions: str | None = None
    aggregation: str | None = None
    decimals: int | bool | None = None
    frame_check: bool = True
    gc: bool = False
    gc_window: int = 5

    def __post_init__(self) -> None:
        if self.alignment is not None and self.alignment not in ALIGNMENTS:
            raise ValueError(f"alignment must be one of {', '.join(ALIGNMENTS)}, got {self.alignment!r}")
        if self.resize_predictions not in (None, "bilinear", "nearest"):
            raise ValueError(f"resize_predictions must be bilinear or nearest, got {self.resize_predictions!r}")
        if self.aggregation not in (None, "per-image", "pooled"):
            raise ValueError(f"aggregation must be per-image or pooled, got {self.aggregation!r}")


# --------------------------------------------------------------------------- scoring one sample


def _fit_shape(array: np.ndarray, shape: tuple[int, int], mode: str | None, what: str, where: str, normals: bool):
    if array.shape[:2] == shape:
        return array
    if mode is None:
        raise InputError(
            f"the {what} is {array.shape[0]}x{array.shape[1]} but the ground truth is {shape[0]}x{shape[1]}; "
            "pass --resize-predictions bilinear to resize predictions",
            where,
        )
    return resize_normals(array, shape) if normals else resize_depth(array, shape, mode)


def fit_maps(maps: Maps, sample: Sample, settings: EvalSettings, *, where: str) -> Maps:
    """``maps`` at the ground truth's shape: unchanged when they have it, resized when asked, else refused.

    Raises
    ------
    InputError
        A map of another shape without ``settings.resize_predictions``.
    """
    mode = settings.resize_predictions
    depth = None if maps.depth is None else _fit_shape(maps.depth, sample.shape, mode, "depth prediction", where, False)
    normal = (
        None if maps.normal is None else _fit_shape(maps.normal, sample.shape, mode, "normal prediction", where, True)
    )
    return maps if depth is maps.depth and normal is maps.normal else Maps(depth, normal)


def score_sample(
    sample: Sample,
    maps: Maps,
    benchmark: Benchmark,
    settings: EvalSettings,
    info: PredictionInfo,
    *,
    where: str,
    depth_range: tuple[float, float] | None = None,
) -> tuple[dict, np.ndarray | None]:
    """One sample's CSV row and its normal errors (None for depth benchmarks).

    Raises
    ------
    InputError
        A prediction of the wrong shape (without resizing) or without the map the benchmark scores.
    """
    maps = fit_maps(maps, sample, settings, where=where)
    row: dict = {"sample_id": sample.id, "domain": sample.domain, "status": "ok"}
    errors = None
    aligned = None
    low, high = depth_range or (benchmark.min_depth, benchmark.max_depth)
    if benchmark.task == "depth" or (settings.gc and maps.depth is not None and sample.depth_gt is not None):
        if maps.depth is None:
            raise InputError("the prediction has no depth map", where)
        depth = maps.depth
        # A prediction's non-finite pixels are invalid (counted in the row); a sample left without a valid
        # pixel, by them or by the ground truth's range, is failed, and the run says so in its exit status.
        finite = np.isfinite(depth)
        valid = sample.depth_valid & finite
        row["n_nonfinite"] = int((sample.depth_valid & ~finite).sum())
        if not valid.any():
            reason = "the prediction is non-finite on every one" if sample.depth_valid.any() else "none in range"
            row.update(status="failed", n_valid=0, message=f"no valid pixel to score ({reason})")
            return row, None
        method = settings.alignment or ALIGNMENT_OF_KIND[info.depth_kind]
        try:
            aligned = align_depth(
                depth,
                sample.depth_gt,
                valid,
                method=method,
                min_depth=low,
                max_depth=high,
                max_resolution=benchmark.max_resolution,
            )
        except ValueError as error:
            row.update(status="failed", n_valid=int(valid.sum()), message=str(error))
            return row, None
        row.update(n_valid=int(valid.sum()), scale=aligned.scale, shift=aligned.shift)
        if benchmark.task == "depth":
            row.update(depth_errors(aligned.depth, sample.depth_gt, valid))
    if benchmark.task == "normal" or settings.gc:
        if maps.normal is None:
            if benchmark.task == "normal":
                raise InputError("the prediction has no normal map", where)
        else:
            normal = maps.normal
            if benchmark.task == "normal":
                valid = sample.normal_valid
                pred = pixels(normal, valid)
                errors = normal_error_map(pred, pixels(sample.normal_gt, valid))
                undefined = count_undefined(np.ascontiguousarray(pred, dtype=np.float64))
                row.update(normal_n_valid=int(valid.sum()), normal_n_undefined=undefined)
                if errors.size:
                    decimals = benchmark.decimals if settings.decimals is None else (settings.decimals or None)
                    stats = normal_stats(errors, decimals=decimals)
                    row.update({f"normal_{k}": v for k, v in stats.items()})
                else:
                    row.update(status="failed", message="no valid ground-truth normal")
            if settings.gc and aligned is not None and sample.intrinsics is not None:
                row["gc"] = geometric_consistency(
                    aligned.depth, normal, sample.intrinsics, sample.depth_valid, window=settings.gc_window
                )
    return row, errors


def pixels(array: np.ndarray, mask: np.ndarray, step: int = 1) -> np.ndarray:
    """(N, C) values of an (H, W, C) array where ``mask`` is True, every ``step``-th (5x faster than ``a[mask]``)."""
    return np.take(array.reshape(-1, array.shape[-1]), np.flatnonzero(mask)[::step], axis=0)


# --------------------------------------------------------------------------- the normal frame self-check

_SIGN_PATTERNS = [np.array([sx, sy, sz]) for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]


def _flip_if_read_as(declared: str, actual: str) -> tuple[int, ...] | None:
    """The per-axis sign that turns normals read as ``declared`` into what ``actual`` files mean (None: not a flip)."""
    if encodes_unit_range(declared) != encodes_unit_range(actual):
        return None
    stored = convert_normals(np.ones(3), "opencv", declared)
    return tuple(int(s) for s in np.sign(convert_normals(stored, actual, "opencv")))


def frame_check(pairs: list[tuple[np.ndarray, np.ndarray]], declared: str) -> None:
    """Stop when a sign flip of the predictions fits the ground truth much better than the declared convention.

    Parameters
    ----------
    pairs : list of ((N, 3), (N, 3))
        Predicted and ground-truth normals (canonical frame) of the first samples, valid pixels.
    declared : str
        The convention the predictions were read in.

    Raises
    ------
    InputError
        The best of the 8 sign patterns is not the identity and beats it by more than 10°.
    """
    pred = np.concatenate([p for p, _ in pairs])
    gt = np.concatenate([g for _, g in pairs])
    means = [float(np.mean(normal_error_map(pred * signs, gt))) for signs in _SIGN_PATTERNS]
    best = int(np.argmin(means))
    if best == 0 or means[0] - means[best] <= FRAME_CHECK_MARGIN:
        return
    likely = [
        name
        for name in CONVENTIONS
        if name != declared and _flip_if_read_as(declared, name) == tuple(_SIGN_PATTERNS[best])
    ]
    hint = f"the predictions look like the {' / '.join(likely)} convention" if likely else "the axes look flipped"
    raise InputError(
        f"normal frame self-check failed: read as {declared}, the mean error is {means[0]:.1f}°, but flipping "
        f"the signs {tuple(int(s) for s in _SIGN_PATTERNS[best])} gives {means[best]:.1f}°: {hint} "
        "(set normal_convention in predictions.json, or --skip-frame-check)"
    )
