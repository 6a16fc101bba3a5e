"""DIODE validation: ``<id>.png``, ``<id>_depth.npy`` (H, W, 1), ``<id>_depth_mask.npy``, ``<id>_normal.npy``.

The valid mask is the **file mask alone**: the benchmark's 0.6–350 m range
only clips the aligned prediction, so ground truth under 0.6 m with mask 1
stays valid. The domain comes from the path (``indoors/`` or ``outdoor/``).
Normals are valid where nonzero; their frame is unverified (OpenCV assumed),
which is why the runner's frame self-check exists.
"""

from __future__ import annotations

import numpy as np

from recon.core.conventions import convert_normals
from recon.errors import InputError
from recon.evaluation.datasets import RootReader, strip_suffix
from recon.evaluation.datasets.archive import DataRoot
from recon.evaluation.samples import Sample

MIN_DEPTH, MAX_DEPTH = 0.6, 350.0
#: The frame DIODE's normal files are read in (unverified; see the module docstring).
NORMAL_CONVENTION = "opencv"


def path_domain(relative: str) -> str:
    """``indoor`` for paths under ``indoors/`` (or ``val/indoors/``), else ``outdoor``."""
    return "indoor" if "indoors/" in f"{relative.removeprefix('./')}" else "outdoor"


class Diode(RootReader):
    """DIODE depth (and normals); split lines ``rgb [depth mask]`` relative to the root."""

    def __init__(self, root: DataRoot, *, normals: bool = False) -> None:
        super().__init__(root)
        self.normals = normals

    def load(self, line: str) -> Sample:
        columns = self.columns_of(line)
        rgb_path = columns[0]
        stem = strip_suffix(rgb_path)
        rgb = self.read_rgb(rgb_path)
        if self.normals:
            normal_path = f"{stem}_normal.npy"
            where = self.root.where(normal_path)
            normal = self.root.read_npy(normal_path, ndim=(3,)).astype(np.float64)
            if normal.shape != (*rgb.shape[:2], 3):
                raise InputError(f"normals are {normal.shape}, the RGB {rgb.shape[:2]}", where)
            valid = np.linalg.norm(normal, axis=-1) > 0
            normal_cv = convert_normals(normal, NORMAL_CONVENTION, "opencv")
            return Sample(stem, rgb, path_domain(rgb_path), normal_gt=normal_cv, normal_valid=valid)
        depth_path = columns[1] if len(columns) > 1 else f"{stem}_depth.npy"
        mask_path = columns[2] if len(columns) > 2 else f"{stem}_depth_mask.npy"
        depth = self.root.read_npy(depth_path, ndim=(2, 3))
        mask = self.root.read_npy(mask_path, ndim=(2,))
        depth = depth[..., 0] if depth.ndim == 3 else depth
        for array, path in ((depth, depth_path), (mask, mask_path)):
            if array.shape != rgb.shape[:2]:
                raise InputError(f"expected {rgb.shape[:2]} like the RGB, got {array.shape}", self.root.where(path))
        depth = depth.astype(np.float64)
        valid = (mask > 0) & np.isfinite(depth) & (depth > 0)
        return Sample(stem, rgb, path_domain(rgb_path), depth_gt=np.where(valid, depth, 0.0), depth_valid=valid)
