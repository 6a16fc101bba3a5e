"""Surface normals: least-squares normals from depth, orientation, angles.

Normals here are canonical (see :mod:`recon.core.conventions`): (H, W, 3), OpenCV
camera frame (x right, y down, z forward), unit length, facing the camera.

The depth→normal fitter follows Long et al. (ECCV 2020), as GeoWizard's
reconstruction uses it: for every pixel, the valid 3D points of its k×k
window are fitted with the plane n·P = 1 in the least-squares sense,
n = (Σ P Pᵀ)⁻¹ Σ P, then normalised and turned toward the camera. The window
moments are sums over the window's columns, so the cost hardly grows with k.
The fits are compiled loops (:mod:`recon.core._plane_kernels`) in float64,
solved in a per-window basis that keeps the 3×3 systems well conditioned;
:mod:`recon.core.normals_torch` is their batched, differentiable twin (any
device), which needs torch.
"""

from __future__ import annotations

import numpy as np

from recon.core.camera import Intrinsics
from recon.core.checks import as_bool_mask, check_intrinsics, check_shape
from recon.core.conventions import CONVENTIONS, convert_normals

__all__ = [
    "CONVENTIONS",
    "angular_error_deg",
    "convert_normals",
    "normals_from_depth",
    "orient_toward_camera",
]


def normals_from_depth(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    window: int = 5,
    mask: np.ndarray | None = None,
    max_rel_depth_jump: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares normals of a z-depth map (Long et al. 2020 plane fit).

    Parameters
    ----------
    depth : (H, W) float
        z-depth along the optical axis (metric or affine-shifted; any
        positive unit). Pixels that are masked out, <= 0, NaN or inf are
        invalid and never influence other pixels.
    intrinsics : Intrinsics
        Camera of the depth map (integer pixel centres).
    window : int, optional
        Odd window side k (default 5). Cost is independent of k unless
        ``max_rel_depth_jump`` is set.
    mask : (H, W) bool, optional
        Pixels to use; default all.
    max_rel_depth_jump : float, optional
        Occlusion-aware gating: a neighbour q of pixel p is dropped from p's
        fit when |d_q - d_p| > max_rel_depth_jump · d_p (e.g. 0.05), so
        normals do not smear across depth edges. This path visits the k²
        offsets, so its cost grows with k.

    Returns
    -------
    normals : (H, W, 3) float32
        Unit normals, OpenCV camera frame, facing the camera; 0 where invalid.
    valid : (H, W) bool
        True where the centre depth is valid and its window holds at least
        three valid, non-collinear pixels with a finite fit.

    Examples
    --------
    A wall at constant depth faces the camera along -z everywhere:

    >>> from recon.core.camera import Intrinsics
    >>> K = Intrinsics.from_fov(width=8, height=6, fov_x_deg=60.0)
    >>> normals, valid = normals_from_depth(np.full((6, 8), 2.0), K, window=3)
    >>> bool(valid.all()), bool(np.allclose(normals, [0.0, 0.0, -1.0], atol=1e-6))
    (True, True)
    """
    depth = np.asarray(depth)
    check_shape(depth, "H W", name="depth")
    check_intrinsics(intrinsics, depth.shape, name="depth")
    check_fit_options(window, max_rel_depth_jump)
    from recon.core import _plane_kernels

    depth = np.asarray(depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = as_bool_mask(mask, depth.shape) & np.isfinite(depth) & (depth > 0)
    camera = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    if max_rel_depth_jump is None:
        normals, solved = _plane_kernels.window_normals(depth, valid, window // 2, *camera)
    else:
        normals, solved = _plane_kernels.gated_window_normals(depth, valid, window // 2, max_rel_depth_jump, *camera)
    return normals.astype(np.float32), solved


def check_fit_options(window: int, max_rel_depth_jump: float | None = None) -> None:
    """Raise ValueError unless ``window`` is an odd integer >= 3 and ``max_rel_depth_jump`` is None or positive."""
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd integer >= 3, got {window}")
    if max_rel_depth_jump is not None and not max_rel_depth_jump > 0:
        raise ValueError(f"max_rel_depth_jump must be positive, got {max_rel_depth_jump}")


def orient_toward_camera(normals: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Flip normals that face away from the camera (n · viewing ray > 0).

    Parameters
    ----------
    normals : (H, W, 3) float, OpenCV frame
    intrinsics : Intrinsics

    Returns
    -------
    (H, W, 3) float
        Same dtype; each vector is either unchanged or negated.
    """
    check_shape(normals, "H W 3", name="normals")
    # n · K⁻¹[u, v, 1] from the rays' two 1-D factors: a third of the time of building every ray.
    u = (np.arange(intrinsics.width) - intrinsics.cx) / intrinsics.fx
    v = (np.arange(intrinsics.height) - intrinsics.cy) / intrinsics.fy
    away = normals[..., 0] * u[None, :] + normals[..., 1] * v[:, None] + normals[..., 2] > 0
    return np.where(away[..., None], -normals, normals).astype(normals.dtype, copy=False)


def angular_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between two normal maps in degrees.

    Uses atan2(|a × b|, a · b), which stays accurate near 0° and 180° where
    arccos loses precision; inputs need not be unit length.

    Parameters
    ----------
    a, b : (..., 3) float

    Returns
    -------
    (...,) float64 angle in [0, 180].

    Examples
    --------
    >>> angular_error_deg([0.0, 0.0, -1.0], [0.0, 1.0, -1.0]).round(6)
    np.float64(45.0)
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.degrees(np.arctan2(cross, np.einsum("...c,...c->...", a, b)))
