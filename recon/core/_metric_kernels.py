"""Compiled kernels for the protocol metrics (numba): least-squares sums, every depth metric, normal angles.

Why hand-written loops: scoring a NYUv2 frame with numpy makes some twenty
whole-image temporaries (masked copies, differences, logarithms, ratios,
norms), and the allocations, not the arithmetic, set the speed; they also
serialise threads on page faults, so a thread pool did not help. Here each
pixel is read once and its terms go to running sums or one output value. Summation runs in float64 in
pixel order, which differs from numpy's pairwise sums by ~1e-12 relative;
the tests hold these kernels to the numpy definitions and to an
independent torch implementation.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Order of the sums :func:`depth_sums` returns.
SUMS = ("n", "abs_rel", "sq_rel", "sq", "log", "log_sq", "log10", "delta1", "delta2", "delta3", "inv_sq")
_LOG10 = math.log(10.0)


@njit(cache=True, nogil=True)
def moments(pred, target, mask):
    """(n, mean p, mean g, Σ (p − p̄)², Σ (p − p̄)(g − ḡ)) over ``mask``; two passes for a centred fit."""
    n = 0
    sum_p = 0.0
    sum_g = 0.0
    height, width = pred.shape
    for i in range(height):
        for j in range(width):
            if mask[i, j]:
                n += 1
                sum_p += pred[i, j]
                sum_g += target[i, j]
    if n == 0:
        return 0, 0.0, 0.0, 0.0, 0.0
    mean_p = sum_p / n
    mean_g = sum_g / n
    spread = 0.0
    cross = 0.0
    for i in range(height):
        for j in range(width):
            if mask[i, j]:
                dp = pred[i, j] - mean_p
                spread += dp * dp
                cross += dp * (target[i, j] - mean_g)
    return n, mean_p, mean_g, spread, cross


@njit(cache=True, nogil=True)
def depth_sums(depth, gt, valid):
    """The sums of :data:`SUMS` over ``valid`` (depth and gt positive there)."""
    out = np.zeros(len(SUMS))
    t1, t2, t3 = 1.25, 1.25**2, 1.25**3
    height, width = depth.shape
    for i in range(height):
        for j in range(width):
            if not valid[i, j]:
                continue
            d = depth[i, j]
            g = gt[i, j]
            diff = d - g
            log_diff = math.log(d) - math.log(g)
            ratio = max(d / g, g / d)
            inv = 1.0 / d - 1.0 / g
            out[0] += 1.0
            out[1] += abs(diff) / g
            out[2] += diff * diff / g
            out[3] += diff * diff
            out[4] += log_diff
            out[5] += log_diff * log_diff
            out[6] += abs(log_diff) / _LOG10
            out[7] += ratio < t1
            out[8] += ratio < t2
            out[9] += ratio < t3
            out[10] += inv * inv
    return out


@njit(cache=True, nogil=True)
def angular_errors(pred, gt, undefined):
    """arccos(clamp(p·g / (‖p‖‖g‖), −1, 1)) in degrees per row of (N, 3); ``undefined`` where ‖p‖‖g‖ is 0 or inf/NaN."""
    out = np.empty(pred.shape[0])
    for k in range(pred.shape[0]):
        px, py, pz = pred[k, 0], pred[k, 1], pred[k, 2]
        gx, gy, gz = gt[k, 0], gt[k, 1], gt[k, 2]
        norms = math.sqrt(px * px + py * py + pz * pz) * math.sqrt(gx * gx + gy * gy + gz * gz)
        if not (norms > 0.0 and norms < math.inf):
            out[k] = undefined
            continue
        cosine = (px * gx + py * gy + pz * gz) / norms
        out[k] = math.degrees(math.acos(min(1.0, max(-1.0, cosine))))
    return out


@njit(cache=True, nogil=True)
def error_moments(errors, thresholds, histogram, bin_width):
    """(Σe, Σe², counts of e < each threshold) of degrees ``errors``; adds them into ``histogram`` when it is nonempty.

    The histogram's bin is ⌊e / bin_width⌋, the last bin taking everything above.
    """
    total = 0.0
    total_sq = 0.0
    below = np.zeros(thresholds.shape[0], dtype=np.int64)
    last = histogram.shape[0] - 1
    for k in range(errors.shape[0]):
        e = errors[k]
        total += e
        total_sq += e * e
        for t in range(thresholds.shape[0]):
            if e < thresholds[t]:
                below[t] += 1
        if last >= 0:
            histogram[min(int(e / bin_width), last)] += 1
    return total, total_sq, below


@njit(cache=True, nogil=True)
def count_undefined(vectors):
    """Rows of (N, 3) whose squared length is zero or not finite (scored 90° by :func:`angular_errors`)."""
    count = 0
    for k in range(vectors.shape[0]):
        squared = vectors[k, 0] * vectors[k, 0] + vectors[k, 1] * vectors[k, 1] + vectors[k, 2] * vectors[k, 2]
        if not (squared > 0.0 and squared < math.inf):
            count += 1
    return count
