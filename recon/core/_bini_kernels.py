"""Compiled kernels for :mod:`recon.core.bini` (numba).

Why hand-written loops: one BiNI run spends almost all its time in tens of
thousands of Jacobi-PCG iterations on a 5-point stencil. With scipy each
iteration is about ten separate array passes plus interpreter overhead
(about 1 ms at 56k pixels). Here the stencil is applied matrix-free and
each CG iteration is three vectorised passes, which no library offers for
this stencil.

Layout shared by all kernels
----------------------------
Arrays are flat views of a padded grid of width ``W2`` (the mask's bounding
box plus one empty row/column on every side). Every kernel works on the
interior ``[W2, n - W2)`` through shifted views (``_slices``), so the four
neighbours of interior cell ``i`` are the same index ``i`` of the up, down,
left and right views. That keeps all indices non-negative and the loops
free of branches, which is what lets LLVM vectorise them. Cells outside the
mask carry zero coefficients, so every vector stays exactly zero there.

The normal matrix A^T W A is a weighted graph Laplacian stored per cell as
``c_up[i]`` (edge to the cell above) and ``c_left[i]`` (edge to the cell on
the left) plus the diagonal (which also holds the prior weight).
``a_up``/``a_down``/``a_right``/``a_left`` are the coefficients ñz/step of
each cell's four difference rows, 0 where the neighbour is missing (an
empty row). ``w_up`` weighs the upward row (the downward row gets
``1 - w_up``), ``w_right`` the rightward row (the leftward gets ``1 - w_right``).
Reductions accumulate in float64 whatever the storage type.
"""

from __future__ import annotations

from numba import njit, prange

_jit = njit(cache=True, fastmath=True, parallel=True)


@njit(cache=True)
def _slices(n, W2):
    """Centre, up, down, left and right slices of a grid vector over the interior cells.

    Slice objects rather than views: numba's parallel loops lose writes made
    through views that a helper function returns (numba 0.68), but handle
    views sliced inside the kernel itself.
    """
    m = n - 2 * W2
    return (
        slice(W2, W2 + m),
        slice(0, m),
        slice(2 * W2, 2 * W2 + m),
        slice(W2 - 1, W2 - 1 + m),
        slice(W2 + 1, W2 + 1 + m),
    )


@_jit
def assemble(
    w_up, w_right, a_up, a_down, a_right, a_left, n_up, n_right, prior_w, prior_z, W2, c_up, c_left, diag, inv_diag, rhs
):
    """Normal matrix stencil and right-hand side A^T W b (+ prior) for the current weights."""
    C, U, D, L, R = _slices(w_up.size, W2)
    wu = w_up[C]
    wu_u = w_up[U]
    wu_d = w_up[D]
    wr = w_right[C]
    wr_l = w_right[L]
    wr_r = w_right[R]
    au = a_up[C]
    au_d = a_up[D]
    ad = a_down[C]
    ad_u = a_down[U]
    ar = a_right[C]
    ar_l = a_right[L]
    al = a_left[C]
    al_r = a_left[R]
    nu = n_up[C]
    nu_u = n_up[U]
    nu_d = n_up[D]
    nr = n_right[C]
    nr_l = n_right[L]
    nr_r = n_right[R]
    pw = prior_w[C]
    pz = prior_z[C]
    cu = c_up[C]
    cu_d = c_up[D]
    cl = c_left[C]
    cl_r = c_left[R]
    for i in prange(cu.size):
        cu[i] = wu[i] * au[i] * au[i] + (1 - wu_u[i]) * ad_u[i] * ad_u[i]
        cl[i] = (1 - wr[i]) * al[i] * al[i] + wr_l[i] * ar_l[i] * ar_l[i]
    # cu_d / cl_r read the next row's / cell's edge, so the edge pass must finish first.
    d = diag[C]
    inv = inv_diag[C]
    b = rhs[C]
    for i in prange(cu.size):
        di = cu[i] + cu_d[i] + cl[i] + cl_r[i] + pw[i]
        d[i] = di
        inv[i] = 1 / max(di, 1e-5)
        # Rows with residual ñz·Δz + n: the cell's own four rows, then the
        # rows of its neighbours that reach it (their b is -n of the neighbour).
        b[i] = (
            pw[i] * pz[i]
            + (wu[i] * au[i] - (1 - wu[i]) * ad[i]) * nu[i]
            + (wr[i] * ar[i] - (1 - wr[i]) * al[i]) * nr[i]
            + (1 - wu_u[i]) * ad_u[i] * nu_u[i]
            - wu_d[i] * au_d[i] * nu_d[i]
            + (1 - wr_r[i]) * al_r[i] * nr_r[i]
            - wr_l[i] * ar_l[i] * nr_l[i]
        )


@_jit
def _apply(c_up, c_left, diag, x, out, W2):
    """out = A x on the interior; returns x·(A x)."""
    C, U, D, L, R = _slices(x.size, W2)
    xc = x[C]
    xu = x[U]
    xd = x[D]
    xl = x[L]
    xr = x[R]
    cu = c_up[C]
    cu_d = c_up[D]
    cl = c_left[C]
    cl_r = c_left[R]
    d = diag[C]
    o = out[C]
    dot = 0.0
    for i in prange(o.size):
        v = d[i] * xc[i] - cu[i] * xu[i] - cu_d[i] * xd[i] - cl[i] * xl[i] - cl_r[i] * xr[i]
        o[i] = v
        dot += xc[i] * v
    return dot


@_jit
def _residual(rhs, q, inv_diag, r):
    """r = rhs - q; returns (||r||², r·M⁻¹r)."""
    r2 = 0.0
    rho = 0.0
    for i in prange(r.size):
        ri = rhs[i] - q[i]
        r[i] = ri
        r2 += ri * ri
        rho += ri * (ri * inv_diag[i])
    return r2, rho


@_jit
def _update_direction(p, r, inv_diag, beta):
    for i in prange(p.size):
        p[i] = r[i] * inv_diag[i] + beta * p[i]


@_jit
def _step(x, r, p, q, inv_diag, alpha):
    """x += alpha p, r -= alpha q; returns (||r||², r·M⁻¹r)."""
    r2 = 0.0
    rho = 0.0
    for i in prange(x.size):
        x[i] += alpha * p[i]
        ri = r[i] - alpha * q[i]
        r[i] = ri
        r2 += ri * ri
        rho += ri * (ri * inv_diag[i])
    return r2, rho


@_jit
def _sum_squares(a):
    s = 0.0
    for i in prange(a.size):
        s += a[i] * a[i]
    return s


@njit(cache=True)
def pcg(c_up, c_left, diag, inv_diag, rhs, x, rtol, max_iter, W2, r, p, q):
    """Jacobi-preconditioned CG, warm-started from ``x`` (updated in place).

    Same update order and stopping rule as ``scipy.sparse.linalg.cg``
    (scipy >= 1.12): before each iteration stop when ||r||_2 < rtol ||rhs||_2
    (unpreconditioned residual), so the iterates match scipy's up to
    floating-point summation order. ``r``, ``p``, ``q`` are work arrays.
    Returns the number of iterations (``max_iter`` when not converged).
    """
    b2 = _sum_squares(rhs)
    if b2 == 0.0:
        x[:] = 0
        return 0
    tol2 = rtol * rtol * b2
    _apply(c_up, c_left, diag, x, q, W2)
    n = x.size
    inner = slice(W2, n - W2)
    r2, rho = _residual(rhs[inner], q[inner], inv_diag[inner], r[inner])
    p[:] = 0
    beta = 0.0
    for it in range(max_iter):
        if r2 < tol2:
            return it
        _update_direction(p[inner], r[inner], inv_diag[inner], beta)
        alpha = rho / _apply(c_up, c_left, diag, p, q, W2)
        r2, rho_new = _step(x[inner], r[inner], p[inner], q[inner], inv_diag[inner], alpha)
        beta = rho_new / rho
        rho = rho_new
    return max_iter


@_jit
def row_differences(z, a_up, a_down, a_right, a_left, k, W2, d_up, d_down, d_right, d_left, t_up, t_right):
    """The four scaled differences A_i z of every cell, and the sigmoid arguments of the new weights.

    t_up = k((A_down z)² - (A_up z)²) and t_right = k((A_left z)² - (A_right z)²).
    """
    C, U, D, L, R = _slices(z.size, W2)
    zc = z[C]
    zu = z[U]
    zd = z[D]
    zl = z[L]
    zr = z[R]
    au = a_up[C]
    ad = a_down[C]
    ar = a_right[C]
    al = a_left[C]
    du = d_up[C]
    dd = d_down[C]
    dr = d_right[C]
    dl = d_left[C]
    tu = t_up[C]
    tr = t_right[C]
    for i in prange(zc.size):
        up = au[i] * (zu[i] - zc[i])
        down = ad[i] * (zc[i] - zd[i])
        right = ar[i] * (zr[i] - zc[i])
        left = al[i] * (zc[i] - zl[i])
        du[i] = up
        dd[i] = down
        dr[i] = right
        dl[i] = left
        tu[i] = k * (down * down - up * up)
        tr[i] = k * (left * left - right * right)


@_jit
def energy(d_up, d_down, d_right, d_left, n_up, n_right, w_up, w_right):
    """sum_r w_r (A z - b)_r² over the four rows of every cell (b = -n), empty rows included.

    Cells outside the mask have n = 0 and zero differences, so they add exactly 0.
    """
    total = 0.0
    for i in prange(d_up.size):
        e_up = d_up[i] + n_up[i]
        e_down = d_down[i] + n_up[i]
        e_right = d_right[i] + n_right[i]
        e_left = d_left[i] + n_right[i]
        total += (
            w_up[i] * e_up * e_up
            + (1 - w_up[i]) * e_down * e_down
            + w_right[i] * e_right * e_right
            + (1 - w_right[i]) * e_left * e_left
        )
    return total
