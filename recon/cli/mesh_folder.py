"""``recon-mesh IMAGES_DIR OUT_DIR``: every photo of a folder, through the batch runner (resumable; ``--ray``).

Each photo is a job of :mod:`recon.cli.recon_mesh` whose outputs and cue files
follow from its stem; :class:`MeshTask` runs them as a :mod:`recon.batch` task,
one model load per worker.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from recon.cli.recon_mesh import (
    PROG,
    Job,
    job_inputs,
    make_predictor,
    reconstruct_job,
    reconstruction_config,
    write_outputs,
)
from recon.errors import InputError
from recon.io import IMAGE_SUFFIXES

#: The record, in an output folder, of the files folder mode wrote there (never taken as inputs).
MANIFEST = ".recon-mesh.json"


def folder_jobs(args: argparse.Namespace, images: Path, out: Path) -> list[Job]:
    """One job per image of ``images`` (not recursive); the files an earlier run wrote are not inputs."""
    from recon.batch import finished_keys, state_folder
    from recon.io.outputs import read_manifest

    if args.depth or args.normal:
        raise InputError("for a folder of images give --depth-dir/--normal-dir, not --depth/--normal")
    if out.exists() and not out.is_dir():
        raise InputError("a folder of images needs an output folder, and this is a file", out)
    for name, option in (("--preview", args.preview), ("--save-cues", args.save_cues)):
        if option is not None and option.exists() and not option.is_dir():
            raise InputError(f"{name} needs a folder for a folder of images, and this is a file", option)
    ours = set()
    for folder in {out, args.preview, args.save_cues} - {None}:
        ours |= read_manifest(folder, MANIFEST)  # written by releases before the batch runner
    ours |= {p.resolve() for key in finished_keys(state_folder(out)) for p in folder_job(args, key).outputs(args)}
    photos = sorted(
        p
        for p in images.iterdir()
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and p.resolve() not in ours
    )
    if not photos:
        raise InputError("no images in the folder", images)
    by_stem: dict[str, Path] = {}
    jobs = []
    for photo in photos:
        if photo.stem in by_stem:
            raise InputError(
                f"{by_stem[photo.stem]} and {photo} have the same stem, so their outputs would collide: rename one",
                photo,
            )
        by_stem[photo.stem] = photo
        jobs.append(folder_job(args, photo.stem, photo))
    return jobs


def folder_job(args: argparse.Namespace, stem: str, photo: Path | None = None) -> Job:
    """The job of the photo ``stem`` of a folder: its outputs and cue files follow from the stem."""
    out = Path(args.paths[1])
    return Job(
        photo,
        out / f"{stem}.{args.format}",
        None if args.preview is None else args.preview / f"{stem}.png",
        None if args.save_cues is None else args.save_cues / stem,
        None if args.depth_dir is None else args.depth_dir / f"{stem}.npy",
        None if args.normal_dir is None else args.normal_dir / f"{stem}.npy",
        args.mask,
    )


#: Options that say where outputs go or how the run is executed, not what the outputs hold.
NOT_SETTINGS = frozenset(
    {"paths", "preview", "save_cues", "quiet", "debug", "max_pixels", "device", "batch"}
    | {"ray", "address", "workers", "gpus_per_worker", "cpus_per_worker", "max_attempts", "overwrite"}
)


@dataclass(frozen=True)
class MeshTask:
    """``recon-mesh`` on one photo of a folder, as a :mod:`recon.batch` task (local loop or Ray).

    ``args`` holds plain values (paths, numbers, names), so Ray can send the task to its workers.
    """

    args: argparse.Namespace
    checkpoint_identity: str | None  # None: every cue comes from the cue folders

    tool = "recon-mesh"
    guarded = True

    def options(self) -> dict:
        settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(self.args).items()}
        settings = {k: v for k, v in sorted(settings.items()) if k not in NOT_SETTINGS}
        return {**settings, "checkpoint_identity": self.checkpoint_identity}

    def outputs(self, key: str) -> list[Path]:
        return folder_job(self.args, key).outputs(self.args)

    def check(self, item) -> None:
        from recon.io.images import image_size

        image_size(item.path, max_pixels=self.args.max_pixels)

    def open(self):
        args, config = self.args, reconstruction_config(self.args)
        predictor = None if self.checkpoint_identity is None else make_predictor(args, required=True)[0]

        def run(item) -> None:
            job = folder_job(args, item.key, item.path)
            inputs = job_inputs(job, args, config, find_predictor=lambda required: (predictor, None))
            write_outputs(reconstruct_job(inputs, args), job, args)

        return run


def run_folder(jobs: list[Job], args: argparse.Namespace) -> int:
    """Every photo of a folder, one model load per worker; a bad photo is reported at the end, the rest is done.

    A rerun with the same settings skips the photos whose outputs all exist (:mod:`recon.batch`).
    """
    from geowizard.config import PredictorConfig
    from recon.batch import BatchItem, BatchOptions, run_batch

    identity = None
    if args.depth_dir is None or args.normal_dir is None:
        loaded, identity = PredictorConfig.from_args(args).resolved()  # a missing one: run_cli's one line, exit 2
        # Workers load the folders the driver found (on a cluster: a shared path), never a download.
        located = {"checkpoint": loaded.checkpoint, "revision": None, "base_checkpoint": loaded.base_checkpoint}
        args = argparse.Namespace(**{**vars(args), **located})
    out = jobs[0].out.parent
    items = [BatchItem(job.image.stem, job.image) for job in jobs]
    summary = run_batch(MeshTask(args, identity), items, out, options=BatchOptions.from_args(args), quiet=args.quiet)
    for message in summary.failure_messages():
        print(f"{PROG}: error: {message}", file=sys.stderr)
    if summary.failed:
        print(f"{PROG}: {len(summary.failed)} of {len(jobs)} images failed", file=sys.stderr)
    elif not args.quiet:
        print(f"wrote {summary.done} meshes to {out} ({summary.skipped_complete} were complete already)")
    return summary.exit_status
