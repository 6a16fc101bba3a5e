"""One ground-truth frame of a benchmark, in the toolkit's conventions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.core.camera import Intrinsics


@dataclass(frozen=True, repr=False)
class Sample:
    """A benchmark frame: the predictor's input and the ground truth it is scored against.

    Attributes
    ----------
    id : str
        The RGB path relative to the benchmark root without its extension
        (``test/kitchen_0004/rgb_0001``); unique within a benchmark, and the
        key of predictions and CSV rows.
    rgb : (H, W, 3) uint8
        Exactly what a predictor sees (KITTI: already cropped to 352×1216).
    domain : str
        ``indoor``, ``outdoor`` or ``object`` (GeoWizard's domain for this frame).
    depth_gt : (H, W) float64, optional
        Metric z-depth, metres; 0 where there is none.
    depth_valid : (H, W) bool, optional
        The benchmark's evaluation mask: range, crop and file mask applied.
    normal_gt : (H, W, 3) float64, optional
        Ground-truth normals in the canonical OpenCV frame (not renormalised:
        quantised files give vectors slightly off unit length).
    normal_valid : (H, W) bool, optional
    intrinsics : Intrinsics, optional
        The camera where the benchmark gives one (for geometric consistency).
    """

    id: str
    rgb: np.ndarray
    domain: str
    depth_gt: np.ndarray | None = None
    depth_valid: np.ndarray | None = None
    normal_gt: np.ndarray | None = None
    normal_valid: np.ndarray | None = None
    intrinsics: Intrinsics | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the frame: the shape every prediction must have."""
        return self.rgb.shape[:2]

    def __repr__(self) -> str:
        height, width = self.shape
        cues = [name for name in ("depth", "normal") if getattr(self, f"{name}_gt") is not None]
        return f"Sample({self.id!r}, {height}x{width}, {self.domain}, gt={'+'.join(cues) or 'none'})"


def eigen_crop(shape: tuple[int, int], rows: tuple[int, int], cols: tuple[int, int]) -> np.ndarray:
    """A boolean mask that is True inside rows[0]:rows[1] × cols[0]:cols[1] (half-open)."""
    mask = np.zeros(shape, dtype=bool)
    mask[rows[0] : rows[1], cols[0] : cols[1]] = True
    return mask
