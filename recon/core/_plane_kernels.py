"""Compiled window plane fits (numba): the depth→normal fitter of :mod:`recon.core.normals`.

Why hand-written loops: each pixel's fit is a 3×3 solve from the sums of its
window, and whole-image array code spends its time in some forty temporaries
of the image's size (the torch twin, :mod:`recon.core.normals_torch`, which
the tests compare with this one). One pass per row builds the window sums
from column sums and solves every pixel's fit in registers. The scale/shift
search (:mod:`recon.core._scale_shift_kernels`) solves the same fits for
shifted depth.

The fit (Long et al. 2020, in the well-conditioned per-window basis of
:mod:`recon.core.normals_torch`): with a = (1, Δu, Δv) the pixel offset from the
window centre, the plane d·(α + β·Δu + γ·Δv) = 1 is fitted over the window's
valid pixels, G [α β γ]ᵀ = h with G = Σ d² a aᵀ and h = Σ d a.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

_ROW_BLOCKS = 64


@njit(cache=True)
def _column_sums(depth, mask, i, radius, columns):
    """Fill columns (w, 9) with Σ d̂ᵏ Δvᵐ (index 3k + m, k, m = 0..2) over the window rows of row i.

    The window sums of every pixel of the row are combinations of these
    (:func:`_window_moments`): the 2-D box sum is split into a column pass
    and a row pass, which halves the work of a 3×3 window.
    """
    height, width = depth.shape
    columns[:] = 0.0
    for dv in range(-radius, radius + 1):
        v = i + dv
        if v < 0 or v >= height:
            continue
        for u in range(width):
            if mask[v, u]:
                d = depth[v, u]
                for k, dk in enumerate((1.0, d, d * d)):
                    columns[u, 3 * k] += dk
                    columns[u, 3 * k + 1] += dk * dv
                    columns[u, 3 * k + 2] += dk * dv * dv


@njit(cache=True)
def _window_moments(columns, j, radius, m):
    """Fill m (18,) with the window sums of pixel j of the row: Σ aaᵀ, Σ d̂ aaᵀ, Σ d̂² aaᵀ (6 each).

    a = (1, Δu, Δv) and aaᵀ is stored as (1, Δu, Δv, Δu², ΔuΔv, Δv²), so
    the first three entries of each group are also Σ a, Σ d̂ a, Σ d̂² a.
    These give the normal equations for any shift ρ, as in
    :class:`recon.core.normals_torch.ShiftedPlaneFit`.
    """
    width = columns.shape[0]
    m[:] = 0.0
    for du in range(-radius, radius + 1):
        u = j + du
        if u < 0 or u >= width:
            continue
        for k in range(3):
            c0, c1, c2 = columns[u, 3 * k], columns[u, 3 * k + 1], columns[u, 3 * k + 2]
            m[6 * k] += c0
            m[6 * k + 1] += du * c0
            m[6 * k + 2] += c1
            m[6 * k + 3] += du * du * c0
            m[6 * k + 4] += du * c1
            m[6 * k + 5] += c2


@njit(cache=True)
def _solve_shifted(m, shift):
    """Plane (α, β, γ) for depth d̂ + shift from :func:`_window_moments`, and whether it is well posed.

    G = Σ d̂² aaᵀ + 2ρ Σ d̂ aaᵀ + ρ² Σ aaᵀ and h = Σ d̂ a + ρ Σ a; same
    solve and "well posed" test as ``recon.core.normals_torch._solve_sym3``.
    """
    r2 = shift * shift
    g00 = m[12] + 2.0 * shift * m[6] + r2 * m[0]
    g0u = m[13] + 2.0 * shift * m[7] + r2 * m[1]
    g0v = m[14] + 2.0 * shift * m[8] + r2 * m[2]
    guu = m[15] + 2.0 * shift * m[9] + r2 * m[3]
    guv = m[16] + 2.0 * shift * m[10] + r2 * m[4]
    gvv = m[17] + 2.0 * shift * m[11] + r2 * m[5]
    h0 = m[6] + shift * m[0]
    hu = m[7] + shift * m[1]
    hv = m[8] + shift * m[2]
    n = m[0]
    c00, c01, c02 = guu * gvv - guv * guv, g0v * guv - g0u * gvv, g0u * guv - g0v * guu
    c11, c12, c22 = g00 * gvv - g0v * g0v, g0u * g0v - g00 * guv, g00 * guu - g0u * g0u
    det = g00 * c00 + g0u * c01 + g0v * c02
    mean_d2 = g00 / max(n, 1.0)
    if not (n > 2.5 and det > 1e-3 * mean_d2 * mean_d2 * mean_d2):
        return 0.0, 0.0, 0.0, False
    alpha = (c00 * h0 + c01 * hu + c02 * hv) / det
    beta = (c01 * h0 + c11 * hu + c12 * hv) / det
    gamma = (c02 * h0 + c12 * hu + c22 * hv) / det
    return alpha, beta, gamma, True


@njit(cache=True)
def _normal(alpha, beta, gamma, fx, fy, cx, cy, i, j):
    """Unit camera-facing normal of a plane, as ``recon.core.normals_torch.planes_to_normals_torch``."""
    nx = beta * fx
    ny = gamma * fy
    nz = alpha - beta * (j - cx) - gamma * (i - cy)
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    scale = (-1.0 if alpha > 0 else 1.0) / norm
    return nx * scale, ny * scale, nz * scale


@njit(cache=True, parallel=True)
def window_normals(depth, valid, radius, fx, fy, cx, cy):
    """(H, W, 3) unit camera-facing normals of the window fits and (H, W) whether each is well posed.

    depth is (H, W) float64 z-depth, valid (H, W) bool (the pixels that enter
    the fits and receive a normal); fx, fy, cx, cy the camera in pixels.
    """
    height, width = depth.shape
    normals = np.zeros((height, width, 3))
    solved = np.zeros((height, width), dtype=np.bool_)
    blocks = min(height, _ROW_BLOCKS)
    for block in prange(blocks):
        columns = np.empty((width, 9))
        moments = np.empty(18)
        for i in range(block, height, blocks):
            _column_sums(depth, valid, i, radius, columns)
            for j in range(width):
                if valid[i, j]:
                    _window_moments(columns, j, radius, moments)
                    _store_normal(moments, fx, fy, cx, cy, i, j, normals, solved)
    return normals, solved


@njit(cache=True, parallel=True)
def gated_window_normals(depth, valid, radius, max_rel_jump, fx, fy, cx, cy):
    """As :func:`window_normals`, each fit keeping only the neighbours q with |d_q - d_p| <= max_rel_jump · d_p.

    The neighbour set depends on the centre pixel p, so the window sums are
    gathered per pixel instead of from column sums.
    """
    height, width = depth.shape
    normals = np.zeros((height, width, 3))
    solved = np.zeros((height, width), dtype=np.bool_)
    blocks = min(height, _ROW_BLOCKS)
    for block in prange(blocks):
        moments = np.empty(18)
        for i in range(block, height, blocks):
            for j in range(width):
                if not valid[i, j]:
                    continue
                centre = depth[i, j]
                moments[:] = 0.0
                for v in range(max(0, i - radius), min(height, i + radius + 1)):
                    for u in range(max(0, j - radius), min(width, j + radius + 1)):
                        d = depth[v, u]
                        if valid[v, u] and abs(d - centre) <= max_rel_jump * centre:
                            _add_point(moments, d, u - j, v - i)
                _store_normal(moments, fx, fy, cx, cy, i, j, normals, solved)
    return normals, solved


@njit(cache=True)
def _add_point(m, d, du, dv):
    """Add one pixel of depth d at window offset (du, dv) to the sums of :func:`_window_moments`."""
    dk = 1.0
    for k in range(3):
        m[6 * k] += dk
        m[6 * k + 1] += dk * du
        m[6 * k + 2] += dk * dv
        m[6 * k + 3] += dk * du * du
        m[6 * k + 4] += dk * du * dv
        m[6 * k + 5] += dk * dv * dv
        dk *= d


@njit(cache=True)
def _store_normal(moments, fx, fy, cx, cy, i, j, normals, solved):
    """Solve pixel (i, j)'s fit from its window sums and store its normal where it is well posed."""
    alpha, beta, gamma, ok = _solve_shifted(moments, 0.0)
    if ok:
        normals[i, j, 0], normals[i, j, 1], normals[i, j, 2] = _normal(alpha, beta, gamma, fx, fy, cx, cy, i, j)
        solved[i, j] = True
