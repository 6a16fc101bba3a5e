"""The reference trainer's geometry and target transforms (spec §3.4, §4.1), every random draw from a generator.

In the order a sample goes through them: :func:`random_crop` to the training size, :func:`flip`
(p = 0.4 in the reference), :func:`photometric` colour changes, :func:`fill_invalid` (far depth,
normal facing the camera), then the
targets :func:`depth_target` (2/98 percentile normalisation to [-1, 1], near = -1) and
:func:`normal_target`. ``invalid_policy`` of spec R3: "fill" (the reference) takes the percentiles
over every pixel, fills included; "mask" over the valid pixels only.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from geowizard.training.data.sample import FAR_NORMAL, Sample

__all__ = ["PHOTOMETRIC", "depth_target", "fill_invalid", "flip", "normal_target", "photometric", "random_crop"]

#: (p_photo, p_grey) per domain (spec §3.1): each colour change applies with p_photo; the grey blend with p_grey.
PHOTOMETRIC = {"indoor": (0.05, 0.1), "object": (0.05, 0.1), "outdoor": (0.1, 0.2)}


def random_crop(sample: Sample, height: int, width: int, rng: np.random.Generator) -> Sample:
    """A ``height`` × ``width`` window at uniform offsets.

    A smaller sample is refused: the reference lets it through uncropped and its batch then fails to
    collate (spec §9, item 10).
    """
    full_height, full_width = sample.size
    if full_height < height or full_width < width:
        raise ValueError(
            f"{sample.name}: {full_width}x{full_height} is smaller than the {width}x{height} training crop; "
            f"resize the dataset (its scale factor) or train at a smaller resolution"
        )
    top = int(rng.integers(0, full_height - height + 1))
    left = int(rng.integers(0, full_width - width + 1))
    window = (slice(top, top + height), slice(left, left + width))
    return replace(
        sample,
        rgb=sample.rgb[window],
        depth=sample.depth[window],
        normal=None if sample.normal is None else sample.normal[window],
        valid=sample.valid[window],
        intrinsics=None if sample.intrinsics is None else sample.intrinsics.crop(left, top, width, height),
    )


def flip(sample: Sample) -> Sample:
    """The mirror image: every map flipped left to right, and the normals' x negated (x points right)."""
    normal = None
    if sample.normal is not None:
        normal = sample.normal[:, ::-1].copy()
        normal[..., 0] *= -1
    return replace(
        sample,
        rgb=sample.rgb[:, ::-1].copy(),
        depth=sample.depth[:, ::-1].copy(),
        normal=normal,
        valid=sample.valid[:, ::-1].copy(),
        intrinsics=None if sample.intrinsics is None else _mirrored(sample.intrinsics),
    )


def _mirrored(K):
    """The camera of the mirror image: column c becomes W − 1 − c (integer pixel centres)."""
    return replace(K, cx=K.width - 1 - K.cx)


def turned_to_camera(normal: np.ndarray, valid: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``normal`` (H, W, 3, OpenCV frame) negated where a valid one faces away from the camera (n · ray > 0);
    returns the normals (float32) and the (H, W) mask of those turned, which the datasets count."""
    away = valid & (np.einsum("hwc,hwc->hw", normal, rays) > 0)
    return np.where(away[..., None], -normal, normal).astype(np.float32), away


def nearest_resize(array: np.ndarray, height: int, width: int) -> np.ndarray:
    """(height, width, ...) nearest-neighbour resampling, pixel edges to pixel edges (maps keep their values)."""
    rows = ((np.arange(height) + 0.5) * array.shape[0] / height).astype(int)
    columns = ((np.arange(width) + 0.5) * array.shape[1] / width).astype(int)
    return array[rows][:, columns]


def rescale(sample: Sample, factor: float) -> Sample:
    """The sample resampled by ``factor`` (colours bicubic; depth, normals and validity nearest, depth values
    unchanged); the camera follows."""
    from PIL import Image

    height, width = (max(1, round(side * factor)) for side in sample.size)
    rgb = np.asarray(Image.fromarray(sample.rgb).resize((width, height), Image.BICUBIC))
    return replace(
        sample,
        rgb=rgb,
        depth=nearest_resize(sample.depth, height, width),
        normal=None if sample.normal is None else nearest_resize(sample.normal, height, width),
        valid=nearest_resize(sample.valid, height, width),
        intrinsics=None if sample.intrinsics is None else sample.intrinsics.resize(width, height),
    )


def resize_and_pad(sample: Sample, height: int, width: int) -> Sample:
    """The reference's framing of object renders (512² → 576 × 768): :func:`rescale` to ``height`` rows, then
    padded left and right to ``width`` columns with white, invalid pixels. The camera follows."""
    scaled = rescale(sample, height / sample.size[0])
    scaled_width = scaled.size[1]
    if scaled_width > width:
        raise ValueError(f"{sample.name}: {scaled_width} columns at height {height} do not fit in {width}")
    left = (width - scaled_width) // 2
    pad = ((0, 0), (left, width - scaled_width - left))
    K = scaled.intrinsics
    return replace(
        scaled,
        rgb=np.pad(scaled.rgb, (*pad, (0, 0)), constant_values=255),
        depth=np.pad(scaled.depth, pad),
        normal=None if scaled.normal is None else np.pad(scaled.normal, (*pad, (0, 0))),
        valid=np.pad(scaled.valid, pad),
        intrinsics=None if K is None else replace(K, cx=K.cx + left, width=width),
    )


def fill_invalid(sample: Sample, far_plane: float) -> Sample:
    """Invalid pixels as the reference trains them: depth ``far_plane``, normal (0, 0, -1) facing the camera."""
    depth = np.where(sample.valid, sample.depth, np.float32(far_plane)).astype(np.float32)
    normal = None
    if sample.normal is not None:
        normal = np.where(sample.valid[..., None], sample.normal, FAR_NORMAL).astype(np.float32)
    return replace(sample, depth=depth, normal=normal)


def depth_target(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 in [-1, 1]: ((d - p2) / (p98 - p2 + 1e-5) - 0.5) · 2, clipped; near = -1, far = +1.

    p2 and p98 are numpy's (linear) percentiles over every pixel (``valid=None``: the reference's
    "fill" policy) or over the valid pixels ("mask").
    """
    values = depth if valid is None else depth[valid]
    if values.size == 0:
        raise ValueError("no valid depth to normalise")
    p2, p98 = np.percentile(values, [2, 98])
    scaled = ((depth - p2) / (p98 - p2 + 1e-5) - 0.5) * 2
    return np.clip(scaled, -1, 1).astype(np.float32)


def normal_target(normal: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32: the OpenCV-frame normals clipped to [-1, 1]; x, y, z become the image's three channels."""
    return np.clip(normal, -1, 1).astype(np.float32)


def photometric(rgb: np.ndarray, rng: np.random.Generator, p_photo: float, p_grey: float) -> np.ndarray:
    """The reference's photometric distortion of (H, W, 3) uint8 colours (spec §3.4), in numpy.

    Every parameter is drawn each time: brightness offset β ~ U(-32, 32), contrast factor ~ U(0.5, 1.5)
    (a plain multiplication), saturation factor ~ U(0.5, 1.5) on HSV's S, hue shift ~ randint(-18, 17)
    on OpenCV's 0-179 scale, and whether contrast goes first or last. With probability ``p_grey`` the
    image is blended with its grey version (α ~ U(0.8, 1.0)) and nothing else happens; otherwise each
    change applies with probability ``p_photo``, clipping to [0, 255] and truncating to uint8 after each.
    """
    beta, contrast, saturation = rng.uniform(-32, 32), rng.uniform(0.5, 1.5), rng.uniform(0.5, 1.5)
    hue, contrast_last, alpha = int(rng.integers(-18, 18)), rng.random() < 0.5, rng.uniform(0.8, 1.0)
    if rng.random() < p_grey:
        grey = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
        return _to_uint8((1 - alpha) * rgb + alpha * grey[..., None])
    brighten = lambda x: _to_uint8(x.astype(np.float64) + beta)
    stretch = lambda x: _to_uint8(x.astype(np.float64) * contrast)
    saturate = lambda x: _hsv(x, saturation=saturation)
    turn = lambda x: _hsv(x, hue=hue)
    changes = [brighten, *([] if contrast_last else [stretch]), saturate, turn, *([stretch] if contrast_last else [])]
    out = rgb
    for change in changes:
        if rng.random() < p_photo:
            out = change(out)
    return out


def _to_uint8(values: np.ndarray) -> np.ndarray:
    return np.clip(values, 0, 255).astype(np.uint8)  # truncation, as the reference's casts


def _hsv(rgb: np.ndarray, *, saturation: float = 1.0, hue: int = 0) -> np.ndarray:
    """Scale HSV's S, or turn H by ``hue`` steps of OpenCV's 0-179 scale (2° each) (scikit-image's HSV)."""
    from skimage.color import hsv2rgb, rgb2hsv

    hsv = rgb2hsv(rgb)
    hsv[..., 1] = np.clip(hsv[..., 1] * saturation, 0, 1)
    hsv[..., 0] = (hsv[..., 0] + hue / 180.0) % 1.0
    return _to_uint8(np.rint(hsv2rgb(hsv) * 255))
