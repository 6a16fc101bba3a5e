"""Images and masks, and the 8/16-bit PNG arrays that depth and normal maps are stored in.

Images are decoded with Pillow and turned upright by their EXIF orientation,
so pixels, cues and intrinsics all live in the frame the photo is seen in.
Sizes are read from the header (orientation from the EXIF block alone)
without decoding the pixels.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from recon.core.config import DEFAULT_MAX_PIXELS
from recon.errors import InputError
from recon.io.atomic import write_bytes_atomic
from recon.io.files import _existing_file, _reason, check_pixel_count, pillow_pixel_limit_lifted, read_npy

if TYPE_CHECKING:  # pragma: no cover
    from PIL import Image as PILImage

    from recon.core.camera import Intrinsics


_SIXTEEN_BIT_MODES = ("I;16", "I;16B", "I;16L", "I")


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
    """:meth:`recon.core.camera.Intrinsics.from_exif` of an image file, for its upright size (None: no usable focal)."""
    from PIL import Image

    from recon.core.camera import Intrinsics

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


def _read_png_array(
    path: "str | os.PathLike[str]", max_pixels: int = DEFAULT_MAX_PIXELS, name: str = "PNG"
) -> np.ndarray:
    """Decode a PNG keeping its bit depth: uint8 or uint16, (H, W) or (H, W, C) in RGB(A) order.

    OpenCV decodes it: Pillow reads 16-bit colour PNGs (normal maps) as 8 bits.
    """
    import cv2
    from PIL import Image

    path = _existing_file(path, name)
    try:
        with pillow_pixel_limit_lifted(), Image.open(path) as header:
            size, kind = header.size, header.format
            check_pixel_count(*size, max_pixels, path)
            if kind == "PNG":
                header.verify()  # every chunk's CRC, before any pixel is decoded
    except InputError:
        raise
    except Exception as error:  # as in open_image
        raise InputError(f"not a readable PNG ({_reason(error, path)})", path) from None
    if kind != "PNG":
        raise InputError(f"the {name} is a {kind or 'non-PNG'} file with a .png name", path)
    # imdecode from bytes rather than imread: OpenCV's file functions reject some non-ASCII paths.
    array = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if array is None or array.size == 0:
        raise InputError(f"not a readable PNG (damaged or truncated {name})", path)
    return _swap_red_blue(array)


def _swap_red_blue(array: np.ndarray) -> np.ndarray:
    """OpenCV's BGR(A) order to RGB(A) and back; single-channel arrays pass unchanged."""
    if array.ndim == 3 and array.shape[2] >= 3:
        return np.concatenate([array[..., 2::-1], array[..., 3:]], axis=2)
    return array


def _write_png_array(path: Path, array: np.ndarray) -> None:
    """Encode uint8/uint16 (H, W) or (H, W, 3) as PNG, atomically."""
    import cv2

    encoded, png = cv2.imencode(".png", np.ascontiguousarray(_swap_red_blue(array)))
    if not encoded:
        raise OSError(f"{path}: could not encode PNG")
    write_bytes_atomic(path, png.tobytes())
