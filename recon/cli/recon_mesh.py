"""``recon-mesh IMAGE OUT [options]``: one command from a photo to a mesh.

Examples::

    recon-mesh photo.jpg photo.ply                      # GeoWizard cues, camera from EXIF or estimated
    recon-mesh photo.jpg photo.glb --fov 60 --domain outdoor
    recon-mesh crab/mask.png crab.ply --depth crab/depth_pred.npy \\
        --normal crab/normal_pred.npy --normal-convention geowizard --domain object
    recon-mesh photos/ meshes/ --format glb             # every image of a folder, one model load
    recon-mesh --batch photos/ meshes/ --ray            # the same on Ray, one model per worker
    recon-mesh --example demo.ply                       # the built-in synthetic example

Options may come before or after the paths. Every output (mesh, texture,
material, preview, saved cues) is checked against the inputs before any
work starts: nothing is overwritten that the command reads. A photo's
outputs appear together when it succeeds and not at all when it fails.
A folder resumes: a rerun with the same settings skips the photos whose
outputs all exist (other settings are refused unless --overwrite).

Exit status: 0 done, 1 the reconstruction failed, 2 bad input or options, 130 interrupted.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from recon.argtypes import face_fraction, fov_degrees, nonnegative_float, positive_float
from recon.cli.common import (
    ArgumentParser,
    Progress,
    add_common_arguments,
    add_normal_convention_argument,
    configure_logging,
    run_cli,
    start_kernel_warm_up,
)
from recon.errors import InputError
from recon.io.meshes import WRITERS

PROG = "recon-mesh"
#: The stages :func:`recon.reconstruct` reports, and the writing.
STAGES = ("load", "predict", "mask", "scale/shift", "integrate", "mesh", "write")

log = logging.getLogger("recon")


def build_parser() -> argparse.ArgumentParser:
    from geowizard.config import PredictorConfig
    from recon import __version__
    from recon.batch.options import add_batch_arguments
    from recon.core.config import FUSIONS, RECOMMENDED_PRIOR_WEIGHT

    parser = ArgumentParser(
        prog=PROG,
        description=__doc__.split("\n\n")[0],
        usage=f"{PROG} IMAGE OUT [options]  |  {PROG} IMAGES_DIR OUT_DIR [options]  |  {PROG} --example OUT [options]",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s (geowizard-recon) {__version__}")
    parser.add_argument(
        "paths",
        nargs="*",
        metavar="IMAGE OUT",
        help="input image and output mesh (.ply, .glb, .obj, .stl), or a folder of images and an "
        "output folder; with --example only OUT",
    )
    cues = parser.add_argument_group("cues (skip the prediction for what is given)")
    cues.add_argument("--depth", type=Path, help="depth cue (.npy, 16-bit .png with --depth-scale, .exr)")
    cues.add_argument("--depth-dir", type=Path, help="folder mode: depth cues <image stem>.npy")
    cues.add_argument("--depth-scale", type=positive_float, help="16-bit depth PNGs: stored value per depth unit")
    cues.add_argument("--normal", type=Path, help="normal cue (.npy or .png)")
    cues.add_argument("--normal-dir", type=Path, help="folder mode: normal cues <image stem>.npy")
    add_normal_convention_argument(cues, "the normal cues (GeoWizard's own .npy: geowizard)")
    cues.add_argument(
        "--example",
        action="store_true",
        help="reconstruct the built-in synthetic example (GeoWizard on its image when a checkpoint "
        "is available, else its rendered cues)",
    )
    camera_group = parser.add_argument_group("camera (default: EXIF, else estimated)")
    camera = camera_group.add_mutually_exclusive_group()
    camera.add_argument("--fov", type=fov_degrees, help="horizontal field of view, degrees")
    camera.add_argument("--focal", type=positive_float, help="focal length, pixels")
    camera.add_argument("--focal-35mm", type=positive_float, help="35 mm equivalent focal length, mm")
    scale = parser.add_argument_group("scale gauge (default: a median depth per domain)").add_mutually_exclusive_group()
    scale.add_argument("--median-depth", type=positive_float, help="median depth of the reconstructed pixels, metres")
    scale.add_argument(
        "--anchor", nargs=3, metavar=("ROW", "COL", "METRES"), help="known depth in metres at the pixel (ROW, COL)"
    )
    recon = parser.add_argument_group("reconstruction")
    recon.add_argument(
        "--mask",
        type=Path,
        help="foreground mask (.png nonzero or .npy bool); the alpha channel of an RGBA image is used too",
    )
    recon.add_argument(
        "--fusion",
        choices=FUSIONS,
        default=None,
        help="how the depth cue and the normals combine: auto (default) follows the normals when "
        "the cue is the noisier, else the cue; prior: BiNI with --prior-weight (the former "
        "default); none: the normals alone",
    )
    recon.add_argument(
        "--prior-weight",
        type=nonnegative_float,
        default=None,
        help=f"BiNI depth-prior weight, scale-free; alone it means --fusion prior (former default "
        f"{RECOMMENDED_PRIOR_WEIGHT:g})",
    )
    output = parser.add_argument_group("output")
    output.add_argument(
        "--format",
        choices=[suffix[1:] for suffix in WRITERS],
        default="ply",
        help="folder mode: the mesh format (default: %(default)s)",
    )
    output.add_argument(
        "--decimate",
        type=face_fraction,
        default=1.0,
        metavar="FRACTION",
        help="keep this fraction of the mesh's faces (quadric decimation; default: %(default)g, every face)",
    )
    kind = output.add_mutually_exclusive_group()
    kind.add_argument("--watertight", action="store_true", help="screened Poisson surface (open3d) instead")
    kind.add_argument("--points", action="store_true", help="a coloured point cloud (.ply) instead")
    output.add_argument(
        "--save-cues",
        type=Path,
        metavar="DIR",
        help="write depth, normals, intrinsics, masks (folder mode: DIR/<stem>/)",
    )
    output.add_argument(
        "--preview",
        type=Path,
        metavar="PNG",
        help="render the mesh off-screen to PNG (folder mode: a folder of <stem>.png)",
    )
    add_declared_options({"cues": cues, "camera": camera_group, "reconstruction": recon, "output": output})
    add_common_arguments(parser)
    PredictorConfig.add_arguments(parser)
    add_batch_arguments(parser)
    parser.add_argument(
        "--batch",
        action="store_true",
        help="IMAGES_DIR OUT_DIR: every photo of the folder (what a folder does anyway; resumable, --ray)",
    )
    return parser


def add_declared_options(groups: dict) -> None:
    """One argument per option :class:`~recon.core.config.ReconstructionConfig` declares (its field is its dest)."""
    from recon.core.config import ReconstructionConfig, declared_options, option_flag

    for declared in declared_options(ReconstructionConfig):
        options = {k: v for k, v in declared.metadata["option"].items() if k not in ("flag", "group", "label")}
        if options.get("action") != "store_true":
            options["help"] += " (default: %(default)s)"
        group = groups[declared.metadata["option"]["group"]]
        group.add_argument(option_flag(declared), dest=declared.name, default=declared.default, **options)


# --------------------------------------------------------------------------- the plan: inputs, outputs, options


@dataclass
class Job:
    """One photo's reconstruction: what it reads and what it writes."""

    image: Path | None  # None: the built-in example
    out: Path
    preview: Path | None = None
    save_cues: Path | None = None
    depth: Path | None = None
    normal: Path | None = None
    mask: Path | None = None

    def inputs(self) -> list[Path]:
        return [p for p in (self.image, self.depth, self.normal, self.mask) if p is not None]

    def outputs(self, args: argparse.Namespace) -> list[Path]:
        from recon.io.meshes import mesh_files

        outputs = mesh_files(self.out, textured=not (args.points or args.watertight))
        if self.save_cues is not None:
            from recon.pipeline import CUE_FILES

            outputs += [self.save_cues / name for name in CUE_FILES]
        if self.preview is not None:
            outputs.append(self.preview)
        return outputs


def make_jobs(args: argparse.Namespace) -> list[Job]:
    """The jobs the arguments describe, with every output checked against every input before any work."""
    from recon.io.outputs import check_outputs

    if args.example:
        if args.batch or args.ray or args.address:
            raise InputError("--batch, --ray and --address take a folder of images, not --example")
        if len(args.paths) != 1:
            raise InputError(f"expected OUT after --example, got {len(args.paths)} paths")
        if args.depth or args.normal or args.depth_dir or args.normal_dir:
            raise InputError("--example brings its own cues: drop the cue options")
        jobs = [Job(None, Path(args.paths[0]), args.preview, args.save_cues)]
    elif len(args.paths) != 2:
        raise InputError(
            f"expected IMAGE OUT (or IMAGES_DIR OUT_DIR), got {len(args.paths)} paths (usage: {PROG} "
            f"IMAGE OUT [options])"
        )
    elif Path(args.paths[0]).is_dir():
        from recon.cli.mesh_folder import folder_jobs

        jobs = folder_jobs(args, Path(args.paths[0]), Path(args.paths[1]))
    elif args.batch or args.ray or args.address:
        raise InputError("--batch, --ray and --address take a folder of images (IMAGES_DIR OUT_DIR)", args.paths[0])
    else:
        if args.depth_dir or args.normal_dir:
            raise InputError("--depth-dir and --normal-dir are for a folder of images; give --depth/--normal")
        jobs = [
            Job(
                Path(args.paths[0]),
                Path(args.paths[1]),
                args.preview,
                args.save_cues,
                args.depth,
                args.normal,
                args.mask,
            )
        ]
    for job in jobs:
        _check_job_options(job, args)
    check_outputs([p for job in jobs for p in job.outputs(args)], [p for job in jobs for p in job.inputs()])
    return jobs


def _check_job_options(job: Job, args: argparse.Namespace) -> None:
    suffix = job.out.suffix.lower()
    if suffix not in WRITERS:
        raise InputError(f"unknown output format {suffix or '(none)'}; use {', '.join(WRITERS)}", job.out)
    if args.points and suffix != ".ply":
        raise InputError("--points writes a .ply point cloud", job.out)
    if suffix == ".glb" and args.frame != "opengl":
        raise InputError(
            "glTF fixes the frame (y up, camera looking along -z): --frame opencv is for .ply, .obj and .stl", job.out
        )
    if job.preview is not None and job.preview.suffix.lower() != ".png":
        raise InputError("--preview writes a .png", job.preview)
    if job.save_cues is not None and job.save_cues.exists() and not job.save_cues.is_dir():
        raise InputError("--save-cues needs a folder, and this is a file", job.save_cues)


def parse_anchor(args: argparse.Namespace) -> tuple[tuple[int, int], float] | None:
    if args.anchor is None:
        return None
    row, col, metres = args.anchor
    try:
        where = int(row), int(col)
        value = float(metres)
    except ValueError:
        raise InputError(
            f"--anchor takes ROW COL METRES (two integers and a number), got {' '.join(args.anchor)}"
        ) from None
    if min(where) < 0 or not (value > 0 and math.isfinite(value)):
        raise InputError(
            f"--anchor needs a pixel with ROW, COL >= 0 and a positive finite depth, got {' '.join(args.anchor)}"
        )
    return where, value


# --------------------------------------------------------------------------- inputs


def cue_files(job: Job, args: argparse.Namespace):
    """The job's cue files and how to read them."""
    from recon.inputs import CueFiles

    return CueFiles(job.depth, job.normal, job.mask, args.depth_scale, args.normal_convention)


def intrinsics_from_args(args: argparse.Namespace, width: int, height: int):
    from recon.core.camera import Intrinsics

    if args.fov is not None:
        return Intrinsics.from_fov(width, height, args.fov)
    if args.focal is not None:
        return Intrinsics.from_focal(width, height, args.focal)
    if args.focal_35mm is not None:
        return Intrinsics.from_focal_35mm(width, height, args.focal_35mm)
    return None


# --------------------------------------------------------------------------- running


def make_predictor(args: argparse.Namespace, required: bool, *, reuse: bool = False):
    """:func:`recon.pipeline.find_predictor` with the arguments' GeoWizard settings."""
    from geowizard.config import PredictorConfig
    from recon.pipeline import find_predictor

    config = PredictorConfig.from_args(args)
    hint = " (or give --depth and --normal)"
    return find_predictor(config, required=required, reuse=reuse, progress=not args.quiet, hint=hint)


def reconstruction_config(args: argparse.Namespace):
    from recon.core.config import MeshConfig, ReconstructionConfig, declared_options

    fusion = args.fusion or ("prior" if args.prior_weight is not None else "auto")
    return ReconstructionConfig(
        **{declared.name: getattr(args, declared.name) for declared in declared_options(ReconstructionConfig)},
        median_depth=args.median_depth,
        anchor=parse_anchor(args),
        fusion=fusion,
        prior_weight=args.prior_weight,
        mesh=MeshConfig(face_fraction=args.decimate),
    )


def run(args: argparse.Namespace) -> int:
    jobs = make_jobs(args)
    _require_extras(args)
    config = reconstruction_config(args)
    start_kernel_warm_up()  # the options are good: the work will begin
    folder = not args.example and Path(args.paths[0]).is_dir()  # make_jobs made one job per photo
    if folder:
        from recon.cli.mesh_folder import run_folder

        return run_folder(jobs, args)
    return run_one(jobs[0], args, config)


def _require_extras(args: argparse.Namespace) -> None:
    """Stop before any work when an option's optional packages are missing (Ray: in BatchOptions.from_args)."""
    from recon.extras import require

    if args.preview is not None:
        require("preview", "--preview")
    if args.watertight:
        require("open3d", "--watertight")
    if not args.example and Path(args.paths[0]).is_dir() and not (args.depth_dir and args.normal_dir):
        require("predict", "predicting the folder's cues with GeoWizard (or give --depth-dir and --normal-dir)")


def job_inputs(job: Job, args: argparse.Namespace, config, find_predictor=None):
    """One job's :class:`recon.inputs.PhotoInputs`: its files read (bounded) and checked, and its predictor.

    The built-in example (``job.image is None``) is predicted by GeoWizard when a checkpoint is found, else
    its rendered cues are used (their ``note`` says why); a photo with a missing cue needs the checkpoint.
    ``find_predictor(required)``: default :func:`make_predictor` with ``args``.
    """
    from recon.inputs import read_inputs
    from recon.testing.example import example_inputs

    find_predictor = find_predictor or (lambda required: make_predictor(args, required))
    if job.image is None:
        return example_inputs(config, find_predictor=find_predictor)
    files = cue_files(job, args)
    return read_inputs(job.image, files, config, find_predictor=find_predictor, max_pixels=args.max_pixels)


def reconstruct_job(inputs, args: argparse.Namespace, **callbacks):
    """:func:`recon.reconstruct` on a job's inputs, with the camera options and the pixel limit of ``args``."""
    intrinsics = intrinsics_from_args(args, *inputs.size)
    return inputs.reconstruct(intrinsics=intrinsics, max_pixels=args.max_pixels, **callbacks)


def run_one(job: Job, args: argparse.Namespace, config) -> int:
    inputs = job_inputs(job, args, config)
    if inputs.note is not None and not args.quiet:
        print(f"{PROG}: note: predictor skipped, using the example's rendered cues. {inputs.note}", file=sys.stderr)
    stages = STAGES if inputs.predictor is not None else [s for s in STAGES if s != "predict"]
    progress = Progress(PROG, stages, quiet=args.quiet)
    start = time.perf_counter()
    try:
        result = reconstruct_job(inputs, args, stage=progress.stage, step=progress.step)
        progress.stage("write")
        written = write_outputs(result, job, args)
    finally:
        progress.close()
    if not args.quiet:
        print(summary(result, written, time.perf_counter() - start))
    return 0


def write_outputs(result, job: Job, args: argparse.Namespace) -> list[Path]:
    """Every output of one photo, as one set: all of them appear, or none."""
    from recon.io.meshes import export_mesh, export_points
    from recon.io.outputs import make_folder, output_set

    metadata = result.metadata()
    with output_set():
        for target in (job.out, job.preview):
            if target is not None:
                make_folder(target.parent)
        if args.points:
            mesh = result.mesh
            written = export_points(mesh, job.out, metadata=metadata)
        else:
            mesh, texture = result.surface(watertight=args.watertight)
            written = export_mesh(mesh, job.out, texture=texture, metadata=metadata)
        if job.save_cues is not None:
            written += result.save_cues(job.save_cues)
        if job.preview is not None:
            from recon.cli.preview import save_preview

            save_preview(mesh, job.preview, intrinsics=result.intrinsics)
            written.append(job.preview)
    return written


def summary(result, written: list[Path], seconds: float) -> str:
    K = result.intrinsics
    camera = f"camera ({result.camera_source}): fx={K.fx:.1f} px, horizontal FOV {K.fov_x_deg:.1f} deg"
    if result.focal_search is not None:
        lo, hi = result.focal_search.fov_interval_deg
        camera += f" (the cues allow {lo:.1f}-{hi:.1f} deg)"
    lines = [
        camera,
        f"cues: {'predicted by GeoWizard' if result.predicted else 'from files / example'}; "
        f"pixels reconstructed: {int(result.mask.sum())}; fusion: {result.fusion.fusion}",
        f"mesh: {len(result.mesh.vertices)} vertices, {len(result.mesh.faces)} faces",
        "time: " + ", ".join(f"{name} {t:.2f} s" for name, t in result.timings.items()) + f"; total {seconds:.2f} s",
        "wrote: " + ", ".join(str(p) for p in written),
    ]
    return "\n".join(lines)


def main(argv: "list[str] | None" = None) -> int:
    parser = build_parser()
    args = parser.parse_intermixed_args(argv)
    configure_logging(PROG, args.quiet)
    return run_cli(PROG, lambda: run(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
