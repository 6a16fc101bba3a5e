"""The GeoWizard joint depth + normal diffusion pipeline (v1: CLIP image conditioning; v2: text).

Reproduces the reference inference (``../shared/specs/geowizard-reference.md``
§3) on stock diffusers/transformers components with the joint attention
processor installed, and adds what the reference lacks: all ensemble
members in one batch, half precision, optional ``torch.compile``, and a
few-step "trailing" timestep schedule (a documented deviation).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import torch
from diffusers import AutoencoderKL, DDIMScheduler, DiffusionPipeline, UNet2DConditionModel
from PIL import Image

from geowizard.attention import install_joint_attention
from geowizard.conditioning import check_domain, class_labels, domain_prompt
from geowizard.ensemble import ensemble_depth, ensemble_normals
from geowizard.image_processing import clip_pixels, load_image, prepare_image, resize_depth, resize_nearest
from geowizard.loading import (
    DEFAULT_REPO_ID,
    DEFAULT_REVISION,
    SD2_REPO_ID,
    CheckpointError,
    locate_release,
)
from geowizard.output import Prediction

#: The latent scale the reference hard-codes (the SD VAE's scaling factor).
LATENT_SCALE = 0.18215


class GeoWizardPipeline(DiffusionPipeline):
    """Joint depth and normal estimation from one image.

    Components keep their diffusers names: ``unet``, ``vae``, ``scheduler``,
    ``image_encoder`` and ``feature_extractor`` (v1), ``text_encoder`` and
    ``tokenizer`` (v2). Every ``attn1`` of the UNet runs the joint processor.
    """

    _optional_components: ClassVar[list[str]] = ["image_encoder", "feature_extractor", "text_encoder", "tokenizer"]

    def __init__(
        self,
        unet: UNet2DConditionModel,
        vae: AutoencoderKL,
        scheduler: DDIMScheduler,
        image_encoder=None,
        feature_extractor=None,
        text_encoder=None,
        tokenizer=None,
        version: str = "v1",
    ) -> None:
        super().__init__()
        if version not in ("v1", "v2"):
            raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")
        needed = (image_encoder, feature_extractor) if version == "v1" else (text_encoder, tokenizer)
        if any(part is None for part in needed):
            raise ValueError(
                f"GeoWizard {version} needs "
                + ("image_encoder and feature_extractor" if version == "v1" else "text_encoder and tokenizer")
            )
        self.register_modules(
            unet=unet,
            vae=vae,
            scheduler=scheduler,
            image_encoder=image_encoder,
            feature_extractor=feature_extractor,
            text_encoder=text_encoder,
            tokenizer=tokenizer,
        )
        self.register_to_config(version=version)
        install_joint_attention(unet)
        self._denoiser = unet

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_pretrained(
        cls,
        path_or_repo_id: "str | os.PathLike[str]" = DEFAULT_REPO_ID,
        *,
        version: Literal["v1", "v2"] | None = None,
        revision: str | None = DEFAULT_REVISION,
        base_path_or_repo_id: "str | os.PathLike[str]" = SD2_REPO_ID,
        base_revision: str | None = None,
        device: "str | torch.device | None" = None,
        torch_dtype: torch.dtype | None = None,
        dtype: torch.dtype | None = None,
        cache_dir: "str | os.PathLike[str] | None" = None,
    ) -> "GeoWizardPipeline":
        """Load a checkpoint: the release (a local folder or the Hub id, pinned to ``revision``) or a saved pipeline.

        Parameters
        ----------
        path_or_repo_id : path or Hub id
            The released layout (``unet/``, ``vae/``, ... and ``unet_v2/``), or
            a folder written by :meth:`save_pretrained`.
        version : {'v1', 'v2'}, optional
            Default: the ``version`` a saved pipeline records, else 'v1'.
            v2 loads ``unet_v2`` from the release and the VAE, scheduler,
            tokenizer and text encoder from ``base_path_or_repo_id`` (Stable
            Diffusion 2), as the reference does.
        torch_dtype : torch.dtype, optional
            Weights and activations (default float32); ``dtype`` is an alias.
        device : str or torch.device, optional
            Default: cuda when available, else cpu.

        Raises
        ------
        geowizard.loading.CheckpointNotFoundError
            The checkpoint is missing (the message says how to download it;
            ``HF_HUB_OFFLINE=1`` keeps everything local).
        geowizard.loading.CheckpointError
            A piece of the checkpoint is damaged (the message names it).
        """
        dtype = _one_of("torch_dtype", torch_dtype, "dtype", dtype, torch.float32)
        saved = _saved_pipeline(path_or_repo_id)
        version = version or (saved or {}).get("version", "v1")
        if version not in ("v1", "v2"):
            raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")
        if saved is not None:  # save_pretrained's layout: every part in its folder, the UNet in unet/
            root = Path(path_or_repo_id)
            parts = _conditioning_parts(root, version, dtype) | _denoising_parts(root, "unet", root, dtype)
        else:
            root, base = locate_release(
                path_or_repo_id,
                version,
                revision=revision,
                base_path_or_repo_id=base_path_or_repo_id,
                base_revision=base_revision,
                cache_dir=cache_dir,
            )
            if base is None:
                parts = _conditioning_parts(root, "v1", dtype) | _denoising_parts(root, "unet", root, dtype)
            else:
                parts = _conditioning_parts(base, "v2", dtype) | _denoising_parts(root, "unet_v2", base, dtype)
        pipe = cls(**parts, version=version)
        device = device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu")
        return pipe.to(device)

    def enable_torch_compile(self, **compile_options) -> None:
        """Run the UNet through ``torch.compile`` (first call compiles; outputs unchanged)."""
        self._denoiser = torch.compile(self.unet, **compile_options)

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def __call__(
        self,
        image: "str | os.PathLike[str] | Image.Image | np.ndarray",
        *,
        domain: str = "indoor",
        num_inference_steps: int | None = None,
        ensemble_size: int | None = None,
        processing_resolution: int | None = None,
        match_input_resolution: bool | None = None,
        generator: torch.Generator | None = None,
        seed: int = 0,
        batch_ensemble: bool = True,
        timestep_spacing: Literal["leading", "trailing"] = "leading",
        return_processing_res: bool = False,
        return_members: bool = False,
        show_progress: bool | None = None,
        steps: int | None = None,
        ensemble: int | None = None,
        processing_res: int | None = None,
        match_input_res: bool | None = None,
    ) -> Prediction:
        """Predict affine depth and normals for one image.

        Parameters
        ----------
        image : path, PIL image or (H, W[, 3|4]) array
        domain : {'indoor', 'outdoor', 'object'}
            Scene-distribution decoupler input.
        num_inference_steps : int, default 10
            DDIM steps (the reference script's default is 10 too). Alias ``steps``.
        ensemble_size : int, default 3
            Members (each from its own noise) merged as in the reference. The
            reference script defaults to 10; 3 is about 3x faster and close in
            accuracy. Alias ``ensemble``.
        processing_resolution : int, default 768
            Longer side at which the model runs (0: the input size). Alias ``processing_res``.
        match_input_resolution : bool, default True
            Resize the outputs back to the input size. Alias ``match_input_res``.
        generator : torch.Generator, optional
            Source of the initial noise; member i uses its i-th draw, as the
            reference does for the first image of a run. Default: a CPU
            generator seeded with ``seed``, so that a seed gives the same
            noise, and the same prediction, on every device.
        seed : int, default 0
            Seeds the default generator.
        batch_ensemble : bool, default True
            Run all members in one UNet batch of 2·ensemble rows (same
            result as the reference's one-member-at-a-time loop, faster).
        timestep_spacing : {'leading', 'trailing'}
            'leading' is the reference schedule (10 steps: 901, 801, ..., 1).
            'trailing' (999, ..., ending at a high-noise-free step) is a
            deviation that suits few steps (e.g. steps=2..4).
        return_processing_res : bool
            Also return the maps at processing resolution.
        return_members : bool
            Also return every member's maps before ensembling (processing resolution).
        show_progress : bool, optional
            False hides the bar over the denoising steps for this call; by
            default it follows :meth:`set_progress_bar_config`.
        """
        steps = _one_of("num_inference_steps", num_inference_steps, "steps", steps, 10)
        ensemble = _one_of("ensemble_size", ensemble_size, "ensemble", ensemble, 3)
        processing_res = _one_of("processing_resolution", processing_resolution, "processing_res", processing_res, 768)
        match_input_res = _one_of(
            "match_input_resolution", match_input_resolution, "match_input_res", match_input_res, True
        )
        self._check_inputs(domain, steps, ensemble, processing_res, timestep_spacing)
        pil = load_image(image)
        device, dtype = self.unet.device, self.unet.dtype

        # 1. Image -> [1, 3, H', W'] in [-1, 1] at processing resolution, and its latent.
        pixels = prepare_image(pil, processing_res).to(device, dtype)
        rgb_latent = self.encode(pixels)  # [1, 4, h, w]
        # 2. Conditioning: CLIP image embedding (v1) or the domain prompt (v2).
        context = self.context(pixels, domain)  # [1, T, D]
        # 3. One noise draw per member, shared by its depth and normal rows.
        noise = [n.to(device, dtype) for n in initial_noise(rgb_latent.shape, ensemble, generator, seed)]
        scheduler = self._scheduler(timestep_spacing)
        scheduler.set_timesteps(steps, device=device)

        groups = [list(range(ensemble))] if batch_ensemble else [[i] for i in range(ensemble)]
        depths, normals, calls = [], [], 0
        progress = self.progress_bar(total=len(groups) * steps) if show_progress is not False else _NoProgress()
        for members in groups:
            latent = self._denoise(
                rgb_latent, torch.cat([noise[i] for i in members]), context, domain, scheduler, progress
            )  # [2m, 4, h, w]
            calls += steps
            depth, normal = self._decode(latent)
            depths.append(depth)
            normals.append(normal)
        progress.close()
        depths = np.concatenate(depths)  # [N, H8, W8]
        normals = np.concatenate(normals)  # [N, 3, H8, W8]

        # 4. Ensemble (the reference skips it for one member), normalise, resize back.
        uncertainty = None
        if ensemble > 1:
            depth, uncertainty = ensemble_depth(depths)
            normal = ensemble_normals(normals)
        else:
            depth, normal = depths[0], normals[0]
        depth = _min_max(depth)
        normal = np.ascontiguousarray(normal.transpose(1, 2, 0))  # HWC, GeoWizard convention
        prediction = self._finish(pil.size, depth, normal, uncertainty, match_input_res, return_processing_res, calls)
        if return_members:
            prediction = replace(prediction, depth_members=depths, normal_raw_members=normals)
        return prediction

    # ------------------------------------------------------------------ steps
    def _check_inputs(self, domain, steps, ensemble, processing_res, timestep_spacing) -> None:
        check_domain(domain)
        if not (isinstance(steps, int) and steps >= 1 and isinstance(ensemble, int) and ensemble >= 1):
            raise ValueError(f"steps and ensemble must be positive integers, got {steps!r}, {ensemble!r}")
        if processing_res < 0:
            raise ValueError(f"processing_res must be >= 0, got {processing_res}")
        if timestep_spacing not in ("leading", "trailing"):
            raise ValueError(f"timestep_spacing must be 'leading' or 'trailing', got {timestep_spacing!r}")

    def encode(self, pixels: torch.Tensor) -> torch.Tensor:
        """(N, 4, H/8, W/8) latents of (N, 3, H, W) pixels in [-1, 1]: the VAE posterior mean (no sampling)
        times 0.18215. Training encodes its RGB, depth and normal targets with it too."""
        moments = self.vae.quant_conv(self.vae.encoder(pixels))
        mean, _ = moments.chunk(2, dim=1)
        return mean * LATENT_SCALE

    def context(self, pixels: torch.Tensor, domain: str) -> torch.Tensor:
        """The cross-attention context of one image (1, 3, H, W) in [-1, 1] of ``domain``: v1 its CLIP image
        embedding (1, 1, D), v2 the domain prompt's text embedding (1, T, D)."""
        if self.config.version == "v1":
            crop = self.feature_extractor.crop_size
            clip_in = clip_pixels(
                pixels.float(),
                (crop["height"], crop["width"]),
                self.feature_extractor.image_mean,
                self.feature_extractor.image_std,
            )
            embeds = self.image_encoder(clip_in.to(pixels.dtype)).image_embeds  # [1, D], not normalised
            return embeds[:, None, :]
        tokens = self.tokenizer(
            domain_prompt(domain),
            padding="do_not_pad",
            truncation=True,
            max_length=self.text_encoder.config.max_position_embeddings,
            return_tensors="pt",
        )
        return self.text_encoder(tokens.input_ids.to(pixels.device))[0]  # [1, T, 1024]

    def _scheduler(self, spacing: str) -> DDIMScheduler:
        if spacing == self.scheduler.config.timestep_spacing:
            return self.scheduler
        return DDIMScheduler.from_config(self.scheduler.config, timestep_spacing=spacing)

    def _denoise(self, rgb_latent, noise, context, domain, scheduler, progress) -> torch.Tensor:
        """DDIM v-prediction on a [depth × m ; normal × m] batch; returns the final geometry latents."""
        members = noise.shape[0]
        geo = torch.cat([noise, noise])  # [2m, 4, h, w]
        rgb = rgb_latent.expand(2 * members, -1, -1, -1)
        context = context.expand(2 * members, -1, -1)
        labels = class_labels(domain, members, version=self.config.version).to(geo.device, geo.dtype)
        for t in scheduler.timesteps:
            unet_in = torch.cat([rgb, geo], dim=1)  # [2m, 8, h, w], RGB first
            v = self._denoiser(
                unet_in, t.expand(2 * members), encoder_hidden_states=context, class_labels=labels
            ).sample
            geo = scheduler.step(v, t, geo).prev_sample
            progress.update()
        return geo

    def _decode(self, latent: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """[depth × m ; normal × m] latents -> depth (m, H8, W8) in [0, 1], raw normals (m, 3, H8, W8)."""
        members = latent.shape[0] // 2
        images = []
        for row in latent:  # one at a time: the decoder's activations dominate memory at 768 px
            z = self.vae.post_quant_conv(row[None] / LATENT_SCALE)
            images.append(self.vae.decoder(z).float())
        images = torch.cat(images)
        depth = (images[:members].mean(dim=1).clamp(-1, 1) + 1) / 2
        normal = images[members:]
        normal = -normal / (normal.norm(dim=1, keepdim=True) + 1e-5)
        return depth.cpu().numpy(), normal.cpu().numpy()

    def _finish(self, input_size, depth, normal, uncertainty, match_input_res, return_processing_res, calls):
        from recon.core.conventions import convert_normals

        depth_out, normal_out, uncertainty_out = depth, normal, uncertainty
        if match_input_res:
            depth_out = resize_depth(depth, input_size)
            normal_out = resize_nearest(normal, input_size)
            if uncertainty is not None:
                uncertainty_out = resize_depth(uncertainty, input_size)
        depth_out = np.clip(depth_out, 0, 1).astype(np.float32)
        normal_out = np.clip(normal_out, -1, 1).astype(np.float32)
        return Prediction(
            depth=depth_out,
            normal=convert_normals(normal_out, "geowizard", "opencv"),
            normal_raw=normal_out,
            uncertainty=uncertainty_out,
            depth_processing=depth if return_processing_res else None,
            normal_raw_processing=normal if return_processing_res else None,
            unet_evaluations=calls,
        )


def initial_noise(shape, count: int, generator: torch.Generator | None, seed: int) -> list[torch.Tensor]:
    """``count`` float32 draws of standard noise of ``shape`` from ``generator`` (default: a CPU one seeded ``seed``).

    Drawn on the generator's device (the CPU by default, whatever device
    the pipeline runs on), so a seed means the same noise everywhere.
    """
    generator = generator if generator is not None else torch.Generator("cpu").manual_seed(seed)
    return [
        torch.randn(tuple(shape), generator=generator, device=generator.device, dtype=torch.float32)
        for _ in range(count)
    ]


class _NoProgress:
    def update(self, *args) -> None:
        pass

    def close(self) -> None:
        pass


def _one_of(name: str, value, alias: str, alias_value, default):
    """An argument given under its diffusers name or its short alias (not both differently), else the default."""
    if value is not None and alias_value is not None and value != alias_value:
        raise ValueError(f"{name}={value!r} and its alias {alias}={alias_value!r} disagree")
    if value is not None:
        return value
    return alias_value if alias_value is not None else default


def _saved_pipeline(path_or_repo_id) -> dict | None:
    """The model_index.json of a folder written by :meth:`GeoWizardPipeline.save_pretrained`, else None."""
    from recon.errors import InputError
    from recon.io.structured import read_json

    index = Path(path_or_repo_id) / "model_index.json"
    if not index.is_file():
        return None
    try:
        config = read_json(index)
    except InputError as error:
        raise CheckpointError(f"not a readable model_index.json ({error.what})", index) from None
    return config if isinstance(config, dict) and config.get("_class_name") == "GeoWizardPipeline" else None


def _conditioning_parts(root: Path, version: str, dtype: torch.dtype) -> dict:
    """v1: the CLIP image encoder and its processor; v2: the CLIP text encoder and tokenizer (from ``root``)."""
    from transformers import CLIPTextModel, CLIPTokenizer, CLIPVisionModelWithProjection

    if version == "v1":
        return dict(
            image_encoder=_load_part(
                root / "image_encoder", CLIPVisionModelWithProjection.from_pretrained, dtype=dtype, use_safetensors=True
            ),
            feature_extractor=_load_part(root / "feature_extractor", clip_image_processor_class().from_pretrained),
        )
    return dict(
        text_encoder=_load_part(
            root / "text_encoder", CLIPTextModel.from_pretrained, dtype=dtype, use_safetensors=True
        ),
        tokenizer=_load_part(root / "tokenizer", CLIPTokenizer.from_pretrained),
    )


def _denoising_parts(unet_root: Path, unet_folder: str, base_root: Path, dtype: torch.dtype) -> dict:
    """UNet from the GeoWizard checkpoint, VAE and DDIM scheduler from the base (the checkpoint itself in v1).

    Weights load from safetensors only: a pickled ``.bin`` can run code when unpickled.
    """
    return dict(
        unet=_load_part(
            unet_root / unet_folder, UNet2DConditionModel.from_pretrained, torch_dtype=dtype, use_safetensors=True
        ),
        vae=_load_part(base_root / "vae", AutoencoderKL.from_pretrained, torch_dtype=dtype, use_safetensors=True),
        scheduler=_load_part(base_root / "scheduler", DDIMScheduler.from_pretrained),
    )


def _load_part(folder: Path, loader, **options):
    """``loader(folder, **options)``; a damaged piece becomes a :class:`CheckpointError` naming it."""
    try:
        return loader(folder, **options)
    except Exception as error:  # diffusers/transformers/safetensors raise OSError, ValueError, RuntimeError, ...
        message = " ".join(str(error).split())[:300]
        raise CheckpointError(
            f"cannot load the checkpoint's {folder.name} ({type(error).__name__}: {message})", folder
        ) from error


def clip_image_processor_class():
    """transformers' CLIP image processor; the PIL variant where it exists (no torchvision needed).

    Only its ``image_mean``, ``image_std`` and ``crop_size`` are used.
    """
    import transformers

    return getattr(transformers, "CLIPImageProcessorPil", None) or transformers.CLIPImageProcessor


def _min_max(depth: np.ndarray) -> np.ndarray:
    lo, hi = float(depth.min()), float(depth.max())
    return ((depth - lo) / max(hi - lo, 1e-12)).astype(np.float32)
