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

from geowizard.loading import SD2_FOLDERS, write_model_index

#: Where :func:`save_tiny_checkpoint` puts the Stable Diffusion 2 parts of a v2 checkpoint.
TINY_SD2_FOLDER = "stable-diffusion-2"

_CONTEXT_DIM = 32
_SCHEDULER = dict(
    num_train_timesteps=1000,
    beta_schedule="scaled_linear",
    beta_start=0.00085,
    beta_end=0.012,
    prediction_type="v_prediction",
    clip_sample=False,
    set_alpha_to_one=False,
    steps_offset=1,
    skip_prk_steps=True,
    trained_betas=None,
)
_CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
_CLIP_STD = [0.26862954, 0.26130258, 0.27577711]


def tiny_unet(class_dim: int):
    """UNet2DConditionModel with GeoWizard's interface (8 in, 4 out, projection class embedding), tiny widths."""
    return _unet(class_dim, (32, 64), head_dims=(2, 4), context_dim=_CONTEXT_DIM, layers_per_block=1, norm_groups=8)


def tiny_vae():
    """AutoencoderKL with the SD layout (4 levels, so latents are floor(H/8) x floor(W/8)), tiny widths."""
    return _vae((8, 8, 8, 8), layers_per_block=1, norm_groups=4, sample_size=32)


def released_size_pipeline():
    """The released v1 architecture (SD2-size UNet, SD VAE, CLIP ViT-L/14) with random weights.

    For timings and peak memory without the checkpoint (``benchmarks/predictor_speed.py --full-size``);
    nothing is downloaded and the predictions are meaningless.
    """
    from diffusers import DDIMScheduler
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    from geowizard.pipeline import GeoWizardPipeline

    unet = _unet(10, (320, 640, 1280, 1280), head_dims=(5, 10, 20, 20), context_dim=768, sample_size=96)
    vae = _vae((128, 256, 512, 512), layers_per_block=2, sample_size=768)
    vision = CLIPVisionConfig(
        hidden_size=1024,
        intermediate_size=4096,
        num_hidden_layers=24,
        num_attention_heads=16,
        patch_size=14,
        image_size=224,
        projection_dim=768,
        hidden_act="quick_gelu",
    )
    encoder = CLIPVisionModelWithProjection(vision)
    return GeoWizardPipeline(unet, vae, DDIMScheduler.from_config(_SCHEDULER), encoder, _clip_processor(224))


def _unet(
    class_dim: int | None,
    widths: tuple[int, ...],
    *,
    head_dims: tuple[int, ...],
    context_dim: int,
    layers_per_block: int = 2,
    norm_groups: int = 32,
    sample_size: int = 8,
    in_channels: int = 8,
):
    """GeoWizard's UNet layout at the given widths: cross-attention at every level but the deepest.

    ``class_dim=None`` and ``in_channels=4``: Stable Diffusion 2's UNet (no class embedding).
    """
    from diffusers import UNet2DConditionModel

    levels = len(widths)
    classes = {} if class_dim is None else dict(class_embed_type="projection")
    return UNet2DConditionModel(
        sample_size=sample_size,
        in_channels=in_channels,
        out_channels=4,
        block_out_channels=widths,
        layers_per_block=layers_per_block,
        down_block_types=("CrossAttnDownBlock2D",) * (levels - 1) + ("DownBlock2D",),
        up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * (levels - 1),
        cross_attention_dim=context_dim,
        attention_head_dim=head_dims,
        norm_num_groups=norm_groups,
        use_linear_projection=True,
        projection_class_embeddings_input_dim=class_dim,
        **classes,
    )


def _vae(widths: tuple[int, ...], *, layers_per_block: int, sample_size: int, norm_groups: int = 32):
    """The Stable Diffusion VAE layout (4 latent channels) at the given widths."""
    from diffusers import AutoencoderKL

    return AutoencoderKL(
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        block_out_channels=widths,
        down_block_types=("DownEncoderBlock2D",) * len(widths),
        up_block_types=("UpDecoderBlock2D",) * len(widths),
        layers_per_block=layers_per_block,
        norm_num_groups=norm_groups,
        sample_size=sample_size,
    )


def _clip_processor(size: int):
    """CLIP's image preprocessing (resize, centre crop, CLIP mean and std) at ``size`` pixels."""
    from geowizard.pipeline import clip_image_processor_class

    return clip_image_processor_class()(
        crop_size={"height": size, "width": size},
        size={"shortest_edge": size},
        image_mean=_CLIP_MEAN,
        image_std=_CLIP_STD,
    )


def save_tiny_checkpoint(path: "str | os.PathLike[str]", version: str = "v1", *, seed: int = 0) -> Path:
    """Write a tiny random checkpoint in the released layout and return its folder.

    v1: ``model_index.json``, ``unet/``, ``vae/``, ``scheduler/``,
    ``image_encoder/``, ``feature_extractor/``. v2: ``unet_v2/`` plus a
    Stable-Diffusion-2-style folder ``<path>/stable-diffusion-2`` (``vae/``,
    ``scheduler/``, ``tokenizer/``, ``text_encoder/``) to pass as
    ``base_path_or_repo_id``.
    """
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    if version == "v1":
        vision = CLIPVisionConfig(
            hidden_size=32,
            intermediate_size=37,
            projection_dim=_CONTEXT_DIM,
            num_hidden_layers=2,
            num_attention_heads=4,
            image_size=32,
            patch_size=8,
        )
        _save_v1(root, tiny_unet(10), tiny_vae(), CLIPVisionModelWithProjection(vision), _clip_processor(32))
    elif version == "v2":
        tiny_unet(4).save_pretrained(root / "unet_v2")
        _save_tiny_sd2(root / TINY_SD2_FOLDER)
    else:
        raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")
    return root


#: The text width of :func:`save_tiny_sd2_base`: unlike the tiny CLIP image embedding (32), so a v1 UNet
#: built from it re-initialises its cross-attention keys and values, as GeoWizard's from SD2 (1024 vs 768).
TINY_SD2_TEXT_DIM = 48


def save_tiny_sd2_base(path: "str | os.PathLike[str]", *, seed: int = 0) -> Path:
    """Write a tiny random Stable-Diffusion-2-style base and return its folder: what training starts from.

    ``unet/`` (4 input channels, no class embedding, cross-attention width
    :data:`TINY_SD2_TEXT_DIM`), ``vae/``, ``scheduler/``, ``tokenizer/``, ``text_encoder/``.
    """
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    unet = _unet(
        None,
        (32, 64),
        head_dims=(2, 4),
        context_dim=TINY_SD2_TEXT_DIM,
        layers_per_block=1,
        norm_groups=8,
        in_channels=4,
    )
    unet.save_pretrained(root / "unet")
    _save_tiny_sd2(root, text_dim=TINY_SD2_TEXT_DIM)
    return root


def save_released_size_checkpoint(path: "str | os.PathLike[str]") -> Path:
    """:func:`released_size_pipeline` written in the released v1 layout (about 5 GB): for timing workers that
    load a checkpoint of the real size (``benchmarks/batch_throughput.py --full-size``). Random weights."""
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    pipe = released_size_pipeline()
    _save_v1(root, pipe.unet, pipe.vae, pipe.image_encoder, pipe.feature_extractor)
    return root


def _save_v1(root: Path, unet, vae, image_encoder, feature_extractor) -> None:
    unet.save_pretrained(root / "unet")
    vae.save_pretrained(root / "vae")
    _write_scheduler(root / "scheduler")
    image_encoder.save_pretrained(root / "image_encoder")
    feature_extractor.save_pretrained(root / "feature_extractor")
    write_model_index(root)


def _write_scheduler(folder: Path) -> None:
    """The released scheduler_config.json (SD2's DDIM config, with keys newer diffusers ignore)."""
    folder.mkdir(parents=True, exist_ok=True)
    config = {"_class_name": "DDIMScheduler", "_diffusers_version": "0.25.0", **_SCHEDULER}
    (folder / "scheduler_config.json").write_text(json.dumps(config, indent=2))


def _save_tiny_sd2(base: Path, *, text_dim: int = _CONTEXT_DIM) -> None:
    from transformers import CLIPTextConfig, CLIPTextModel

    tiny_vae().save_pretrained(base / "vae")
    _write_scheduler(base / "scheduler")
    tokenizer = _tiny_tokenizer(base / "tokenizer")
    text = CLIPTextConfig(
        vocab_size=len(tokenizer),
        hidden_size=text_dim,
        intermediate_size=37,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=77,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id,
    )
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
    printable = (
        list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    )
    extra = [b for b in range(256) if b not in printable]
    return [chr(b) for b in printable] + [chr(256 + i) for i in range(len(extra))]
