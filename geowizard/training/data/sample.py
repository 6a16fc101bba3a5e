"""One training sample, in the toolkit's conventions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geowizard.config import DOMAINS
from recon.core.camera import Intrinsics

__all__ = ["FAR_NORMAL", "Sample"]

#: The normal of far, invalid and background pixels: facing the camera head-on (OpenCV frame).
FAR_NORMAL = np.array([0.0, 0.0, -1.0], dtype=np.float32)


@dataclass(frozen=True)
class Sample:
    """An image with its depth and normals.

    Attributes
    ----------
    rgb : (H, W, 3) uint8
    depth : (H, W) float32
        Planar z-depth (never ray length), in the dataset's units; invalid pixels hold anything.
    normal : (H, W, 3) float32 or None
        Unit normals in the OpenCV camera frame (x right, y down, z forward), facing the camera.
    valid : (H, W) bool
        Pixels whose depth (and normal) are measured.
    domain : {'indoor', 'outdoor', 'object'}
    name : str
        Where the sample came from, for messages.
    intrinsics : recon.core.camera.Intrinsics, optional
        The camera, where known (validation scores geometric consistency with it).
    far_plane : float, optional
        The depth its invalid pixels are trained as (the dataset's "far background", e.g. 5 for the
        reference's object renders); None: the sample's largest valid depth.
    """

    rgb: np.ndarray
    depth: np.ndarray
    normal: np.ndarray | None
    valid: np.ndarray
    domain: str
    name: str = ""
    intrinsics: "Intrinsics | None" = None
    far_plane: float | None = None

    def __post_init__(self) -> None:
        height, width = self.depth.shape
        shapes = {"rgb": (height, width, 3), "valid": (height, width)}
        if self.normal is not None:
            shapes["normal"] = (height, width, 3)
        for field, shape in shapes.items():
            if getattr(self, field).shape != shape:
                raise ValueError(f"{self.name}: {field} is {getattr(self, field).shape}, expected {shape}")
        if self.intrinsics is not None and self.intrinsics.size != (width, height):
            raise ValueError(f"{self.name}: the camera is for {self.intrinsics.size}, the maps are {width}x{height}")
        if self.domain not in DOMAINS:
            raise ValueError(f"{self.name}: domain must be one of {', '.join(DOMAINS)}, got {self.domain!r}")

    def fill_depth(self) -> float:
        """The depth of its invalid pixels when they are filled: :attr:`far_plane`, or the largest valid depth."""
        if self.far_plane is not None:
            return float(self.far_plane)
        return float(self.depth[self.valid].max()) if self.valid.any() else 1.0

    @property
    def size(self) -> tuple[int, int]:
        """(height, width)."""
        return self.depth.shape

    def __repr__(self) -> str:
        height, width = self.size
        normals = "normals" if self.normal is not None else "no normals"
        return f"Sample({self.name!r}, {width}x{height}, {self.domain}, {normals}, {int(self.valid.sum())} valid)"
