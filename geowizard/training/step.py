"""One training step of the reference recipe on one process: encode a batch, draw (t, noise), update.

The encoders are those of :class:`geowizard.GeoWizardPipeline` (``encode``, ``context``), so the
training targets and the conditioning are computed by the code that predicts (spec §4.1: "identical
to inference"). Every random draw of a micro-batch comes from a generator keyed to (seed, global
micro-batch index) (spec R5), so a run resumes exactly and does not depend on how many processes
share it. The loop over steps and processes is :class:`geowizard.training.trainer.Trainer`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from geowizard.conditioning import batch_class_labels
from geowizard.training.config import TrainConfig, model_sources
from geowizard.training.data.sample import Sample
from geowizard.training.data.transforms import depth_target, fill_invalid, normal_target
from geowizard.training.noise import pyramid_noise
from geowizard.training.objective import micro_batch_loss

__all__ = [
    "EncodedBatch",
    "draw_timesteps_and_noise",
    "encode_batch",
    "make_optimizer",
    "micro_batch_generator",
    "train_micro_batch",
    "training_pipeline",
]


@dataclass(frozen=True)
class EncodedBatch:
    """A micro-batch of B samples as the UNet sees it (latents (.., 4, h, w), h = H / 8)."""

    rgb_latent: torch.Tensor  # (B, 4, h, w)
    geometry_latent: torch.Tensor  # (2B, 4, h, w): depth rows, then normal rows
    context: torch.Tensor  # (B, T, D)
    class_labels: torch.Tensor  # (2B, 10 | 4)
    latent_mask: torch.Tensor | None  # (B, 1, h, w) bool: latent cells whose 8x8 pixels are all valid


def training_pipeline(config: TrainConfig):
    """A :class:`geowizard.GeoWizardPipeline` whose UNet is the one to train (:func:`build_unet`, with LoRA
    adapters when ``config.lora_rank`` is set) and whose
    VAE, scheduler and conditioning encoders (frozen) come from the base (v1's image encoder from
    ``config.image_encoder``): the code path that encodes the training batches and, exported, predicts."""
    from diffusers import AutoencoderKL, DDIMScheduler

    from geowizard.pipeline import GeoWizardPipeline, clip_image_processor_class
    from geowizard.training.model import add_lora, build_unet

    sources = model_sources(config)
    unet = build_unet(sources["unet"], version=config.version, init=config.init, image_embed_dim=config.image_embed_dim)
    if config.lora_rank is not None:
        add_lora(unet, config.lora_rank)
    parts = dict(
        vae=AutoencoderKL.from_pretrained(sources["base"], subfolder="vae"),
        scheduler=DDIMScheduler.from_pretrained(sources["base"], subfolder="scheduler"),
    )
    if config.version == "v1":
        from transformers import CLIPVisionModelWithProjection

        parts["image_encoder"] = CLIPVisionModelWithProjection.from_pretrained(
            sources["image_encoder"], subfolder="image_encoder"
        )
        parts["feature_extractor"] = clip_image_processor_class().from_pretrained(
            sources["image_encoder"], subfolder="feature_extractor"
        )
    else:
        from transformers import CLIPTextModel, CLIPTokenizer

        parts["text_encoder"] = CLIPTextModel.from_pretrained(sources["base"], subfolder="text_encoder")
        parts["tokenizer"] = CLIPTokenizer.from_pretrained(sources["base"], subfolder="tokenizer")
    for name in ("vae", "image_encoder", "text_encoder"):
        if name in parts:
            parts[name].requires_grad_(False).eval()
    return GeoWizardPipeline(unet, **parts, version=config.version)


def encode_batch(
    pipe, samples: Sequence[Sample], *, far_plane: float | None = None, invalid_policy: str = "fill"
) -> EncodedBatch:
    """Encode ``samples`` (equal sizes, multiples of 8) with the pipeline's frozen VAE and conditioning.

    ``invalid_policy``: "fill" (the reference: invalid pixels become the far plane and face the camera,
    percentiles over every pixel, unmasked loss) or "mask" (percentiles over the valid pixels and the
    loss on the latent cells whose pixels are all valid). In both, the holes the VAE sees are filled
    with each sample's :meth:`Sample.fill_depth`, or ``far_plane`` for all when it is given.
    """
    if invalid_policy not in ("fill", "mask"):
        raise ValueError(f"invalid_policy must be 'fill' or 'mask', got {invalid_policy!r}")
    filled = [fill_invalid(s, s.fill_depth() if far_plane is None else far_plane) for s in samples]
    if any(sample.normal is None for sample in filled):
        raise ValueError("every training sample needs normals (derive them from the depth first)")
    masked = invalid_policy == "mask"
    rgb = np.stack([s.rgb for s in filled]).astype(np.float32) / 255.0 * 2 - 1
    depth = np.stack([depth_target(s.depth, s.valid if masked else None) for s in filled])
    normal = np.stack([normal_target(s.normal) for s in filled])
    device, dtype = pipe.vae.device, pipe.vae.dtype
    to_tensor = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(device, dtype)
    rgb_pixels = to_tensor(rgb.transpose(0, 3, 1, 2))
    depth_pixels = to_tensor(np.repeat(depth[:, None], 3, axis=1))
    normal_pixels = to_tensor(normal.transpose(0, 3, 1, 2))
    with torch.no_grad():
        latents = pipe.encode(torch.cat([rgb_pixels, depth_pixels, normal_pixels]))
        contexts = [pipe.context(rgb_pixels[i : i + 1], s.domain) for i, s in enumerate(filled)]
    if len({c.shape[1] for c in contexts}) > 1:  # v2 prompts; padding would change the cross-attention
        raise ValueError("the domain prompts of this batch tokenise to different lengths: batch one domain at a time")
    context = torch.cat(contexts)
    b = len(filled)
    mask = None
    if masked:
        valid = torch.from_numpy(np.stack([s.valid for s in filled])[:, None].astype(np.float32))
        mask = (torch.nn.functional.avg_pool2d(valid, 8) == 1).to(device)
    labels = batch_class_labels([s.domain for s in filled], version=pipe.config.version).to(device, dtype)
    return EncodedBatch(latents[:b], latents[b:], context, labels, mask)


def micro_batch_generator(seed: int, index: int, device: "str | torch.device" = "cpu") -> torch.Generator:
    """The generator of global micro-batch ``index`` of a run with ``seed``: its own stream, whatever the rank."""
    state = np.random.SeedSequence([seed, index]).generate_state(2, dtype=np.uint32)
    return torch.Generator(device).manual_seed(int(state[0]) << 32 | int(state[1]))


def make_optimizer(unet, config: TrainConfig) -> torch.optim.Optimizer:
    """AdamW (or Adam, or plain SGD) with two groups: the class embedding at ``class_embedding_lr_mult`` times the rate.

    Weight decay applies to every parameter, norms and biases included, as in the reference.
    """
    embedding, rest = [], []
    for name, parameter in unet.named_parameters():
        if parameter.requires_grad:
            (embedding if "class_embedding" in name else rest).append(parameter)
    groups = [
        {"params": rest, "lr": config.learning_rate},
        {"params": embedding, "lr": config.learning_rate * config.class_embedding_lr_mult},
    ]
    if config.optimizer == "sgd":
        return torch.optim.SGD(groups, momentum=0.0, weight_decay=config.weight_decay)
    if config.optimizer == "adam":
        return torch.optim.Adam(groups, betas=(0.9, 0.999), eps=1e-8, weight_decay=config.weight_decay)
    return torch.optim.AdamW(groups, betas=(0.9, 0.999), eps=1e-8, weight_decay=config.weight_decay)


def draw_timesteps_and_noise(batch: EncodedBatch, generator: torch.Generator, config: TrainConfig, scheduler):
    """(t (B,), noise (2B, 4, h, w)): t uniform in [0, T), shared by a sample's two rows; pyramid noise per row."""
    b = batch.rgb_latent.shape[0]
    steps = scheduler.config.num_train_timesteps
    timesteps = torch.randint(0, steps, (b,), generator=generator, device=generator.device)
    noise = pyramid_noise(
        tuple(batch.geometry_latent.shape),
        timesteps.repeat(2),
        generator,
        levels=config.noise_levels,
        discount=config.noise_discount,
        ratio_range=config.noise_ratio_range,
        num_train_timesteps=steps,
    )
    device = batch.geometry_latent.device
    return timesteps.to(device), noise.to(device, batch.geometry_latent.dtype)


def train_micro_batch(
    unet,
    scheduler,
    batch: EncodedBatch,
    generator: torch.Generator,
    config: TrainConfig,
    accumulation: int = 1,
    backward: Callable[[torch.Tensor], None] = torch.Tensor.backward,
):
    """Forward and backward of one micro-batch (gradients accumulate in ``unet``, the loss divided by
    ``accumulation`` so that accumulated micro-batches average); returns the loss.

    ``backward``: e.g. ``accelerator.backward`` (which scales an fp16 loss).
    """
    timesteps, noise = draw_timesteps_and_noise(batch, generator, config, scheduler)
    loss = micro_batch_loss(
        unet,
        scheduler,
        batch.rgb_latent,
        batch.geometry_latent,
        timesteps,
        noise,
        batch.class_labels,
        batch.context,
        latent_mask=batch.latent_mask,
    )
    backward(loss / accumulation)
    return loss.detach()
