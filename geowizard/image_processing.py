"""Image loading, the reference resizing rules, normalisation, and resizing predictions back.

Follows GeoWizard's inference (``../shared/specs/geowizard-reference.md`` §3.2,
§3.3, §3.6): the longer side is scaled to ``processing_res`` by truncation
(it can come out one pixel short, small images are upscaled), in the
image's own PIL mode with PIL's default filter, before the alpha channel is
dropped (not composited). Unlike the reference, EXIF orientation is
applied. Predictions go back to the input size with PIL bicubic (depth)
and OpenCV-style nearest neighbour (normals, not renormalised).
"""

from __future__ import annotations

import os

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image


def load_image(image: "str | os.PathLike[str] | Image.Image | np.ndarray") -> Image.Image:
    """Open ``image`` as a PIL image: a path, a PIL image, or an (H, W) / (H, W, 3|4) array.

    Paths are opened with :func:`recon.io.open_image`: size checked from
    the header, EXIF orientation applied (the reference ignores it, so a
    portrait phone photo would be predicted sideways). Arrays may be uint8,
    uint16 (scaled by 1/257) or float in [0, 1]. 16-bit greyscale images
    become 8-bit greyscale (the reference would saturate them at 255 when
    converting to RGB).
    """
    from recon.io.images import open_image, to_8bit

    if isinstance(image, (str, os.PathLike)):
        return open_image(image)
    if isinstance(image, Image.Image):
        return to_8bit(image)
    return Image.fromarray(_array_to_uint8(np.asarray(image)))


def _array_to_uint8(array: np.ndarray) -> np.ndarray:
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (3, 4)):
        raise ValueError(f"image arrays must be (H, W), (H, W, 3) or (H, W, 4); got {array.shape}")
    if array.dtype == np.uint8:
        return array
    if array.dtype == np.uint16:
        return np.rint(array / 257.0).astype(np.uint8)
    if np.issubdtype(array.dtype, np.floating):
        if not np.all(np.isfinite(array)) or array.min() < 0 or array.max() > 1:
            raise ValueError("float image arrays must hold finite values in [0, 1]")
        return np.rint(array * 255.0).astype(np.uint8)
    raise ValueError(f"unsupported image dtype {array.dtype}")


def processing_size(width: int, height: int, processing_res: int) -> tuple[int, int]:
    """(width, height) after the reference resize: scale min(res/W, res/H), truncated; 0 keeps the size."""
    if processing_res <= 0:
        return width, height
    scale = min(processing_res / width, processing_res / height)
    return int(width * scale), int(height * scale)


def prepare_image(image: Image.Image, processing_res: int) -> torch.Tensor:
    """(1, 3, H', W') float32 in [-1, 1]: resized in its own mode, alpha dropped, v / 255 * 2 - 1."""
    size = processing_size(*image.size, processing_res)
    resized = image.resize(size) if size != image.size else image
    rgb = np.asarray(resized.convert("RGB"), dtype=np.float64)
    return torch.from_numpy((rgb / 255.0 * 2.0 - 1.0).astype(np.float32)).permute(2, 0, 1)[None]


def clip_pixels(image: torch.Tensor, size: tuple[int, int], mean, std) -> torch.Tensor:
    """CLIP input from a [-1, 1] image: squash to ``size`` (h, w) ignoring aspect, bicubic + antialias, normalise."""
    unit = (image + 1.0) / 2.0
    squashed = F.interpolate(unit, size=size, mode="bicubic", antialias=True, align_corners=False)
    mean = torch.tensor(mean, dtype=squashed.dtype, device=squashed.device).view(1, 3, 1, 1)
    std = torch.tensor(std, dtype=squashed.dtype, device=squashed.device).view(1, 3, 1, 1)
    return (squashed - mean) / std


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 from (h, w) with PIL's bicubic on a float image; ``size`` is (W, H)."""
    return np.asarray(Image.fromarray(depth.astype(np.float32)).resize(size), dtype=np.float32)


def resize_nearest(values: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, C) from (h, w, C) by OpenCV's INTER_NEAREST rule: source index floor(i * h / H)."""
    width, height = size
    rows = np.minimum((np.arange(height) * values.shape[0]) // height, values.shape[0] - 1)
    cols = np.minimum((np.arange(width) * values.shape[1]) // width, values.shape[1] - 1)
    return values[rows[:, None], cols[None, :]]
