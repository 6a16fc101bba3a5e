"""One micro-batch of the reference objective (spec §4.2, §4.4): v-prediction on both branches.

The geometry latents are laid out [depth × B; normal × B] (the joint attention pairs row i with row
B + i); sample i's depth and normal rows share its RGB latent, its context and its timestep, not
their noise. The loss is the mean squared error against the velocity target over every element,
both branches weighed equally.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import torch

__all__ = ["micro_batch_loss", "noise_scheduler", "velocity_target"]


def noise_scheduler(base: "str | os.PathLike[str] | Mapping"):
    """The training scheduler: DDPM with the base's (SD2's) betas and v-prediction, 1000 steps.

    ``base``: the Stable Diffusion 2 folder, or its scheduler's config (e.g. a loaded pipeline's).
    """
    from diffusers import DDPMScheduler

    config = dict(base) if isinstance(base, Mapping) else DDPMScheduler.load_config(base, subfolder="scheduler")
    return DDPMScheduler.from_config({**config, "prediction_type": "v_prediction"})


def velocity_target(scheduler, x0: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor):
    """(x_t, v): x_t = √ᾱ_t·x₀ + √(1−ᾱ_t)·n and v = √ᾱ_t·n − √(1−ᾱ_t)·x₀ (diffusers' own functions)."""
    return scheduler.add_noise(x0, noise, timesteps), scheduler.get_velocity(x0, noise, timesteps)


def micro_batch_loss(
    unet,
    scheduler,
    rgb_latent: torch.Tensor,
    geometry_latent: torch.Tensor,
    timesteps: torch.Tensor,
    noise: torch.Tensor,
    class_labels: torch.Tensor,
    context: torch.Tensor,
    *,
    latent_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The mean squared v-prediction error of one micro-batch.

    Parameters
    ----------
    rgb_latent : (B, 4, h, w)
    geometry_latent : (2B, 4, h, w)
        Depth latents (rows 0..B-1), then normal latents (rows B..2B-1).
    timesteps : (B,) int
        One per sample, shared by its two rows.
    noise : (2B, 4, h, w)
        Independent per row (e.g. :func:`geowizard.training.noise.pyramid_noise`).
    class_labels : (2B, 10 | 4)
        :func:`geowizard.conditioning.batch_class_labels`.
    context : (B, T, D)
        Cross-attention context per sample (v1: the CLIP image embedding; v2: the domain prompt's).
    latent_mask : (B, 1, h, w) bool, optional
        The masked-loss mode: only latent cells whose pixels are all valid count (both branches).
    """
    rows = timesteps.repeat(2)
    noisy, target = velocity_target(scheduler, geometry_latent, noise, rows)
    unet_input = torch.cat([rgb_latent.repeat(2, 1, 1, 1), noisy], dim=1)
    prediction = unet(unet_input, rows, encoder_hidden_states=context.repeat(2, 1, 1), class_labels=class_labels)
    error = (prediction.sample.float() - target.float()) ** 2
    if latent_mask is None:
        return error.mean()
    weight = latent_mask.repeat(2, 1, 1, 1).to(error.dtype).expand_as(error)
    return (error * weight).sum() / weight.sum().clamp_min(1.0)
