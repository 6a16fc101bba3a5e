"""The depth→normal fitter of :mod:`recon.core.normals` in torch: batched, differentiable, on any device.

The same window fit (Long et al. 2020) as :func:`recon.core.normals.normals_from_depth`,
for training losses and searches that need gradients with respect to depth or
the intrinsics. It always computes in float64 because the 3×3 normal equations
are ill-conditioned in camera coordinates (10⁴–10⁷, f / window squared); the
basis below brings them to about 10². Needs torch (``pip install
'geowizard-recon[predict]'``); the tests check it against the compiled fitter.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from recon.core.camera import Intrinsics
from recon.core.checks import ShapeError, check_shape
from recon.core.normals import check_fit_options

__all__ = ["ShiftedPlaneFit", "depth_planes_torch", "normals_from_depth_torch", "planes_to_normals_torch"]


def normals_from_depth_torch(
    depth: torch.Tensor,
    K: torch.Tensor | Intrinsics,
    window: int = 5,
    mask: torch.Tensor | None = None,
    max_rel_depth_jump: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched, differentiable twin of :func:`recon.core.normals.normals_from_depth`.

    Parameters
    ----------
    depth : (B, H, W) or (H, W) tensor
        z-depth; invalid where <= 0, NaN, inf or masked out.
    K : (3, 3) or (B, 3, 3) tensor, or Intrinsics
        OpenCV intrinsics in pixels (integer centres). Gradients flow into
        fx, fy, cx, cy when K requires grad.
    window, max_rel_depth_jump
        As in :func:`recon.core.normals.normals_from_depth`.
    mask : (B, H, W) or (H, W) bool tensor, optional

    Returns
    -------
    normals : (B, H, W, 3) or (H, W, 3) tensor
        Unit, OpenCV frame, facing the camera; 0 where invalid. Same dtype as
        ``depth`` (computed in float64), differentiable w.r.t. depth and K.
    valid : bool tensor of the leading shape of ``normals``
    """
    depth_safe, valid_in, out_dtype, unbatched = _prepare_depth(depth, mask, window, max_rel_depth_jump)
    height, width = depth_safe.shape[1:]
    radius = window // 2
    # Work in bands of rows so the ~40 temporaries stay in cache: the fit is
    # memory-bound, and whole-image temporaries run at DRAM speed (3x slower).
    # Each band carries a halo of `radius` rows; bands of >= 16 radii keep that
    # overhead small, so the cost stays flat in the window size.
    band = max(16 * radius, _BAND_PIXELS // width)
    normals, valid = [], []
    for top in range(0, height, band):
        bottom = min(height, top + band)
        lo, hi = max(0, top - radius), min(height, bottom + radius)
        n_band, ok_band = _fit_rows(depth_safe[:, lo:hi], valid_in[:, lo:hi], K, radius, max_rel_depth_jump, lo)
        normals.append(n_band[:, :, top - lo : bottom - lo])
        valid.append(ok_band[:, top - lo : bottom - lo])
    normals, valid = torch.cat(normals, dim=2), torch.cat(valid, dim=1)
    normals = normals.permute(0, 2, 3, 1).to(out_dtype)
    if unbatched:
        return normals[0], valid[0]
    return normals, valid


def depth_planes_torch(
    depth: torch.Tensor,
    window: int = 5,
    mask: torch.Tensor | None = None,
    max_rel_depth_jump: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel plane coefficients of a depth map, independent of the intrinsics.

    The window fit of :func:`recon.core.normals.normals_from_depth` in the basis described
    below: d·(α + β·Δu + γ·Δv) = 1 over each window. Pair with
    :func:`planes_to_normals_torch` to get normals for any K; this split lets
    a focal-length search reuse one fit per depth map. Unbanded: meant for
    small maps (use :func:`normals_from_depth_torch` for large ones).

    Parameters
    ----------
    depth : (B, H, W) tensor
        z-depth; invalid where <= 0, NaN, inf or masked out.
    window, mask, max_rel_depth_jump
        As in :func:`normals_from_depth_torch`.

    Returns
    -------
    planes : (B, 3, H, W) float64 tensor
        (α, β, γ) per pixel; differentiable w.r.t. depth.
    valid : (B, H, W) bool tensor
    """
    depth_safe, valid_in, _, _ = _prepare_depth(depth, mask, window, max_rel_depth_jump)
    planes, solved = _window_planes(depth_safe, valid_in, window // 2, max_rel_depth_jump)
    return planes, valid_in & solved


def planes_to_normals_torch(planes: torch.Tensor, K: torch.Tensor | Intrinsics, row0: int = 0) -> torch.Tensor:
    """Unit camera-facing normals (B, 3, H, W) from :func:`depth_planes_torch` coefficients.

    n = (β·fx, γ·fy, α - β·(u - cx) - γ·(v - cy)); since n·K⁻¹[u, v, 1] = α, the
    normal faces the camera exactly when α < 0. ``K`` is (3, 3), (B, 3, 3) or
    an Intrinsics; ``row0`` is the image row of the first row of ``planes``.
    Differentiable w.r.t. the planes and K.
    """
    if isinstance(K, Intrinsics):
        K = torch.from_numpy(K.matrix)
    K = K.to(device=planes.device, dtype=torch.float64)
    if K.dim() == 2:
        K = K.expand(planes.shape[0], 3, 3)
    check_shape(K, "B 3 3", name="K")
    fx, fy, cx, cy = (K[:, i, j][:, None, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    u = torch.arange(planes.shape[3], device=planes.device, dtype=torch.float64)
    v = torch.arange(row0, row0 + planes.shape[2], device=planes.device, dtype=torch.float64)[:, None]
    alpha, beta, gamma = planes.unbind(1)
    nx, ny = beta * fx, gamma * fy
    nz = alpha - beta * (u - cx) - gamma * (v - cy)
    # Component-wise norm: a strided vector_norm over dim 1 is several times slower on CPU.
    # sqrt sees 1 where the vector is 0 (invalid windows), so its gradient stays finite.
    squared = nx * nx + ny * ny + nz * nz
    norm = torch.sqrt(torch.where(squared > 0, squared, torch.ones_like(squared)))
    scale = torch.where(alpha > 0, -1.0, 1.0) / norm
    return torch.stack([nx * scale, ny * scale, nz * scale], dim=1)


class ShiftedPlaneFit:
    """Plane fits of ``depth + ρ`` for any shifts ρ, from one set of window sums.

    With d = d̂ + ρ the normal equations of :func:`depth_planes_torch` are
    polynomial in ρ: G(ρ) = G₂ + 2ρ·G₁ + ρ²·G₀ and h(ρ) = h₁ + ρ·h₀, where
    G_k = Σ d̂ᵏ a aᵀ and h_k = Σ d̂ᵏ a. Computing G₀, G₁, G₂, h₀, h₁ once makes
    each further shift a per-pixel 3×3 solve: what a search over the shift
    of an affine depth map (``recon.core.scale_shift``) evaluates again and again.

    Parameters
    ----------
    depth : (H, W) tensor
        d̂; invalid where not finite or masked out (ρ must keep d̂ + ρ > 0).
    window : int
        Odd window size, as in :func:`depth_planes_torch`.
    mask : (H, W) bool tensor, optional
    """

    def __init__(self, depth: torch.Tensor, window: int = 5, mask: torch.Tensor | None = None) -> None:
        check_shape(depth, "H W", name="depth")
        check_fit_options(window)
        depth = depth.to(torch.float64)
        valid = torch.isfinite(depth)
        if mask is not None:
            valid &= mask.to(device=depth.device, dtype=torch.bool)
        d = torch.where(valid, depth, torch.zeros_like(depth))[None]
        w = valid.to(torch.float64)[None]
        radius = window // 2
        self.count, self.g0, self.h0 = _weighted_moments(w, w, w, radius)
        _, self.g1, self.h1 = _weighted_moments(w, w * d, w * d, radius)
        _, self.g2, _ = _weighted_moments(w, w * d * d, w, radius)
        self.valid = valid

    def planes(self, shifts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(R, 3, H, W) plane coefficients and (R, H, W) validity for shifts (R,); differentiable in them."""
        rho = shifts.to(torch.float64)[:, None, None, None]
        gram = self.g2 + 2 * rho * self.g1 + rho * rho * self.g0
        rhs = self.h1 + rho * self.h0
        planes, solved = _solve_sym3(gram, rhs, self.count.expand(len(shifts), -1, -1))
        return planes, solved & self.valid[None]


# --------------------------------------------------------------------------- internals


def _prepare_depth(
    depth: torch.Tensor, mask: torch.Tensor | None, window: int, max_rel_depth_jump: float | None
) -> tuple[torch.Tensor, torch.Tensor, torch.dtype, bool]:
    """Validate arguments; return float64 (B, H, W) depth with 1 at invalid pixels, validity, dtype, unbatched."""
    check_fit_options(window, max_rel_depth_jump)
    unbatched = depth.dim() == 2
    if unbatched:
        depth = depth[None]
        mask = None if mask is None else mask[None]
    check_shape(depth, "B H W", name="depth")
    out_dtype = depth.dtype if depth.is_floating_point() else torch.float32
    depth = depth.to(torch.float64)
    valid = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        check_shape(mask, "B H W", name="mask")
        if mask.shape != depth.shape:
            raise ShapeError(f"mask: expected shape {tuple(depth.shape)}, got {tuple(mask.shape)}")
        valid &= mask.to(device=depth.device, dtype=torch.bool)
    return torch.where(valid, depth, torch.ones_like(depth)), valid, out_dtype, unbatched


# The fit is solved in a per-window basis that keeps the 3×3 system well
# conditioned. With P = d·K⁻¹[u, v, 1] and (Δu, Δv) the pixel offset from the
# window centre c, the plane n·P = 1 reads d·(α + β·Δu + γ·Δv) = 1 with
#     α = n·K⁻¹[u_c, v_c, 1],  β = n_x / fx,  γ = n_y / fy.
# The least-squares problem over the window is the same as Long et al.'s (a
# linear change of unknowns), but its normal equations
#     G [α β γ]ᵀ = h,  G = Σ d² a aᵀ,  h = Σ d a,  a = [1, Δu, Δv]ᵀ
# are in pixel units (condition ~10²) instead of the 10⁴–10⁷ of Σ P Pᵀ.
# G and h do not depend on the intrinsics: K only enters planes_to_normals_torch.


_BAND_PIXELS = 1 << 16


def _fit_rows(
    depth: torch.Tensor,
    valid: torch.Tensor,
    K: torch.Tensor | Intrinsics,
    radius: int,
    max_rel_jump: float | None,
    row0: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normals (B, 3, h, W) and validity (B, h, W) of rows row0 .. row0 + h of the image.

    Windows are cut at the slab's first and last rows, so callers pass a halo
    of ``radius`` rows around the rows they keep (none at the image border).
    """
    planes, solved = _window_planes(depth, valid, radius, max_rel_jump)
    normals = planes_to_normals_torch(planes, K, row0)
    ok = valid & solved
    return torch.where(ok[:, None], normals, torch.zeros_like(normals)), ok


def _window_planes(
    depth: torch.Tensor, valid: torch.Tensor, radius: int, max_rel_jump: float | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(α, β, γ) per pixel and the "well posed" flag, by box sums or the gated loop."""
    if max_rel_jump is None:
        count, gram, rhs = _box_moments(depth, valid, radius)
    else:
        count, gram, rhs = _gated_moments(depth, valid, radius, max_rel_jump)
    return _solve_sym3(gram, rhs, count)


def _box_sum(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Sum of (B, C, H, W) over (2r+1)² windows with zero padding, via cumulative sums."""
    size = 2 * radius + 1
    x = F.pad(x, (radius + 1, radius, radius + 1, radius))
    x = x.cumsum(-1)
    x = x[..., size:] - x[..., :-size]
    x = x.cumsum(-2)
    return x[..., size:, :] - x[..., :-size, :]


def _box_moments(
    depth: torch.Tensor, valid: torch.Tensor, radius: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Window count, G (B, 6, H, W: 00 0u 0v uu uv vv) and h (B, 3, H, W) by box sums."""
    w = valid.to(depth.dtype)
    d1 = depth * w
    count, gram, rhs = _weighted_moments(w, d1 * depth, d1, radius)
    return count, gram, rhs


def _weighted_moments(
    count_weight: torch.Tensor, gram_weight: torch.Tensor, rhs_weight: torch.Tensor, radius: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Window sums Σ c, Σ g·a aᵀ and Σ r·a for per-pixel weights c, g, r (B, H, W), a = [1, Δu, Δv].

    Sums are taken in pixel coordinates with the origin at the slab centre
    and re-centred on each window; in float64 the cancellation costs about
    1e-10 relative, far below what the solve or the validity test resolves.
    """
    _, height, width = gram_weight.shape
    dtype, device = gram_weight.dtype, gram_weight.device
    u = torch.arange(width, device=device, dtype=dtype) - width / 2
    v = (torch.arange(height, device=device, dtype=dtype) - height / 2)[:, None]
    g, r = gram_weight, rhs_weight
    per_pixel = [count_weight, g, g * u, g * v, g * u * u, g * u * v, g * v * v, r, r * u, r * v]
    sums = _box_sum(torch.stack(per_pixel, 1), radius)
    count, s, su, sv, suu, suv, svv, t, tu, tv = sums.unbind(1)
    gram = torch.stack(
        [
            s,
            su - u * s,
            sv - v * s,
            suu - 2 * u * su + u * u * s,
            suv - u * sv - v * su + u * v * s,
            svv - 2 * v * sv + v * v * s,
        ],
        dim=1,
    )
    rhs = torch.stack([t, tu - u * t, tv - v * t], dim=1)
    return count, gram, rhs


def _gated_moments(
    depth: torch.Tensor, valid: torch.Tensor, radius: int, max_rel_jump: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """As :func:`_box_moments`, keeping only neighbours within a relative depth jump of the centre.

    The neighbour set depends on the centre pixel, so box filters cannot be
    used; this loops over the k² window offsets, each step vectorised over
    all pixels.
    """
    batch, height, width = depth.shape
    pad = (radius, radius, radius, radius)
    depth_pad = F.pad(depth, pad, value=1.0)
    valid_pad = F.pad(valid, pad, value=False)
    zeros = torch.zeros(batch, height, width, dtype=depth.dtype, device=depth.device)
    count = zeros.clone()
    gram = [zeros.clone() for _ in range(6)]
    rhs = [zeros.clone() for _ in range(3)]
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            neighbour = depth_pad[:, radius + dv : radius + dv + height, radius + du : radius + du + width]
            keep = valid_pad[:, radius + dv : radius + dv + height, radius + du : radius + du + width]
            keep = (keep & ((neighbour - depth).abs() <= max_rel_jump * depth)).to(depth.dtype)
            d1 = neighbour * keep
            d2 = d1 * neighbour
            count = count + keep
            for i, weight in enumerate((1, du, dv, du * du, du * dv, dv * dv)):
                gram[i] = gram[i] + weight * d2
            for i, weight in enumerate((1, du, dv)):
                rhs[i] = rhs[i] + weight * d1
    return count, torch.stack(gram, 1), torch.stack(rhs, 1)


def _solve_sym3(gram: torch.Tensor, rhs: torch.Tensor, count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve G x = h per pixel by the adjugate; also return the "well posed" flag.

    The fit is well posed when the window holds at least 3 valid pixels that
    are not collinear. For unit weights det(G) is then an integer >= 1 (and 0
    when collinear); with weights d² it is compared against 1e-3·(mean d²)³.
    """
    g00, g0u, g0v, guu, guv, gvv = gram.unbind(1)
    c00, c01, c02 = guu * gvv - guv * guv, g0v * guv - g0u * gvv, g0u * guv - g0v * guu
    c11, c12, c22 = g00 * gvv - g0v * g0v, g0u * g0v - g00 * guv, g00 * guu - g0u * g0u
    det = g00 * c00 + g0u * c01 + g0v * c02
    h0, hu, hv = rhs.unbind(1)
    adj_h = torch.stack(
        [c00 * h0 + c01 * hu + c02 * hv, c01 * h0 + c11 * hu + c12 * hv, c02 * h0 + c12 * hu + c22 * hv], dim=1
    )
    mean_d2 = g00 / count.clamp(min=1)
    ok = (count > 2.5) & (det > 1e-3 * mean_d2**3)
    solution = adj_h / torch.where(ok, det, torch.ones_like(det))[:, None]
    return solution, ok
