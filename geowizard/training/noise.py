"""The reference trainer's pyramid ("multi-resolution") noise, with every draw from a generator passed in.

For each geometry row, white noise plus ``levels`` coarser noise fields upsampled bilinearly, level i
at size (h, w) / r_iⁱ with r_i uniform in ``ratio_range`` (level 0 is a second full-resolution field),
weighted (t / T) · discountⁱ, then divided by the standard deviation of the whole batch (spec §4.3).
Rows with a large t thus carry more low-frequency energy. This is not Marigold's variant, whose level
weight is (discount · t / T)ⁱ.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

__all__ = ["level_sizes", "pyramid_noise"]


def level_sizes(height: int, width: int, ratios: Sequence[float]) -> list[tuple[int, int]]:
    """The (h, w) of each noise level: (max(1, ⌊h / rᵢⁱ⌋), max(1, ⌊w / rᵢⁱ⌋)), stopping after a side reaches 1."""
    sizes = []
    for i, ratio in enumerate(ratios):
        size = (max(1, int(height / ratio**i)), max(1, int(width / ratio**i)))
        sizes.append(size)
        if min(size) == 1:
            break
    return sizes


def pyramid_noise(
    shape: Sequence[int],
    timesteps: torch.Tensor,
    generator: torch.Generator,
    *,
    levels: int = 10,
    discount: float = 0.9,
    ratio_range: tuple[float, float] = (1.5, 3.0),
    num_train_timesteps: int = 1000,
    normalise: str = "batch",
) -> torch.Tensor:
    """(N, C, H, W) float32 pyramid noise for rows with diffusion timesteps ``timesteps`` (N,).

    Parameters
    ----------
    shape : (N, C, H, W)
    timesteps : (N,) int tensor
        Each row's timestep in [0, num_train_timesteps).
    generator : torch.Generator
        Every draw (ratios, white noise, levels) comes from it, in a fixed order, on its device.
    normalise : {'batch', 'row'}
        'batch' (the reference): divide by the standard deviation of the whole tensor (unbiased);
        'row': by each row's own, so a row does not depend on its batch-mates.
    """
    n, c, height, width = shape
    device = generator.device
    low, high = ratio_range
    ratios = (low + (high - low) * torch.rand(levels, generator=generator, device=device)).tolist()
    noise = torch.randn(tuple(shape), generator=generator, device=device)
    weight = (timesteps.to(device=device, dtype=torch.float32) / num_train_timesteps).view(n, 1, 1, 1)
    for i, size in enumerate(level_sizes(height, width, ratios)):
        level = torch.randn((n, c, *size), generator=generator, device=device)
        noise = noise + F.interpolate(level, size=(height, width), mode="bilinear", align_corners=False) * (
            weight * discount**i
        )
    if normalise == "batch":
        return noise / noise.std()
    if normalise == "row":
        return noise / noise.flatten(1).std(dim=1).view(n, 1, 1, 1)
    raise ValueError(f"normalise must be 'batch' or 'row', got {normalise!r}")
