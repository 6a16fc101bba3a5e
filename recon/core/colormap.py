"""Depth maps as pictures: GeoWizard's colours (matplotlib's Spectral, near warm, far cool)."""

from __future__ import annotations

import numpy as np


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 picture of a depth map in [0, 1] (0 near): matplotlib's Spectral colormap, as GeoWizard's.

    The colormap's lookup table is indexed with floor(d · 256), clamped to
    [0, 255]; NaN (no depth) maps to index 0 like the reference's casts.
    """
    from matplotlib import colormaps

    lut = colormaps["Spectral"](np.linspace(0, 1, 256))[:, :3]
    index = np.clip(np.nan_to_num(depth * 256, nan=0.0), 0, 255).astype(np.int64)
    return (lut[index] * 255).astype(np.uint8)


def depth_picture(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 picture of a depth map of any units: min–max over ``mask`` (near warm), white outside it.

    Parameters
    ----------
    depth : (H, W) float
        z-depth, affine or metric.
    mask : (H, W) bool
        The pixels with depth; those outside are white.
    """
    inside = depth[mask]
    near, far = (float(inside.min()), float(inside.max())) if inside.size else (0.0, 1.0)
    scaled = (depth - near) / max(far - near, 1e-12)
    return np.where(mask[..., None], colorize_depth(scaled), 255).astype(np.uint8)
