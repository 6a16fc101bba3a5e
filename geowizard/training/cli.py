"""``geowizard train``, ``geowizard export`` and ``geowizard make-dataset-manifest``.

Examples::

    geowizard make-dataset-manifest my_data --domain indoor --depth-scale 1000 --fov 60
    geowizard train --config run.yaml                  # run.yaml: preset, base, datasets, ...
    geowizard train --config run.yaml --resume latest  # continue exactly where the last checkpoint stopped
    accelerate launch --config_file 8gpu.yaml -m geowizard train --config run.yaml   # or torchrun
    geowizard export run/ exported/                    # the released layout, EMA weights
    recon-mesh photo.jpg photo.ply --checkpoint exported/
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from geowizard.loading import disable_loading_bars
from recon.argtypes import positive_float
from recon.errors import InputError

__all__ = ["add_commands", "run_command"]


def add_commands(commands) -> dict:
    """Add the training commands to ``geowizard``'s sub-parsers; returns them by name."""
    from geowizard.config import DOMAINS
    from recon.core.conventions import CONVENTIONS

    train = commands.add_parser("train", help="train or fine-tune GeoWizard from a YAML run file")
    train.add_argument("--config", type=Path, required=True, help="the run file (preset: reference or paper)")
    train.add_argument("--resume", metavar="CHECKPOINT", help="'latest' or a checkpoint folder of this run")
    export = commands.add_parser("export", help="write a run's checkpoint in the released layout")
    export.add_argument("checkpoint", type=Path, help="a run folder (its newest checkpoint) or a checkpoint folder")
    export.add_argument("out", type=Path, help="the new folder for the exported model")
    export.add_argument("--no-ema", action="store_true", help="the raw weights instead of their EMA")
    manifest = commands.add_parser("make-dataset-manifest", help="describe a folder of training data")
    manifest.add_argument("folder", type=Path, help="with rgb/, depth/ and optionally normal/, mask/, camera/")
    manifest.add_argument("--domain", choices=DOMAINS, required=True, help="the scene domain of every sample")
    manifest.add_argument("--depth-type", choices=["planar", "ray"], default="planar", help="z-depth or ray length")
    manifest.add_argument("--depth-scale", type=positive_float, help="16-bit depth PNGs: stored value per unit")
    manifest.add_argument("--normal-convention", choices=CONVENTIONS, default="opencv", help="of normal/ files")
    manifest.add_argument("--fov", type=positive_float, help="horizontal field of view to assume without cameras")
    manifest.add_argument("--far-plane", type=positive_float, help="depth of invalid pixels (default: the farthest)")
    manifest.add_argument("--weight", type=positive_float, help="share in a weighted mixture (default 1)")
    manifest.add_argument("--overwrite", action="store_true", help="replace an existing manifest")
    for parser in (train, export, manifest):
        parser.add_argument("--quiet", action="store_true", help="print only errors")
        parser.add_argument("--debug", action="store_true", help="tracebacks for unexpected errors")
    return {"train": train, "export": export, "make-dataset-manifest": manifest}


def run_command(args: argparse.Namespace) -> int:
    from recon.extras import require

    if args.command != "make-dataset-manifest":
        require("predict", f"geowizard {args.command}")
    if args.command == "train":
        require("train", "geowizard train")
    return {"train": train, "export": export, "make-dataset-manifest": make_manifest}[args.command](args)


def train(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from geowizard.training.config import load_config, model_sources
    from geowizard.training.data.mixture import MixtureDataset, dataset_weight, open_dataset

    config = load_config(args.config)
    if not config.datasets:
        raise InputError("the run file names no datasets (datasets: [folder, ...])", args.config)
    opened = [open_dataset(spec, source=args.config) for spec in config.datasets]
    weights = None
    if config.dataset_mixture == "weighted":
        try:
            weights = [dataset_weight(spec, dataset) for spec, dataset in zip(config.datasets, opened)]
        except ValueError as error:
            raise InputError(str(error), args.config) from None
    samples = MixtureDataset(opened, weights, seed=config.seed)
    held_out = [s for spec in config.validation_datasets for s in open_dataset(spec, source=args.config)]
    model_sources(config)
    # The model code (torch, diffusers: about 4 s) once the run file, its datasets and models are checked.
    from geowizard.training.trainer import Trainer

    disable_loading_bars()
    trainer = Trainer(config, samples, validation=held_out)
    if args.resume:
        trainer.resume(args.resume)
    steps = config.max_train_steps or config.num_train_epochs * math.ceil(len(samples) / trainer.global_batch)
    shown = trainer.accelerator.is_main_process and not args.quiet
    bar = tqdm(total=steps, initial=trainer.global_step, unit="step", disable=not shown, dynamic_ncols=True)
    start, done = time.perf_counter(), trainer.global_step

    def progress(trainer, loss: float) -> None:
        rate = (time.perf_counter() - start) / (trainer.global_step - done)
        lr = trainer.lr_scheduler.get_last_lr()[0]
        bar.set_postfix_str(f"loss {loss:.4f}  lr {lr:.2e}  {rate:.2f} s/step", refresh=False)
        bar.update()
        if shown and held_out and trainer.global_step % config.validation_steps == 0:
            scores = "; ".join(
                f"{s.domain} AbsRel {s.abs_rel:.4f} δ1 {s.delta1:.3f} normals {s.normal_mean:.1f}°"
                for s in trainer.validation_scores
            )
            bar.write(f"validation at step {trainer.global_step}: {scores}")

    try:
        losses = trainer.train(steps, on_step=progress)
    finally:
        bar.close()  # an error is then printed on a line of its own
    if shown and losses:
        tenth = max(1, len(losses) // 10)  # one step's loss depends on its random timesteps: average a few
        first, last = sum(losses[:tenth]) / tenth, sum(losses[-tenth:]) / tenth
        summary = f"mean loss {first:.4f} over the first {tenth} -> {last:.4f} over the last"
        print(f"trained steps {done + 1}-{steps}: {summary}")
    if shown:
        print(f"checkpoints in {trainer.checkpoints}; export with: geowizard export {trainer.run} <folder>")
    return 0


def export(args: argparse.Namespace) -> int:
    from geowizard.training.checkpoint import latest_checkpoint, read_trainer_state
    from geowizard.training.config import load_config

    if args.out.exists():  # before any model is loaded
        raise InputError("the export folder exists already (choose another)", args.out)
    checkpoint = args.checkpoint
    if (checkpoint / "checkpoints").is_dir():
        checkpoint = latest_checkpoint(checkpoint / "checkpoints", purpose="to export")
    if not (checkpoint / "trainer_state.json").is_file():
        raise InputError("not a training run folder nor one of its checkpoints", checkpoint)
    run = checkpoint.parent.parent
    config = load_config(run / "config.yaml")
    state = read_trainer_state(checkpoint)
    step = state["global_step"]
    # The model code (torch, diffusers: about 4 s) once the folders are known to be a run and its checkpoint.
    import torch

    from geowizard.training.checkpoint import weights_to_export
    from geowizard.training.export import export_release
    from geowizard.training.step import training_pipeline
    from geowizard.training.trainer import config_hash

    disable_loading_bars()
    torch.manual_seed(0)
    pipe = training_pipeline(config)
    weights = weights_to_export(pipe.unet, checkpoint, use_ema=not args.no_ema)
    info = {
        "weights": weights,
        "lora_rank": config.lora_rank,
        "global_step": step,
        "config_hash": config_hash(config),
        "checkpoint": str(checkpoint),
        "datasets": list(config.datasets),
    }
    if state.get("best_score") is not None:
        info["best_validation_abs_rel"] = state["best_score"]
    out = export_release(pipe, args.out, info=info)
    if not args.quiet:
        print(f"wrote {out} ({info['weights']} weights of step {step}); use it with --checkpoint {out}")
    return 0


def make_manifest(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from geowizard.training.data.folder import MANIFEST, FolderDataset, FolderManifest
    from recon.io.atomic import write_json_atomic

    path = args.folder / MANIFEST
    if path.exists() and not args.overwrite:
        raise InputError("the folder has a manifest already (--overwrite replaces it)", path)
    values = {"domain": args.domain, "depth_type": args.depth_type, "normal_convention": args.normal_convention}
    optional = {"depth_scale": args.depth_scale, "assume_fov_deg": args.fov, "far_plane": args.far_plane}
    optional["weight"] = args.weight
    values |= {key: value for key, value in optional.items() if value is not None}
    # The layout and every sample (decodable, plausible depth and camera) are checked now, not at the first
    # training step, and before anything is written.
    dataset = FolderDataset(args.folder, manifest=FolderManifest.from_values(values, path))
    for index in tqdm(range(len(dataset)), desc="geowizard make-dataset-manifest: checking", disable=args.quiet):
        dataset[index]
    write_json_atomic(path, values)
    if not args.quiet:
        print(f"wrote {path}: {len(dataset)} samples, {args.domain}")
    return 0
