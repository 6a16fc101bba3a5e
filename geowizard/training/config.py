"""The settings of a training run, as one frozen dataclass with YAML in and out, and the two presets.

``reference`` is what the reference trainer runs (spec §4–§5: AdamW 3e-5 with weight decay 0.01 on
every parameter and 10× the rate on the class embedding, a constant rate, clipping at norm 1, EMA,
4 × 8 GPUs × 8 accumulation = 256 samples per step, 100 epochs); ``paper`` is the paper's account of
it (Adam at 1e-5, no weight decay, 20,000 steps), everything else equal.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

__all__ = ["PRESETS", "TrainConfig", "load_config", "save_config"]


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
    optimizer: Literal["adamw", "adam"] = "adamw"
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
    validation_num_inference_steps: int = 10
    """DDIM steps of the validation predictions (ensemble 1, a fixed seed, the training resolution)."""
    report_to: Literal["tensorboard", "wandb", "none"] = "tensorboard"
    """Where losses, validation metrics and image grids are logged (``<output_dir>/logs`` for TensorBoard)."""
    lora_rank: int | None = None
    """Parameter-efficient fine-tuning: rank of the LoRA adapters on the UNet's attention projections (peft);
    the input convolution and the class embedding stay fully trainable. None: every weight is trained."""

    def __post_init__(self) -> None:
        choices = {
            "version": ("v1", "v2"),
            "init": ("sd2", "geowizard"),
            "optimizer": ("adamw", "adam"),
            "mixed_precision": ("no", "bf16", "fp16"),
            "invalid_policy": ("fill", "mask"),
            "report_to": ("tensorboard", "wandb", "none"),
            "dataset_mixture": ("concat", "weighted"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        if self.init == "geowizard" and not self.checkpoint:
            raise ValueError("init='geowizard' fine-tunes a released checkpoint: give checkpoint")
        positive = (
            "train_batch_size",
            "gradient_accumulation_steps",
            "num_train_epochs",
            "checkpointing_steps",
            "validation_steps",
            "validation_num_inference_steps",
        )
        for name in positive:
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if not (isinstance(self.dataloader_num_workers, int) and self.dataloader_num_workers >= 0):
            raise ValueError(f"dataloader_num_workers must be 0 or more, got {self.dataloader_num_workers!r}")
        if self.lora_rank is not None and not (isinstance(self.lora_rank, int) and self.lora_rank >= 1):
            raise ValueError(f"lora_rank must be a positive integer or null, got {self.lora_rank!r}")
        if self.lora_rank is not None and self.init != "geowizard":
            # From SD2, v1's cross-attention keys and values are random: frozen under adapters, they stay so.
            raise ValueError("lora_rank fine-tunes a released checkpoint: set init: geowizard and its checkpoint")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")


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
    import yaml

    from recon.errors import InputError, one_line

    path = Path(path)
    try:
        values = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as error:
        raise InputError(f"cannot read the run file ({one_line(error)})", path) from None
    if not isinstance(values, dict):
        raise InputError("a run file is a mapping of settings", path)
    preset = values.pop("preset", "reference")
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}; use one of {', '.join(PRESETS)}", path)
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - names)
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

    from recon.io import write_bytes_atomic

    values = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}
    write_bytes_atomic(path, yaml.safe_dump(values, sort_keys=False).encode())
    return Path(path)
