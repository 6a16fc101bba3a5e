"""A plain torch implementation of the consistency loss of recon.core.scale_shift, as a test oracle.

Built from whole-image tensor operations on the library's own plane fit
(:class:`recon.core.normals_torch.ShiftedPlaneFit`, :func:`recon.core.normals_torch.planes_to_normals_torch`)
rather than per-pixel loops, so it shares no code with the compiled kernels
it checks (``recon.core._plane_kernels``).
"""

from __future__ import annotations

import math

import torch

from recon.core.normals_torch import ShiftedPlaneFit, planes_to_normals_torch


def mean_loss_deg2(problem, ratio: float, focal: float) -> float:
    """Mean Cauchy loss (degrees²) of ``problem`` (a ``_scale_shift_search._Problem``) at (ρ, full-resolution f)."""
    fit = ShiftedPlaneFit(torch.from_numpy(problem.depth), problem.config.window, torch.from_numpy(problem.mask))
    planes, valid = fit.planes(torch.tensor([ratio], dtype=torch.float64))
    fx, fy, cx, cy = problem.camera(focal)
    K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    fitted = planes_to_normals_torch(planes, K)
    target = torch.from_numpy(problem.target).permute(2, 0, 1)
    # Invalid pixels compare the target with itself (no NaN from zero-length normals).
    fitted = torch.where(valid[:, None], fitted, target[None])
    metric = problem.config.metric
    err2 = spherical_error2(fitted, target) if metric == "spherical" else angle_error2(fitted, target)
    c2 = math.radians(problem.config.robust_scale_deg) ** 2
    per_pixel = c2 * torch.log1p(err2 / c2) * math.degrees(1.0) ** 2
    return float(torch.where(valid, per_pixel, torch.zeros_like(per_pixel)).sum() / valid.sum())


def spherical_error2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared spherical-coordinate difference (rad²) of (R, 3, h, w) and (3, h, w) normals.

    Polar angle θ from (0, 0, -1), azimuth φ = atan2(y, x), Δφ wrapped to
    (-π, π] and weighted by √(sin θa · sin θb).
    """
    theta_a, phi_a, sin_a = _spherical(a)
    theta_b, phi_b, sin_b = _spherical(b[None])
    d_phi = torch.remainder(phi_a - phi_b + math.pi, 2 * math.pi) - math.pi
    return (theta_a - theta_b) ** 2 + sin_a * sin_b * d_phi**2


def _spherical(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x, y, z = n.unbind(-3)
    radial = torch.sqrt(x * x + y * y + 1e-24)
    return torch.atan2(radial, -z), torch.atan2(y, x), radial


def angle_error2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared angle (rad²) between (R, 3, h, w) and (3, h, w) normals."""
    b = b[None].expand_as(a)
    cross = torch.linalg.cross(a, b, dim=-3)
    sin = torch.sqrt((cross * cross).sum(-3) + 1e-24)
    return torch.atan2(sin, (a * b).sum(-3)) ** 2
