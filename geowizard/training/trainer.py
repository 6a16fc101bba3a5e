"""The training loop, on one process or many (accelerate): accumulation, EMA, validation, checkpoints
and exact resume (spec R4–R7).

Every draw is keyed to counters, not to a global generator (:mod:`geowizard.training.data.order`):
micro-batch ``k`` holds the samples ``k·B …`` of per-epoch permutations, augmented by their own
generators, and its timesteps and noise come from (seed, k). Process ``r`` of ``W`` runs micro-batch
``(s·A + a)·W + r`` at step ``s``, so one process accumulating A = 2 trains exactly as two with A = 1, and a
checkpoint is the weights, the EMA, the optimiser and learning-rate states and a step counter: a resumed
run continues with the very sample it would have drawn. Launch several processes with ``accelerate
launch`` or ``torchrun``; the gradients are averaged across them by accelerate (DDP). The main process
alone keeps the EMA, validates, logs and writes checkpoints (atomically: a temporary folder, then a
rename), pruned to the last ``keep``.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import os
import pickle
import shutil
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from geowizard.training.checkpoint import (
    complete_checkpoints,
    latest_checkpoint,
    load_weights,
    read_trainer_state,
    save_weights,
)
from geowizard.training.config import TrainConfig, save_config
from geowizard.training.data.order import MicroBatches, micro_batch_index
from geowizard.training.data.sample import Sample
from geowizard.training.export import make_ema, trained_parameters
from geowizard.training.objective import noise_scheduler
from geowizard.training.step import (
    encode_batch,
    make_optimizer,
    micro_batch_generator,
    train_micro_batch,
    training_pipeline,
)
from recon.batch.state import RunLock
from recon.errors import InputError, one_line
from recon.io.outputs import atomic_folder, make_folder

__all__ = ["Trainer", "config_hash", "make_accelerator", "settings_differences", "weight_settings"]

#: Settings that do not change the weights a step makes: a run may resume with other values.
_NOT_HASHED = {
    "output_dir",
    "max_train_steps",
    "num_train_epochs",
    "gradient_accumulation_steps",  # with the world size, as long as the global batch is kept (checked on resume)
    "dataloader_num_workers",
    "checkpointing_steps",
    "validation_datasets",
    "validation_steps",
    "validation_num_inference_steps",
    "keep_best",
    "report_to",
}


def weight_settings(config: TrainConfig) -> dict:
    """The settings that decide the weights (where and how long to train, and how to log, left out), as JSON values."""
    return json.loads(json.dumps({k: v for k, v in asdict(config).items() if k not in _NOT_HASHED}, default=list))


def config_hash(config: TrainConfig) -> str:
    """A digest of :func:`weight_settings`, recorded in checkpoints and exports."""
    return hashlib.sha256(json.dumps(weight_settings(config), sort_keys=True).encode()).hexdigest()[:16]


def settings_differences(recorded: dict, config: TrainConfig) -> list[str]:
    """``"name: <recorded> there, <config's> here"`` for each weight setting that differs. A setting the record
    lacks (added by a later version of the toolkit) differs only when ``config`` does not hold its default."""
    ours, defaults = weight_settings(config), weight_settings(TrainConfig())
    return [
        f"{name}: {recorded.get(name, defaults[name])!r} there, {value!r} here"
        for name, value in ours.items()
        if recorded.get(name, defaults[name]) != value
    ]


def make_accelerator(config: TrainConfig):
    """The :class:`accelerate.Accelerator` of a run: its precision and trackers; the processes are those of the
    launcher (``accelerate launch``, ``torchrun``), on the CPU (gloo) where there is no GPU.

    Accumulation is not handed to accelerate: the trainer draws each micro-batch by its global index."""
    from accelerate import Accelerator
    from accelerate.utils import ProjectConfiguration

    trackers = None if config.report_to == "none" else config.report_to
    if trackers is not None and importlib.util.find_spec(trackers) is None:  # accelerate would only warn
        raise ValueError(f"report_to: {trackers} needs the {trackers} package (pip install {trackers}), or use none")
    project = ProjectConfiguration(project_dir=config.output_dir, logging_dir=str(Path(config.output_dir) / "logs"))
    return Accelerator(
        mixed_precision=config.mixed_precision,
        cpu=not torch.cuda.is_available(),
        log_with=trackers,
        project_config=project,
    )


class Trainer:
    """Train ``config``'s UNet on ``dataset`` (a sequence of :class:`Sample`), into ``config.output_dir``.

    Parameters
    ----------
    config : TrainConfig
    dataset : sequence of Sample
        E.g. a :class:`geowizard.training.data.folder.FolderDataset`.
    keep : int
        Checkpoints kept (the newest).
    validation : sequence of Sample, optional
        Held-out samples, scored every ``config.validation_steps`` (:mod:`geowizard.training.validate`).
    accelerator : accelerate.Accelerator, optional
        Default: :func:`make_accelerator`.
    """

    def __init__(
        self,
        config: TrainConfig,
        dataset: Sequence[Sample],
        *,
        keep: int = 3,
        validation: Sequence[Sample] = (),
        accelerator=None,
    ):
        self.config, self.keep, self.validation = config, keep, list(validation)
        self.draws = MicroBatches(
            dataset, seed=config.seed, batch_size=config.train_batch_size, resolution=config.resolution
        )
        self.run = Path(config.output_dir)
        self.accelerator = accelerator or make_accelerator(config)
        torch.manual_seed(config.seed)  # the fresh tensors of the UNet, the same on every process
        self.pipe = training_pipeline(config).to(self.accelerator.device)
        self.unet = self.pipe.unet
        if config.gradient_checkpointing:
            self.unet.enable_gradient_checkpointing()
        self.scheduler = noise_scheduler(self.pipe.scheduler.config)  # the base as resolved for the pipeline
        optimizer = make_optimizer(self.unet, config)
        # The learning-rate schedule is stepped here once per optimiser step, not by accelerate (which would
        # step it once per process).
        self.lr_scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: min(1.0, (step + 1) / (config.lr_warmup_steps + 1))
        )
        self.model, self.optimizer = self.accelerator.prepare(self.unet, optimizer)
        main = self.accelerator.is_main_process
        self.ema = make_ema(self.unet, max_decay=config.ema_max_decay) if config.use_ema and main else None
        self.global_step = 0
        self.losses: list[float] = []
        self.best_score: float | None = None  # the lowest mean validation AbsRel so far (keep_best)
        self.validation_scores: list = []  # the latest validation's, per domain (main process)

    def __repr__(self) -> str:
        world = self.accelerator.num_processes
        return f"Trainer({str(self.run)!r}, step {self.global_step}, {world} process{'es' * (world > 1)})"

    # ------------------------------------------------------------------ data
    def samples(self, micro_batch: int) -> list[Sample]:
        """The samples of global micro-batch ``micro_batch``, cropped, flipped and recoloured by their own draws."""
        return self.draws[micro_batch]

    def _micro_batches(self, step: int) -> list[int]:
        """The global indices of this process's micro-batches at optimiser step ``step``."""
        state, accumulation = self.accelerator.state, self.config.gradient_accumulation_steps
        return [
            micro_batch_index(step, accumulation, state.num_processes, state.process_index, a)
            for a in range(accumulation)
        ]

    # ------------------------------------------------------------------ steps
    def step(self, micro_batches: Sequence[list[Sample]] | None = None) -> float:
        """One optimiser step over ``gradient_accumulation_steps`` micro-batches (default: drawn now);
        returns the loss averaged over them and over the processes."""
        indices = self._micro_batches(self.global_step)
        if micro_batches is None:
            micro_batches = [self.draws[k] for k in indices]
        accumulation = len(indices)
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        total = torch.zeros((), device=self.accelerator.device)
        for a, (k, samples) in enumerate(zip(indices, micro_batches)):
            batch = encode_batch(self.pipe, samples, invalid_policy=self.config.invalid_policy)
            generator = micro_batch_generator(self.config.seed, k)
            # Gradients are averaged across processes once, after the last micro-batch.
            synced = a == accumulation - 1
            with contextlib.nullcontext() if synced else self.accelerator.no_sync(self.model):
                total += train_micro_batch(
                    self.model, self.scheduler, batch, generator, self.config, accumulation, self.accelerator.backward
                )
        self.accelerator.clip_grad_norm_(self.model.parameters(), self.config.max_grad_norm)
        self.optimizer.step()
        self.lr_scheduler.step()
        if self.ema is not None:
            self.ema.step(trained_parameters(self.unet))
        self.global_step += 1
        self.losses.append(float(self.accelerator.reduce(total / accumulation, reduction="mean")))
        return self.losses[-1]

    def train(self, steps: int, on_step: Callable[["Trainer", float], None] | None = None) -> list[float]:
        """Run until ``steps`` optimiser steps are done in all (a resumed run counts its earlier ones),
        validating every ``validation_steps`` and saving every ``checkpointing_steps`` and at the end;
        returns this call's losses.

        ``on_step(trainer, loss)`` is called after each step (and its checkpoint), e.g. for progress.
        """
        before = set(self.run.iterdir()) if self.run.is_dir() else None
        try:
            return self._train(steps, on_step)
        except BaseException:
            # A run that failed before its first checkpoint (a check of its data, an interrupt) leaves nothing,
            # so that the corrected run starts as this one would have: no config.yaml of other settings.
            if self.accelerator.is_main_process and not complete_checkpoints(self.checkpoints):
                _remove_new(self.run, before)
            raise

    def _train(self, steps: int, on_step) -> list[float]:
        with contextlib.ExitStack() as owned:
            if self.accelerator.is_main_process:
                owned.enter_context(RunLock(self.run / ".train"))  # one run per output folder
                self._record_config()
                self._sweep_staging()
                if self.config.report_to != "none":
                    self.accelerator.init_trackers("geowizard", config=_flat(self.config))
            accumulation = self.config.gradient_accumulation_steps
            indices = [k for s in range(self.global_step, steps) for k in self._micro_batches(s)]
            loader = self.draws.loader(indices, self.config.dataloader_num_workers)
            start = len(self.losses)
            while self.global_step < steps:
                loss = self.step([next(loader) for _ in range(accumulation)])
                self.log({"train/loss": loss, "train/lr": self.lr_scheduler.get_last_lr()[0]})
                if self.validation and self.global_step % self.config.validation_steps == 0:
                    self.run_validation()
                if self.global_step % self.config.checkpointing_steps == 0 or self.global_step == steps:
                    self.save()
                if on_step is not None:
                    on_step(self, loss)
            self.accelerator.end_training()
        return self.losses[start:]

    # ------------------------------------------------------------------ validation and logs
    def log(self, values: dict[str, float]) -> None:
        """Log ``values`` at the current step to the run's trackers (main process; nothing with ``report_to: none``)."""
        if self.config.report_to != "none":
            self.accelerator.log(values, step=self.global_step)

    def run_validation(self) -> list:
        """Score the validation samples with the EMA weights (main process); log the scores and an image grid
        and append them to ``validation.jsonl``. Every process waits for it."""
        from geowizard.training.validate import image_grid, validate

        scores = []
        if self.accelerator.is_main_process:
            with self._ema_weights():
                self.unet.eval()
                scores, predictions = validate(
                    self.pipe,
                    self.validation,
                    num_inference_steps=self.config.validation_num_inference_steps,
                    processing_resolution=max(self.config.resolution),
                    seed=self.config.seed,
                )
            for domain in scores:
                self.log(domain.as_log())
            self._log_image("val/grid", image_grid(self.validation, predictions))
            record = {"step": self.global_step, "scores": [asdict(domain) for domain in scores]}
            with open(make_folder(self.run) / "validation.jsonl", "a") as log:
                log.write(json.dumps(record) + "\n")
            self.validation_scores = scores
            score = float(np.mean([domain.abs_rel for domain in scores]))
            if self.config.keep_best and (self.best_score is None or score < self.best_score):
                self.best_score = score
                self._write_checkpoint(self.checkpoints / "best")
        self.accelerator.wait_for_everyone()
        return scores

    @contextlib.contextmanager
    def _ema_weights(self):
        """The UNet holds the EMA weights inside the block, its own again after it."""
        if self.ema is None:
            yield
            return
        self.ema.store(trained_parameters(self.unet))
        self.ema.copy_to(trained_parameters(self.unet))
        try:
            yield
        finally:
            self.ema.restore(trained_parameters(self.unet))

    def _log_image(self, name: str, grid: np.ndarray) -> None:
        for tracker in self.accelerator.trackers:
            if tracker.name == "tensorboard":
                tracker.log_images({name: grid[None]}, step=self.global_step, dataformats="NHWC")
            else:
                tracker.log_images({name: [grid]}, step=self.global_step)

    # ------------------------------------------------------------------ checkpoints
    @property
    def checkpoints(self) -> Path:
        return self.run / "checkpoints"

    def save(self) -> Path:
        """``checkpoints/step-NNNNNNNN/``: ``unet/``, ``unet_ema/``, ``optimizer.pt``, ``lr_scheduler.pt``,
        ``trainer_state.json``; complete or absent, written by the main process while the others wait.
        Older ones beyond ``keep`` are removed (``checkpoints/best/`` is not one of them)."""
        target = self.checkpoints / f"step-{self.global_step:08d}"
        if self.accelerator.is_main_process:
            self._write_checkpoint(target)
            for old in complete_checkpoints(self.checkpoints)[: -self.keep]:
                shutil.rmtree(old, ignore_errors=True)
        self.accelerator.wait_for_everyone()
        return target

    def _write_checkpoint(self, target: Path) -> None:
        with atomic_folder(target, replace=True) as staging:
            save_weights(self.unet, self.ema, staging)
            torch.save(self.optimizer.state_dict(), staging / "optimizer.pt")
            torch.save(self.lr_scheduler.state_dict(), staging / "lr_scheduler.pt")
            (staging / "trainer_state.json").write_text(json.dumps(self._state(), indent=2))

    def _sweep_staging(self) -> None:
        """Remove the half-written checkpoints a killed run left (this run owns the folder: it holds the lock)."""
        if self.checkpoints.is_dir():
            for staging in self.checkpoints.glob(".step-*.tmp"):
                shutil.rmtree(staging, ignore_errors=True)

    def _state(self) -> dict:
        world = self.accelerator.num_processes
        return {
            "global_step": self.global_step,
            "micro_batches": self.global_step * self.config.gradient_accumulation_steps * world,
            "world_size": world,
            "train_batch_size": self.config.train_batch_size,
            "gradient_accumulation_steps": self.config.gradient_accumulation_steps,
            "global_batch": self.global_batch,
            "seed": self.config.seed,
            "config_hash": config_hash(self.config),
            "settings": weight_settings(self.config),
            "best_score": self.best_score,
            "losses": self.losses,
        }

    @property
    def global_batch(self) -> int:
        """Samples per optimiser step over every process."""
        config = self.config
        return config.train_batch_size * config.gradient_accumulation_steps * self.accelerator.num_processes

    def _record_config(self) -> None:
        """``config.yaml`` of the run, written once and never rewritten: it may be the user's own run file
        (resuming with it). A folder holding the settings of another run is refused; settings that do not
        change the weights (the step budget, logging, validation, accumulation) may differ."""
        from geowizard.training.config import load_config

        path = make_folder(self.run) / "config.yaml"
        if not path.exists():
            save_config(self.config, path)
        else:  # more steps or other logging: the same run
            differences = settings_differences(weight_settings(load_config(path)), self.config)
            if differences:
                raise InputError(
                    f"this run folder holds the config.yaml of other settings ({'; '.join(differences[:3])}): "
                    "choose another output_dir",
                    path,
                )

    def resume(self, checkpoint: "str | os.PathLike[str]" = "latest") -> Path:
        """Load a checkpoint of this run (``"latest"``: the newest complete one) and continue from it exactly."""
        path = self._checkpoint(checkpoint)
        state_path = path / "trainer_state.json"
        state = read_trainer_state(path)
        recorded = state.get("settings")
        differences = settings_differences(recorded, self.config) if isinstance(recorded, dict) else []
        if differences or (recorded is None and state.get("config_hash") != config_hash(self.config)):
            shown = "; ".join(differences[:3]) or "its config hash differs"
            raise InputError(f"this checkpoint was made with other settings ({shown})", state_path)
        if state.get("global_batch", self.global_batch) != self.global_batch:
            warnings.warn(
                f"{state_path}: the run was trained with {state['global_batch']} samples per step, it goes on with "
                f"{self.global_batch}: the data order changes from here",
                stacklevel=2,
            )
        try:
            load_weights(self.unet, self.ema, path)
            self.optimizer.load_state_dict(torch.load(path / "optimizer.pt", weights_only=True, map_location="cpu"))
            self.lr_scheduler.load_state_dict(torch.load(path / "lr_scheduler.pt", weights_only=True))
        except InputError:
            raise
        except (OSError, ValueError, RuntimeError, KeyError, pickle.UnpicklingError) as error:
            raise InputError(f"cannot load the checkpoint ({one_line(error)})", path) from None
        self.global_step, self.losses = state["global_step"], list(state["losses"])
        self.best_score = state.get("best_score")
        return path

    def _checkpoint(self, checkpoint) -> Path:
        return latest_checkpoint(self.checkpoints) if checkpoint == "latest" else Path(checkpoint)


def _remove_new(folder: Path, before: "set[Path] | None") -> None:
    """Remove what is in ``folder`` but not in ``before`` (None: the folder did not exist, so all of it)."""
    if before is None:
        shutil.rmtree(folder, ignore_errors=True)
        return
    for entry in set(folder.iterdir()) - before if folder.is_dir() else ():
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)


def _flat(config: TrainConfig) -> dict:
    """The settings as trackers take them (numbers, strings and booleans)."""
    return {k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in asdict(config).items()}
