"""NYUv2 depth: Marigold's labeled extract (tar or folder) and the official ``.mat`` files.

Ground truth is the **raw** Kinect depth (never the in-painted ``filled``
map), scored inside the Eigen crop, rows 45:471 × columns 41:601, with
1e-3 < g < 10 m. Predictions are made on the full 480×640 frame.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from recon.core.camera import Intrinsics
from recon.errors import InputError, one_line
from recon.evaluation.datasets import RootReader, strip_suffix
from recon.evaluation.samples import Sample, eigen_crop

EIGEN_ROWS = (45, 471)
EIGEN_COLS = (41, 601)
MIN_DEPTH, MAX_DEPTH = 1e-3, 10.0
#: The NYU toolbox's colour camera (used for geometric consistency only).
NYU_INTRINSICS = dict(fx=518.8579, fy=519.4696, cx=325.5824, cy=253.7362)


def nyu_sample(sample_id: str, rgb: np.ndarray, depth: np.ndarray, where: str) -> Sample:
    """A NYUv2 sample from its decoded frame: range and Eigen-crop mask, toolbox intrinsics."""
    if rgb.shape[:2] != depth.shape:
        raise InputError(f"RGB is {rgb.shape[:2]} but depth is {depth.shape}", where)
    valid = (depth > MIN_DEPTH) & (depth < MAX_DEPTH) & eigen_crop(depth.shape, EIGEN_ROWS, EIGEN_COLS)
    height, width = depth.shape
    intrinsics = Intrinsics(**NYU_INTRINSICS, width=width, height=height) if (height, width) == (480, 640) else None
    return Sample(sample_id, rgb, "indoor", depth_gt=depth, depth_valid=valid, intrinsics=intrinsics)


class NyuFolder(RootReader):
    """Marigold's ``nyu_labeled_extracted`` layout; split lines ``rgb depth filled`` (relative paths)."""

    columns = 2

    def load(self, line: str) -> Sample:
        rgb_path, depth_path = self.columns_of(line)[:2]
        rgb = self.read_rgb(rgb_path)
        depth = self.root.read_uint16(depth_path) / 1000.0
        return nyu_sample(strip_suffix(rgb_path), rgb, depth, self.root.where(depth_path))


class NyuMat:
    """The official ``nyu_depth_v2_labeled.mat`` (MATLAB v7.3 = HDF5); split lines are 1-based frame indices.

    h5py sees MATLAB's axes reversed: ``images`` (N, 3, W, H), ``rawDepths``
    (N, W, H) in metres, ``scenes`` object references to uint16 strings.
    Sample ids follow the extract's naming, ``test/<scene>/rgb_<index:04d>``.
    """

    def __init__(self, mat_path: "str | os.PathLike[str]") -> None:
        from recon.extras import require

        require("eval", "the NYUv2 .mat reader")
        import h5py

        self.path = Path(mat_path)
        try:
            self._file = h5py.File(self.path, "r")
            self._images, self._depths, self._scenes = (self._file[k] for k in ("images", "rawDepths", "scenes"))
        except (OSError, KeyError) as error:
            raise InputError(f"not a NYUv2 labeled .mat file ({error})", self.path) from None

    def __repr__(self) -> str:
        return f"NyuMat({str(self.path)!r}, {self._images.shape[0]} frames)"

    def _scene(self, index: int) -> str:
        reference = self._scenes[0, index - 1] if self._scenes.shape[0] == 1 else self._scenes[index - 1, 0]
        name = "".join(map(chr, np.asarray(self._file[reference]).ravel()))
        if not name or not all(c.isalnum() or c in "_-." for c in name) or name.startswith("."):
            raise InputError(f"scene name {name!r} of frame {index} is not a plain folder name", self.path)
        return name

    def _index(self, line: str) -> int:
        try:
            index = int(float(line.split()[0]))
        except (ValueError, IndexError):
            raise InputError(f"split entry {line!r} is not a frame index", self.path) from None
        if not 1 <= index <= self._images.shape[0]:
            raise InputError(f"frame index {index} is outside 1..{self._images.shape[0]}", self.path)
        return index

    def sample_id(self, line: str) -> str:
        index = self._index(line)
        return f"test/{self._scene(index)}/rgb_{index:04d}"

    def load(self, line: str) -> Sample:
        index = self._index(line)
        rgb = np.ascontiguousarray(np.asarray(self._images[index - 1]).transpose(2, 1, 0))
        depth = np.asarray(self._depths[index - 1], dtype=np.float64).T
        return nyu_sample(self.sample_id(line), rgb, depth, str(self.path))


def read_mat_split(splits_path: "str | os.PathLike[str]", key: str = "testNdxs") -> list[str]:
    """The 1-based frame indices of ``splits.mat`` (MATLAB v5) as split lines."""
    import scipy.io

    try:
        indices = np.asarray(scipy.io.loadmat(splits_path)[key]).ravel()
        if indices.dtype.kind not in "iuf" or not np.all(np.isfinite(indices)) or not np.all(indices >= 1):
            raise ValueError(f"{key} must hold frame indices from 1, got {indices.dtype} values")
    except Exception as error:  # scipy raises MatReadError, ValueError, TypeError, ... for damaged files
        raise InputError(f"not a NYUv2 splits.mat with {key} ({one_line(error)})", splits_path) from None
    return [str(int(i)) for i in indices]
