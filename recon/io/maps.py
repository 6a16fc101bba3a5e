"""Normal maps, depth maps, EXR channels and BiNI-style folders.

Readers take an explicit convention (normals) or scale (16-bit depth PNGs);
nothing is guessed from file contents.

Normal maps
    ``.npy``: (H, W, 3) float in the named convention.
    ``.png``: 8- or 16-bit RGB storing (n + 1) / 2 of the named convention's
    vector (``omnidata`` values are stored as they are, since they already
    are (n + 1) / 2 of OpenCV normals). Decoding is v / (2^bits - 1) · 2 - 1;
    decoded vectors are not renormalised.
Depth maps
    ``.npy``: (H, W) float32. ``.png``: 16-bit, value = round(depth · scale),
    0 = invalid; ``scale`` is required to read and write. ``.exr``: one
    float32 channel ``Z`` (needs the ``openexr`` package).
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from recon.core.checks import check_same_hw, check_shape
from recon.core.config import DEFAULT_MAX_PIXELS
from recon.core.conventions import check_convention, convert_normals, encodes_unit_range
from recon.errors import InputError
from recon.io.atomic import save_npy_atomic
from recon.io.files import _existing_file, _reason, check_pixel_count, read_npy
from recon.io.images import _read_png_array, _write_png_array
from recon.io.outputs import atomic_output

if TYPE_CHECKING:  # pragma: no cover
    from recon.core.camera import Intrinsics


def read_normals(
    path: "str | os.PathLike[str]",
    convention: str,
    *,
    dtype: "np.typing.DTypeLike" = np.float32,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> np.ndarray:
    """Read a normal map stored in ``convention`` and return it canonical.

    Parameters
    ----------
    path : str or PathLike
        ``.npy`` holding (H, W, 3), or an 8/16-bit RGB(A) ``.png``.
    convention : {'opencv', 'opengl', 'geowizard', 'omnidata', 'dsine'}
        How the file stores the vectors.
    dtype : numpy dtype, default float32
        Output type; PNGs are decoded as v / (2^bits - 1) * 2 - 1 in this type.
    max_pixels : int
        Largest H × W accepted.

    Returns
    -------
    normals : (H, W, 3) ``dtype``
        OpenCV camera frame, as decoded (no renormalisation, no reorientation).
    """
    check_convention(convention)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        stored = read_npy(path, "H W 3", name="normal map", max_pixels=max_pixels).astype(dtype, copy=False)
    elif suffix == ".png":
        unit = _read_png_unit(path, dtype, max_pixels)
        stored = unit if encodes_unit_range(convention) else unit * 2.0 - 1.0
    else:
        raise InputError(f"normal maps must be .npy or .png, not {suffix or 'a file without extension'}", path)
    return convert_normals(stored, convention, "opencv")


def write_normals(path: "str | os.PathLike[str]", normals_cv: np.ndarray, convention: str, *, bits: int = 16) -> None:
    """Write canonical normals in ``convention`` to ``.npy`` or an 8/16-bit ``.png``.

    Parameters
    ----------
    path : str or PathLike
    normals_cv : (H, W, 3) float
        OpenCV frame. Values outside the unit ball are an error for PNG.
    convention : {'opencv', 'opengl', 'geowizard', 'omnidata', 'dsine'}
    bits : {8, 16}
        PNG bit depth (ignored for ``.npy``).
    """
    check_convention(convention)
    check_shape(normals_cv, "H W 3", name="normals_cv")
    path = Path(path)
    suffix = path.suffix.lower()
    stored = convert_normals(np.asarray(normals_cv, dtype=np.float32), "opencv", convention)
    if suffix == ".npy":
        save_npy_atomic(path, stored)
    elif suffix == ".png":
        unit = stored if encodes_unit_range(convention) else (stored + 1.0) / 2.0
        _write_png_unit(path, unit, bits)
    else:
        raise ValueError(f"{path.name}: normal maps must be .npy or .png, got {suffix or 'no extension'}")


def read_depth(
    path: "str | os.PathLike[str]", *, scale: float | None = None, max_pixels: int = DEFAULT_MAX_PIXELS
) -> np.ndarray:
    """Read a z-depth map.

    Parameters
    ----------
    path : str or PathLike
        ``.npy`` (H, W), 16-bit ``.png`` or ``.exr``.
    scale : float, optional
        Required for ``.png``: stored value = depth · scale (e.g. 1000 for
        millimetres when depth is in metres). Stored 0 reads as NaN.
    max_pixels : int
        Largest H × W accepted.

    Returns
    -------
    depth : (H, W) float32
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        depth = read_npy(path, "H W", name="depth map", max_pixels=max_pixels)
    elif suffix == ".png":
        if scale is None or not (scale > 0 and math.isfinite(scale)):
            raise InputError("reading a depth PNG needs a positive scale (stored = depth * scale, --depth-scale)", path)
        stored = _read_png_array(path, max_pixels, name="depth map")
        if stored.ndim != 2 or stored.dtype != np.uint16:
            raise InputError(f"depth PNGs must be single-channel 16-bit, got {stored.dtype} {stored.shape}", path)
        depth = np.where(stored > 0, stored / scale, np.nan)
    elif suffix == ".exr":
        depth = _read_exr_depth(path, max_pixels)
    else:
        raise InputError(f"depth maps must be .npy, .png or .exr, not {suffix or 'a file without extension'}", path)
    return depth.astype(np.float32, copy=False)


def write_depth(path: "str | os.PathLike[str]", depth: np.ndarray, *, scale: float | None = None) -> None:
    """Write a z-depth map as ``.npy`` (float32), 16-bit ``.png`` or ``.exr``.

    Parameters
    ----------
    depth : (H, W) float
        Non-finite values are stored as 0 in PNG and kept in npy/EXR.
    scale : float, optional
        Required for ``.png``: stored = round(depth · scale). Values that do
        not fit in [1, 65535] raise instead of being clipped.
    """
    check_shape(depth, "H W", name="depth")
    path = Path(path)
    suffix = path.suffix.lower()
    depth = np.asarray(depth, dtype=np.float32)
    if suffix == ".npy":
        save_npy_atomic(path, depth)
    elif suffix == ".png":
        if scale is None or not scale > 0:
            raise ValueError(f"{path.name}: writing a depth PNG needs a positive scale (stored = depth * scale)")
        finite = np.isfinite(depth)
        stored = np.rint(np.where(finite, depth, 0.0) * scale)
        if np.any(finite & ((stored < 1) | (stored > 65535))):
            raise ValueError(
                f"{path.name}: depth * scale must lie in [1, 65535] for a 16-bit PNG; "
                f"range is [{np.nanmin(depth) * scale:g}, {np.nanmax(depth) * scale:g}]"
            )
        _write_png_array(path, stored.astype(np.uint16))
    elif suffix == ".exr":
        OpenEXR = _import_openexr()
        exr = OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"Z": depth})
        with atomic_output(path) as tmp:
            exr.write(str(tmp))
    else:
        raise ValueError(f"{path.name}: depth maps must be .npy, .png or .exr, got {suffix or 'no extension'}")


def _read_exr_depth(path: Path, max_pixels: int) -> np.ndarray:
    channels = read_exr_channels(path, what="depth map", max_pixels=max_pixels)
    depth = channels["Z"] if "Z" in channels else next(iter(channels.values()))
    if depth.ndim != 2:
        raise InputError(f"EXR depth must be one channel, got shape {depth.shape}", path)
    return depth


def read_exr_channels(
    path: "str | os.PathLike[str]", *, what: str = "image", max_pixels: int = DEFAULT_MAX_PIXELS
) -> dict[str, np.ndarray]:
    """Every channel of an OpenEXR file by name (``"R"``, ``"G"``, ``"B"``, ``"A"``, ``"Z"``, ...), each (H, W).

    The pixel count is checked against ``max_pixels`` from the header, before any pixel is read.
    """
    path = _existing_file(Path(path), what)
    return _exr_channels(lambda: str(path), path, what, max_pixels)


def decode_exr_channels(
    data: bytes, where: "str | os.PathLike[str]", *, what: str = "image", max_pixels: int = DEFAULT_MAX_PIXELS
) -> dict[str, np.ndarray]:
    """:func:`read_exr_channels` of an EXR file's bytes (a member of an archive), named ``where`` in errors."""
    return _exr_channels(lambda: io.BytesIO(data), where, what, max_pixels)


#: An EXR may hold as many samples as this many channels at the pixel limit.
MAX_EXR_CHANNELS = 4


def _exr_channels(source, where, what: str, max_pixels: int) -> dict[str, np.ndarray]:
    """The channels of the EXR that ``source()`` opens (a path or a fresh stream), its header checked first."""
    OpenEXR = _import_openexr()
    try:
        with OpenEXR.File(source(), header_only=True) as exr:
            header = exr.header()
            (xmin, ymin), (xmax, ymax) = header["dataWindow"]
            channels = len(header.get("channels", ()))
        width, height = int(xmax) - int(xmin) + 1, int(ymax) - int(ymin) + 1
        check_pixel_count(width, height, max_pixels, where)
        # Every channel is decoded: a valid header of many channels would take their number times the
        # pixel limit's memory, so the samples are bounded as four channels (RGBA) at the limit are.
        if channels * width * height > MAX_EXR_CHANNELS * max_pixels:
            raise InputError(
                f"{channels} channels of {width}x{height} pixels, more samples than {MAX_EXR_CHANNELS} channels "
                f"at the pixel limit ({max_pixels:,} pixels)",
                where,
            )
        with OpenEXR.File(source(), separate_channels=True) as exr:
            return {name: np.asarray(channel.pixels) for name, channel in exr.channels().items()}
    except InputError:
        raise
    except Exception as error:  # OpenEXR raises RuntimeError/ValueError/KeyError for damaged files
        raise InputError(f"not a readable EXR {what} ({_reason(error, Path(where))})", where) from None


@dataclass(frozen=True)
class BiniInput:
    """A BiNI-style data folder, converted to the toolkit's conventions.

    Attributes
    ----------
    normals : (H, W, 3) float64
        OpenCV frame, decoded from ``normal_map.png`` (OpenGL convention,
        8 or 16 bit) as v / (2^bits - 1) * 2 - 1, not renormalised.
    mask : (H, W) bool
        ``mask.png`` nonzero pixels; all True when the file is absent.
    intrinsics : Intrinsics or None
        From ``K.txt`` (OpenCV layout, integer pixel centres); None
        (orthographic) when the file is absent.
    """

    normals: np.ndarray
    mask: np.ndarray
    intrinsics: "Intrinsics | None"

    def __repr__(self) -> str:
        height, width = self.mask.shape
        camera = "orthographic" if self.intrinsics is None else f"perspective fx={self.intrinsics.fx:.1f}"
        return f"BiniInput({width}x{height}, {int(self.mask.sum())} mask pixels, {camera})"


def read_bini_folder(folder: "str | os.PathLike[str]") -> BiniInput:
    """Read ``normal_map.png``, optional ``mask.png`` and optional ``K.txt`` from ``folder``.

    ``K.txt`` must use the OpenCV layout of the BiNI repository since 2026;
    older copies store a swapped matrix (fx <-> fy, cx <-> cy) and must be
    converted first.
    """
    from recon.core.camera import Intrinsics

    folder = Path(folder)
    normal_path = folder / "normal_map.png"
    if not normal_path.is_file():
        raise InputError("no normal_map.png in the folder", folder)
    normals = read_normals(normal_path, "opengl", dtype=np.float64)
    height, width = normals.shape[:2]
    mask_path = folder / "mask.png"
    if mask_path.is_file():
        stored = _read_png_array(mask_path, name="mask")
        mask = (stored if stored.ndim == 2 else stored.max(axis=2)) > 0
        check_same_hw(normals, mask, names=("normal_map.png", "mask.png"))
    else:
        mask = np.ones((height, width), dtype=bool)
    k_path = folder / "K.txt"
    intrinsics = None
    if k_path.is_file():
        try:
            intrinsics = Intrinsics.from_matrix(np.loadtxt(k_path), width, height)
        except ValueError as error:
            raise InputError(f"not a 3x3 intrinsic matrix ({error})", k_path) from None
    return BiniInput(normals, mask, intrinsics)


def _import_openexr():
    from recon.extras import require

    require("exr", "reading and writing EXR files")
    import OpenEXR

    return OpenEXR


def _read_png_unit(
    path: Path, dtype: "np.typing.DTypeLike" = np.float32, max_pixels: int = DEFAULT_MAX_PIXELS
) -> np.ndarray:
    """(H, W, 3) values in [0, 1] from the first three channels of an 8/16-bit PNG."""
    stored = _read_png_array(path, max_pixels, name="normal map")
    if stored.ndim != 3 or stored.shape[2] < 3:
        raise InputError(f"normal PNGs need 3 colour channels, got shape {stored.shape}", path)
    return stored[..., :3].astype(dtype) / np.iinfo(stored.dtype).max


def _write_png_unit(path: Path, unit: np.ndarray, bits: int) -> None:
    """Quantise (H, W, 3) values in [0, 1] to an 8/16-bit RGB PNG."""
    if bits not in (8, 16):
        raise ValueError(f"PNG bit depth must be 8 or 16, got {bits}")
    if np.any(~np.isfinite(unit)) or unit.min() < -1e-6 or unit.max() > 1 + 1e-6:
        raise ValueError(f"{path.name}: normals must be finite with components in [-1, 1] to store as PNG")
    top = (1 << bits) - 1
    _write_png_array(path, np.rint(np.clip(unit, 0, 1) * top).astype(np.uint8 if bits == 8 else np.uint16))
