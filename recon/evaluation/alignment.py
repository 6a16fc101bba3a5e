"""Alignment of an affine-invariant (or disparity) depth prediction to metric ground truth.

The benchmark protocols score a prediction only after fitting it to the ground
truth, then clipping it to the benchmark's depth range:

=========================  ===========================================================  =============
method                     fit                                                          prediction is
=========================  ===========================================================  =============
``least_square``           min Σ (s·p + t − g)² over the valid pixels (Marigold)        affine depth
``least_square_disparity`` the same fit to 1/g, then inverted (Marigold)                affine disparity
``polyfit``                the same fit on 0 < g < max_depth, (1, 0) under 11 pixels    affine depth
                           (GeoWizard / Metric3D)
``median``                 s = median(g / p), t = 0                                     up to scale
``none``                   s = 1, t = 0                                                 metric depth
=========================  ===========================================================  =============

Every method ends with the same post-processing (Marigold's protocol): clip to
[min_depth, max_depth], then to ≥ 1e-6. Fits run in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.core.metrics import least_squares_fit

ALIGNMENTS: tuple[str, ...] = ("least_square", "least_square_disparity", "polyfit", "median", "none")
#: Smallest depth a clipped prediction may take, so logarithms and ratios stay finite.
DEPTH_FLOOR = 1e-6
#: Smallest aligned disparity before inversion (Marigold's value).
DISPARITY_FLOOR = 1e-3


@dataclass(frozen=True)
class AlignedDepth:
    """A prediction in the ground truth's units after fitting and clipping.

    Attributes
    ----------
    depth : (H, W) float64
        s·p + t (or its disparity counterpart), clipped to the benchmark range.
    scale, shift : float
        The fitted coefficients (of the disparity for ``least_square_disparity``).
    """

    depth: np.ndarray
    scale: float
    shift: float

    def __repr__(self) -> str:
        height, width = self.depth.shape
        return f"AlignedDepth({height}x{width}, scale={self.scale:.4g}, shift={self.shift:.4g})"


def subsample_columns(array: np.ndarray, max_resolution: int) -> np.ndarray:
    """Marigold's "alignment max resolution" subsampling, quirk included.

    Marigold hands a (1, H, W) array to ``torch.nn.Upsample(scale_factor=f,
    mode="nearest")`` with f = min(R/H, R/W); a 3-D input is read as (N, C, L),
    so only the **columns** are subsampled: output width ⌊W·f⌋, source column
    ⌊j / f⌋. Done here in numpy so that scoring needs no torch. Arrays are
    returned unchanged when f ≥ 1.

    Examples
    --------
    >>> subsample_columns(np.arange(7.0)[None].repeat(2, 0), 3).tolist()
    [[0.0, 2.0, 4.0], [0.0, 2.0, 4.0]]
    """
    height, width = array.shape[:2]
    factor = min(max_resolution / height, max_resolution / width)
    if factor >= 1:
        return array
    out_width = int(np.floor(width * factor))
    # torch computes the source index in float32 from 1/f; float64 of i/f agrees on every index tested.
    source = np.minimum(np.floor(np.arange(out_width) / factor).astype(np.int64), width - 1)
    return array[:, source]


def _fit_least_square(pred, gt, valid, max_resolution):
    if max_resolution is not None:
        pred, gt = subsample_columns(pred, max_resolution), subsample_columns(gt, max_resolution)
        valid = subsample_columns(valid, max_resolution)
    return least_squares_fit(pred, gt, valid)


def _fit_polyfit(pred, gt, valid, max_depth):
    fit_mask = valid & (gt > 0) & (gt < max_depth)
    if fit_mask.sum() <= 10:
        return 1.0, 0.0
    scale, shift = np.polyfit(pred[fit_mask].astype(np.float64), gt[fit_mask].astype(np.float64), 1)
    return float(scale), float(shift)


def _fit_median(pred, gt, valid):
    from recon.core.metrics import align_median_ratio

    return align_median_ratio(pred, gt, valid & (pred > 0)), 0.0


def align_depth(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray,
    *,
    method: str = "least_square",
    min_depth: float,
    max_depth: float,
    max_resolution: int | None = None,
) -> AlignedDepth:
    """Fit ``pred`` to ``gt`` on ``valid`` and clip it to the benchmark range.

    Parameters
    ----------
    pred : (H, W) float
        The raw prediction: depth (affine or metric) or disparity, as ``method`` expects.
    gt : (H, W) float
        Metric ground-truth z-depth, metres.
    valid : (H, W) bool
        The benchmark's evaluation mask (range, crop, file mask).
    method : str
        One of :data:`ALIGNMENTS` (module table).
    min_depth, max_depth : float
        The benchmark's range, metres (``max_depth`` may be ``inf``); the
        aligned depth is clipped to it, then to ≥ 1e-6.
    max_resolution : int, optional
        Fit on a subsampled copy (:func:`subsample_columns`, ETH3D: 1024);
        ``least_square`` only.

    Returns
    -------
    AlignedDepth
    """
    if method not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {method!r}; choose one of {', '.join(ALIGNMENTS)}")
    valid = valid & np.isfinite(pred)
    pred64 = np.asarray(pred, dtype=np.float64)
    if method == "least_square_disparity":
        gt_disparity = np.where(gt > 0, 1.0 / np.where(gt > 0, gt, 1.0), 0.0)
        scale, shift = least_squares_fit(pred64, gt_disparity, valid & (gt > 0) & (pred64 > 0))
        depth = 1.0 / np.maximum(scale * pred64 + shift, DISPARITY_FLOOR)
    else:
        if method == "least_square":
            scale, shift = _fit_least_square(pred64, gt, valid, max_resolution)
        elif method == "polyfit":
            scale, shift = _fit_polyfit(pred64, gt, valid, max_depth)
        elif method == "median":
            scale, shift = _fit_median(pred64, gt, valid)
        else:
            scale, shift = 1.0, 0.0
        depth = scale * pred64 + shift
    np.clip(depth, min_depth, max_depth, out=depth)
    np.maximum(depth, DEPTH_FLOOR, out=depth)
    return AlignedDepth(depth, scale, shift)
