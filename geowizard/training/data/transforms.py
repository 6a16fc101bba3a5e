"""The reference trainer's geometry and target transforms (spec §3.4, §4.1), every random draw from a generator.

In the order a sample goes through them: :func:`random_crop` to the training size, :func:`flip`
(p = 0.4 in the reference), :func:`fill_invalid` (far depth, normal facing the camera), then the
targets :func:`depth_target` (2/98 percentile normalisation to [-1, 1], near = -1) and
:func:`normal_target`. ``invalid_policy`` of spec R3: "fill" (the reference) takes the percentiles
over every pixel, fills included; "mask" over the valid pixels only.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from geowizard.training.data.sample import FAR_NORMAL, Sample

__all__ = ["depth_target", "fill_invalid", "flip", "normal_target", "random_crop"]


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
