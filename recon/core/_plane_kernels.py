"""Compiled window plane fits (numba): the depth→normal fitter and the scale/shift consistency losses.

Why hand-written loops: each pixel's fit is a 3×3 solve from the sums of its
window, and whole-image array code spends its time in some forty temporaries
of the image's size per evaluation (the torch twin of the fit,
:mod:`recon.core.normals_torch`, which the tests compare with this one). One
pass per row builds the window sums from column sums and solves every pixel's
fit in registers. :mod:`recon.core.normals` calls the fit for a depth map
(:func:`window_normals`, :func:`gated_window_normals`); :mod:`recon.core.scale_shift`
evaluates the consistency loss at full resolution (hundreds of thousands of
pixels): one pass per pixel solves the fit for two shifts, forms the normals
for two focal lengths and accumulates the loss with its Gauss-Newton terms,
and the grid search solves each pixel's fit once per shift for all focal
lengths. No library fuses this chain. The masks, block means and error map
that go with it are single passes too. The tests check the losses against a
torch implementation built on :mod:`recon.core.normals_torch`
(``tests/recon/scale_shift_oracle.py``).

The fit (Long et al. 2020, in the well-conditioned per-window basis of
:mod:`recon.core.normals_torch`): with a = (1, Δu, Δv) the pixel offset from the
window centre, the plane d·(α + β·Δu + γ·Δv) = 1 is fitted over the window's
valid pixels, G [α β γ]ᵀ = h with G = Σ d² a aᵀ and h = Σ d a.

One module, because numba's cache of a kernel does not notice edits to the
kernels it calls from another file. Parallel loops run over interleaved
blocks of rows (block b takes rows b, b + B, b + 2B, ...): prange hands each
thread one contiguous run of its range, and a mask is often concentrated in
part of the image, which left one core idle.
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


# --------------------------------------------------------------------------- scale/shift losses


@njit(cache=True)
def _wrap(angle):
    """Angle wrapped to [-π, π)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _spherical_residual(ax, ay, az, theta_b, sin_theta_b, phi_b):
    """Δθ, the weight √(sin θa sin θb) of Δφ, and the wrapped Δφ of a fitted normal against a target."""
    radial = math.sqrt(ax * ax + ay * ay + 1e-24)
    theta_a = math.atan2(radial, -az)
    d_phi = _wrap(math.atan2(ay, ax) - phi_b)
    return theta_a - theta_b, math.sqrt(radial * sin_theta_b), d_phi


@njit(cache=True)
def _angle(ax, ay, az, bx, by, bz):
    """Angle between a and b (radians) by the stable atan2(|a × b|, a · b), and |a × b|."""
    cx = ay * bz - az * by
    cy = az * bx - ax * bz
    cz = ax * by - ay * bx
    sin = math.sqrt(cx * cx + cy * cy + cz * cz + 1e-24)
    return math.atan2(sin, ax * bx + ay * by + az * bz), sin


@njit(cache=True)
def _angle_residual(ax, ay, az, bx, by, bz, e1x, e1y, e1z, e2x, e2y, e2z):
    """The angle from b to a as a tangent vector at b: angle · (direction in the basis e1, e2)."""
    angle, sin = _angle(ax, ay, az, bx, by, bz)
    # a - (a·b) b has length |a × b|; its components in (e1, e2) are a·e1 and a·e2.
    return angle * (ax * e1x + ay * e1y + az * e1z) / sin, angle * (ax * e2x + ay * e2y + az * e2z) / sin


@njit(cache=True)
def _squared_error(nx, ny, nz, t, spherical):
    """Squared difference (rad²) of a fitted normal and the target with constants t (see :func:`kernel_target`)."""
    if spherical:
        d_theta, weight, d_phi = _spherical_residual(nx, ny, nz, t[0], t[11], t[1])
        return d_theta * d_theta + weight * weight * d_phi * d_phi
    angle, _ = _angle(nx, ny, nz, t[2], t[3], t[4])
    return angle * angle


@njit(cache=True)
def _accumulate_pixel(moments, t, i, j, shifts, focals, fy_over_fx, cx, cy, spherical, c2, out):
    """Add pixel (i, j)'s terms to out (10,) (see :func:`gauss_newton_terms`)."""
    al0, be0, ga0, ok0 = _solve_shifted(moments, shifts[0])
    al1, be1, ga1, ok1 = _solve_shifted(moments, shifts[1])
    if not (ok0 and ok1):
        return
    fx0, fx1 = focals[0], focals[1]
    n0 = _normal(al0, be0, ga0, fx0, fx0 * fy_over_fx, cx, cy, i, j)
    n1 = _normal(al1, be1, ga1, fx0, fx0 * fy_over_fx, cx, cy, i, j)
    n2 = _normal(al0, be0, ga0, fx1, fx1 * fy_over_fx, cx, cy, i, j)
    if spherical:
        d0, s0, p0 = _spherical_residual(n0[0], n0[1], n0[2], t[0], t[11], t[1])
        d1, s1, p1 = _spherical_residual(n1[0], n1[1], n1[2], t[0], t[11], t[1])
        d2, s2, p2 = _spherical_residual(n2[0], n2[1], n2[2], t[0], t[11], t[1])
        # Unwrap Δφ of the displaced points relative to the base point.
        p1 = p0 + _wrap(p1 - p0)
        p2 = p0 + _wrap(p2 - p0)
        r0x, r0y = d0, s0 * p0
        r1x, r1y = d1, s1 * p1
        r2x, r2y = d2, s2 * p2
    else:
        r0x, r0y = _angle_residual(n0[0], n0[1], n0[2], t[2], t[3], t[4], t[5], t[6], t[7], t[8], t[9], t[10])
        r1x, r1y = _angle_residual(n1[0], n1[1], n1[2], t[2], t[3], t[4], t[5], t[6], t[7], t[8], t[9], t[10])
        r2x, r2y = _angle_residual(n2[0], n2[1], n2[2], t[2], t[3], t[4], t[5], t[6], t[7], t[8], t[9], t[10])
    step_rho = math.log(shifts[1] / shifts[0])
    step_f = math.log(focals[1] / focals[0])
    jx0, jy0 = (r1x - r0x) / step_rho, (r1y - r0y) / step_rho
    jx1, jy1 = (r2x - r0x) / step_f, (r2y - r0y) / step_f
    e2 = r0x * r0x + r0y * r0y
    w = 1.0 / (1.0 + e2 / c2)
    out[0] += c2 * math.log1p(e2 / c2)
    out[1] += 1.0
    out[2] += w * (jx0 * jx0 + jy0 * jy0)
    out[3] += w * (jx0 * jx1 + jy0 * jy1)
    out[4] += w * (jx1 * jx1 + jy1 * jy1)
    q0 = jx0 * r0x + jy0 * r0y
    q1 = jx1 * r0x + jy1 * r0y
    out[5] += w * q0
    out[6] += w * q1
    # The Cauchy weight's own derivative: the exact Hessian is Σ w JᵀJ - 2 Σ (w²/c²) q qᵀ, q = Jᵀr.
    v = w * w / c2
    out[7] += v * q0 * q0
    out[8] += v * q0 * q1
    out[9] += v * q1 * q1


@njit(cache=True, parallel=True)
def gauss_newton_terms(depth, mask, target, radius, shifts, focals, fy_over_fx, cx, cy, spherical, c2, tiles):
    """Robust loss at (shifts[0], focals[0]) and its Gauss-Newton terms in (log ρ, log f), per row and column tile.

    Parameters
    ----------
    depth : (h, w) float64
        Normalised affine depth d̂; the fits use d̂ + ρ.
    mask : (h, w) bool
        Pixels that are evaluated and that enter the window fits.
    target : (h, w, 12) float64
        Per-pixel constants of the target normals, from :func:`kernel_target`.
    radius : int
        Window radius (window = 2·radius + 1).
    shifts : (2,) float64
        ρ and ρ·e^δρ (the second gives the finite-difference derivative).
    focals : (2,) float64
        fx and fx·e^δf, in this map's pixels.
    fy_over_fx, cx, cy : float
        The rest of the camera, in this map's pixels.
    spherical : bool
        Spherical-coordinate residual (Δθ, √(sin θa sin θb) Δφ), else the plain angle.
    c2 : float
        Cauchy scale² (rad²).
    tiles : int
        Column j is summed into tile j // ceil(w / tiles).

    Returns
    -------
    terms : (h, tiles, 10) float64
        Per row and column tile: Σ loss (rad²), pixel count, Σ w JᵀJ (00,
        01, 11), Σ w q (0, 1) and Σ (w²/c²) q qᵀ (00, 01, 11), with r the
        residual, J its derivative in (log ρ, log f) by forward differences,
        q = Jᵀr and w = 1 / (1 + |r|²/c²) the Cauchy IRLS weight. Summed,
        half the loss gradient is Σ w q; half its Hessian is
        Σ w JᵀJ - 2 Σ (w²/c²) q qᵀ (up to the residuals' second derivatives).
    """
    height, width = depth.shape
    tile_width = (width + tiles - 1) // tiles
    rows = np.zeros((height, tiles, 10))
    blocks = min(height, _ROW_BLOCKS)
    for block in prange(blocks):
        columns = np.empty((width, 9))
        moments = np.empty(18)
        for i in range(block, height, blocks):
            _column_sums(depth, mask, i, radius, columns)
            for j in range(width):
                if mask[i, j]:
                    _window_moments(columns, j, radius, moments)
                    _accumulate_pixel(
                        moments,
                        target[i, j],
                        i,
                        j,
                        shifts,
                        focals,
                        fy_over_fx,
                        cx,
                        cy,
                        spherical,
                        c2,
                        rows[i, j // tile_width],
                    )
    return rows


@njit(cache=True, parallel=True)
def grid_losses(depth, mask, target, radius, shifts, focals, fy_over_fx, cx, cy, spherical, c2):
    """Mean robust loss (rad²) for every pair of shifts (R,) and focal lengths (F,): (R, F).

    Arguments as in :func:`gauss_newton_terms`; the window fit is solved
    once per pixel and shift and serves every focal length. NaN where no
    pixel has a fit.
    """
    height, width = depth.shape
    blocks = min(height, _ROW_BLOCKS)
    sums = np.zeros((blocks, shifts.size, focals.size))
    counts = np.zeros((blocks, shifts.size))
    for block in prange(blocks):
        columns = np.empty((width, 9))
        moments = np.empty(18)
        for i in range(block, height, blocks):
            _column_sums(depth, mask, i, radius, columns)
            for j in range(width):
                if not mask[i, j]:
                    continue
                _window_moments(columns, j, radius, moments)
                for r in range(shifts.size):
                    alpha, beta, gamma, ok = _solve_shifted(moments, shifts[r])
                    if not ok:
                        continue
                    counts[block, r] += 1.0
                    for f in range(focals.size):
                        n = _normal(alpha, beta, gamma, focals[f], focals[f] * fy_over_fx, cx, cy, i, j)
                        e2 = _squared_error(n[0], n[1], n[2], target[i, j], spherical)
                        sums[block, r, f] += c2 * math.log1p(e2 / c2)
    count = counts.sum(axis=0)
    return sums.sum(axis=0) / count.reshape(-1, 1)


@njit(cache=True, parallel=True)
def kernel_target(normals):
    """(h, w, 12) per-pixel constants of :func:`gauss_newton_terms` for (h, w, 3) unit target normals.

    Channels: θ, φ, the normal b, unit vectors e1, e2 perpendicular to b
    (e1 = b × the coordinate axis least aligned with b, e2 = b × e1), sin θ.
    """
    height, width = normals.shape[:2]
    out = np.empty((height, width, 12))
    for i in prange(height):
        for j in range(width):
            bx, by, bz = normals[i, j, 0], normals[i, j, 1], normals[i, j, 2]
            radial = math.sqrt(bx * bx + by * by)
            # b × x̂ = (0, bz, -by), b × ŷ = (-bz, 0, bx), b × ẑ = (by, -bx, 0)
            if abs(bx) <= abs(by) and abs(bx) <= abs(bz):
                e1x, e1y, e1z = 0.0, bz, -by
            elif abs(by) <= abs(bz):
                e1x, e1y, e1z = -bz, 0.0, bx
            else:
                e1x, e1y, e1z = by, -bx, 0.0
            norm = max(math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z), 1e-12)  # 0 only for unused pixels
            e1x, e1y, e1z = e1x / norm, e1y / norm, e1z / norm
            values = (
                math.atan2(math.sqrt(radial * radial + 1e-24), -bz),
                math.atan2(by, bx),
                bx,
                by,
                bz,
                e1x,
                e1y,
                e1z,
                by * e1z - bz * e1y,
                bz * e1x - bx * e1z,
                bx * e1y - by * e1x,
                radial,
            )
            for k in range(12):
                out[i, j, k] = values[k]
    return out


@njit(cache=True, parallel=True)
def smooth_windows(depth, mask, normals, radius, shift, max_rel_range, min_cos):
    """Pixels whose whole window lies in the mask and holds neither a depth edge nor a crease.

    Parameters
    ----------
    depth : (h, w) float64
        Normalised affine depth; the edge test uses depth + shift.
    mask : (h, w) bool
    normals : (h, w, 3) float64
        Target normals.
    radius : int
        Window radius; windows are cut at the image border.
    shift : float
    max_rel_range : float
        A window whose depth range exceeds this fraction of the centre depth holds an edge.
    min_cos : float
        A window with a normal whose cosine to the centre's is below this holds a crease.

    Returns
    -------
    (h, w) bool
    """
    height, width = depth.shape
    smooth = np.zeros((height, width), dtype=np.bool_)
    blocks = min(height, _ROW_BLOCKS)
    for block in prange(blocks):
        for i in range(block, height, blocks):
            for j in range(width):
                if mask[i, j]:
                    smooth[i, j] = _window_is_smooth(depth, mask, normals, i, j, radius, shift, max_rel_range, min_cos)
    return smooth


@njit(cache=True)
def _window_is_smooth(depth, mask, normals, i, j, radius, shift, max_rel_range, min_cos):
    height, width = depth.shape
    centre = depth[i, j] + shift
    lo = hi = centre
    for v in range(max(i - radius, 0), min(i + radius + 1, height)):
        for u in range(max(j - radius, 0), min(j + radius + 1, width)):
            if not mask[v, u]:
                return False
            cos = (
                normals[v, u, 0] * normals[i, j, 0]
                + normals[v, u, 1] * normals[i, j, 1]
                + normals[v, u, 2] * normals[i, j, 2]
            )
            if cos < min_cos:
                return False
            lo = min(lo, depth[v, u] + shift)
            hi = max(hi, depth[v, u] + shift)
    return hi - lo <= max_rel_range * centre


@njit(cache=True, parallel=True)
def block_means(values, valid, stride):
    """Means of (H, W, C) values over the valid pixels of stride × stride blocks, and which blocks are all valid.

    Trailing rows/columns that do not fill a block are dropped. Returns
    (H // stride, W // stride, C) float64 means (0 for an empty block) and
    the (H // stride, W // stride) bool "all valid" map.
    """
    height, width = valid.shape[0] // stride, valid.shape[1] // stride
    channels = values.shape[2]
    means = np.zeros((height, width, channels))
    full = np.zeros((height, width), dtype=np.bool_)
    for i in prange(height):
        for j in range(width):
            count = 0
            for v in range(i * stride, (i + 1) * stride):
                for u in range(j * stride, (j + 1) * stride):
                    if valid[v, u]:
                        count += 1
                        for c in range(channels):
                            means[i, j, c] += values[v, u, c]
            for c in range(channels):
                means[i, j, c] /= max(count, 1)
            full[i, j] = count == stride * stride
    return means, full


@njit(cache=True, parallel=True)
def fit_errors(depth, mask, normals, radius, shift, fx, fy, cx, cy):
    """Angle (degrees) between the window fit of depth + shift and (h, w, 3) normals; NaN where there is none.

    The fit and its normals are those of
    :func:`recon.core.normals.normals_from_depth` with this mask (no edge gating).
    """
    height, width = depth.shape
    errors = np.full((height, width), np.nan)
    blocks = min(height, _ROW_BLOCKS)
    for block in prange(blocks):
        columns = np.empty((width, 9))
        moments = np.empty(18)
        for i in range(block, height, blocks):
            _column_sums(depth, mask, i, radius, columns)
            for j in range(width):
                if not mask[i, j]:
                    continue
                _window_moments(columns, j, radius, moments)
                alpha, beta, gamma, ok = _solve_shifted(moments, shift)
                if ok:
                    ax, ay, az = _normal(alpha, beta, gamma, fx, fy, cx, cy, i, j)
                    angle, _ = _angle(ax, ay, az, normals[i, j, 0], normals[i, j, 1], normals[i, j, 2])
                    errors[i, j] = math.degrees(angle)
    return errors


@njit(cache=True)
def warm_up():
    """Nothing: a kernel to load (from the cache) to start numba, see ``recon.cli.common.start_kernel_warm_up``."""
    return 0
