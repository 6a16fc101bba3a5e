"""Bilateral normal integration (BiNI; Cao et al., ECCV 2022), with depth fusion.

Integrates a normal map into depth while keeping depth discontinuities:
iteratively reweighted least squares (IRLS) over four one-sided differences
per pixel, each weighted by a sigmoid of how much the two sides disagree.
The unknown is depth (orthographic) or log-depth (perspective).

Frames and units
----------------
Normals in: OpenCV camera frame (x right, y down, z forward), facing the
camera, as everywhere in the toolkit; they are used as given (no
renormalisation, as in the reference). Depth out: z-depth, NaN outside the
mask. Orthographic depth is in units of ``step_size`` per pixel;
perspective depth has an arbitrary global scale unless a depth prior fixes
it. Pieces of the mask that are not 4-connected (or that the weights cut
apart completely) have arbitrary relative offsets or scales.

The iteration (as in the reference code, so the reference results carry over)
------------------------------------------------------------------------------
For pixel p with normal n (BiNI components: n_up = -y, n_right = x,
n_fwd = z) every existing up/down neighbour gives a row
ñz_v(p) (z_up - z_p) = -n_up(p) (and ñz_v(p) (z_p - z_down) = -n_up(p)), every
left/right neighbour a row with ñz_h and -n_right. Orthographic:
ñz = n_fwd / step. Perspective: ñz_v = (cy - row) n_up + (col - cx) n_right
+ fy n_fwd and ñz_h the same with fx. Rows without a neighbour stay in the
energy as constants. IRLS starts from z = 0 and weights 1/2; each step
solves (A^T W A + λ P) z = A^T W b + λ P z_prior by Jacobi-preconditioned CG
(warm start, stop at ||r|| < ``cg_rtol`` ||rhs||), then sets the weights
w_up = σ_k((A_down z)² - (A_up z)²), w_right = σ_k((A_left z)² - (A_right z)²)
and stops when the energy sum_r w_r (A z - b)_r² changes by less than
``tol`` relatively.

The loose inner solve is part of the method: solving each step exactly
lands in different IRLS minima (DiLiGenT mean MADE 1.61 mm instead of 1.50,
``../shared/specs/bini-reference.md`` §6.1). Both modes below therefore run
this same iteration; they differ only in the precision of its storage.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from recon.core.camera import Intrinsics
from recon.core.checks import as_bool_mask, check_intrinsics, check_same_hw, check_shape
from recon.core.config import RECOMMENDED_PRIOR_WEIGHT  # noqa: F401  (re-exported: the weight of fusion="prior")

Mode = Literal["fast", "reference"]


@dataclass(frozen=True)
class BiniResult:
    """Output of :func:`integrate`.

    Attributes
    ----------
    depth : (H, W) float64
        z-depth, NaN outside the mask (and at isolated pixels that have no
        4-neighbour in the mask and no prior). Orthographic: units of
        ``step_size`` per pixel, arbitrary offset. Perspective: arbitrary
        global scale unless a prior was given.
    weight_right, weight_up : (H, W) float64
        Final bilateral weights of each pixel's rightward and upward
        difference (the paper's w_u and w_v); the leftward and downward
        differences get ``1 - w``. 0.5 means smooth; values near 0 or 1 mark
        a discontinuity on one side. NaN outside the mask.
    energies : (iterations,) float64
        Energy after each IRLS step (prior term excluded), as used by the
        stopping rule.
    cg_iterations : (iterations,) int
        Inner CG iterations per IRLS step.
    converged : bool
        Whether the relative energy change fell below ``tol`` before ``max_iter``.
    seconds : float
        Wall time of the solve (setup included).
    """

    depth: np.ndarray
    weight_right: np.ndarray
    weight_up: np.ndarray
    energies: np.ndarray
    cg_iterations: np.ndarray
    converged: bool
    seconds: float = field(default=0.0, compare=False)

    @property
    def iterations(self) -> int:
        """Number of IRLS steps performed."""
        return int(self.energies.size)

    def discontinuity(self, threshold: float = 0.1) -> np.ndarray:
        """(H, W) bool: pixels where a weight is within ``threshold`` of 0 or 1."""
        edge = lambda w: np.nan_to_num(np.abs(w - 0.5), nan=0.0) > 0.5 - threshold
        return edge(self.weight_right) | edge(self.weight_up)

    def __repr__(self) -> str:
        height, width = self.depth.shape
        state = "converged" if self.converged else "not converged"
        return f"BiniResult({width}x{height}, {self.iterations} iterations, {state}, {self.seconds:.2f} s)"


# --------------------------------------------------------------------------- problem setup


@dataclass(frozen=True)
class _Grid:
    """The mask's bounding box padded by one cell, flattened row-major.

    ``cells`` are the flat grid indices of the mask pixels in row-major
    order of the image; ``rows``/``cols`` their image coordinates;
    ``has_up`` etc. say whether a cell and that neighbour are both in the mask.
    """

    shape: tuple[int, int]
    cells: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    has_up: np.ndarray
    has_down: np.ndarray
    has_left: np.ndarray
    has_right: np.ndarray

    @property
    def width(self) -> int:
        return self.shape[1]

    @property
    def size(self) -> int:
        return self.shape[0] * self.shape[1]

    def scatter(self, values: np.ndarray) -> np.ndarray:
        """Grid vector holding ``values`` (one per mask pixel) and 0 elsewhere."""
        out = np.zeros(self.size)
        out[self.cells] = values
        return out

    def to_image(self, values: np.ndarray, image_shape: tuple[int, int]) -> np.ndarray:
        """(H, W) float64 image of per-pixel ``values``, NaN outside the mask."""
        image = np.full(image_shape, np.nan)
        image[self.rows, self.cols] = values
        return image


def _make_grid(mask: np.ndarray) -> _Grid:
    rows_any = np.flatnonzero(mask.any(axis=1))
    cols_any = np.flatnonzero(mask.any(axis=0))
    box = mask[rows_any[0] : rows_any[-1] + 1, cols_any[0] : cols_any[-1] + 1]
    padded = np.pad(box, 1)
    up = np.zeros_like(padded)
    up[1:] = padded[1:] & padded[:-1]
    left = np.zeros_like(padded)
    left[:, 1:] = padded[:, 1:] & padded[:, :-1]
    down = np.zeros_like(padded)
    down[:-1] = up[1:]
    right = np.zeros_like(padded)
    right[:, :-1] = left[:, 1:]
    rows, cols = np.nonzero(mask)
    return _Grid(
        padded.shape, np.flatnonzero(padded), rows, cols, up.ravel(), down.ravel(), left.ravel(), right.ravel()
    )


@dataclass(frozen=True)
class _System:
    """One BiNI problem as grid vectors (all 0 outside the mask).

    ``a_*`` are the coefficients ñz/step of each cell's four difference
    rows, 0 for an empty row (missing neighbour); ``n_up`` (= -y) pairs with
    the vertical rows and ``n_right`` (= x) with the horizontal ones.
    """

    grid: _Grid
    n_up: np.ndarray
    n_right: np.ndarray
    a_up: np.ndarray
    a_down: np.ndarray
    a_right: np.ndarray
    a_left: np.ndarray
    prior_w: np.ndarray  # λ on prior pixels, else 0
    prior_z: np.ndarray  # prior in the unknown's units (depth or log-depth), minus z_offset
    perspective: bool
    z_offset: float = 0.0  # the solution is z + z_offset

    def isolated(self) -> np.ndarray:
        """(pixels,) bool: mask pixels with no 4-neighbour in the mask and no prior."""
        g = self.grid
        linked = g.has_up | g.has_down | g.has_left | g.has_right | (self.prior_w > 0)
        return ~linked[g.cells]


def _effective_nz(
    normals: np.ndarray, grid: _Grid, intrinsics: Intrinsics | None, step_size: float
) -> tuple[np.ndarray, np.ndarray]:
    """ñz of the vertical and horizontal rows per mask pixel, divided by the step."""
    n = normals[grid.rows, grid.cols].astype(np.float64)
    n_fwd = n[:, 2]
    if intrinsics is None:
        return n_fwd / step_size, n_fwd / step_size
    # Reference formula: exact for fx == fy; with fx != fy it omits an fx/fy
    # factor on one cross term, which we keep so results match the reference.
    cross = (intrinsics.cy - grid.rows) * -n[:, 1] + (grid.cols - intrinsics.cx) * n[:, 0]
    return (cross + intrinsics.fy * n_fwd) / step_size, (cross + intrinsics.fx * n_fwd) / step_size


def _build_system(
    normals: np.ndarray,
    mask: np.ndarray,
    intrinsics: Intrinsics | None,
    step_size: float,
    depth_prior: np.ndarray | None,
    prior_mask: np.ndarray,
    prior_weight: float,
) -> _System:
    grid = _make_grid(mask)
    nz_v, nz_h = _effective_nz(normals, grid, intrinsics, step_size)
    n = normals[grid.rows, grid.cols].astype(np.float64)
    prior_w = np.zeros(grid.size)
    prior_z = np.zeros(grid.size)
    if depth_prior is not None and prior_weight > 0:
        # λ relative to the mean normal-term weight of a pixel, so one
        # prior_weight means the same in both camera models: with
        # prior_weight = 1/L², the normals dominate over about L pixels.
        lam = prior_weight * float(np.mean(nz_v**2 + nz_h**2))
        on = prior_mask[grid.rows, grid.cols]
        values = depth_prior[grid.rows, grid.cols]
        z = np.log(values) if intrinsics is not None else values
        # Solve for z - offset: the normal terms do not see a constant, but the CG
        # stopping test (relative to ||rhs||, which holds λ·z_prior) would: with log
        # depth in mm (~7) every solve would stop at once. Same solution, unit-independent.
        offset = float(np.median(z[on]))
        prior_w[grid.cells[on]] = lam
        prior_z[grid.cells[on]] = z[on] - offset
    else:
        offset = 0.0
    a_v, a_h = grid.scatter(nz_v), grid.scatter(nz_h)
    return _System(
        grid,
        grid.scatter(-n[:, 1]),
        grid.scatter(n[:, 0]),
        a_v * grid.has_up,
        a_v * grid.has_down,
        a_h * grid.has_right,
        a_h * grid.has_left,
        prior_w,
        prior_z,
        intrinsics is not None,
        offset,
    )


# --------------------------------------------------------------------------- public API


def integrate(
    normals: np.ndarray,
    mask: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
    *,
    k: float = 2.0,
    depth_prior: np.ndarray | None = None,
    prior_mask: np.ndarray | None = None,
    prior_weight: float = 0.0,
    max_iter: int = 150,
    tol: float = 1e-4,
    step_size: float = 1.0,
    cg_rtol: float = 1e-3,
    cg_max_iter: int = 5000,
    mode: Mode = "fast",
    device: "str | None" = None,
    initial_depth: np.ndarray | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> BiniResult:
    """Integrate a normal map into a depth map, keeping discontinuities.

    Parameters
    ----------
    normals : (H, W, 3) float
        OpenCV camera frame, facing the camera (z < 0 on visible surfaces).
        Used as given, not renormalised; must be finite and non-zero inside the mask.
    mask : (H, W) bool, optional
        Pixels to integrate; default all.
    intrinsics : Intrinsics, optional
        Perspective camera (integer pixel centres). None: orthographic.
    k : float, default 2
        Sigmoid sharpness of the bilateral weights; 0 gives plain least squares.
    depth_prior : (H, W) float, optional
        Depth to fuse with (z-depth; same units as wanted for the output).
        Perspective: must be > 0 where used; the prior acts on log-depth.
    prior_mask : (H, W) bool, optional
        Where the prior is valid; default where it is finite (and > 0 in
        perspective). Restricted to ``mask``.
    prior_weight : float, default 0
        Scale-free prior weight: λ = prior_weight × mean over the mask of
        (ñz_v² + ñz_h²), so that prior_weight ≈ 1/L² lets the normals decide
        the shape over about L pixels in either camera model. See
        :data:`RECOMMENDED_PRIOR_WEIGHT` for fusing a predicted depth. With a
        prior the unknown is shifted by the median prior (log-)depth, so the
        result does not depend on the prior's unit (the reference's does).
    max_iter : int, default 150
        Maximum IRLS steps.
    tol : float, default 1e-4
        Stop when |E_i - E_{i-1}| / E_{i-1} < tol.
    step_size : float, default 1
        Pixel size (orthographic depth units per pixel; perspective: divides ñz).
    cg_rtol, cg_max_iter : float, int
        Inner Jacobi-PCG stopping rule, ||r||_2 < cg_rtol ||rhs||_2. Part of
        the method (see the module docstring); change only knowingly.
    mode : {'fast', 'reference'}
        'reference': everything in float64; reproduces the reference
        iteration counts and final energies. 'fast': the stencil, weights
        and preconditioner in float32 (vectors and reductions in float64):
        10-25% faster, DiLiGenT MADE within 0.3% of the reference, but not
        trajectory-identical (iteration counts may differ by one or two,
        more on large maps). See ``benchmarks/bini_diligent.py``.
    device : str or torch.device, optional
        None (default): the compiled CPU kernels (numba, both cores). A torch
        device (``"cuda"``, ``"cpu"``, ...): the same iteration with torch
        tensors on that device, e.g. on a GPU.
    initial_depth : (H, W) float, optional
        Start the iteration from this z-depth (> 0 in perspective; finite on
        the mask) and the weights of its differences, instead of z = 0 with
        all weights ½ (the reference's start). A depth cue makes a good
        start: IRLS then keeps its discontinuity structure and piece offsets
        while the normals shape the surface (see :mod:`recon.core.fusion`).
    callback : callable(step, energy), optional
        Called after every IRLS step.

    Returns
    -------
    BiniResult
    """
    start = time.perf_counter()
    normals, mask, prior, prior_mask = _check_inputs(
        normals, mask, intrinsics, depth_prior, prior_mask, prior_weight, mode, k, max_iter, step_size
    )
    system = _build_system(normals, mask, intrinsics, step_size, prior, prior_mask, prior_weight)
    matrix_dtype = np.float64 if mode == "reference" else np.float32
    if device is None:
        backend = _NumbaBackend(system, matrix_dtype)
    else:
        from recon.core._bini_torch import TorchBackend

        backend = TorchBackend(system, matrix_dtype, device)
    with warnings.catch_warnings():
        # numba probes TBB before OpenMP and warns when the installed TBB is too old.
        warnings.filterwarnings("ignore", message=".*TBB.*")
        start_energy = None
        if initial_depth is not None:
            start_energy = _start_from(system, backend, _check_initial(initial_depth, mask, intrinsics), k)
        energies, cg_counts, converged = _irls(
            system, k, max_iter, tol, cg_rtol, cg_max_iter, backend, callback, start_energy
        )
    z, w_up, w_right = backend.result()
    grid = system.grid
    values = z[grid.cells] + system.z_offset
    depth_values = np.exp(values) if system.perspective else values
    depth_values[system.isolated()] = np.nan
    shape = mask.shape
    return BiniResult(
        depth=grid.to_image(depth_values, shape),
        weight_right=grid.to_image(w_right[grid.cells].astype(np.float64), shape),
        weight_up=grid.to_image(w_up[grid.cells].astype(np.float64), shape),
        energies=np.asarray(energies),
        cg_iterations=np.asarray(cg_counts, dtype=np.int64),
        converged=converged,
        seconds=time.perf_counter() - start,
    )


def _check_inputs(normals, mask, intrinsics, depth_prior, prior_mask, prior_weight, mode, k, max_iter, step_size):
    check_shape(normals, "H W 3", name="normals")
    normals = np.asarray(normals)
    shape = normals.shape[:2]
    mask = as_bool_mask(mask, shape)
    if mode not in ("fast", "reference"):
        raise ValueError(f"mode must be 'fast' or 'reference', got {mode!r}")
    if not (0 <= k < np.inf and max_iter >= 1 and 0 < step_size < np.inf):
        raise ValueError(f"need finite k >= 0, max_iter >= 1, finite step_size > 0; got {k}, {max_iter}, {step_size}")
    if not mask.any():
        raise ValueError("mask is empty: nothing to integrate")
    inside = normals[mask]
    if not np.all(np.isfinite(inside)):
        raise ValueError(f"normals: {int(np.sum(~np.isfinite(inside).all(1)))} pixels inside the mask are not finite")
    if np.any(np.linalg.norm(inside, axis=1) < 1e-6):
        raise ValueError("normals: zero-length vectors inside the mask")
    if intrinsics is not None:
        check_intrinsics(intrinsics, shape, name="the normal map")
    if depth_prior is None:
        if prior_weight != 0 or prior_mask is not None:
            raise ValueError("prior_weight/prior_mask given without depth_prior")
        return normals, mask, None, None
    depth_prior = np.asarray(depth_prior, dtype=np.float64)
    check_shape(depth_prior, "H W", name="depth_prior")
    check_same_hw(normals, depth_prior, names=("normals", "depth_prior"))
    if not 0 <= prior_weight < np.inf:
        raise ValueError(f"prior_weight must be finite and >= 0, got {prior_weight}")
    usable = np.isfinite(depth_prior) & ((depth_prior > 0) if intrinsics is not None else True)
    if prior_mask is None:
        prior_mask = usable
    else:
        prior_mask = as_bool_mask(prior_mask, shape, name="prior_mask")
        if np.any(prior_mask & mask & ~usable):
            raise ValueError("depth_prior is not finite (or not > 0 in perspective) inside prior_mask")
    return normals, mask, depth_prior, prior_mask & mask


def _check_initial(initial_depth, mask: np.ndarray, intrinsics) -> np.ndarray:
    initial = np.asarray(initial_depth, dtype=np.float64)
    check_shape(initial, "H W", name="initial_depth")
    if initial.shape != mask.shape:
        raise ValueError(
            f"initial_depth is {initial.shape[1]}x{initial.shape[0]} but the normal map is "
            f"{mask.shape[1]}x{mask.shape[0]}"
        )
    inside = initial[mask]
    if not np.all(np.isfinite(inside)) or (intrinsics is not None and np.any(inside <= 0)):
        raise ValueError("initial_depth must be finite (and > 0 in perspective) inside the mask")
    return initial


def _start_from(system: _System, backend, initial: np.ndarray, k: float) -> float:
    """Put ``initial`` (in the unknown's units, less the offset) into the backend; returns its energy."""
    grid = system.grid
    values = initial[grid.rows, grid.cols]
    z = grid.scatter((np.log(values) if system.perspective else values) - system.z_offset)
    backend.set_depth(z)
    return backend.update_weights(k)


def _irls(system: _System, k, max_iter, tol, cg_rtol, cg_max_iter, backend, callback, start_energy=None):
    """The BiNI IRLS loop; ``backend`` holds the state and runs the kernels."""
    # E_0 = ½||b||² (z = 0, all weights ½; b holds -n_up twice and -n_right twice per pixel), or the
    # energy of the given start.
    energy_prev = float(np.sum(system.n_up**2 + system.n_right**2)) if start_energy is None else start_energy
    energies, cg_counts, converged = [], [], False
    for step in range(max_iter):
        backend.shift_toward_prior()
        backend.assemble()
        cg_counts.append(backend.solve(cg_rtol, cg_max_iter))
        energy = backend.update_weights(k)
        energies.append(energy)
        if callback is not None:
            callback(step, energy)
        # A zero energy (e.g. every normal facing straight at the camera) is converged too.
        if energy_prev == 0 or abs(energy - energy_prev) < tol * energy_prev:
            converged = True
            break
        energy_prev = energy
    return energies, cg_counts, converged


class _NumbaBackend:
    """CPU state and kernels (:mod:`recon.core._bini_kernels`).

    Vectors (z, residuals, right-hand side) are float64; ``matrix_dtype``
    stores the stencil, the weights and the preconditioner.
    """

    def __init__(self, system: _System, matrix_dtype) -> None:
        from recon.core import _bini_kernels

        self.kernels = _bini_kernels
        self.s = system
        size = system.grid.size
        self.w_up = np.full(size, 0.5, dtype=matrix_dtype)
        self.w_right = np.full(size, 0.5, dtype=matrix_dtype)
        self.z = np.zeros(size)
        self.c_up, self.c_left, self.diag, self.inv_diag = (np.zeros(size, dtype=matrix_dtype) for _ in range(4))
        self.rhs, self.r, self.p, self.q = (np.zeros(size) for _ in range(4))
        self.differences = tuple(np.zeros(size) for _ in range(4))  # A_up z, A_down z, A_right z, A_left z
        self.prior_cells = np.flatnonzero(system.prior_w > 0)

    def set_depth(self, z: np.ndarray) -> None:
        """Start from the grid vector ``z`` (0 outside the mask)."""
        self.z[:] = z

    def shift_toward_prior(self) -> None:
        """Shift the warm start by the mean prior difference.

        Without this the global offset (the null space) would follow the
        prior only through the weak λ term. As in the reference, differences
        that are exactly 0 are left out of the mean.
        """
        if self.prior_cells.size:
            diff = self.s.prior_z[self.prior_cells] - self.z[self.prior_cells]
            diff = diff[diff != 0]
            if diff.size:
                self.z[self.s.grid.cells] += diff.mean()  # padding cells stay exactly 0

    def assemble(self) -> None:
        s = self.s
        self.kernels.assemble(
            self.w_up,
            self.w_right,
            s.a_up,
            s.a_down,
            s.a_right,
            s.a_left,
            s.n_up,
            s.n_right,
            s.prior_w,
            s.prior_z,
            s.grid.width,
            self.c_up,
            self.c_left,
            self.diag,
            self.inv_diag,
            self.rhs,
        )

    def solve(self, rtol: float, max_iter: int) -> int:
        return self.kernels.pcg(
            self.c_up,
            self.c_left,
            self.diag,
            self.inv_diag,
            self.rhs,
            self.z,
            rtol,
            max_iter,
            self.s.grid.width,
            self.r,
            self.p,
            self.q,
        )

    def update_weights(self, k: float) -> float:
        """New weights from z; returns the energy with the new weights."""
        s, w2 = self.s, self.s.grid.width
        # r and q are free until the next solve: they hold the sigmoid arguments.
        self.kernels.row_differences(
            self.z, s.a_up, s.a_down, s.a_right, s.a_left, k, w2, *self.differences, self.r, self.q
        )
        _sigmoid(self.r, out=self.w_up)
        _sigmoid(self.q, out=self.w_right)
        return self.kernels.energy(*self.differences, s.n_up, s.n_right, self.w_up, self.w_right)

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(z, w_up, w_right) as float64 numpy grid vectors."""
        return self.z, self.w_up.astype(np.float64), self.w_right.astype(np.float64)


def _sigmoid(t: np.ndarray, out: np.ndarray) -> None:
    """out = 1 / (1 + exp(-t)), without overflow; numpy's exp is SIMD-vectorised."""
    e = np.exp(-np.abs(t))
    np.divide(np.where(t >= 0, 1.0, e), 1.0 + e, out=out, casting="same_kind")
