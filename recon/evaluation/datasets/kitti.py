"""KITTI, Eigen test split with the annotated (accumulated LiDAR) depth.

RGB and ground truth are cut to 352×1216 by the KB crop **before**
prediction (top = H − 352, left = ⌊(W − 1216)/2⌋), and scored inside the
Eigen crop computed on that cropped frame, with 1e-5 < g < 80 m. Split lines
read ``rgb gt focal``; lines whose gt is ``None`` have no ground truth and are
dropped (652 of 697 remain).
"""

from __future__ import annotations

import math

import numpy as np

from recon.core.camera import Intrinsics
from recon.errors import InputError
from recon.evaluation.datasets import RootReader, strip_suffix
from recon.evaluation.datasets.archive import DataRoot
from recon.evaluation.samples import Sample, eigen_crop

KB_HEIGHT, KB_WIDTH = 352, 1216
MIN_DEPTH, MAX_DEPTH = 1e-5, 80.0
#: Eigen (default) and Garg crops as fractions of the cropped frame: (rows), (cols).
CROPS = {
    "eigen": ((0.3324324, 0.91351351), (0.0359477, 0.96405229)),
    "garg": ((0.40810811, 0.99189189), (0.0359477, 0.96405229)),
}


def kb_crop(array: np.ndarray) -> np.ndarray:
    """The 352×1216 KB crop of a KITTI frame, bottom-aligned and centred horizontally."""
    height, width = array.shape[:2]
    top, left = height - KB_HEIGHT, (width - KB_WIDTH) // 2
    return array[top : top + KB_HEIGHT, left : left + KB_WIDTH]


def crop_mask(shape: tuple[int, int], crop: str = "eigen") -> np.ndarray:
    """The Eigen (or Garg) evaluation crop of a (cropped) KITTI frame."""
    (r0, r1), (c0, c1) = CROPS[crop]
    height, width = shape
    rows = (math.floor(r0 * height), math.floor(r1 * height))
    return eigen_crop(shape, rows, (math.floor(c0 * width), math.floor(c1 * width)))


def has_ground_truth(line: str) -> bool:
    """False for the split lines whose gt column is ``None``."""
    columns = line.split()
    return len(columns) >= 2 and columns[1] != "None"


class Kitti(RootReader):
    """KITTI Eigen split; split lines ``rgb gt focal`` relative to the root."""

    columns = 2

    def __init__(self, root: DataRoot, crop: str = "eigen") -> None:
        if crop not in CROPS:
            raise ValueError(f"crop must be one of {', '.join(CROPS)}, got {crop!r}")
        super().__init__(root)
        self.crop = crop

    def load(self, line: str) -> Sample:
        rgb_path, gt_path, *rest = self.columns_of(line)
        rgb = self.read_rgb(rgb_path)
        depth = self.root.read_uint16(gt_path) / 256.0
        if rgb.shape[:2] != depth.shape:
            raise InputError(f"RGB is {rgb.shape[:2]} but depth is {depth.shape}", self.root.where(gt_path))
        if depth.shape[0] < KB_HEIGHT or depth.shape[1] < KB_WIDTH:
            raise InputError(
                f"a KITTI frame is at least {KB_HEIGHT}x{KB_WIDTH}, got {depth.shape}", self.root.where(gt_path)
            )
        rgb, depth = np.ascontiguousarray(kb_crop(rgb)), kb_crop(depth)
        valid = (depth > MIN_DEPTH) & (depth < MAX_DEPTH) & crop_mask(depth.shape, self.crop)
        intrinsics = None
        if rest:
            try:
                intrinsics = Intrinsics.from_focal(KB_WIDTH, KB_HEIGHT, float(rest[0]))
            except ValueError:
                raise InputError(f"split line {line!r} has no usable focal", str(self.root.path)) from None
        return Sample(strip_suffix(rgb_path), rgb, "outdoor", depth_gt=depth, depth_valid=valid, intrinsics=intrinsics)
