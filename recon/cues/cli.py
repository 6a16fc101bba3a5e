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
import json
import math
import os
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from recon.argtypes import positive_int
from recon.cli.common import (
    ArgumentParser,
    add_common_arguments,
    add_normal_convention_argument,
    configure_logging,
    run_cli,
)
from recon.cues.frames import first_repeat
from recon.errors import InputError
from recon.io import IMAGE_SUFFIXES
from recon.io.structured import read_json

PROG = "recon-cues"
CACHE_FOLDER = ".cue_cache"


def build_parser() -> argparse.ArgumentParser:
    from geowizard.config import DOMAINS, PredictorConfig
    from recon import __version__
    from recon.batch.options import add_batch_arguments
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
    add_batch_arguments(parser)
    return parser


# --------------------------------------------------------------------------- inputs


class ImageFolder(Mapping):
    """Images by relative path ('/' separators), in folder order; each path is made when asked."""

    def __init__(self, folder: Path, names: list[str]) -> None:
        self.folder = folder
        self._names = dict.fromkeys(sorted(names, key=_folder_order))  # a set that keeps the folder order

    def __getitem__(self, name: str) -> Path:
        if name not in self._names:
            raise KeyError(name)
        return self.path(name)

    def path(self, name: str) -> Path:
        """The path of ``name``, one of the folder's own names (not looked up)."""
        return self.folder / name

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def __repr__(self) -> str:
        return f"ImageFolder({str(self.folder)!r}, {len(self)} images)"


def _folder_order(name: str) -> str:
    """Sort key of a relative path: by its parts, as paths sort (``a/b`` before ``a-b``).

    NUL, which no name holds, sorts before every character, so comparing the names with '/' read
    as NUL compares their parts one by one; a string key costs less than a list of parts.
    """
    return name.replace("/", "\0")


def list_images(folder: Path, ours: set[Path]) -> ImageFolder:
    """Images under ``folder`` by relative path ('/' separators), skipping hidden entries and ``ours``."""
    if not folder.is_dir():
        raise InputError("no such image folder", folder)
    names: list[str] = []  # held only until stored
    # os.walk gives names, not a path object per file: a folder of 10,000 frames is listed in little memory.
    for top, folders, files in os.walk(folder):
        folders[:] = [name for name in folders if not name.startswith(".")]
        prefix = Path(top).relative_to(folder).as_posix()
        for name in files:
            if name.startswith(".") or os.path.splitext(name)[1].lower() not in IMAGE_SUFFIXES:
                continue
            path = os.path.join(top, name)
            if not os.path.isfile(path) or (ours and Path(path).resolve() in ours):
                continue
            names.append(name if prefix == "." else f"{prefix}/{name}")
    if not names:
        raise InputError("no images in the folder", folder)
    return ImageFolder(folder, names)


def earlier_outputs(args) -> set[Path]:
    """The files an earlier export of this format wrote into OUT (from its frames.json), resolved.

    They are never taken as inputs, so an export into (or beside) its own image folder can be rerun.
    """

    from recon.cues import planned_files
    from recon.cues.frames import FRAME_NAMES_FILE

    options = writer_options(args)
    for record in planned_files(args.format, args.out, 0, **options):
        if record.name == FRAME_NAMES_FILE and record.is_file():
            try:
                count = len(read_json(record)["frames"])
            except (OSError, ValueError, KeyError, TypeError, RecursionError):
                return set()
            return {p.resolve() for p in planned_files(args.format, args.out, count, **options)}
    return set()


def camera_source(args, images: ImageFolder):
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


@dataclass(frozen=True)
class CueFolders:
    """The ``--depth-dir``/``--normal-dir`` folders (None: predicted); a frame's cue file is named from its image."""

    depth: Path | None = None
    normal: Path | None = None

    def of(self, name: str) -> dict[str, Path]:
        """The cue files of the image ``name`` in each folder, by label."""
        folders = (("depth", self.depth), ("normal", self.normal))
        return {label: folder / self.cue_name(name) for label, folder in folders if folder is not None}

    @staticmethod
    def cue_name(name: str) -> str:
        """The cue file of the image ``name`` relative to a cue folder: its relative path, ``.npy`` for its suffix."""
        return PurePosixPath(name).with_suffix(".npy").as_posix()


def cue_folders(args, images: ImageFolder) -> CueFolders:
    """The cue folders, checked: each exists, and no two images would read one cue file."""
    folders = CueFolders(args.depth_dir, args.normal_dir)
    labelled = [(label, folder) for label, folder in (("depth", folders.depth), ("normal", folders.normal)) if folder]
    for label, folder in labelled:
        if not folder.is_dir():
            raise InputError(f"no such {label} folder", folder)
    if labelled:
        label, folder = labelled[0]
        twice = first_repeat((folders.cue_name(name), name) for name in images)
        if twice is not None:
            cue = folders.cue_name(twice[1])
            raise InputError(
                f"{twice[0]} and {twice[1]} would both read the {label} cue "
                f"{PurePosixPath(cue).name}: rename one of the images",
                folder / cue,
            )
    return folders


def check_plan(args, images: ImageFolder, cues: CueFolders) -> None:
    """Every file the export may write, checked against every input before any work."""
    from recon.cues import planned_files
    from recon.io.outputs import check_outputs

    def inputs() -> Iterator[Path]:
        for name, path in images.items():
            yield path
            yield from cues.of(name).values()
        for model in (args.colmap, args.transforms):
            if model is not None:
                yield from [model] if model.is_file() else [p for p in model.glob("*") if p.is_file()]

    options = writer_options(args)
    check_outputs(planned_files(args.format, args.out, len(images), **options), inputs())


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
        self.loaded, identity = self.config.resolved()  # a missing one: run_cli's one line, exit 2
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
        from recon.io.images import open_image

        if self.predict is None:  # the model loads only when an image is not in the cache
            self.predict = self.loaded.load_predictor(progress=not self.quiet)
        prediction = self.predict(open_image(path, max_pixels=self.max_pixels), domain=self.domain)
        self.cache.save(path, prediction.depth, prediction.normal)
        return prediction.depth, prediction.normal


@dataclass(frozen=True)
class CacheFillTask:
    """The prediction stage as a :mod:`recon.batch` task: each image's cache entry, locally or on Ray.

    The cache is named by a digest of the image and every setting, so it
    cannot mix settings and needs no options guard.
    """

    images: Path
    cache_folder: Path
    settings: dict
    config: object  # PredictorConfig, with the checkpoint resolved to a local folder
    domain: str
    max_pixels: int

    tool = "recon-cues predict"
    guarded = False

    def cache(self):
        from recon.cues.cache import PredictionCache

        return PredictionCache(self.cache_folder, self.settings)

    def options(self) -> dict:
        return self.settings

    def outputs(self, key: str) -> list[Path]:
        return [self.cache().path(self.images / key)]

    def check(self, item) -> None:
        from recon.io.images import image_size

        image_size(item.path, max_pixels=self.max_pixels)

    def open(self):
        from recon.io.images import open_image

        predict, cache = self.config.load_predictor(progress=False), self.cache()

        def run(item) -> None:
            prediction = predict(open_image(item.path, max_pixels=self.max_pixels), domain=self.domain)
            cache.save(item.path, prediction.depth, prediction.normal)

        return run


def fill_cache(args, images: ImageFolder, predict: Predictor) -> None:
    """Predict every image not in the cache yet (``--ray``: on Ray); failed images are listed, then refused."""
    from recon.batch import BatchItem, BatchOptions, run_batch

    settings = json.loads(predict.cache.settings_json)
    task = CacheFillTask(args.images, predict.cache.folder, settings, predict.loaded, args.domain, args.max_pixels)
    items = [BatchItem(name, path) for name, path in images.items()]
    summary = run_batch(task, items, args.out, options=BatchOptions.from_args(args), quiet=args.quiet)
    if summary.failed:
        for message in summary.failure_messages():
            print(f"{PROG}: error: {message}", file=sys.stderr)
        raise FramesFailed(summary)


class FramesFailed(Exception):
    """Some frames could not be predicted (each reported already); nothing is exported."""

    def __init__(self, summary) -> None:
        super().__init__(f"{len(summary.failed)} of {summary.inputs} frames failed; nothing was exported")
        self.exit_status = summary.exit_status


def frame_cues(args, name: str, path: Path, shape, files: dict, predict) -> tuple[np.ndarray, np.ndarray]:
    """(depth, normals_cv) of one frame: from the cue folders, the cache, or the predictor."""
    from recon.io.files import read_npy
    from recon.io.maps import read_normals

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


def read_frame_arrays(args, name: str, path: Path, files: dict, predict, *, check: bool):
    """(image, depth, normals_cv, mask or None) of one frame; ``check``: test the normal cue's convention."""
    from recon.core.plausibility import depth_problem, diagnose_normals, normalize_normals
    from recon.inputs import convention_message
    from recon.io.images import read_image

    image, alpha = read_image(path, max_pixels=args.max_pixels)
    depth, normal = frame_cues(args, name, path, image.shape[:2], files, predict)
    if check and "depth" in files:
        problem = depth_problem(depth, alpha, metric=args.depth_kind == "metric")
        if problem is not None:
            raise InputError(f"frame {name}: the depth cue is not usable: {problem}", files["depth"])
    normal, has_normal, _ = normalize_normals(normal)
    if check and args.normal_dir is not None:
        problem = diagnose_normals(normal, args.normal_convention, alpha, depth=depth)
        if problem is not None:
            raise InputError(f"frame {name}: {convention_message(problem)}", files["normal"])
    mask = has_normal if alpha is None else alpha & has_normal
    return image, depth, normal, None if mask.all() else mask


def frame_camera(args, name: str, path: Path, image, depth, normal, mask, source):
    """(intrinsics, c2w, observed world points or None) of a frame: its view, or a focal fitted to its cues."""
    from recon.core.scale_shift import fit_depth_geometry

    if source is not None:
        view = source.views[name]
        if view.intrinsics.size != (image.shape[1], image.shape[0]):
            raise InputError(
                f"frame {name}: the camera is {view.intrinsics.width}x{view.intrinsics.height}, the "
                f"image is {image.shape[1]}x{image.shape[0]}",
                path,
            )
        return view.intrinsics, view.c2w, view.points
    try:
        fit = fit_depth_geometry(depth, normal, None, np.ones(depth.shape, bool) if mask is None else mask)
    except ValueError as error:
        raise InputError(f"frame {name}: the focal length cannot be estimated ({error})", path) from None
    return fit.intrinsics, np.eye(4), None


def build_frames(args, images: ImageFolder, source, cues: CueFolders):
    """The scene's frames as a :class:`~recon.cues.frames.FrameStore` (on disk), and the kind of their depth.

    One pass reads every frame once, to fit its camera (without cameras)
    and its alignment to the COLMAP points; the store reads a frame again
    whenever a writer asks for it, so memory does not grow with the frames.
    """
    from tqdm import tqdm

    from recon.cues.align import align_depth_to_points
    from recon.cues.frames import CueFrame, FrameStore, FrameView

    needs_prediction = args.depth_dir is None or args.normal_dir is None
    predict = Predictor(args) if needs_prediction else None
    if predict is not None:
        fill_cache(args, images, predict)
    depth_kind = args.depth_kind if args.depth_dir else "affine"
    views: list[FrameView] = []
    alignments = []
    for name, path in tqdm(images.items(), desc=PROG, disable=args.quiet):
        image, depth, normal, mask = read_frame_arrays(args, name, path, cues.of(name), predict, check=True)
        intrinsics, c2w, observed = frame_camera(args, name, path, image, depth, normal, mask, source)
        frame = CueFrame(name, image, depth, normal, intrinsics, c2w, mask)
        views.append(FrameView.of(frame))
        if observed is not None and not args.no_align:
            alignments.append(align_depth_to_points(frame, observed, depth_kind))
    fits = {}
    if alignments and any(fit is None for fit in alignments):
        # Aligning only some frames would mix units across the export.
        print(f"{PROG}: warning: some frames see too few COLMAP points to align; depth left unaligned", file=sys.stderr)
    elif alignments:
        fits, depth_kind = {view.name: fit for view, fit in zip(views, alignments)}, "metric"
        check_alignments(fits, args.colmap)

    def load(view: FrameView) -> CueFrame:
        path = images.path(view.name)
        image, depth, normal, mask = read_frame_arrays(args, view.name, path, cues.of(view.name), predict, check=False)
        if view.name in fits:
            scale, shift = fits[view.name]
            depth = (scale * depth + shift).astype(np.float32)
        return CueFrame(view.name, image, depth, normal, view.intrinsics, view.c2w, mask)

    return FrameStore(views, load), depth_kind


def remove_unless_cached(out: Path) -> None:
    """Remove the folder ``out`` of a refused run, unless it holds cached predictions (a rerun reuses them)."""
    import shutil

    from recon.batch.state import STATE_FOLDER

    if out.is_dir() and all(entry.name == STATE_FOLDER for entry in out.iterdir()):
        shutil.rmtree(out, ignore_errors=True)


def check_alignments(fits: dict[str, tuple[float, float]], colmap: "Path | None") -> None:
    """Refuse alignments to the COLMAP points that cannot be right: a scale that is not positive and finite, or
    a shift beyond :data:`recon.core.plausibility.MAX_DEPTH_MAGNITUDE` (points behind the cameras, another scene)."""
    from recon.core.plausibility import MAX_DEPTH_MAGNITUDE

    for name, (scale, shift) in fits.items():
        if not (math.isfinite(scale) and 0 < scale < MAX_DEPTH_MAGNITUDE and abs(shift) < MAX_DEPTH_MAGNITUDE):
            raise InputError(
                f"frame {name}: the COLMAP points give its depth the scale {scale:.3g} and shift {shift:.3g}, "
                "which no capture has (points of another scene, or behind the cameras?); --no-align skips it",
                colmap,
            )


# --------------------------------------------------------------------------- running


def run(args) -> int:
    from recon.batch.state import RunLock, state_folder
    from recon.cues import CueScene, export_cues

    images = list_images(args.images, earlier_outputs(args))
    source = camera_source(args, images)
    cues = cue_folders(args, images)
    options = writer_options(args)
    check_plan(args, images, cues)
    fresh = not args.out.exists()
    try:
        with RunLock(state_folder(args.out)):  # one run owns OUT: its cache, its export
            frames, depth_kind = build_frames(args, images, source, cues)
            points = source.points if source is not None else None
            colors = source.point_colors if source is not None else None
            # The frames hold their cameras now; each per-frame table goes before the export.
            del source
            scene = CueScene.create(frames, depth_kind, points, colors)
            del frames
            written, next_step = export_cues(scene, args.out, args.format, **options)
    except BaseException as error:
        if fresh:  # refused before any export: an OUT made for this run goes, unless it caches predictions
            remove_unless_cached(args.out)
        if not isinstance(error, FramesFailed):
            raise
        print(f"{PROG}: {error}", file=sys.stderr)
        return error.exit_status
    if not args.quiet:
        print(
            f"wrote {len(written)} files for {len(scene.frames)} frames to {args.out} "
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
