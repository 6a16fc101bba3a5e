"""A second, deliberately plain BiNI implementation: scipy.sparse matrices and scipy's CG.

Written from the algorithm description in ``../shared/specs/bini-reference.md``
(§2), independently of ``recon.core.bini``'s stencil kernels: the four difference
operators are explicit sparse matrices over the mask pixels (row-major),
the normal equations are formed by sparse products, and each step is
solved by ``scipy.sparse.linalg.cg`` with a Jacobi preconditioner. It is
the oracle of ``tests/recon/test_bini.py`` and the baseline of
``benchmarks/bini_diligent.py`` (it has the structure, and about the speed,
of the reference numpy code).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import cg


@dataclass
class OracleResult:
    depth: np.ndarray  # (H, W), NaN outside the mask
    energies: list[float]
    cg_iterations: list[int]


def _difference(mask: np.ndarray, d_row: int, d_col: int, coeff: np.ndarray, sign: float) -> sp.csr_matrix:
    """sign * coeff_p * (z_q - z_p) for q = p + (d_row, d_col) when q is in the mask, else an empty row."""
    h, w = mask.shape
    index = -np.ones((h, w), dtype=np.int64)
    index[mask] = np.arange(mask.sum())
    rows, cols = np.nonzero(mask)
    qr, qc = rows + d_row, cols + d_col
    ok = (qr >= 0) & (qr < h) & (qc >= 0) & (qc < w)
    ok[ok] = mask[qr[ok], qc[ok]]
    p = index[rows[ok], cols[ok]]
    q = index[qr[ok], qc[ok]]
    values = np.concatenate([sign * coeff[ok], -sign * coeff[ok]])
    n = rows.size
    return sp.csr_matrix((values, (np.concatenate([p, p]), np.concatenate([q, p]))), shape=(n, n))


def integrate_oracle(
    normals_cv: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray | None = None,
    *,
    k: float = 2.0,
    max_iter: int = 150,
    tol: float = 1e-4,
    depth_prior: np.ndarray | None = None,
    prior_lambda: float = 0.0,
) -> OracleResult:
    """BiNI with scipy. ``K`` is the OpenCV 3x3 matrix (None: orthographic, unit step).

    ``prior_lambda`` is the raw λ of the reference (not the toolkit's scale-free weight).
    """
    rows, cols = np.nonzero(mask)
    n = normals_cv[mask].astype(np.float64)
    n_up, n_right, n_fwd = -n[:, 1], n[:, 0], n[:, 2]
    if K is None:
        nz_v = nz_h = n_fwd
    else:
        cross = (K[1, 2] - rows) * n_up + (cols - K[0, 2]) * n_right
        nz_v, nz_h = cross + K[1, 1] * n_fwd, cross + K[0, 0] * n_fwd
    A_up = _difference(mask, -1, 0, nz_v, 1.0)  # ñz (z_up - z_p)
    A_down = _difference(mask, 1, 0, nz_v, -1.0)  # ñz (z_p - z_down)
    A_right = _difference(mask, 0, 1, nz_h, 1.0)  # ñz (z_right - z_p)
    A_left = _difference(mask, 0, -1, nz_h, -1.0)  # ñz (z_p - z_left)
    A = sp.vstack([A_up, A_down, A_right, A_left]).tocsr()
    b = np.concatenate([-n_up, -n_up, -n_right, -n_right])
    count = rows.size
    z = np.zeros(count)
    w = np.full(4 * count, 0.5)
    prior = None
    if depth_prior is not None:
        prior = np.log(depth_prior[mask]) if K is not None else depth_prior[mask]
    energy_prev = 0.5 * float(b @ b)
    energies, cg_counts = [], []
    for _ in range(max_iter):
        W = sp.diags(w)
        M = (A.T @ W @ A).tocsr()
        rhs = A.T @ (w * b)
        if prior is not None:
            diff = prior - z
            z = z + diff[diff != 0].mean()
            M = M + prior_lambda * sp.eye(count)
            rhs = rhs + prior_lambda * prior
        jacobi = sp.diags(1.0 / np.maximum(M.diagonal(), 1e-5))
        iterations = [0]
        z, _ = cg(
            M,
            rhs,
            x0=z,
            M=jacobi,
            rtol=1e-3,
            maxiter=5000,
            callback=lambda _x: iterations.__setitem__(0, iterations[0] + 1),
        )
        cg_counts.append(iterations[0])
        d_up, d_down, d_right, d_left = np.split(A @ z, 4)
        with np.errstate(over="ignore"):  # exp overflow gives the exact limit 0
            w_up = 1 / (1 + np.exp(-k * (d_down**2 - d_up**2)))
            w_right = 1 / (1 + np.exp(-k * (d_left**2 - d_right**2)))
        w = np.concatenate([w_up, 1 - w_up, w_right, 1 - w_right])
        energy = float(w @ (A @ z - b) ** 2)
        energies.append(energy)
        if abs(energy - energy_prev) / energy_prev < tol:
            break
        energy_prev = energy
    depth = np.full(mask.shape, np.nan)
    depth[mask] = np.exp(z) if K is not None else z
    return OracleResult(depth, energies, cg_counts)
