"""The training loop on one process: data order, accumulation, EMA, checkpoints and exact resume (spec R5, R6).

Every draw is keyed to counters, not to a global generator: sample ``i`` of the run (counting from 0
over all micro-batches) is position ``i mod N`` of a permutation drawn from (seed, epoch), its crop
and flip from (seed, epoch, position), and micro-batch ``k``'s timesteps and noise from (seed, k).
A checkpoint is therefore the weights, the EMA, the optimiser and learning-rate states and two
counters; a resumed run continues with the very sample it would have drawn. Checkpoints are
written atomically (a temporary folder, then a rename) and pruned to the last ``keep``.

The multi-process loop (accelerate) and validation come next (issue 17).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from geowizard.training.config import TrainConfig, save_config
from geowizard.training.data.sample import Sample
from geowizard.training.data.transforms import PHOTOMETRIC, flip, photometric, random_crop
from geowizard.training.export import make_ema
from geowizard.training.objective import noise_scheduler
from geowizard.training.step import (
    encode_batch,
    make_optimizer,
    micro_batch_generator,
    train_micro_batch,
    training_pipeline,
)
from recon.errors import InputError, one_line
from recon.outputs import atomic_folder, make_folder

__all__ = ["Trainer", "config_hash"]

#: Probability of a horizontal flip (the reference's 0.4).
FLIP_PROBABILITY = 0.4
_STEP_FOLDER = re.compile(r"^step-(\d{8})$")


def config_hash(config: TrainConfig) -> str:
    """A digest of the settings that decide the weights (the output folder and the step budget excluded)."""
    values = {k: v for k, v in asdict(config).items() if k not in ("output_dir", "max_train_steps", "num_train_epochs")}
    return hashlib.sha256(json.dumps(values, sort_keys=True, default=list).encode()).hexdigest()[:16]


class Trainer:
    """Train ``config``'s UNet on ``dataset`` (a sequence of :class:`Sample`), into ``config.output_dir``.

    Parameters
    ----------
    config : TrainConfig
    dataset : sequence of Sample
        E.g. a :class:`geowizard.training.data.folder.FolderDataset`.
    far_plane : float, optional
        Depth given to invalid pixels; default: each sample's largest valid depth.
    keep : int
        Checkpoints kept (the newest).
    """

    def __init__(self, config: TrainConfig, dataset: Sequence[Sample], *, far_plane: float | None = None, keep=3):
        if not len(dataset):
            raise ValueError("the dataset is empty")
        self.config, self.dataset, self.far_plane, self.keep = config, dataset, far_plane, keep
        self.run = Path(config.output_dir)
        torch.manual_seed(config.seed)  # the fresh tensors of the UNet
        self.pipe = training_pipeline(config)
        self.unet = self.pipe.unet
        if config.gradient_checkpointing:
            self.unet.enable_gradient_checkpointing()
        self.scheduler = noise_scheduler(config.base)
        self.optimizer = make_optimizer(self.unet, config)
        self.lr_scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda step: min(1.0, (step + 1) / (config.lr_warmup_steps + 1))
        )
        self.ema = make_ema(self.unet, max_decay=config.ema_max_decay) if config.use_ema else None
        self.global_step = 0
        self.losses: list[float] = []

    # ------------------------------------------------------------------ data
    def samples(self, micro_batch: int) -> list[Sample]:
        """The samples of global micro-batch ``micro_batch``, cropped, flipped and recoloured by their own draws."""
        size, count = self.config.train_batch_size, len(self.dataset)
        chosen = []
        for i in range(micro_batch * size, (micro_batch + 1) * size):
            epoch, position = divmod(i, count)
            order = np.random.default_rng([self.config.seed, epoch]).permutation(count)
            rng = np.random.default_rng([self.config.seed, epoch, position])
            sample = random_crop(self.dataset[int(order[position])], *self.config.resolution, rng)
            sample = flip(sample) if rng.random() < FLIP_PROBABILITY else sample
            chosen.append(replace(sample, rgb=photometric(sample.rgb, rng, *PHOTOMETRIC[sample.domain])))
        return chosen

    def _far_plane(self, samples: Sequence[Sample]) -> float:
        if self.far_plane is not None:
            return self.far_plane
        return max(float(s.depth[s.valid].max()) for s in samples if s.valid.any())

    # ------------------------------------------------------------------ steps
    def step(self) -> float:
        """One optimiser step over ``gradient_accumulation_steps`` micro-batches; returns the mean loss."""
        accumulation = self.config.gradient_accumulation_steps
        self.unet.train()
        self.optimizer.zero_grad(set_to_none=True)
        total = 0.0
        for a in range(accumulation):
            k = self.global_step * accumulation + a
            samples = self.samples(k)
            batch = encode_batch(self.pipe, samples, far_plane=self._far_plane(samples))
            generator = micro_batch_generator(self.config.seed, k)
            total += float(train_micro_batch(self.unet, self.scheduler, batch, generator, self.config, accumulation))
        torch.nn.utils.clip_grad_norm_(self.unet.parameters(), self.config.max_grad_norm)
        self.optimizer.step()
        self.lr_scheduler.step()
        if self.ema is not None:
            self.ema.step(self.unet.parameters())
        self.global_step += 1
        self.losses.append(total / accumulation)
        return self.losses[-1]

    def train(self, steps: int, on_step: Callable[["Trainer", float], None] | None = None) -> list[float]:
        """Run until ``steps`` optimiser steps are done in all (a resumed run counts its earlier ones),
        saving every ``checkpointing_steps`` and at the end; returns this call's losses.

        ``on_step(trainer, loss)`` is called after each step (and its checkpoint), e.g. for progress.
        """
        start = len(self.losses)
        while self.global_step < steps:
            loss = self.step()
            if self.global_step % self.config.checkpointing_steps == 0 or self.global_step == steps:
                self.save()
            if on_step is not None:
                on_step(self, loss)
        return self.losses[start:]

    # ------------------------------------------------------------------ checkpoints
    @property
    def checkpoints(self) -> Path:
        return self.run / "checkpoints"

    def save(self) -> Path:
        """``checkpoints/step-NNNNNNNN/``: ``unet/``, ``unet_ema/``, ``optimizer.pt``, ``lr_scheduler.pt``,
        ``trainer_state.json``; complete or absent. Older ones beyond ``keep`` are removed."""
        target = self.checkpoints / f"step-{self.global_step:08d}"
        self._record_config()
        with atomic_folder(target, replace=True) as staging:
            self.unet.save_pretrained(staging / "unet")
            if self.ema is not None:
                self.ema.save_pretrained(staging / "unet_ema")
            torch.save(self.optimizer.state_dict(), staging / "optimizer.pt")
            torch.save(self.lr_scheduler.state_dict(), staging / "lr_scheduler.pt")
            state = {
                "global_step": self.global_step,
                "micro_batches": self.global_step * self.config.gradient_accumulation_steps,
                "train_batch_size": self.config.train_batch_size,
                "gradient_accumulation_steps": self.config.gradient_accumulation_steps,
                "seed": self.config.seed,
                "config_hash": config_hash(self.config),
                "losses": self.losses,
            }
            (staging / "trainer_state.json").write_text(json.dumps(state, indent=2))
        for old in complete_checkpoints(self.checkpoints)[: -self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        return target

    def _record_config(self) -> None:
        """``config.yaml`` of the run, written once and never rewritten: it may be the user's own run file
        (resuming with it), and a folder holding another run's settings is refused."""
        from geowizard.training.config import load_config

        path = make_folder(self.run) / "config.yaml"
        if not path.exists():
            save_config(self.config, path)
        elif load_config(path) != self.config:
            raise InputError("this run folder holds the config.yaml of other settings: choose another output_dir", path)

    def resume(self, checkpoint: "str | os.PathLike[str]" = "latest") -> Path:
        """Load a checkpoint of this run (``"latest"``: the newest complete one) and continue from it exactly."""
        from diffusers import UNet2DConditionModel

        path = self._checkpoint(checkpoint)
        state_path = path / "trainer_state.json"
        try:
            state = json.loads(state_path.read_text())
        except (OSError, ValueError) as error:
            raise InputError(f"not a complete checkpoint ({one_line(error)})", path) from None
        if state.get("config_hash") != config_hash(self.config):
            raise InputError("this checkpoint was made with other settings (its config hash differs)", state_path)
        saved = UNet2DConditionModel.from_pretrained(path / "unet")
        self.unet.load_state_dict(saved.state_dict())
        if self.ema is not None:
            from diffusers.training_utils import EMAModel

            ema = EMAModel.from_pretrained(path / "unet_ema", model_cls=UNet2DConditionModel)
            self.ema.load_state_dict(ema.state_dict())
        self.optimizer.load_state_dict(torch.load(path / "optimizer.pt", weights_only=True))
        self.lr_scheduler.load_state_dict(torch.load(path / "lr_scheduler.pt", weights_only=True))
        self.global_step, self.losses = state["global_step"], list(state["losses"])
        return path

    def _checkpoint(self, checkpoint) -> Path:
        if checkpoint != "latest":
            return Path(checkpoint)
        found = complete_checkpoints(self.checkpoints)
        if not found:
            raise InputError("no complete checkpoint to resume from", self.checkpoints)
        return found[-1]


def complete_checkpoints(folder: Path) -> list[Path]:
    """The complete checkpoints in ``folder``, oldest first (a half-written one has another name)."""
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if _STEP_FOLDER.match(p.name) and (p / "trainer_state.json").is_file())
