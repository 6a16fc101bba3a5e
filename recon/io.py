"""File I/O at the toolkit's edges: bounded readers, normal maps, depth maps, images, masks, atomic writes.

Every reader checks what a file claims before it allocates anything: the
pixel count of an image from its header (:data:`DEFAULT_MAX_PIXELS`), the
shape and dtype of an ``.npy`` from its header against the file size, the
data window of an EXR. A file that fails a check, or cannot be decoded,
raises :class:`recon.errors.InputError` naming it; nothing is pickled.
Readers take an explicit convention (normals) or scale (16-bit depth
PNGs); nothing is guessed from file contents. Writers go through
:func:`recon.outputs.atomic_output`, so a failure never leaves a
half-written file.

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
Images
    Decoded with Pillow and turned upright by their EXIF orientation, so
    pixels, cues and intrinsics all live in the frame the photo is seen in.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from recon.checks import ShapeError, check_same_hw, check_shape
from recon.config import DEFAULT_MAX_PIXELS
from recon.conventions import check_convention, convert_normals, encodes_unit_range
from recon.errors import InputError
from recon.outputs import atomic_output

if TYPE_CHECKING:  # pragma: no cover
    from PIL import Image as PILImage

    from recon.camera import Intrinsics


_SIXTEEN_BIT_MODES = ("I;16", "I;16B", "I;16L", "I")
_pillow_limit_lock = threading.Lock()


# --------------------------------------------------------------------------- writing


def write_bytes_atomic(path: "str | os.PathLike[str]", data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file, then rename)."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: "str | os.PathLike[str]", data, *, default=None) -> Path:
    """``data`` as JSON (indent 2, a final newline) at ``path``, atomically; returns the path.

    Encoded piece by piece into the file, so a scene's list of every frame is never held as one string.
    ``default`` converts what ``json`` cannot (as :func:`json.dump`'s).
    """
    import json

    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, default=default)
        f.write("\n")
    return Path(path)


def write_json_streamed(path: "str | os.PathLike[str]", head: dict, key: str, items: Iterable) -> Path:
    """``{**head, key: list(items)}`` as :func:`write_json_atomic` writes it, each item encoded as it comes.

    ``items`` may be a generator that writes other files as it goes (a frame's images, then its entry), so
    a scene's frame list is never held, as objects or as text. ``key`` must not be in ``head``.
    """
    import json

    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        opening = json.dumps(head, indent=2)[:-1].rstrip()  # "{" and head's members, without the "}"
        f.write(f"{opening}{',' if head else ''}\n  {json.dumps(key)}: [")
        empty = True
        for item in items:
            f.write(("\n    " if empty else ",\n    ") + json.dumps(item, indent=2).replace("\n", "\n    "))
            empty = False
        f.write("]\n}\n" if empty else "\n  ]\n}\n")
    return Path(path)


def png_bytes(pixels: np.ndarray) -> bytes:
    """PNG encoding (Pillow) of (H, W) uint8/uint16 or (H, W, 3) uint8 pixels."""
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
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.save(f, array)


# --------------------------------------------------------------------------- bounded readers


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
        Expected axes, as for :func:`recon.checks.check_shape` (e.g. ``"H W 3"``).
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


def open_image(
    path: "str | os.PathLike[str]", *, max_pixels: int = DEFAULT_MAX_PIXELS, upright: bool = True, name: str = "image"
) -> "PILImage.Image":
    """Open, check and decode an image with Pillow.

    The pixel count is checked from the header before decoding. With
    ``upright`` the EXIF orientation is applied (as photo viewers and
    diffusers' ``load_image`` do). 16-bit greyscale becomes 8-bit
    (values / 257 when any exceeds 255).

    Raises
    ------
    InputError
        Missing, unreadable, truncated or too large.
    """
    from PIL import Image, ImageOps

    path = _existing_file(path, name)
    try:
        with pillow_pixel_limit_lifted():
            image = Image.open(path)
            check_pixel_count(*image.size, max_pixels, path)
            image.load()
    except InputError:
        raise
    except Exception as error:  # Pillow's decoders raise OSError, SyntaxError, ValueError, struct.error, ...
        raise InputError(f"not a readable {name} ({_reason(error, path)})", path) from None
    if upright:
        with contextlib.suppress(Exception):  # a damaged EXIF block: keep the stored orientation
            image = ImageOps.exif_transpose(image)
    return to_8bit(image)


def _reason(error: Exception, path: Path) -> str:
    """A decoder's message in one line, without the full path (the error names the file already)."""
    return " ".join(str(error).replace(str(path), path.name).split()) or type(error).__name__


def to_8bit(image: "PILImage.Image") -> "PILImage.Image":
    """16-bit greyscale PIL images as 8-bit greyscale (scaled by 1/257 when any value exceeds 255)."""
    from PIL import Image

    if image.mode not in _SIXTEEN_BIT_MODES:
        return image
    values = np.asarray(image, dtype=np.float64)
    scale = 257.0 if values.size and values.max() > 255 else 1.0
    return Image.fromarray(np.clip(np.rint(values / scale), 0, 255).astype(np.uint8))


def image_size(
    path: "str | os.PathLike[str]", *, max_pixels: int = DEFAULT_MAX_PIXELS, upright: bool = True
) -> tuple[int, int]:
    """(width, height) of an image from its header alone: as seen (EXIF orientation applied) or as stored."""
    from PIL import Image

    path = _existing_file(path, "image")
    try:
        with pillow_pixel_limit_lifted(), Image.open(path) as image:
            width, height = image.size
            check_pixel_count(width, height, max_pixels, path)  # before anything else is read
            orientation = _exif_orientation(image) if upright else 1
    except InputError:
        raise
    except Exception as error:  # as in open_image
        raise InputError(f"not a readable image ({_reason(error, path)})", path) from None
    return (height, width) if orientation in (5, 6, 7, 8) else (width, height)


def exif_intrinsics(path: "str | os.PathLike[str]") -> "Intrinsics | None":
    """:meth:`recon.camera.Intrinsics.from_exif` of an image file, for its upright size (None: no usable focal)."""
    from PIL import Image

    from recon.camera import Intrinsics

    path = _existing_file(path, "image")
    try:
        with pillow_pixel_limit_lifted(), Image.open(path) as image:
            return Intrinsics.from_exif(image)
    except Exception as error:  # as in open_image
        raise InputError(f"not a readable image ({_reason(error, path)})", path) from None


def _exif_orientation(image: "PILImage.Image") -> int:
    """EXIF Orientation (1-8; 1 when absent or unreadable), from the blocks read with the header.

    Pillow's PNG reader decodes the whole image to look for an eXIf chunk after the pixels (a 300 KB PNG
    of 50,000 x 50,000 pixels took 2.4 GB); the base class reads the EXIF and XMP blocks found so far.
    """
    from PIL import Image

    try:
        value = int(Image.Image.getexif(image).get(0x0112, 1))
    except Exception:  # damaged EXIF
        return 1
    return value if 1 <= value <= 8 else 1


def read_image(
    path: "str | os.PathLike[str]", *, max_pixels: int = DEFAULT_MAX_PIXELS
) -> tuple[np.ndarray, np.ndarray | None]:
    """Colours and alpha mask of an image file, upright.

    Returns
    -------
    rgb : (H, W, 3) uint8
    alpha : (H, W) bool or None
        alpha > 127, when the image has an alpha channel.
    """
    image = open_image(path, max_pixels=max_pixels)
    array = np.asarray(image.convert("RGBA") if "A" in image.getbands() else image.convert("RGB"))
    alpha = array[..., 3] > 127 if array.shape[2] == 4 else None
    return np.ascontiguousarray(array[..., :3]), alpha


def read_mask(path: "str | os.PathLike[str]", *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """(H, W) bool mask: an ``.npy`` (bool or numbers, nonzero = in) or an image (nonzero in any channel).

    Masks are data, not photos: no EXIF orientation is applied.
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        return read_npy(path, "H W", name="mask", max_pixels=max_pixels) != 0
    array = np.asarray(open_image(path, max_pixels=max_pixels, upright=False, name="mask"))
    return (array.max(axis=2) if array.ndim == 3 else array) > 0


# --------------------------------------------------------------------------- normal maps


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


# --------------------------------------------------------------------------- depth maps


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


def _exr_channels(source, where, what: str, max_pixels: int) -> dict[str, np.ndarray]:
    """The channels of the EXR that ``source()`` opens (a path or a fresh stream), its header checked first."""
    OpenEXR = _import_openexr()
    try:
        with OpenEXR.File(source(), header_only=True) as exr:
            (xmin, ymin), (xmax, ymax) = exr.header()["dataWindow"]
        check_pixel_count(int(xmax) - int(xmin) + 1, int(ymax) - int(ymin) + 1, max_pixels, where)
        with OpenEXR.File(source(), separate_channels=True) as exr:
            return {name: np.asarray(channel.pixels) for name, channel in exr.channels().items()}
    except InputError:
        raise
    except Exception as error:  # OpenEXR raises RuntimeError/ValueError/KeyError for damaged files
        raise InputError(f"not a readable EXR {what} ({_reason(error, Path(where))})", where) from None


# --------------------------------------------------------------------------- BiNI-style folders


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
    from recon.camera import Intrinsics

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


# --------------------------------------------------------------------------- PNG helpers
# PNGs go through open3d: Pillow silently decodes 16-bit RGB PNGs (BiNI's and
# DiLiGenT's normal maps) to 8 bits and cannot write them. Pillow reads the
# header first, so the size is checked before open3d decodes anything.


def _read_png_array(
    path: "str | os.PathLike[str]", max_pixels: int = DEFAULT_MAX_PIXELS, name: str = "PNG"
) -> np.ndarray:
    """Decode a PNG keeping its bit depth: uint8 or uint16, (H, W) or (H, W, C)."""
    import open3d as o3d
    from PIL import Image

    path = _existing_file(path, name)
    try:
        with pillow_pixel_limit_lifted(), Image.open(path) as header:
            size, kind = header.size, header.format
            check_pixel_count(*size, max_pixels, path)
            if kind == "PNG":
                header.verify()  # every chunk's CRC: open3d decodes a truncated file without failing
    except InputError:
        raise
    except Exception as error:  # as in open_image
        raise InputError(f"not a readable PNG ({_reason(error, path)})", path) from None
    if kind != "PNG":
        raise InputError(f"the {name} is a {kind or 'non-PNG'} file with a .png name", path)
    with _open3d_quiet():
        array = np.array(o3d.io.read_image(str(path)))
    if array.size == 0:
        raise InputError(f"not a readable PNG (damaged or truncated {name})", path)
    return array


@contextlib.contextmanager
def _open3d_quiet() -> Iterator[None]:
    """open3d prints its own warnings for damaged files; the toolkit reports them in one line instead."""
    import open3d as o3d

    previous = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        yield
    finally:
        o3d.utility.set_verbosity_level(previous)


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
