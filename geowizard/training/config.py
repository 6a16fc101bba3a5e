"""The settings of a training run, as one frozen dataclass with YAML in and out, and the two presets.

``reference`` is what the reference trainer runs (spec §4–§5: AdamW 3e-5 with weight decay 0.01 on
every parameter and 10× the rate on the class embedding, a constant rate, clipping at norm 1, EMA,
4 × 8 GPUs × 8 accumulation = 256 samples per step, 100 epochs); ``paper`` is the paper's account of
it (Adam at 1e-5, no weight decay, 20,000 steps), everything else equal.
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from recon.errors import shown

__all__ = ["PRESETS", "RELEASED_UNET", "TrainConfig", "load_config", "model_sources", "save_config"]

#: The UNet folder of each version in a released checkpoint.
RELEASED_UNET = {"v1": "unet", "v2": "unet_v2"}


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of a run; :func:`save_config` writes the resolved copy a run keeps beside its checkpoints."""

    version: Literal["v1", "v2"] = "v1"
    """GeoWizard v1 (CLIP image context, 10-value class label) or v2 (text context, 4-value label)."""
    init: Literal["sd2", "geowizard"] = "sd2"
    """Start from Stable Diffusion 2 (training from scratch) or a released GeoWizard UNet (fine-tuning)."""
    base: str = "stabilityai/stable-diffusion-2"
    """The Stable Diffusion 2 folder or Hub id (its UNet for ``init="sd2"``; its VAE, scheduler and, for v2,
    text encoder always)."""
    checkpoint: str | None = None
    """``init="geowizard"``: the released checkpoint folder or Hub id to fine-tune."""
    image_encoder: str = "lambdalabs/sd-image-variations-diffusers"
    """v1: where the CLIP image encoder and its preprocessing come from (the reference's hard-coded id)."""
    image_embed_dim: int = 768
    """v1: width of the CLIP image embedding, the UNet's cross-attention width."""
    optimizer: Literal["adamw", "adam", "sgd"] = "adamw"
    """``sgd`` is plain gradient descent (no momentum): its step is linear in the gradient, so two runs whose
    gradients differ in the last bits (another reduction order) stay as close; Adam divides by the gradient's
    running size and turns such bits of a tiny gradient into steps of the full learning rate."""
    learning_rate: float = 3e-5
    weight_decay: float = 0.01
    """Applied to every parameter, norms and biases included, as the reference does."""
    class_embedding_lr_mult: float = 10.0
    """The class embedding's learning rate is this many times ``learning_rate``."""
    lr_warmup_steps: int = 0
    max_grad_norm: float = 1.0
    train_batch_size: int = 4
    """Samples per process and micro-batch."""
    gradient_accumulation_steps: int = 8
    max_train_steps: int | None = None
    """Optimiser steps; None: ``num_train_epochs`` epochs."""
    num_train_epochs: int = 100
    use_ema: bool = True
    ema_max_decay: float = 0.9999
    gradient_checkpointing: bool = True
    mixed_precision: Literal["no", "bf16", "fp16"] = "no"
    seed: int = 1234
    resolution: tuple[int, int] = (576, 768)
    """(height, width) of the training crops."""
    noise_levels: int = 10
    noise_discount: float = 0.9
    noise_ratio_range: tuple[float, float] = (1.5, 3.0)
    invalid_policy: Literal["fill", "mask"] = "fill"
    """"fill": the reference (invalid pixels become the far plane, facing the camera, and are trained on);
    "mask": for real or sparse data (depth percentiles over valid pixels, loss on fully valid latent cells)."""
    dataloader_num_workers: int = 0
    """Processes that read and augment the next micro-batches while the UNet runs (0: the main process)."""
    checkpointing_steps: int = 1000
    output_dir: str = "geowizard-run"
    datasets: tuple[str | dict, ...] = field(default_factory=tuple)
    """Dataset folders (the generic folder layout) or adapter mappings (:mod:`geowizard.training.data.mixture`)."""
    dataset_mixture: Literal["concat", "weighted"] = "concat"
    """"concat": the reference (shares follow the sizes); "weighted": each dataset's share follows its weight."""
    validation_datasets: tuple[str | dict, ...] = field(default_factory=tuple)
    """Held-out datasets (as ``datasets``), scored every ``validation_steps`` with the EMA weights."""
    validation_steps: int = 1000
    keep_best: bool = False
    """Keep the checkpoint of the lowest mean validation AbsRel in ``checkpoints/best/`` (export it like any other)."""
    validation_num_inference_steps: int = 10
    """DDIM steps of the validation predictions (ensemble 1, a fixed seed, the training resolution)."""
    report_to: Literal["tensorboard", "wandb", "none"] = "tensorboard"
    """Where losses, validation metrics and image grids are logged (``<output_dir>/logs`` for TensorBoard)."""
    lora_rank: int | None = None
    """Parameter-efficient fine-tuning: rank of the LoRA adapters on the UNet's attention projections (peft);
    the input convolution and the class embedding stay fully trainable. None: every weight is trained."""

    def __post_init__(self) -> None:
        for name, hint in _field_types().items():  # every setting has its annotated type (Literal choices too)
            if not _conforms(getattr(self, name), hint):
                raise ValueError(f"{name} must be {_describe(hint)}, got {shown(getattr(self, name))}")
        if self.init == "geowizard" and not self.checkpoint:
            raise ValueError("init='geowizard' fine-tunes a released checkpoint: give checkpoint")
        at_least = dict.fromkeys(_POSITIVE_INTEGERS, 1) | {"dataloader_num_workers": 0, "lr_warmup_steps": 0}
        for name, low in at_least.items():
            value = getattr(self, name)
            if value is not None and value < low:
                raise ValueError(f"{name} must be {'positive' if low else '0 or more'}, got {value!r}")
            high = _AT_MOST.get(name, MAX_COUNT)
            if value is not None and value > high:
                raise ValueError(f"{name} must be at most {high:,}, got {shown(value)}")
        if self.lora_rank is not None and self.init != "geowizard":
            # From SD2, v1's cross-attention keys and values are random: frozen under adapters, they stay so.
            raise ValueError("lora_rank fine-tunes a released checkpoint: set init: geowizard and its checkpoint")
        for name in ("learning_rate", "max_grad_norm", "class_embedding_lr_mult"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not (self.weight_decay >= 0 and 0 < self.ema_max_decay < 1 and 0 < self.noise_discount <= 1):
            raise ValueError("weight_decay must be >= 0, ema_max_decay in (0, 1) and noise_discount in (0, 1]")
        if any(side < 8 or side % 8 or side > MAX_SIDE for side in self.resolution):
            raise ValueError(
                f"resolution must be (height, width) in multiples of 8 (the latent grid) up to {MAX_SIDE}, "
                f"got {shown(self.resolution)}"
            )
        low, high = self.noise_ratio_range
        if not 1 < low < high:
            raise ValueError(f"noise_ratio_range must be (low, high) with 1 < low < high, got {self.noise_ratio_range}")


#: The largest count any integer setting may hold (steps, epochs, seeds aside): a typo such as 10^20 would
#: otherwise run for ever or allocate without bound.
MAX_COUNT = 10**9
#: Tighter physical bounds: what fits a machine's memory at all.
_AT_MOST = {
    "train_batch_size": 4096,
    "gradient_accumulation_steps": 65_536,
    "validation_num_inference_steps": 1000,
    "image_embed_dim": 8192,
    "noise_levels": 1000,
    "lora_rank": 4096,
    "dataloader_num_workers": 1024,
}
#: The longest side of a training crop, pixels.
MAX_SIDE = 8192

#: Integer settings that must be at least 1 (when set).
_POSITIVE_INTEGERS = (
    "train_batch_size",
    "gradient_accumulation_steps",
    "num_train_epochs",
    "max_train_steps",
    "checkpointing_steps",
    "validation_steps",
    "validation_num_inference_steps",
    "image_embed_dim",
    "noise_levels",
    "lora_rank",
)


def _field_types() -> dict:
    return typing.get_type_hints(TrainConfig)


def _conforms(value, hint) -> bool:
    """Whether ``value`` is of the annotated type ``hint`` (the few forms TrainConfig uses)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Literal:
        return value in args
    if origin in (typing.Union, types.UnionType):
        return any(_conforms(value, a) for a in args)
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_conforms(v, args[0]) for v in value)
        return len(value) == len(args) and all(_conforms(v, a) for v, a in zip(value, args))
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def _describe(hint) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Literal:
        return "one of " + ", ".join(map(str, args))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list (each {_describe(args[0])})"
        return f"a list of {len(args)} ({', '.join(_describe(a) for a in args)})"
    return {type(None): "null", int: "an integer", float: "a finite number", str: "a string", bool: "true or false",
            dict: "a mapping"}.get(hint, getattr(hint, "__name__", str(hint)))  # fmt: skip


#: Named starting points; a YAML file names one with ``preset:`` and overrides what it changes.
PRESETS = {
    "reference": TrainConfig(),
    "paper": TrainConfig(optimizer="adam", learning_rate=1e-5, weight_decay=0.0, max_train_steps=20_000),
}

#: Fields whose YAML lists are tuples in the dataclass.
_TUPLES = {"resolution", "noise_ratio_range", "datasets", "validation_datasets"}
#: Local folders: a relative path in a run file is read from the run file's folder (not the working directory).
_LOCAL_PATHS = {"output_dir", "datasets", "validation_datasets"}
#: A folder or a Hub id: a relative path is read from the run file's folder when it exists there.
_FOLDER_OR_HUB = {"base", "checkpoint", "image_encoder"}


def load_config(path: "str | os.PathLike[str]") -> TrainConfig:
    """Read a YAML run file: ``preset:`` (default ``reference``) plus any fields to change.

    Unknown keys are refused with the file named (a misspelt setting must not be ignored). Relative
    paths are read from the run file's folder, so a run resumes from any working directory: always for
    ``output_dir`` and the datasets; for ``base``, ``checkpoint`` and ``image_encoder`` when the path exists
    there (otherwise they are Hub ids).
    """
    from recon.errors import InputError
    from recon.io.structured import read_yaml

    path = Path(path)
    try:
        values = read_yaml(path) or {}
    except InputError as error:
        raise InputError(f"cannot read the run file ({error.what})", path) from None
    if not isinstance(values, dict):
        raise InputError("a run file is a mapping of settings", path)
    preset = values.pop("preset", "reference")
    if not isinstance(preset, str) or preset not in PRESETS:
        raise InputError(f"unknown preset {shown(preset)}; use one of {', '.join(PRESETS)}", path)
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(shown(key) for key in set(values) - names)
    if unknown:
        raise InputError(f"unknown settings {', '.join(unknown)}", path)
    values = {k: tuple(v) if k in _TUPLES and isinstance(v, list) else v for k, v in values.items()}
    values = {k: _resolved(k, v, path.parent) for k, v in values.items()}
    try:
        config = dataclasses.replace(PRESETS[preset], **values)
    except (TypeError, ValueError) as error:
        raise InputError(str(error), path) from None
    # The default output_dir too: beside the run file.
    return dataclasses.replace(config, **{k: _resolved(k, getattr(config, k), path.parent) for k in _LOCAL_PATHS})


def _resolved(name: str, value, folder: Path):
    """``value`` of setting ``name`` with its relative paths read from ``folder`` (see :func:`load_config`)."""
    if name in _LOCAL_PATHS:
        if isinstance(value, tuple):
            return tuple(_resolved(name, v, folder) for v in value)
        if isinstance(value, dict):  # an adapter's entry: its path-valued keys
            from geowizard.training.data.mixture import PATH_KEYS

            return {k: _resolved(name, v, folder) if k in PATH_KEYS else v for k, v in value.items()}
        if isinstance(value, str):
            local = Path(value).expanduser()
            return str(local if local.is_absolute() else (folder / local).resolve())
    if name in _FOLDER_OR_HUB and isinstance(value, str):
        local = Path(value).expanduser()
        beside = local if local.is_absolute() else folder / local
        if beside.exists():
            return str(beside.resolve())
    return value


def save_config(config: TrainConfig, path: "str | os.PathLike[str]") -> Path:
    """Write every field of ``config`` (resolved: no preset, so the file alone reproduces the run), atomically."""
    import yaml

    from recon.io.atomic import write_bytes_atomic

    values = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}
    write_bytes_atomic(path, yaml.safe_dump(values, sort_keys=False).encode())
    return Path(path)


def model_sources(config: TrainConfig) -> dict:
    """The local folders a run loads from (``base``, ``unet``, v1's ``image_encoder``): local paths as they
    are, Hub ids through the cache or a download, each checked for the sub-folders used before anything
    loads. Raises :class:`geowizard.loading.CheckpointNotFoundError` saying how to fetch a missing one."""
    from geowizard.loading import resolve_checkpoint

    use = "name that folder in the run file"
    base_parts = ["vae", "scheduler"] + (["unet"] if config.init == "sd2" else [])
    base_parts += ["text_encoder", "tokenizer"] if config.version == "v2" else []
    sources = {"base": resolve_checkpoint(config.base, base_parts, what="Stable Diffusion 2 base", use=use)}
    sources["unet"] = sources["base"]
    if config.init == "geowizard":
        unet_folder = [RELEASED_UNET[config.version]]
        sources["unet"] = resolve_checkpoint(config.checkpoint, unet_folder, what="GeoWizard checkpoint", use=use)
    if config.version == "v1":
        parts = ["image_encoder", "feature_extractor"]
        sources["image_encoder"] = resolve_checkpoint(config.image_encoder, parts, what="image encoder", use=use)
    return sources
