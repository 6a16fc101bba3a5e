"""``recon-cues IMAGES_DIR OUT --format monosdf|sdfstudio|nerfstudio|dn-splatter``: cues for NeRF/SDF pipelines.

Cameras come from ``--colmap DIR`` (a sparse model, text or binary),
``--transforms FILE`` (nerfstudio), or nowhere (single images: identity
pose, focal estimated from the cues). Cues come from GeoWizard, or from
``--depth-dir``/``--normal-dir`` holding ``<image stem>.npy`` at the image
resolution. Predictions are cached in ``OUT/.cue_cache/``, so an
interrupted run resumes where it stopped. With COLMAP points, each frame's
depth is aligned to them (scene units) unless ``--no-align``.

Exit status: 0 done, 2 bad input or options.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


class InputError(Exception):
    """Reported in one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    from recon.conventions import CONVENTIONS
    from recon.cues import WRITERS

    parser = argparse.ArgumentParser(prog="recon-cues", description=__doc__.split("\n\n")[0],
                                     epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("images", type=Path, help="folder of images")
    parser.add_argument("out", type=Path, help="output folder")
    parser.add_argument("--format", required=True, choices=list(WRITERS))
    cameras = parser.add_mutually_exclusive_group()
    cameras.add_argument("--colmap", type=Path, help="COLMAP sparse model folder (e.g. sparse/0)")
    cameras.add_argument("--transforms", type=Path, help="nerfstudio transforms.json")
    parser.add_argument("--depth-dir", type=Path, help="existing depth cues: <stem>.npy (H, W)")
    parser.add_argument("--depth-kind", choices=["affine", "metric"], default="affine",
                        help="kind of the --depth-dir maps (GeoWizard's are affine; default: %(default)s)")
    parser.add_argument("--normal-dir", type=Path, help="existing normal cues: <stem>.npy (H, W, 3)")
    parser.add_argument("--normal-convention", choices=sorted(CONVENTIONS), default="opencv")
    parser.add_argument("--size", type=int, nargs=2, metavar=("W", "H"),
                        help="centre crop + resize (MonoSDF default 384 384; others: native size)")
    parser.add_argument("--scan-id", type=int, default=1, help="MonoSDF scan number (default: 1)")
    parser.add_argument("--scene-type", choices=["indoor", "object"], default="indoor", help="SDFStudio scene box")
    parser.add_argument("--normal-encoding", choices=["omnidata", "opengl"], default="omnidata",
                        help="dn-splatter normal PNGs (default: omnidata)")
    parser.add_argument("--no-align", action="store_true", help="do not align depth to the COLMAP points")
    parser.add_argument("--domain", choices=["indoor", "outdoor", "object"], default="indoor")
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--ensemble", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--processing-res", type=int, default=768)
    parser.add_argument("--device", default=None)
    parser.add_argument("--quiet", action="store_true")
    return parser


def list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    images = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise InputError(f"{folder}: no images")
    return images


def camera_views(args, images: list[Path]):
    """Views by stem, and the scene points (or None)."""
    from recon.cues.cameras import cameras_from_colmap, cameras_from_transforms

    try:
        if args.colmap is not None:
            views, points = cameras_from_colmap(args.colmap)
        elif args.transforms is not None:
            views, points = cameras_from_transforms(args.transforms), None
        else:
            return None, None
    except (OSError, ValueError, KeyError) as error:
        raise InputError(str(error)) from None
    missing = [p.name for p in images if p.stem not in views]
    if missing:
        raise InputError(f"no camera for {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
    return views, points


def frame_cues(args, image_path: Path, image: np.ndarray, predict):
    """(depth, normals_cv) of one frame: from the cue folders, the cache, or the predictor."""
    from recon.conventions import convert_normals
    from recon.io import save_npy_atomic

    stem, shape = image_path.stem, image.shape[:2]
    cache = args.out / ".cue_cache"
    depth = _load_cue(args.depth_dir, stem, shape, "H W", "depth") if args.depth_dir else None
    normal = _load_cue(args.normal_dir, stem, shape, "H W 3", "normal") if args.normal_dir else None
    if normal is not None:
        normal = convert_normals(normal, args.normal_convention, "opencv")
    cached_depth, cached_normal = cache / f"{stem}_depth.npy", cache / f"{stem}_normal.npy"
    if (depth is None or normal is None) and cached_depth.is_file() and cached_normal.is_file():
        depth = np.load(cached_depth) if depth is None else depth
        normal = np.load(cached_normal) if normal is None else normal
    if depth is None or normal is None:
        prediction = predict(image_path)
        cache.mkdir(parents=True, exist_ok=True)
        save_npy_atomic(cached_depth, prediction.depth)
        save_npy_atomic(cached_normal, prediction.normal)
        depth = prediction.depth if depth is None else depth
        normal = prediction.normal if normal is None else normal
    return np.asarray(depth, np.float32), np.asarray(normal, np.float32)


def _load_cue(folder: Path, stem: str, shape, layout: str, label: str) -> np.ndarray:
    from recon.checks import check_shape

    path = folder / f"{stem}.npy"
    if not path.is_file():
        raise InputError(f"frame {stem}: no {label} cue {path}")
    cue = np.load(path)
    check_shape(cue, layout, name=f"frame {stem}: {label} cue")
    if cue.shape[:2] != tuple(shape):
        raise InputError(f"frame {stem}: {label} cue is {cue.shape[1]}x{cue.shape[0]}, the image is "
                         f"{shape[1]}x{shape[0]}")
    return cue


def make_predictor(args):
    from geowizard.loading import DEFAULT_REPO_ID, CheckpointNotFoundError
    from geowizard.pipeline import GeoWizardPipeline

    state = {}

    def predict(path: Path):
        if "pipe" not in state:  # load lazily: a fully cached or cue-given run never needs it
            try:
                state["pipe"] = GeoWizardPipeline.from_pretrained(args.checkpoint or DEFAULT_REPO_ID,
                                                                  device=args.device)
            except CheckpointNotFoundError as error:
                raise InputError(str(error)) from None
        return state["pipe"](path, domain=args.domain, steps=args.steps, ensemble=args.ensemble, seed=args.seed,
                             processing_res=args.processing_res, show_progress=False)

    return predict


def build_frames(args, images, views):
    from tqdm import tqdm

    from recon.cues.align import align_depth_to_points
    from recon.cues.frames import CueFrame
    from recon.reconstruct import load_rgb
    from recon.scale_shift import fit_depth_geometry

    predict = make_predictor(args)
    depth_kind = args.depth_kind if args.depth_dir else "affine"
    frames, alignments = [], []
    for path in tqdm(images, desc="recon-cues", disable=args.quiet):
        try:
            image, alpha = load_rgb(path)
        except (OSError, ValueError) as error:
            raise InputError(str(error)) from None
        depth, normal = frame_cues(args, path, image, predict)
        if views is not None:
            view = views[path.stem]
            if view.intrinsics.size != (image.shape[1], image.shape[0]):
                raise InputError(f"frame {path.stem}: camera is {view.intrinsics.size}, the image is "
                                 f"{image.shape[1]}x{image.shape[0]}")
            intrinsics, c2w, observed = view.intrinsics, view.c2w, view.points
        else:
            intrinsics = fit_depth_geometry(depth, normal, None, alpha).intrinsics
            c2w, observed = np.eye(4), None
        frame = CueFrame(path.stem, image, depth, normal, intrinsics, c2w, alpha)
        if observed is not None and not args.no_align:
            alignments.append(align_depth_to_points(frame, observed, depth_kind))
        frames.append(frame)
    if not alignments:
        return frames, depth_kind
    if any(fit is None for fit in alignments):
        # Aligning only some frames would mix units across the export.
        print("warning: some frames see too few COLMAP points to align; depth left unaligned", file=sys.stderr)
        return frames, depth_kind
    aligned = [replace(f, depth=(a * f.depth + b).astype(np.float32)) for f, (a, b) in zip(frames, alignments)]
    return aligned, "metric"


def run(args) -> int:
    from recon.cues import CueScene, export_cues

    images = list_images(args.images)
    views, points = camera_views(args, images)
    frames, depth_kind = build_frames(args, images, views)
    scene = CueScene.create(frames, depth_kind, points)
    options = {}
    if args.format == "monosdf":
        options = {"scan_id": args.scan_id, "size": tuple(args.size) if args.size else (384, 384)}
    elif args.format == "sdfstudio":
        options = {"scene_type": args.scene_type, "size": tuple(args.size) if args.size else None}
    elif args.format == "dn-splatter":
        options = {"normal_encoding": args.normal_encoding}
    if args.size and args.format in ("nerfstudio", "dn-splatter"):
        raise InputError(f"--size is not supported for {args.format} (it uses the images' resolution)")
    try:
        written, next_step = export_cues(scene, args.out, args.format, **options)
    except ValueError as error:
        raise InputError(str(error)) from None
    if not args.quiet:
        print(f"wrote {len(written)} files for {len(frames)} frames to {args.out} "
              f"(depth: {depth_kind}{', aligned to COLMAP points' if depth_kind == 'metric' and args.colmap else ''})")
        print(f"next: {next_step}")
    return 0


def main(argv: "list[str] | None" = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except InputError as error:
        print(f"recon-cues: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
