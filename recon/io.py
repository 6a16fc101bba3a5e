"""File I/O at the toolkit's edges: atomic writes, normal maps, depth maps.

Every reader and writer takes an explicit convention (normals) or scale
(16-bit depth PNGs); nothing is guessed from file contents. Writers go
through :func:`atomic_output`, so a failure never leaves a half-written file.

Normal maps
    ``.npy``: (H, W, 3) float32 in the named convention.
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

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from recon.checks import check_shape
from recon.conventions import check_convention, convert_normals, encodes_unit_range

@contextlib.contextmanager
def atomic_output(path: "str | os.PathLike[str]") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary file keeps the target's suffix so format-sniffing writers
    work. On any exception it is removed and ``path`` is left untouched.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"output folder {str(path.parent)!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600 files; give the result the usual permissions
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: "str | os.PathLike[str]", data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file, then rename)."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def png_bytes(pixels: np.ndarray) -> bytes:
    """PNG encoding (Pillow) of (H, W) uint8/uint16 or (H, W, 3) uint8 pixels."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.asarray(pixels)).save(buffer, format="PNG")
    return buffer.getvalue()


def write_png_atomic(path: "str | os.PathLike[str]", pixels: np.ndarray) -> Path:
    """Write (H, W) uint8/uint16 or (H, W, 3) uint8 pixels as a PNG, atomically; returns the path."""
    write_bytes_atomic(path, png_bytes(pixels))
    return Path(path)


def save_npy_atomic(path: "str | os.PathLike[str]", array: np.ndarray) -> None:
    """``np.save`` through a temporary file; ``path`` must end in ``.npy``."""
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, array)


# --------------------------------------------------------------------------- normal maps


def read_normals(
    path: "str | os.PathLike[str]", convention: str, *, dtype: "np.typing.DTypeLike" = np.float32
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

    Returns
    -------
    normals : (H, W, 3) ``dtype``
        OpenCV camera frame, as decoded (no renormalisation, no reorientation).
    """
    check_convention(convention)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        stored = np.load(path)
        check_shape(stored, "H W 3", name=f"normal map {path.name}")
        stored = stored.astype(dtype, copy=False)
    elif suffix == ".png":
        unit = _read_png_unit(path, dtype)
        stored = unit if encodes_unit_range(convention) else unit * 2.0 - 1.0
    else:
        raise ValueError(f"{path.name}: normal maps must be .npy or .png, got {suffix or 'no extension'}")
    return convert_normals(stored, convention, "opencv")


def write_normals(
    path: "str | os.PathLike[str]", normals_cv: np.ndarray, convention: str, *, bits: int = 16
) -> None:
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


# --------------------------------------------------------------------------- depth maps


def read_depth(path: "str | os.PathLike[str]", *, scale: Optional[float] = None) -> np.ndarray:
    """Read a z-depth map.

    Parameters
    ----------
    path : str or PathLike
        ``.npy`` (H, W), 16-bit ``.png`` or ``.exr``.
    scale : float, optional
        Required for ``.png``: stored value = depth · scale (e.g. 1000 for
        millimetres when depth is in metres). Stored 0 reads as NaN.

    Returns
    -------
    depth : (H, W) float32
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        depth = np.load(path)
    elif suffix == ".png":
        if scale is None or not scale > 0:
            raise ValueError(f"{path.name}: reading a depth PNG needs a positive scale (stored = depth * scale)")
        stored = _read_png_array(path)
        if stored.ndim != 2 or stored.dtype != np.uint16:
            raise ValueError(
                f"{path.name}: depth PNGs must be single-channel 16-bit, got {stored.dtype} {stored.shape}"
            )
        depth = np.where(stored > 0, stored / scale, np.nan)
    elif suffix == ".exr":
        OpenEXR = _import_openexr()
        with OpenEXR.File(str(path)) as exr:
            channels = exr.channels()
            key = "Z" if "Z" in channels else next(iter(channels))
            depth = np.asarray(channels[key].pixels)
    else:
        raise ValueError(f"{path.name}: depth maps must be .npy, .png or .exr, got {suffix or 'no extension'}")
    check_shape(depth, "H W", name=f"depth map {path.name}")
    return depth.astype(np.float32, copy=False)


def write_depth(path: "str | os.PathLike[str]", depth: np.ndarray, *, scale: Optional[float] = None) -> None:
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


# --------------------------------------------------------------------------- PNG helpers
# PNGs go through open3d: Pillow silently decodes 16-bit RGB PNGs (BiNI's and
# DiLiGenT's normal maps) to 8 bits and cannot write them.


def _read_png_array(path: Path) -> np.ndarray:
    """Decode a PNG keeping its bit depth: uint8 or uint16, (H, W) or (H, W, C)."""
    import open3d as o3d

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    array = np.array(o3d.io.read_image(str(path)))
    if array.size == 0:
        raise ValueError(f"{path.name}: not a readable PNG")
    return array


def _read_png_unit(path: Path, dtype: "np.typing.DTypeLike" = np.float32) -> np.ndarray:
    """(H, W, 3) values in [0, 1] from the first three channels of an 8/16-bit PNG."""
    stored = _read_png_array(path)
    if stored.ndim != 3 or stored.shape[2] < 3:
        raise ValueError(f"{path.name}: normal PNGs need 3 colour channels, got shape {stored.shape}")
    return stored[..., :3].astype(dtype) / np.iinfo(stored.dtype).max


def _write_png_unit(path: Path, unit: np.ndarray, bits: int) -> None:
    """Quantise (H, W, 3) values in [0, 1] to an 8/16-bit RGB PNG."""
    if bits not in (8, 16):
        raise ValueError(f"PNG bit depth must be 8 or 16, got {bits}")
    if np.any(~np.isfinite(unit)) or unit.min() < -1e-6 or unit.max() > 1 + 1e-6:
        raise ValueError(f"{path.name}: normals must be finite with components in [-1, 1] to store as PNG")
    top = (1 << bits) - 1
    _write_png_array(path, np.rint(np.clip(unit, 0, 1) * top).astype(np.uint8 if bits == 8 else np.uint16))


def _write_png_array(path: Path, array: np.ndarray) -> None:
    """Encode uint8/uint16 (H, W) or (H, W, 3) as PNG, atomically."""
    import open3d as o3d

    with atomic_output(path) as tmp:
        if not o3d.io.write_image(str(tmp), o3d.geometry.Image(np.ascontiguousarray(array))):
            raise OSError(f"{path}: could not write PNG")


def _import_openexr():
    try:
        import OpenEXR
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("EXR support needs the 'openexr' package: pip install 'geowizard-recon[exr]'") from exc
    return OpenEXR
