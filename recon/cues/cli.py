"""``recon-cues IMAGES_DIR OUT --format monosdf|sdfstudio|nerfstudio|dn-splatter``: cues for NeRF/SDF pipelines.

Cameras come from ``--colmap DIR`` (a sparse model, text or binary),
``--transforms FILE`` (nerfstudio), or nowhere (single images: identity
pose, focal estimated from the cues); images are matched to them by their
path relative to IMAGES_DIR, as COLMAP names them. Cues come from
GeoWizard, or from ``--depth-dir``/``--normal-dir`` holding
``<relative path without suffix>.npy`` at the image resolution.
Predictions are cached in ``OUT/.cue_cache/``, keyed on each image's
content and every predictor setting, so an interrupted run resumes where
it stopped and a run with other settings predicts again. With COLMAP
points, each frame's depth is aligned to them (scene units) unless
``--no-align``. Every file of the export is checked against the inputs
before any work starts, and the export appears complete or not at all.

Exit status: 0 done, 1 failed, 2 bad input or options, 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path, PurePosixPath

import numpy as np

from recon.cli_common import (
    IMAGE_SUFFIXES,
    ArgumentParser,
    add_common_arguments,
    add_normal_convention_argument,
    configure_logging,
    convention_error,
    positive_int,
    run_cli,
)
from recon.errors import InputError

PROG = "recon-cues"
CACHE_FOLDER = ".cue_cache"


def build_parser() -> argparse.ArgumentParser:
    from geowizard.config import DOMAINS, PredictorConfig
    from recon import __version__
    from recon.cues import WRITERS

    parser = ArgumentParser(
        prog=PROG,
        description=__doc__.split("\n\n")[0],
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s (geowizard-recon) {__version__}")
    parser.add_argument("images", type=Path, help="folder of images (sub-folders included)")
    parser.add_argument("out", type=Path, help="output folder")
    parser.add_argument("--format", required=True, choices=list(WRITERS), help="the consumer's layout")
    cameras = parser.add_mutually_exclusive_group()
    cameras.add_argument("--colmap", type=Path, help="COLMAP sparse model folder (e.g. sparse/0)")
    cameras.add_argument("--transforms", type=Path, help="nerfstudio transforms.json")
    parser.add_argument("--depth-dir", type=Path, help="existing depth cues: <relative path>.npy (H, W)")
    parser.add_argument(
        "--depth-kind",
        choices=["affine", "metric"],
        default="affine",
        help="kind of the --depth-dir maps (GeoWizard's are affine; default: %(default)s)",
    )
    parser.add_argument("--normal-dir", type=Path, help="existing normal cues: <relative path>.npy (H, W, 3)")
    add_normal_convention_argument(parser, "the --normal-dir maps")
    parser.add_argument(
        "--size",
        type=positive_int,
        nargs=2,
        metavar=("W", "H"),
        help="centre crop + resize (MonoSDF default 384 384; others: native size)",
    )
    parser.add_argument("--scan-id", type=positive_int, default=1, help="MonoSDF scan number (default: 1)")
    parser.add_argument("--scene-type", choices=["indoor", "object"], default="indoor", help="SDFStudio scene box")
    parser.add_argument(
        "--normal-encoding",
        choices=["omnidata", "opengl"],
        default="omnidata",
        help="dn-splatter normal PNGs (default: omnidata)",
    )
    parser.add_argument("--no-align", action="store_true", help="do not align depth to the COLMAP points")
    parser.add_argument(
        "--domain",
        choices=DOMAINS,
        default="indoor",
        help="GeoWizard scene domain (default: %(default)s)",
    )
    add_common_arguments(parser)
    PredictorConfig.add_arguments(parser)
    return parser


# --------------------------------------------------------------------------- inputs


def list_images(folder: Path, ours: set[Path]) -> dict[str, Path]:
    """Images under ``folder`` by relative path ('/' separators), skipping hidden entries and ``ours``."""
    if not folder.is_dir():
        raise InputError("no such image folder", folder)
    images = {}
    for path in sorted(folder.rglob("*")):
        relative = path.relative_to(folder)
        if any(part.startswith(".") for part in relative.parts) or not path.is_file():
            continue
        if path.suffix.lower() not in IMAGE_SUFFIXES or path.resolve() in ours:
            continue
        images[relative.as_posix()] = path
    if not images:
        raise InputError("no images in the folder", folder)
    return images


def earlier_outputs(args) -> set[Path]:
    """The files an earlier export of this format wrote into OUT (from its frames.json), resolved.

    They are never taken as inputs, so an export into (or beside) its own image folder can be rerun.
    """
    import json

    from recon.cues import planned_files
    from recon.cues.frames import FRAME_NAMES_FILE

    options = writer_options(args)
    for record in planned_files(args.format, args.out, 0, **options):
        if record.name == FRAME_NAMES_FILE and record.is_file():
            try:
                count = len(json.loads(record.read_text())["frames"])
            except (OSError, ValueError, KeyError, TypeError, RecursionError):
                return set()
            return {p.resolve() for p in planned_files(args.format, args.out, count, **options)}
    return set()


def camera_source(args, images: dict[str, Path]):
    """Views by relative path and the scene points (a CameraSource), or None without cameras."""
    from recon.cues.cameras import cameras_from_colmap, cameras_from_transforms

    if args.colmap is not None:
        source = cameras_from_colmap(args.colmap)
    elif args.transforms is not None:
        source = cameras_from_transforms(args.transforms, args.images)
    else:
        return None
    missing = [name for name in images if name not in source.views]
    if missing:
        hint = ""
        by_file_name = {PurePosixPath(view).name: view for view in source.views}
        if PurePosixPath(missing[0]).name in by_file_name:
            hint = f" (the model has {by_file_name[PurePosixPath(missing[0]).name]!r}: names are matched by path)"
        raise InputError(
            f"no camera for {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}{hint}",
            args.colmap or args.transforms,
        )
    return source


def cue_files(args, images: dict[str, Path]) -> dict[str, dict[str, Path]]:
    """The --depth-dir/--normal-dir file of each image; two images that would share one are refused."""
    files: dict[str, dict[str, Path]] = {name: {} for name in images}
    for label, folder in (("depth", args.depth_dir), ("normal", args.normal_dir)):
        if folder is None:
            continue
        if not folder.is_dir():
            raise InputError(f"no such {label} folder", folder)
        owners: dict[Path, str] = {}
        for name in images:
            path = folder / PurePosixPath(name).with_suffix(".npy")
            if path in owners:
                raise InputError(
                    f"{owners[path]} and {name} would both read the {label} cue {path.name}: rename one of the images",
                    path,
                )
            owners[path] = name
            files[name][label] = path
    return files


def check_plan(args, images: dict[str, Path], cues: dict) -> None:
    """Every file the export may write, checked against every input before any work."""
    from recon.cues import planned_files
    from recon.outputs import check_outputs

    inputs = list(images.values()) + [p for entry in cues.values() for p in entry.values()]
    for model in (args.colmap, args.transforms):
        if model is not None:
            inputs += [model] if model.is_file() else [p for p in model.glob("*") if p.is_file()]
    check_outputs(planned_files(args.format, args.out, len(images), **writer_options(args)), inputs)


def writer_options(args) -> dict:
    if args.size and args.format in ("nerfstudio", "dn-splatter"):
        raise InputError(f"--size is not supported for {args.format} (it uses the images' resolution)")
    if args.format == "monosdf":
        return {"scan_id": args.scan_id, "size": tuple(args.size) if args.size else (384, 384)}
    if args.format == "sdfstudio":
        return {"scene_type": args.scene_type, "size": tuple(args.size) if args.size else None}
    if args.format == "dn-splatter":
        return {"normal_encoding": args.normal_encoding}
    return {}


# --------------------------------------------------------------------------- per-frame cues


class Predictor:
    """GeoWizard, loaded on first use, with the settings-keyed cache in front of it."""

    def __init__(self, args) -> None:
        from geowizard.config import PredictorConfig
        from recon import __version__
        from recon.cues.cache import PredictionCache

        self.config = PredictorConfig.from_args(args)
        self.domain = args.domain
        self.max_pixels = args.max_pixels
        self.quiet = args.quiet
        self.predict = None
        try:
            _, identity = self.config.locate()
        except FileNotFoundError as error:  # CheckpointNotFoundError: say how to get it
            raise InputError(str(error)) from None
        settings = {
            **self.config.settings(),
            "checkpoint_identity": identity,
            "domain": self.domain,
            "toolkit": __version__,
        }
        settings.pop("device")  # the same prediction on any device
        self.cache = PredictionCache(args.out / CACHE_FOLDER, settings)

    def __call__(self, path: Path, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        cached = self.cache.load(path, shape)
        if cached is not None:
            return cached
        from recon.io import open_image

        if self.predict is None:  # the model loads only when an image is not in the cache
            self.predict = self.config.load_predictor(progress=not self.quiet)
        prediction = self.predict(open_image(path, max_pixels=self.max_pixels), domain=self.domain)
        self.cache.save(path, prediction.depth, prediction.normal)
        return prediction.depth, prediction.normal


def frame_cues(args, name: str, path: Path, shape, files: dict, predict) -> tuple[np.ndarray, np.ndarray]:
    """(depth, normals_cv) of one frame: from the cue folders, the cache, or the predictor."""
    from recon.io import read_normals, read_npy

    depth = normal = None
    if "depth" in files:
        depth = read_npy(files["depth"], "H W", name="depth cue", max_pixels=args.max_pixels)
    if "normal" in files:
        normal = read_normals(files["normal"], args.normal_convention, max_pixels=args.max_pixels)
    for label, cue in (("depth", depth), ("normal", normal)):
        if cue is not None and cue.shape[:2] != tuple(shape):
            raise InputError(
                f"frame {name}: the {label} cue is {cue.shape[1]}x{cue.shape[0]}, the image is {shape[1]}x{shape[0]}",
                files[label],
            )
    if depth is None or normal is None:
        predicted_depth, predicted_normal = predict(path, shape)
        depth = predicted_depth if depth is None else depth
        normal = predicted_normal if normal is None else normal
    return np.asarray(depth, np.float32), np.asarray(normal, np.float32)


def build_frames(args, images: dict[str, Path], source, cues: dict):
    from tqdm import tqdm

    from recon.cues.align import align_depth_to_points
    from recon.cues.frames import CueFrame
    from recon.io import read_image
    from recon.plausibility import diagnose_normals, normalize_normals
    from recon.scale_shift import fit_depth_geometry

    needs_prediction = args.depth_dir is None or args.normal_dir is None
    predict = Predictor(args) if needs_prediction else None
    depth_kind = args.depth_kind if args.depth_dir else "affine"
    frames, alignments = [], []
    for name, path in tqdm(images.items(), desc=PROG, disable=args.quiet):
        image, alpha = read_image(path, max_pixels=args.max_pixels)
        depth, normal = frame_cues(args, name, path, image.shape[:2], cues[name], predict)
        normal, has_normal, _ = normalize_normals(normal)
        if args.normal_dir is not None:
            problem = diagnose_normals(normal, args.normal_convention, alpha, depth=depth)
            if problem is not None:
                raise InputError(f"frame {name}: {convention_error(problem)}", cues[name]["normal"])
        mask = has_normal if alpha is None else alpha & has_normal
        if source is not None:
            view = source.views[name]
            if view.intrinsics.size != (image.shape[1], image.shape[0]):
                raise InputError(
                    f"frame {name}: the camera is {view.intrinsics.width}x{view.intrinsics.height}, the "
                    f"image is {image.shape[1]}x{image.shape[0]}",
                    path,
                )
            intrinsics, c2w, observed = view.intrinsics, view.c2w, view.points
        else:
            try:
                intrinsics = fit_depth_geometry(depth, normal, None, mask).intrinsics
            except ValueError as error:
                raise InputError(f"frame {name}: the focal length cannot be estimated ({error})", path) from None
            c2w, observed = np.eye(4), None
        frame = CueFrame(name, image, depth, normal, intrinsics, c2w, None if mask.all() else mask)
        if observed is not None and not args.no_align:
            alignments.append(align_depth_to_points(frame, observed, depth_kind))
        frames.append(frame)
    if not alignments:
        return frames, depth_kind
    if any(fit is None for fit in alignments):
        # Aligning only some frames would mix units across the export.
        print(f"{PROG}: warning: some frames see too few COLMAP points to align; depth left unaligned", file=sys.stderr)
        return frames, depth_kind
    aligned = [replace(f, depth=(a * f.depth + b).astype(np.float32)) for f, (a, b) in zip(frames, alignments)]
    return aligned, "metric"


# --------------------------------------------------------------------------- running


def run(args) -> int:
    from recon.cues import CueScene, export_cues

    images = list_images(args.images, earlier_outputs(args))
    source = camera_source(args, images)
    cues = cue_files(args, images)
    options = writer_options(args)
    check_plan(args, images, cues)
    frames, depth_kind = build_frames(args, images, source, cues)
    points = source.points if source is not None else None
    colors = source.point_colors if source is not None else None
    scene = CueScene.create(frames, depth_kind, points, colors)
    written, next_step = export_cues(scene, args.out, args.format, **options)
    if not args.quiet:
        print(
            f"wrote {len(written)} files for {len(frames)} frames to {args.out} "
            f"(depth: {depth_kind}{', aligned to COLMAP points' if depth_kind == 'metric' and args.colmap else ''})"
        )
        print(f"next: {next_step}")
    return 0


def main(argv: "list[str] | None" = None) -> int:
    args = build_parser().parse_intermixed_args(argv)
    configure_logging(PROG, args.quiet)
    return run_cli(PROG, lambda: run(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
