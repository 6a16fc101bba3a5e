"""Tiny randomly initialised GeoWizard checkpoints in the released folder layout, for tests and notebooks.

They load through the same :meth:`GeoWizardPipeline.from_pretrained` path
as the real weights and run on a CPU in a fraction of a second. Their
predictions are meaningless: random weights.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from geowizard.loading import SD2_FOLDERS

#: Where :func:`save_tiny_checkpoint` puts the Stable Diffusion 2 parts of a v2 checkpoint.
TINY_SD2_FOLDER = "stable-diffusion-2"

_CONTEXT_DIM = 32
_SCHEDULER = dict(num_train_timesteps=1000, beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012,
                  prediction_type="v_prediction", clip_sample=False, set_alpha_to_one=False, steps_offset=1,
                  skip_prk_steps=True, trained_betas=None)
_CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
_CLIP_STD = [0.26862954, 0.26130258, 0.27577711]


def tiny_unet(class_dim: int):
    """UNet2DConditionModel with GeoWizard's interface (8 in, 4 out, projection class embedding), tiny widths."""
    from diffusers import UNet2DConditionModel

    return UNet2DConditionModel(
        sample_size=8, in_channels=8, out_channels=4, block_out_channels=(32, 64), layers_per_block=1,
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"), up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        cross_attention_dim=_CONTEXT_DIM, attention_head_dim=(2, 4), norm_num_groups=8, use_linear_projection=True,
        class_embed_type="projection", projection_class_embeddings_input_dim=class_dim)


def tiny_vae():
    """AutoencoderKL with the SD layout (4 levels, so latents are floor(H/8) x floor(W/8)), tiny widths."""
    from diffusers import AutoencoderKL

    return AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(8, 8, 8, 8),
                         down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
                         layers_per_block=1, norm_num_groups=4, sample_size=32)


def save_tiny_checkpoint(path: "str | os.PathLike[str]", version: str = "v1", *, seed: int = 0) -> Path:
    """Write a tiny random checkpoint in the released layout and return its folder.

    v1: ``model_index.json``, ``unet/``, ``vae/``, ``scheduler/``,
    ``image_encoder/``, ``feature_extractor/``. v2: ``unet_v2/`` plus a
    Stable-Diffusion-2-style folder ``<path>/stable-diffusion-2`` (``vae/``,
    ``scheduler/``, ``tokenizer/``, ``text_encoder/``) to pass as
    ``base_path_or_repo_id``.
    """
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    from geowizard.pipeline import clip_image_processor_class

    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    if version == "v1":
        tiny_unet(10).save_pretrained(root / "unet")
        tiny_vae().save_pretrained(root / "vae")
        _write_scheduler(root / "scheduler")
        vision = CLIPVisionConfig(hidden_size=32, intermediate_size=37, projection_dim=_CONTEXT_DIM,
                                  num_hidden_layers=2, num_attention_heads=4, image_size=32, patch_size=8)
        CLIPVisionModelWithProjection(vision).save_pretrained(root / "image_encoder")
        clip_image_processor_class()(crop_size={"height": 32, "width": 32}, size={"shortest_edge": 32},
                           image_mean=_CLIP_MEAN, image_std=_CLIP_STD).save_pretrained(root / "feature_extractor")
        _write_model_index(root)
    elif version == "v2":
        tiny_unet(4).save_pretrained(root / "unet_v2")
        _save_tiny_sd2(root / TINY_SD2_FOLDER)
    else:
        raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")
    return root


def _write_scheduler(folder: Path) -> None:
    """The released scheduler_config.json (SD2's DDIM config, with keys newer diffusers ignore)."""
    folder.mkdir(parents=True, exist_ok=True)
    config = {"_class_name": "DDIMScheduler", "_diffusers_version": "0.25.0", **_SCHEDULER}
    (folder / "scheduler_config.json").write_text(json.dumps(config, indent=2))


def _write_model_index(root: Path) -> None:
    index = {
        "_class_name": "DepthNormalEstimationPipeline",
        "_diffusers_version": "0.25.0",
        "feature_extractor": ["transformers", "CLIPImageProcessor"],
        "image_encoder": ["transformers", "CLIPVisionModelWithProjection"],
        "scheduler": ["diffusers", "DDIMScheduler"],
        "unet": ["diffusers", "UNet2DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"],
    }
    (root / "model_index.json").write_text(json.dumps(index, indent=2))


def _save_tiny_sd2(base: Path) -> None:
    from transformers import CLIPTextConfig, CLIPTextModel

    tiny_vae().save_pretrained(base / "vae")
    _write_scheduler(base / "scheduler")
    tokenizer = _tiny_tokenizer(base / "tokenizer")
    text = CLIPTextConfig(vocab_size=len(tokenizer), hidden_size=_CONTEXT_DIM, intermediate_size=37,
                          num_hidden_layers=2, num_attention_heads=4, max_position_embeddings=77,
                          bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                          pad_token_id=tokenizer.pad_token_id)
    CLIPTextModel(text).save_pretrained(base / "text_encoder")
    assert all((base / f).is_dir() for f in SD2_FOLDERS)


def _tiny_tokenizer(folder: Path):
    """A character-level CLIP BPE tokenizer (every byte is a token, no merges)."""
    from transformers import CLIPTokenizer

    folder.mkdir(parents=True, exist_ok=True)
    chars = _byte_characters()
    vocab = {}
    for token in chars + [c + "</w>" for c in chars] + ["<|startoftext|>", "<|endoftext|>"]:
        vocab.setdefault(token, len(vocab))
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), pad_token="<|endoftext|>")
    tokenizer.save_pretrained(folder)
    return tokenizer


def _byte_characters() -> list[str]:
    """The 256 printable characters GPT-2/CLIP byte-level BPE uses for the bytes 0..255."""
    printable = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) \
        + list(range(ord("®"), ord("ÿ") + 1))
    extra = [b for b in range(256) if b not in printable]
    return [chr(b) for b in printable] + [chr(256 + i) for i in range(len(extra))]
