"""``geowizard predict IMAGE_OR_DIR... -o OUT``: GeoWizard depth and normals for images and folders.

Per image ``<stem>`` it writes, atomically and as a set:

* ``<stem>_depth.npy`` (float32, affine [0, 1], 0 near), ``<stem>_depth.png``
  (16-bit, depth × 65535) and ``<stem>_depth_colored.png`` (Spectral);
* ``<stem>_normal.npy`` and ``<stem>_normal.png`` (16-bit, (n + 1) / 2) in
  ``--normal-convention`` (default opencv);
* the reference layout, so existing scripts keep working:
  ``depth_npy/<stem>_pred.npy``, ``normal_npy/<stem>_pred.npy`` (GeoWizard's
  own convention), ``depth_colored/<stem>_pred_colored.png``,
  ``normal_colored/<stem>_pred_colored.png``.

Unlike the reference, every image is seeded with ``--seed`` (its result does
not depend on which images came before it), EXIF orientation is applied,
files that are not images are skipped, two inputs with the same stem are
refused before anything runs, no output may overwrite an input, the files
the command wrote before are never taken as inputs, and a bad image is
reported at the end instead of stopping the run.

Many images: a rerun with the same settings skips the images whose files
all exist (other settings are refused unless ``--overwrite``), so an
interrupted run resumes; ``OUT/.batch/`` holds the run's manifest, item log
and lock. ``--ray`` runs the images on Ray, one model per worker, with the
same outputs; ``--address auto`` on a cluster's head node.

Exit status: 0 done, 1 failed, 2 bad input or options (a bad image included), 130 interrupted.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from geowizard.output import output_files
from recon.cli.common import (
    ArgumentParser,
    add_common_arguments,
    add_normal_convention_argument,
    configure_logging,
    run_cli,
)
from recon.errors import InputError
from recon.io import IMAGE_SUFFIXES

PROG = "geowizard"
#: The record, in the output folder, of the files this command wrote there.
MANIFEST = ".geowizard_predict.json"
log = logging.getLogger("geowizard")


def build_parser() -> argparse.ArgumentParser:
    from geowizard.config import DOMAINS, PredictorConfig
    from recon import __version__
    from recon.batch.options import add_batch_arguments

    parser = ArgumentParser(prog=PROG, description="GeoWizard joint depth and normal prediction.")
    parser.add_argument("--version", action="version", version=f"%(prog)s (geowizard-recon) {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)
    predict = commands.add_parser(
        "predict",
        help="predict depth and normals for images or folders of images",
        description=__doc__.split("\n\n")[0],
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    predict.add_argument("inputs", nargs="+", type=Path, help="image files or folders (not recursive)")
    predict.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    predict.add_argument("--domain", choices=DOMAINS, default="indoor", help="scene domain (default: indoor)")
    add_normal_convention_argument(predict, "<stem>_normal.npy/.png")
    add_common_arguments(predict)
    PredictorConfig.add_arguments(predict)
    add_batch_arguments(predict)
    commands.add_parser(
        "evaluate",
        add_help=False,
        help="score GeoWizard on a benchmark: recon-eval run --geowizard with the same options "
        "(recon-eval run --help lists them)",
    )
    from geowizard.training.cli import add_commands

    parser.commands = {"predict": predict, **add_commands(commands)}
    return parser


def evaluate(argv: list[str]) -> int:
    """``geowizard evaluate ARGS`` runs ``recon-eval run --geowizard ARGS`` in a child process.

    The scoring lives in :mod:`recon.evaluation`, which this package must not
    import (it uses the reconstruction chain's normal fitter); a process
    boundary keeps the dependency one way.
    """
    import subprocess

    return subprocess.run([sys.executable, "-m", "recon.evaluation.cli", "run", "--geowizard", *argv]).returncode


# --------------------------------------------------------------------------- inputs and outputs


def collect_images(inputs: list[Path], out: Path) -> tuple[list[Path], list[str]]:
    """Image files named or found in folders (sorted), and problems with the inputs.

    Files an earlier run of this command wrote into ``out`` are not inputs.
    Two images with the same stem would write the same files: refused.
    """
    from recon.batch import finished_keys, state_folder
    from recon.io.outputs import read_manifest

    ours = read_manifest(out, MANIFEST)  # written by releases before the batch runner
    ours |= {p.resolve() for key in finished_keys(state_folder(out)) for p in output_files(out, key)}
    images, problems = [], []
    for item in inputs:
        if item.is_dir():
            images += sorted(
                p
                for p in item.iterdir()
                if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and p.resolve() not in ours
            )
        elif item.is_file():
            images.append(item)
        else:
            problems.append(f"no such file or folder, {item}")
    by_stem: dict[str, Path] = {}
    for path in images:
        if path.stem in by_stem:
            raise InputError(
                f"{by_stem[path.stem]} and {path} have the same stem, so their outputs would "
                f"collide: rename one or predict them into different folders",
                path,
            )
        by_stem[path.stem] = path
    return images, problems


# --------------------------------------------------------------------------- running


def predict(args: argparse.Namespace) -> int:
    from geowizard.batch import PredictTask
    from geowizard.config import PredictorConfig
    from recon.batch import BatchItem, BatchOptions, run_batch
    from recon.extras import require
    from recon.io.outputs import check_outputs

    require("predict", "geowizard predict")
    batch = BatchOptions.from_args(args)
    images, missing = collect_images(args.inputs, args.output)
    if not images:
        for problem in missing:
            print(f"{PROG}: error: {problem}", file=sys.stderr)
        raise InputError("no images to process")
    check_outputs([f for path in images for f in output_files(args.output, path.stem)], images)
    task = PredictTask.create(  # a missing checkpoint is reported before the model code loads
        args.output,
        PredictorConfig.from_args(args),
        domain=args.domain,
        normal_convention=args.normal_convention,
        max_pixels=args.max_pixels,
    )
    summary = run_batch(task, [BatchItem(p.stem, p) for p in images], args.output, options=batch, quiet=args.quiet)
    return report(summary, missing)


def report(summary, missing: list[str]) -> int:
    """Print each failed input in one line, the count, and return the exit status (2 when an input was bad)."""
    problems = list(missing) + summary.failure_messages()
    for problem in problems:
        print(f"{PROG}: error: {problem}", file=sys.stderr)
    if problems:
        print(f"{PROG}: {len(problems)} of {summary.inputs + len(missing)} inputs failed", file=sys.stderr)
    return 2 if missing else summary.exit_status


def main(argv: "list[str] | None" = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "evaluate":
        return evaluate(argv[1:])
    if argv and argv[0] in parser.commands:  # options may come anywhere among a command's paths
        args = parser.commands[argv[0]].parse_intermixed_args(argv[1:])
        args.command = argv[0]
    else:
        args = parser.parse_args(argv)
    configure_logging(PROG, args.quiet)
    if args.command != "predict":
        from geowizard.training.cli import run_command

        return run_cli(PROG, lambda: run_command(args), debug=args.debug)
    return run_cli(PROG, lambda: predict(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
