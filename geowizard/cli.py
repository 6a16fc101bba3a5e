"""``geowizard predict IMAGE_OR_DIR... -o OUT``: GeoWizard depth and normals for images and folders.

Per image ``<stem>`` it writes, atomically:

* ``<stem>_depth.npy`` (float32, affine [0, 1], 0 near), ``<stem>_depth.png``
  (16-bit, depth × 65535) and ``<stem>_depth_colored.png`` (Spectral);
* ``<stem>_normal.npy`` and ``<stem>_normal.png`` (16-bit, (n + 1) / 2) in
  ``--normal-convention`` (default opencv);
* the reference layout, so existing scripts keep working:
  ``depth_npy/<stem>_pred.npy``, ``normal_npy/<stem>_pred.npy`` (GeoWizard's
  own convention), ``depth_colored/<stem>_pred_colored.png``,
  ``normal_colored/<stem>_pred_colored.png``.

Unlike the reference, every image is seeded with ``--seed`` (its result does
not depend on which images came before it), files that are not images are
skipped, and a bad image is reported at the end instead of stopping the run.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

REFERENCE_FOLDERS = ("depth_npy", "normal_npy", "depth_colored", "normal_colored")
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
log = logging.getLogger("geowizard")


def build_parser() -> argparse.ArgumentParser:
    from geowizard.conditioning import DOMAINS
    from geowizard.loading import DEFAULT_REPO_ID, DEFAULT_REVISION
    from recon.conventions import CONVENTIONS

    parser = argparse.ArgumentParser(prog="geowizard", description="GeoWizard joint depth and normal prediction.")
    commands = parser.add_subparsers(dest="command", required=True)
    predict = commands.add_parser("predict", help="predict depth and normals for images or folders of images")
    predict.add_argument("inputs", nargs="+", type=Path, help="image files or folders (not recursive)")
    predict.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    predict.add_argument("--domain", choices=DOMAINS, default="indoor", help="scene domain (default: indoor)")
    predict.add_argument("--steps", type=int, default=10, help="DDIM steps (default: 10)")
    predict.add_argument("--ensemble", type=int, default=3, help="ensemble members (default: 3)")
    predict.add_argument("--seed", type=int, default=0, help="noise seed, the same for every image (default: 0)")
    predict.add_argument("--processing-res", type=int, default=768, help="longer side the model runs at; 0: native")
    predict.add_argument("--dtype", choices=["float32", "float16", "bfloat16"], default="float32")
    predict.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    predict.add_argument("--checkpoint", default=DEFAULT_REPO_ID, help="local folder or Hub id (default: %(default)s)")
    predict.add_argument("--revision", default=DEFAULT_REVISION, help="Hub revision (default: pinned release)")
    predict.add_argument("--version", choices=["v1", "v2"], default="v1")
    predict.add_argument("--base-checkpoint", default=None, help="v2 only: Stable Diffusion 2 folder or Hub id")
    predict.add_argument("--timestep-spacing", choices=["leading", "trailing"], default="leading",
                         help="'trailing' is a faster few-step deviation from the reference schedule")
    predict.add_argument("--normal-convention", choices=sorted(CONVENTIONS), default="opencv",
                         help="convention of <stem>_normal.npy/.png (default: opencv)")
    predict.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def collect_images(inputs: list[Path]) -> tuple[list[Path], list[str]]:
    """Image files named or found in folders (sorted), and problems with the inputs."""
    images, problems = [], []
    for item in inputs:
        if item.is_dir():
            images += sorted(p for p in item.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        elif item.is_file():
            images.append(item)
        else:
            problems.append(f"{item}: no such file or folder")
    return images, problems


def write_prediction(out: Path, stem: str, prediction, normal_convention: str) -> None:
    """All output files of one image (each written atomically)."""
    from recon.conventions import convert_normals
    from recon.io import png_bytes, save_npy_atomic, write_bytes_atomic, write_normals

    for folder in REFERENCE_FOLDERS:
        (out / folder).mkdir(parents=True, exist_ok=True)
    save_npy_atomic(out / f"{stem}_depth.npy", prediction.depth)
    # Affine depth includes an exact 0 (the nearest pixel), so this is not a metric depth PNG (0 = invalid).
    write_bytes_atomic(out / f"{stem}_depth.png", png_bytes(np.rint(prediction.depth * 65535).astype(np.uint16)))
    colored = png_bytes(_spectral(prediction.depth))
    write_bytes_atomic(out / f"{stem}_depth_colored.png", colored)
    save_npy_atomic(out / f"{stem}_normal.npy", convert_normals(prediction.normal, "opencv", normal_convention))
    write_normals(out / f"{stem}_normal.png", prediction.normal, normal_convention, bits=16)
    # The reference's folders and names.
    save_npy_atomic(out / "depth_npy" / f"{stem}_pred.npy", prediction.depth)
    save_npy_atomic(out / "normal_npy" / f"{stem}_pred.npy", prediction.normal_raw)
    write_bytes_atomic(out / "depth_colored" / f"{stem}_pred_colored.png", colored)
    normal_rgb = ((prediction.normal_raw + 1.0) / 2.0 * 255.0).astype(np.uint8)  # truncation, as the reference
    write_bytes_atomic(out / "normal_colored" / f"{stem}_pred_colored.png", png_bytes(normal_rgb))


def _spectral(depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: matplotlib's Spectral colormap, LUT index floor(d * 256) clamped to 255."""
    from matplotlib import colormaps

    lut = colormaps["Spectral"](np.linspace(0, 1, 256))[:, :3]
    index = np.clip((depth * 256).astype(np.int64), 0, 255)
    return (lut[index] * 255).astype(np.uint8)


def predict(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from geowizard.loading import CheckpointNotFoundError, SD2_REPO_ID
    from geowizard.pipeline import GeoWizardPipeline

    images, problems = collect_images(args.inputs)
    if not images:
        for problem in problems:
            print(f"error: {problem}", file=sys.stderr)
        print("error: no images to process", file=sys.stderr)
        return 2
    try:
        pipe = GeoWizardPipeline.from_pretrained(
            args.checkpoint, version=args.version, revision=args.revision,
            base_path_or_repo_id=args.base_checkpoint or SD2_REPO_ID, device=args.device,
            dtype=getattr(torch, args.dtype))
    except CheckpointNotFoundError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    args.output.mkdir(parents=True, exist_ok=True)
    failed = list(problems)
    for path in tqdm(images, desc="images", disable=args.quiet):
        try:
            prediction = pipe(path, domain=args.domain, steps=args.steps, ensemble=args.ensemble, seed=args.seed,
                              processing_res=args.processing_res, timestep_spacing=args.timestep_spacing,
                              show_progress=False)
            write_prediction(args.output, path.stem, prediction, args.normal_convention)
        except (OSError, ValueError) as error:
            failed.append(f"{path}: {error}")
    for problem in failed:
        print(f"error: {problem}", file=sys.stderr)
    if failed:
        print(f"{len(failed)} of {len(images) + len(problems)} inputs failed", file=sys.stderr)
    return 1 if failed else 0


def main(argv: "list[str] | None" = None) -> int:
    args = build_parser().parse_args(argv)
    for name, value in (("--steps", args.steps), ("--ensemble", args.ensemble)):
        if value < 1:
            print(f"error: {name} must be >= 1, got {value}", file=sys.stderr)
            return 2
    return predict(args)


if __name__ == "__main__":
    sys.exit(main())
