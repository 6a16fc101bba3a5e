"""The UNet to train: Stable Diffusion 2's turned into GeoWizard's (spec §2.2, §2.3), or a released one.

From SD2 (``init="sd2"``), as the reference trainer builds it:

* the input convolution takes 8 channels (RGB latent, geometry latent): SD2's 4-channel kernel tiled
  twice and halved, so ``conv_in([z, z])`` equals SD2's ``conv_in(z)``, with SD2's bias;
* a "projection" class embedding (10 inputs for v1, 4 for v2), freshly initialised;
* v1's cross-attention width becomes the CLIP image embedding's (768 against SD2's 1024 text width),
  so the keys and values of every cross-attention are freshly initialised; v2 keeps them all;
* everything else is SD2's, unchanged.

Joint attention between the depth and normal branches is always installed (our SDPA processor,
which is differentiable): the reference trained without it unless xformers was enabled.

For fine-tuning on one consumer GPU, :func:`add_lora` freezes the UNet and adds LoRA adapters (peft)
to its attention projections; :func:`merge_lora` folds them back into plain weights for export.
"""

from __future__ import annotations

import logging
import os

import torch

from geowizard.attention import install_joint_attention
from geowizard.training.config import RELEASED_UNET

__all__ = ["LORA_TARGETS", "add_lora", "build_unet", "merge_lora"]

log = logging.getLogger(__name__)

#: The class label width of each version (geowizard.conditioning).
CLASS_DIMS = {"v1": 10, "v2": 4}
#: The attention projections that get LoRA adapters (self-, joint and cross-attention alike).
LORA_TARGETS = ("to_q", "to_k", "to_v", "to_out.0")


def build_unet(
    source: "str | os.PathLike[str]",
    *,
    version: str = "v1",
    init: str = "sd2",
    image_embed_dim: int = 768,
):
    """The ``UNet2DConditionModel`` to train, with joint attention installed.

    Parameters
    ----------
    source : path or Hub id
        ``init="sd2"``: a Stable Diffusion 2 folder (its ``unet/``); ``init="geowizard"``: a released
        GeoWizard checkpoint (its ``unet/`` for v1, ``unet_v2/`` for v2), loaded unchanged.
    version : {'v1', 'v2'}
    init : {'sd2', 'geowizard'}
    image_embed_dim : int
        v1 from SD2: the CLIP image embedding's width, the new cross-attention width.

    The fresh tensors (class embedding; v1's cross-attention keys and values) get PyTorch's default
    initialisation from the global generator: seed it first for a reproducible start.
    """
    from diffusers import UNet2DConditionModel

    if version not in CLASS_DIMS:
        raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")
    if init == "geowizard":
        unet = UNet2DConditionModel.from_pretrained(source, subfolder=RELEASED_UNET[version])
    elif init == "sd2":
        unet = _from_sd2(UNet2DConditionModel.from_pretrained(source, subfolder="unet"), version, image_embed_dim)
    else:
        raise ValueError(f"init must be 'sd2' or 'geowizard', got {init!r}")
    install_joint_attention(unet)
    return unet


def _from_sd2(base, version: str, image_embed_dim: int):
    """GeoWizard's UNet made from SD2's ``base`` (the same tensors as diffusers' ``ignore_mismatched_sizes``
    loading, done here so that SD2's UNet is read once)."""
    from diffusers import UNet2DConditionModel

    overrides = dict(
        in_channels=8, class_embed_type="projection", projection_class_embeddings_input_dim=CLASS_DIMS[version]
    )
    if version == "v1":
        overrides["cross_attention_dim"] = image_embed_dim
    unet = UNet2DConditionModel.from_config({**base.config, **overrides})
    ours, theirs = unet.state_dict(), base.state_dict()
    kept = {name: tensor for name, tensor in theirs.items() if name in ours and ours[name].shape == tensor.shape}
    unet.load_state_dict(kept, strict=False)
    fresh = sorted(set(ours) - set(kept))
    log.info("from SD2: %d tensors kept, %d fresh (%s)", len(kept), len(fresh), ", ".join(fresh[:4]))
    with torch.no_grad():
        weight = base.conv_in.weight
        unet.conv_in.weight.copy_(torch.cat([weight, weight], dim=1) / 2)
    return unet


def add_lora(unet, rank: int):
    """Freeze ``unet`` and add rank-``rank`` LoRA adapters to :data:`LORA_TARGETS` (in place; returns it).

    The adapters start at zero (peft's Gaussian A, zero B), so the model starts as the checkpoint it
    fine-tunes. The input convolution and the class embedding stay fully trainable: they are small and
    carry the geometry and domain switchers.
    """
    from peft import LoraConfig

    unet.requires_grad_(False)
    config = LoraConfig(r=rank, lora_alpha=rank, init_lora_weights="gaussian", target_modules=list(LORA_TARGETS))
    unet.add_adapter(config)
    unet.conv_in.requires_grad_(True)
    unet.class_embedding.requires_grad_(True)
    return unet


def merge_lora(unet):
    """Fold the LoRA adapters of ``unet`` into its weights and remove them (in place; returns it): a plain
    UNet with the released layout's tensors."""
    unet.fuse_lora()
    unet.unload_lora()
    return unet
