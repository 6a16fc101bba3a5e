"""What the GeoWizard pipeline returns, and how its depth is coloured for viewing."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Prediction:
    """One image's GeoWizard prediction.

    Attributes
    ----------
    depth : (H, W) float32
        Affine-invariant z-depth in [0, 1], 0 = nearest, 1 = farthest (not
        disparity), min-max normalised per image, at the input resolution.
    normal : (H, W, 3) float32
        Unit normals (up to resizing) in the toolkit's OpenCV camera frame
        (x right, y down, z forward), facing the camera.
    normal_raw : (H, W, 3) float32
        The same normals in GeoWizard's own convention (x left, y up,
        z toward the viewer; ``convert_normals(..., "geowizard", ...)``).
    uncertainty : (H, W) float32 or None
        Depth ensemble spread (median absolute deviation over the range);
        None for a single member.
    depth_processing, normal_raw_processing : arrays or None
        The maps at processing resolution (8·floor(h/8) × 8·floor(w/8)),
        when requested with ``return_processing_res=True``.
    depth_members, normal_raw_members : arrays or None
        (N, h, w) depth and (N, 3, h, w) raw normals of every member before
        ensembling, at processing resolution, with ``return_members=True``.
    unet_evaluations : int
        UNet forward calls made for this image (batched calls count once).
    """

    depth: np.ndarray
    normal: np.ndarray
    normal_raw: np.ndarray
    uncertainty: np.ndarray | None = None
    depth_processing: np.ndarray | None = None
    normal_raw_processing: np.ndarray | None = None
    depth_members: np.ndarray | None = None
    normal_raw_members: np.ndarray | None = None
    unet_evaluations: int = 0

    def __repr__(self) -> str:
        height, width = self.depth.shape
        members = "" if self.depth_members is None else f", {len(self.depth_members)} members"
        spread = "" if self.uncertainty is None else ", uncertainty"
        return (
            f"Prediction({width}x{height}, affine depth, normals in the opencv frame{spread}{members}, "
            f"{self.unet_evaluations} UNet calls)"
        )


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 picture of a depth map in [0, 1] (0 near): matplotlib's Spectral colormap, as GeoWizard's.

    The colormap's lookup table is indexed with floor(d · 256), clamped to
    [0, 255]; NaN (no depth) maps to index 0 like the reference's casts.
    """
    from matplotlib import colormaps

    lut = colormaps["Spectral"](np.linspace(0, 1, 256))[:, :3]
    index = np.clip(np.nan_to_num(depth * 256, nan=0.0), 0, 255).astype(np.int64)
    return (lut[index] * 255).astype(np.uint8)
