"""Readers of the benchmarks' own file layouts.

Each reader turns one line of its benchmark's split file into a
:class:`~recon.evaluation.samples.Sample` (ground truth decoded, masked and
cropped by the published protocol, normals converted to the OpenCV frame), and
names the sample without reading it (:meth:`sample_id`), so a resumed run
skips what is scored and a missing prediction is a row, not a crash.

=================  =====================================================  =================
reader             layout                                                 module
=================  =====================================================  =================
``nyuv2``          Marigold's labeled tar/folder (``rgb depth filled``)   :mod:`.nyuv2`
``nyuv2-mat``      the official ``nyu_depth_v2_labeled.mat`` + splits     :mod:`.nyuv2`
``kitti``          Eigen split, KB crop then Eigen crop                   :mod:`.kitti`
``eth3d``          raw float32 depth named ``.JPG``                       :mod:`.eth3d`
``scannet``        ``color/*.jpg`` + ``depth/*.png`` (mm)                 :mod:`.scannet`
``diode``          ``_depth.npy`` + ``_depth_mask.npy`` (+ ``_normal.npy``) :mod:`.diode`
``dsine``          DSINE's normal sets (PNG or iBims EXR, ``_intrins``)   :mod:`.dsine`
``marigold``       Marigold's copy of them (HWC ``_normal.npy``)          :mod:`.dsine`
``omniobject3d``   Blender renders: RGBA, depth EXR, world normals        :mod:`.omniobject3d`
``folder``         any folder of RGB + ``_depth.npy`` / ``_normal.npy``   :mod:`.folder`
=================  =====================================================  =================
"""

from __future__ import annotations

from pathlib import PurePosixPath
from typing import TYPE_CHECKING, Protocol

from recon.evaluation.samples import Sample

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

    from recon.evaluation.datasets.archive import DataRoot


class Reader(Protocol):
    """What the runner needs of a benchmark reader."""

    def sample_id(self, line: str) -> str:
        """The sample's id, from its split line alone."""

    def load(self, line: str) -> Sample:
        """Decode the sample; an :class:`~recon.errors.InputError` names the file at fault."""


class RootReader:
    """Base of the readers whose split lines start with the RGB path, relative to a :class:`DataRoot`.

    Subclasses set :attr:`columns` (how many leading columns a line must have) and write ``load``.
    """

    columns = 1

    def __init__(self, root: "DataRoot") -> None:
        self.root = root

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.root!r})"

    def columns_of(self, line: str) -> list[str]:
        """The line's columns; the paths among them (every column but a number) must stay inside the root."""
        columns = split_columns(line, self.columns, str(self.root.path))
        for column in columns:
            self.root.check_inside(column)
        return columns

    def sample_id(self, line: str) -> str:
        return strip_suffix(self.columns_of(line)[0])

    def read_rgb(self, relative: str) -> "np.ndarray":
        """(H, W, 3) uint8 of an image in the root."""
        return self.root.read_rgb(relative)


def strip_suffix(relative: str) -> str:
    """A relative path without its extension: the sample id of an RGB file."""
    return str(PurePosixPath(relative).with_suffix(""))


def split_columns(line: str, count: int, where: str) -> list[str]:
    """The first ``count`` whitespace-separated columns of a split line."""
    from recon.errors import InputError

    columns = line.split()
    if len(columns) < count:
        raise InputError(f"split line {line!r} has {len(columns)} columns, expected {count}", where)
    return columns
