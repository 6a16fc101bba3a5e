"""The bounded-reader base every reader of :mod:`recon.io` builds on.

Every reader checks what a file claims before it allocates anything: the
pixel count of an image from its header (:data:`recon.core.config.DEFAULT_MAX_PIXELS`),
the shape and dtype of an ``.npy`` from its header against the file size. A
file that fails a check, or cannot be decoded, raises
:class:`recon.errors.InputError` naming it; nothing is pickled.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from recon.core.checks import ShapeError, check_shape
from recon.core.config import DEFAULT_MAX_PIXELS
from recon.errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    pass


_pillow_limit_lock = threading.Lock()


def read_npy(
    path: "str | os.PathLike[str]",
    layout: str | None = None,
    *,
    name: str = "array",
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> np.ndarray:
    """Read an ``.npy`` file after checking its header against the file and the expected layout.

    Parameters
    ----------
    path : path-like
    layout : str, optional
        Expected axes, as for :func:`recon.core.checks.check_shape` (e.g. ``"H W 3"``).
    name : str
        What the array is, for messages ("depth map", "mask").
    max_pixels : int
        Largest H × W (the first two axes) accepted.

    Raises
    ------
    InputError
        Not an ``.npy`` file, pickled objects, a non-numeric dtype, a data
        size that differs from what the header claims (truncated or padded),
        another layout, or too many pixels.
    """
    path = _existing_file(path, name)
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            read_header = (
                np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            )
            shape, _fortran_order, dtype = read_header(f)
        except Exception as error:  # numpy raises ValueError, EOFError or SyntaxError for damaged headers
            raise InputError(f"not a readable .npy file ({_reason(error, path)})", path) from None
        data_bytes = path.stat().st_size - f.tell()
    if dtype.hasobject:
        raise InputError(f"the {name} holds Python objects (a pickled array); refusing to load it", path)
    if dtype.kind not in "biuf":
        raise InputError(f"the {name} has dtype {dtype}; expected numbers or booleans", path)
    expected_bytes = math.prod(shape) * dtype.itemsize
    if data_bytes != expected_bytes:
        raise InputError(
            f"the {name}'s header claims {shape} {dtype} ({expected_bytes} bytes) but the file "
            f"holds {data_bytes} bytes of data (truncated or damaged)",
            path,
        )
    if layout is not None:
        try:
            check_shape(_ShapeOnly(shape), layout, name=name)
        except ShapeError as error:
            raise InputError(str(error), path) from None
    if len(shape) >= 2:
        check_pixel_count(shape[1], shape[0], max_pixels, path)
    array = np.load(path, allow_pickle=False)
    return array


@dataclass(frozen=True)
class _ShapeOnly:
    """An object with just a ``shape``, to check a header before the data is read."""

    shape: tuple


def _megapixels(pixels: int) -> str:
    """One decimal (12.2), or three significant digits for small limits (0.0144)."""
    return f"{pixels / 1e6:.1f}" if pixels >= 100_000 else f"{pixels / 1e6:.3g}"


def check_pixel_count(width: int, height: int, max_pixels: int, path: "str | os.PathLike[str]") -> None:
    """Raise :class:`InputError` when ``width`` × ``height`` exceeds ``max_pixels``."""
    if width * height > max_pixels:
        raise InputError(
            f"{width}x{height} is {_megapixels(width * height)} megapixels, over the limit of "
            f"{max_pixels / 1e6:g} (--max-pixels)",
            path,
        )


def _existing_file(path: "str | os.PathLike[str]", name: str) -> Path:
    path = Path(path)
    if not path.exists():
        raise InputError(f"no such {name} file", path)
    if not path.is_file():
        raise InputError(f"the {name} is not a regular file", path)
    if not os.access(path, os.R_OK):
        raise InputError(f"cannot read the {name}", path)
    return path


@contextlib.contextmanager
def pillow_pixel_limit_lifted() -> Iterator[None]:
    """Let Pillow open any size: :func:`check_pixel_count` applies the toolkit's own limit, with its message."""
    from PIL import Image

    with _pillow_limit_lock:
        saved = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None
        try:
            yield
        finally:
            Image.MAX_IMAGE_PIXELS = saved


def _reason(error: Exception, path: Path) -> str:
    """A decoder's message in one line, without the full path (the error names the file already)."""
    return " ".join(str(error).replace(str(path), path.name).split()) or type(error).__name__
