"""Torch backend of :mod:`recon.core.bini`: the same IRLS iteration on any torch device.

Mirrors :class:`recon.core.bini._NumbaBackend` (same state, same grid layout,
same formulas; see :mod:`recon.core._bini_kernels` for the layout) with torch
tensor operations, so the integrator runs on a GPU when one is present.
Each CG iteration reads ||r|| back to the host for the stopping test,
which keeps the iteration identical to the CPU one.
"""

from __future__ import annotations

import numpy as np
import torch


class TorchBackend:
    def __init__(self, system, matrix_dtype, device) -> None:
        self.device = torch.device(device)
        self.matrix_dtype = torch.float64 if matrix_dtype == np.float64 else torch.float32
        self.s = system
        w2, size = system.grid.width, system.grid.size
        self.C, self.U, self.D = slice(w2, size - w2), slice(0, size - 2 * w2), slice(2 * w2, size)
        self.L, self.R = slice(w2 - 1, size - w2 - 1), slice(w2 + 1, size - w2 + 1)
        vec = lambda a: torch.as_tensor(a, dtype=torch.float64, device=self.device)
        self.a_up, self.a_down, self.a_right, self.a_left = map(
            vec, (system.a_up, system.a_down, system.a_right, system.a_left)
        )
        self.n_up, self.n_right = vec(system.n_up), vec(system.n_right)
        self.prior_w, self.prior_z = vec(system.prior_w), vec(system.prior_z)
        self.prior_cells = torch.as_tensor(np.flatnonzero(system.prior_w > 0), device=self.device)
        self.cells = torch.as_tensor(system.grid.cells, device=self.device)
        zeros = lambda dtype: torch.zeros(size, dtype=dtype, device=self.device)
        self.z = zeros(torch.float64)
        self.w_up = zeros(self.matrix_dtype) + 0.5
        self.w_right = zeros(self.matrix_dtype) + 0.5
        self.c_up, self.c_left, self.diag = (zeros(self.matrix_dtype) for _ in range(3))
        self.rhs = zeros(torch.float64)

    def set_depth(self, z: np.ndarray) -> None:
        self.z = torch.as_tensor(z, dtype=torch.float64, device=self.device).clone()

    def shift_toward_prior(self) -> None:
        if self.prior_cells.numel():
            diff = self.prior_z[self.prior_cells] - self.z[self.prior_cells]
            diff = diff[diff != 0]
            if diff.numel():
                self.z[self.cells] += diff.mean()

    def assemble(self) -> None:
        C, U, D, L, R = self.C, self.U, self.D, self.L, self.R
        wu, wr = self.w_up.double(), self.w_right.double()
        au, ad, ar, al = self.a_up, self.a_down, self.a_right, self.a_left
        nu, nr = self.n_up, self.n_right
        c_up = torch.zeros_like(self.z)
        c_left = torch.zeros_like(self.z)
        c_up[C] = wu[C] * au[C] ** 2 + (1 - wu[U]) * ad[U] ** 2
        c_left[C] = (1 - wr[C]) * al[C] ** 2 + wr[L] * ar[L] ** 2
        diag = torch.zeros_like(self.z)
        diag[C] = c_up[C] + c_up[D] + c_left[C] + c_left[R] + self.prior_w[C]
        self.rhs[C] = (
            self.prior_w[C] * self.prior_z[C]
            + (wu[C] * au[C] - (1 - wu[C]) * ad[C]) * nu[C]
            + (wr[C] * ar[C] - (1 - wr[C]) * al[C]) * nr[C]
            + (1 - wu[U]) * ad[U] * nu[U]
            - wu[D] * au[D] * nu[D]
            + (1 - wr[R]) * al[R] * nr[R]
            - wr[L] * ar[L] * nr[L]
        )
        self.c_up, self.c_left, self.diag = (t.to(self.matrix_dtype) for t in (c_up, c_left, diag))
        self.inv_diag = 1 / torch.clamp(self.diag, min=1e-5)

    def _apply(self, x: torch.Tensor) -> torch.Tensor:
        C, U, D, L, R = self.C, self.U, self.D, self.L, self.R
        out = torch.zeros_like(x)
        out[C] = (
            self.diag[C] * x[C]
            - self.c_up[C] * x[U]
            - self.c_up[D] * x[D]
            - self.c_left[C] * x[L]
            - self.c_left[R] * x[R]
        )
        return out

    def solve(self, rtol: float, max_iter: int) -> int:
        """Jacobi-PCG with scipy's update order and stopping rule (see ``_bini_kernels.pcg``)."""
        b2 = float(torch.dot(self.rhs, self.rhs))
        if b2 == 0.0:
            self.z.zero_()
            return 0
        tol2 = rtol * rtol * b2
        inv = self.inv_diag.double()
        r = self.rhs - self._apply(self.z)
        rho = torch.dot(r, r * inv)
        p = torch.zeros_like(r)
        beta = torch.zeros((), dtype=torch.float64, device=self.device)
        for it in range(max_iter):
            if float(torch.dot(r, r)) < tol2:
                return it
            p = r * inv + beta * p
            q = self._apply(p)
            alpha = rho / torch.dot(p, q)
            self.z += alpha * p
            r -= alpha * q
            rho_new = torch.dot(r, r * inv)
            beta = rho_new / rho
            rho = rho_new
        return max_iter

    def update_weights(self, k: float) -> float:
        C, U, D, L, R = self.C, self.U, self.D, self.L, self.R
        z = self.z
        d_up = self.a_up[C] * (z[U] - z[C])
        d_down = self.a_down[C] * (z[C] - z[D])
        d_right = self.a_right[C] * (z[R] - z[C])
        d_left = self.a_left[C] * (z[C] - z[L])
        w_up = torch.sigmoid(k * (d_down**2 - d_up**2))
        w_right = torch.sigmoid(k * (d_left**2 - d_right**2))
        self.w_up[C] = w_up.to(self.matrix_dtype)
        self.w_right[C] = w_right.to(self.matrix_dtype)
        wu, wr = self.w_up[C].double(), self.w_right[C].double()
        nu, nr = self.n_up[C], self.n_right[C]
        energy = (
            wu * (d_up + nu) ** 2
            + (1 - wu) * (d_down + nu) ** 2
            + wr * (d_right + nr) ** 2
            + (1 - wr) * (d_left + nr) ** 2
        ).sum()
        return float(energy)

    def result(self):
        return (self.z.cpu().numpy(), self.w_up.double().cpu().numpy(), self.w_right.double().cpu().numpy())
