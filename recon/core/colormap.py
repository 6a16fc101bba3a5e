"""Depth maps as pictures: GeoWizard's colours (the Spectral colormap, near warm, far cool)."""

from __future__ import annotations

import numpy as np

#: ColorBrewer's 11-class Spectral scheme (8-bit RGB, red to violet): matplotlib's "Spectral" interpolates it
#: linearly. Stored here so that a depth picture needs no plotting library.
SPECTRAL_RGB = (
    (158, 1, 66), (213, 62, 79), (244, 109, 67), (253, 174, 97), (254, 224, 139), (255, 255, 191),
    (230, 245, 152), (171, 221, 164), (102, 194, 165), (50, 136, 189), (94, 79, 162),
)  # fmt: skip


def spectral_lut(entries: int = 256) -> np.ndarray:
    """(entries, 3) float64 RGB in [0, 1]: the Spectral colormap sampled evenly, as matplotlib's lookup table."""
    anchors = np.asarray(SPECTRAL_RGB, dtype=np.float64) / 255
    where = np.linspace(0, 1, entries)
    stops = np.linspace(0, 1, len(anchors))
    return np.stack([np.interp(where, stops, anchors[:, c]) for c in range(3)], axis=1)


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 picture of a depth map in [0, 1] (0 near): the Spectral colormap, as GeoWizard's.

    The colormap's lookup table is indexed with floor(d · 256), clamped to
    [0, 255]; NaN (no depth) maps to index 0 like the reference's casts.
    """
    index = np.clip(np.nan_to_num(depth * 256, nan=0.0), 0, 255).astype(np.int64)
    return (spectral_lut()[index] * 255).astype(np.uint8)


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
