"""``recon-mesh IMAGE OUT [options]``: one command from a photo to a mesh.

Examples::

    recon-mesh photo.jpg photo.ply                      # GeoWizard cues, camera from EXIF or estimated
    recon-mesh photo.jpg photo.glb --fov 60 --domain outdoor
    recon-mesh crab/mask.png crab.ply --depth crab/depth_pred.npy \\
        --normal crab/normal_pred.npy --normal-convention geowizard --domain object
    recon-mesh --example demo.ply                       # the built-in synthetic example

Exit status: 0 done, 1 the reconstruction failed, 2 bad input or options.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from recon.mesh import MESH_SUFFIXES

log = logging.getLogger("recon")


class InputError(Exception):
    """Bad input or options: reported in one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    from recon.bini import RECOMMENDED_PRIOR_WEIGHT
    from recon.conventions import CONVENTIONS
    from recon.reconstruct import ReconstructionConfig

    defaults = ReconstructionConfig()
    parser = argparse.ArgumentParser(prog="recon-mesh", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    parser.add_argument("paths", nargs="+", metavar="IMAGE OUT",
                        help="input image and output mesh (.ply, .glb, .obj, .stl); with --example only OUT")
    cues = parser.add_argument_group("cues (skip the prediction for what is given)")
    cues.add_argument("--depth", type=Path, help="depth cue (.npy, 16-bit .png with --depth-scale, .exr)")
    cues.add_argument("--depth-kind", choices=["affine", "metric"], default=defaults.depth_kind,
                      help="affine-invariant (GeoWizard, 0 near) or metric z-depth (default: %(default)s)")
    cues.add_argument("--depth-scale", type=float, help="16-bit depth PNGs: stored value per depth unit")
    cues.add_argument("--normal", type=Path, help="normal cue (.npy or .png)")
    cues.add_argument("--normal-convention", choices=sorted(CONVENTIONS), default="opencv",
                      help="convention of --normal (GeoWizard's own .npy: geowizard; default: %(default)s)")
    cues.add_argument("--example", action="store_true",
                      help="reconstruct the built-in synthetic example (GeoWizard on its image when a checkpoint "
                           "is available, else its rendered cues)")
    camera = parser.add_argument_group("camera (default: EXIF, else estimated)").add_mutually_exclusive_group()
    camera.add_argument("--fov", type=float, help="horizontal field of view, degrees")
    camera.add_argument("--focal", type=float, help="focal length, pixels")
    camera.add_argument("--focal-35mm", type=float, help="35 mm equivalent focal length, mm")
    scale = parser.add_argument_group("scale gauge (default: a median depth per domain)").add_mutually_exclusive_group()
    scale.add_argument("--median-depth", type=float, help="median depth of the reconstructed pixels, metres")
    scale.add_argument("--anchor", nargs=3, type=float, metavar=("ROW", "COL", "METRES"),
                       help="known depth at one pixel")
    recon = parser.add_argument_group("reconstruction")
    recon.add_argument("--domain", choices=["indoor", "outdoor", "object"], default=defaults.domain)
    recon.add_argument("--mask", type=Path, help="foreground mask (.png nonzero or .npy bool); the alpha "
                                                 "channel of an RGBA image is used too")
    recon.add_argument("--keep-background", action="store_true", help="outdoor: keep the sky/far region")
    recon.add_argument("--prior-weight", type=float, default=RECOMMENDED_PRIOR_WEIGHT,
                       help="BiNI depth-prior weight, scale-free (default: %(default)g)")
    recon.add_argument("-k", type=float, default=defaults.k, help="BiNI discontinuity sharpness (default: %(default)g)")
    output = parser.add_argument_group("output")
    output.add_argument("--frame", choices=["opengl", "opencv"], default=defaults.frame,
                        help="mesh frame (default: %(default)s, y up and z toward the viewer)")
    kind = output.add_mutually_exclusive_group()
    kind.add_argument("--watertight", action="store_true", help="screened Poisson surface (open3d) instead")
    kind.add_argument("--points", action="store_true", help="a coloured point cloud (.ply) instead")
    output.add_argument("--save-cues", type=Path, metavar="DIR", help="write depth, normals, intrinsics, masks")
    output.add_argument("--preview", type=Path, metavar="PNG", help="render the mesh off-screen to PNG")
    output.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    predictor = parser.add_argument_group("GeoWizard predictor")
    predictor.add_argument("--checkpoint", default=None, help="local folder or Hub id (default: the release)")
    predictor.add_argument("--revision", default=None, help="Hub revision (default: pinned)")
    predictor.add_argument("--steps", type=int, default=10)
    predictor.add_argument("--ensemble", type=int, default=3)
    predictor.add_argument("--seed", type=int, default=0)
    predictor.add_argument("--processing-res", type=int, default=768)
    predictor.add_argument("--device", default=None)
    predictor.add_argument("--dtype", choices=["float32", "float16", "bfloat16"], default="float32")
    return parser


# --------------------------------------------------------------------------- argument checks


def resolve_paths(args: argparse.Namespace) -> tuple[Path | None, Path]:
    expected = 1 if args.example else 2
    if len(args.paths) != expected:
        raise InputError("usage: recon-mesh IMAGE OUT [options], or recon-mesh --example OUT")
    image = None if args.example else Path(args.paths[0])
    out = Path(args.paths[-1])
    suffix = out.suffix.lower()
    if args.points and suffix != ".ply":
        raise InputError(f"{out.name}: --points writes a .ply point cloud")
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"{out.name}: unknown output format {suffix or '(none)'}; use {', '.join(MESH_SUFFIXES)}")
    for target in [out] + [p for p in (args.preview,) if p is not None]:
        parent = target.parent if str(target.parent) else Path(".")
        if not parent.is_dir() or not os.access(parent, os.W_OK):
            raise InputError(f"{target}: cannot write into {parent}")
    if args.preview is not None and args.preview.suffix.lower() != ".png":
        raise InputError(f"{args.preview.name}: --preview writes a .png")
    if args.example and (args.depth or args.normal):
        raise InputError("--example brings its own cues: drop --depth/--normal")
    if image is not None and not image.is_file():
        raise InputError(f"{image}: no such image file")
    return image, out


def load_cues(args: argparse.Namespace):
    from recon.io import read_depth, read_normals

    depth = normal = mask = None
    try:
        if args.depth is not None:
            depth = read_depth(args.depth, scale=args.depth_scale)
        if args.normal is not None:
            normal = read_normals(args.normal, args.normal_convention)
        if args.mask is not None:
            mask = _read_mask(args.mask)
    except (OSError, ValueError) as error:
        raise InputError(str(error)) from None
    return depth, normal, mask


def _read_mask(path: Path) -> np.ndarray:
    if path.suffix.lower() == ".npy":
        return np.load(path).astype(bool)
    from PIL import Image

    with Image.open(path) as image:
        array = np.asarray(image)
    return (array.max(axis=2) if array.ndim == 3 else array) > 0


def intrinsics_from_args(args: argparse.Namespace, width: int, height: int):
    from recon.camera import Intrinsics

    if args.fov is not None:
        return Intrinsics.from_fov(width, height, args.fov)
    if args.focal is not None:
        return Intrinsics.from_focal(width, height, args.focal)
    if args.focal_35mm is not None:
        return Intrinsics.from_focal_35mm(width, height, args.focal_35mm)
    return None


# --------------------------------------------------------------------------- running


def make_predictor(args: argparse.Namespace, required: bool):
    """A callable GeoWizard predictor, or None (with the reason) when the checkpoint is missing and not required."""
    from geowizard.loading import DEFAULT_REPO_ID, DEFAULT_REVISION, V1_FOLDERS, CheckpointNotFoundError, \
        resolve_checkpoint

    # Find the checkpoint before importing the model code (diffusers, transformers:
    # about 5 s), so a run without one falls back to its cues at once.
    try:
        root = resolve_checkpoint(args.checkpoint or DEFAULT_REPO_ID, V1_FOLDERS,
                                  revision=args.revision or DEFAULT_REVISION)
    except CheckpointNotFoundError as error:
        if required:
            raise InputError(str(error)) from None
        return None, str(error)

    import torch

    from geowizard.pipeline import GeoWizardPipeline

    pipe = GeoWizardPipeline.from_pretrained(root, device=args.device, dtype=getattr(torch, args.dtype))

    def predict(image, domain):
        return pipe(image, domain=domain, steps=args.steps, ensemble=args.ensemble, seed=args.seed,
                    processing_res=args.processing_res, show_progress=False)

    return predict, None


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from recon.reconstruct import ReconstructionConfig, check_cues, reconstruct

    image_path, out = resolve_paths(args)
    depth, normal, mask = load_cues(args)
    anchor = None if args.anchor is None else ((int(args.anchor[0]), int(args.anchor[1])), args.anchor[2])
    config = ReconstructionConfig(domain=args.domain, depth_kind=args.depth_kind, median_depth=args.median_depth,
                                  anchor=anchor, prior_weight=args.prior_weight, k=args.k,
                                  keep_background=args.keep_background, frame=args.frame)
    if args.example:
        image, depth, normal, intrinsics, config = _example_inputs(args, config)
    else:
        image = image_path
        size = _image_size(image_path)
        try:
            check_cues((size[1], size[0]), depth, normal, mask)
        except ValueError as error:
            raise InputError(str(error)) from None
        intrinsics = intrinsics_from_args(args, *size)
    predictor = None
    if not args.example and (depth is None or normal is None):
        predictor, _ = make_predictor(args, required=True)
    elif args.example:
        predictor, reason = make_predictor(args, required=False)
        if predictor is None:
            print(f"note: predictor skipped, using the example's rendered cues. {reason}", file=sys.stderr)
        else:
            depth = normal = None  # predict the example image's cues with GeoWizard

    bar = tqdm(total=7, desc="recon-mesh", disable=args.quiet, bar_format="{desc}: {n}/{total} {bar} {elapsed}")

    def stage(name: str) -> None:
        bar.set_description(f"recon-mesh: {name}")
        bar.update(1)

    start = time.perf_counter()
    try:
        result = reconstruct(image, depth=depth, normal=normal, intrinsics=intrinsics, mask=mask, config=config,
                             predictor=predictor, stage=stage)
    except ValueError as error:  # includes ShapeError: mismatched cue sizes
        bar.close()
        raise InputError(str(error)) from None
    stage("write")
    written = write_outputs(result, out, args)
    bar.update(bar.total - bar.n)
    bar.close()
    if not args.quiet:
        print(summary(result, written, time.perf_counter() - start))
    return 0


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    try:
        with Image.open(path) as image:
            return image.size
    except (OSError, ValueError) as error:
        raise InputError(f"{path.name}: not a readable image ({error})") from None


def _example_inputs(args, config):
    from dataclasses import replace

    from recon.example import example_scene

    scene = example_scene()
    config = replace(config, domain=scene.domain)
    return scene.image, scene.depth_affine, scene.normals_cv, intrinsics_from_args(args, *scene.intrinsics.size), config


def write_outputs(result, out: Path, args: argparse.Namespace) -> list[Path]:
    from recon.mesh import export_mesh, export_points, poisson_mesh

    mesh = result.mesh
    if args.points:
        written = export_points(mesh, out)
    else:
        if args.watertight:
            mesh = poisson_mesh(mesh)
        written = export_mesh(mesh, out, texture=None if args.watertight else result.image)
    if args.save_cues is not None:
        written += save_cues(result, args.save_cues)
    if args.preview is not None:
        from recon.preview import save_preview

        save_preview(mesh, args.preview, intrinsics=result.intrinsics)
        written.append(args.preview)
    return written


def save_cues(result, folder: Path) -> list[Path]:
    """Depth, normals (npy and 16-bit PNG), intrinsics (JSON), masks and BiNI discontinuity maps."""
    from recon.io import save_npy_atomic, write_bytes_atomic, write_depth, write_normals, write_png_atomic

    folder.mkdir(parents=True, exist_ok=True)
    files = {
        "depth.npy": lambda p: save_npy_atomic(p, result.depth.astype(np.float32)),
        "depth_aligned.npy": lambda p: save_npy_atomic(p, result.depth_aligned.astype(np.float32)),
        "normal_opencv.npy": lambda p: save_npy_atomic(p, result.normals),
        "normal_opengl.png": lambda p: write_normals(p, np.where(result.mask[..., None], result.normals, [0, 0, -1]),
                                                     "opengl", bits=16),
        "mask.png": lambda p: write_png_atomic(p, result.mask.astype(np.uint8) * 255),
        "bini_weight_right.npy": lambda p: save_npy_atomic(p, result.bini.weight_right.astype(np.float32)),
        "bini_weight_up.npy": lambda p: save_npy_atomic(p, result.bini.weight_up.astype(np.float32)),
        "discontinuity.png": lambda p: write_png_atomic(p, result.bini.discontinuity().astype(np.uint8) * 255),
        "intrinsics.json": lambda p: write_bytes_atomic(p, json.dumps(_intrinsics_record(result), indent=2).encode()),
    }
    depth_mm = np.where(result.mask, result.depth * 1000.0, np.nan)
    if np.nanmax(depth_mm) <= 65535:
        files["depth_mm.png"] = lambda p: write_depth(p, depth_mm / 1000.0, scale=1000.0)
    else:
        log.warning("depth exceeds 65.535 m: depth_mm.png not written (depth.npy holds it)")
    for name, write in files.items():
        write(folder / name)
    return [folder / name for name in files]


def _intrinsics_record(result) -> dict:
    K = result.intrinsics
    return {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height,
            "pixel_centers": "integer (OpenCV): the top-left pixel's centre is (0, 0)",
            "source": result.camera_source, "depth_unit": "metres under the scale gauge",
            "gauge": result.fit.gauge if result.fit is not None else "metric depth cue"}


def summary(result, written: list[Path], seconds: float) -> str:
    K = result.intrinsics
    lines = [f"camera ({result.camera_source}): fx={K.fx:.1f} px, horizontal FOV {K.fov_x_deg:.1f} deg",
             f"cues: {'predicted by GeoWizard' if result.predicted else 'from files / example'}; "
             f"pixels reconstructed: {int(result.mask.sum())}",
             f"mesh: {len(result.mesh.vertices)} vertices, {len(result.mesh.faces)} faces",
             "time: " + ", ".join(f"{name} {t:.2f} s" for name, t in result.timings.items()) + f"; total {seconds:.2f} s",
             "wrote: " + ", ".join(str(p) for p in written)]
    return "\n".join(lines)


def main(argv: "list[str] | None" = None) -> int:
    args = build_parser().parse_args(argv)
    # The summary reports the camera and timings; log lines would only interleave with the progress bar.
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    try:
        return run(args)
    except InputError as error:
        print(f"recon-mesh: error: {error}", file=sys.stderr)
        return 2
    except (OSError, RuntimeError) as error:
        print(f"recon-mesh: failed: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
