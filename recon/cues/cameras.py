"""Where the cameras of a cue export come from: COLMAP, a nerfstudio transforms.json, or nothing.

All sources give integer-centre intrinsics and OpenCV camera-to-world
poses, keyed by the image's path relative to the image folder ('/'
separators, suffix included), the way COLMAP names images: ``rigA/view_a.png``
and ``rigB/view_a.png`` are different images.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from recon.core.camera import Intrinsics
from recon.core.plausibility import is_rigid
from recon.cues.nerfstudio import opengl_c2w
from recon.errors import InputError
from recon.io.colmap import read_colmap_model
from recon.io.structured import stream_json


@dataclass(frozen=True, slots=True)
class CameraView:
    """intrinsics (integer pixel centres), c2w (4, 4) OpenCV, points (N, 3) world points it observes."""

    intrinsics: Intrinsics
    c2w: np.ndarray
    points: np.ndarray | None = None


@dataclass(frozen=True)
class CameraSource:
    """Views by relative image path, and the scene's world points with their colours (or None)."""

    views: Mapping[str, CameraView]
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None


def cameras_from_colmap(folder: "str | Path") -> CameraSource:
    """Views and all 3-D points (with colours) of a COLMAP sparse model (text or binary)."""
    model = read_colmap_model(folder)
    views = {}
    for image in model.images:
        K = model.cameras[image.camera_id]
        _check_camera(K, image.c2w, f"image {image.name!r}", folder)
        views[image.name] = CameraView(K, image.c2w, model.points_of(image))
    ids = list(model.points)
    points = np.array([model.points[i] for i in ids]).reshape(-1, 3)
    colors = np.array([model.point_colors.get(i, (128, 128, 128)) for i in ids], dtype=np.uint8).reshape(-1, 3)
    return CameraSource(views, points, colors)


def cameras_from_transforms(path: "str | Path", images: "str | Path | None" = None) -> CameraSource:
    """Views from a nerfstudio transforms.json (OpenGL poses, +0.5 pixel centres).

    Parameters
    ----------
    path : path-like
        The ``transforms.json``; its frames' ``file_path`` are relative to its folder.
    images : path-like, optional
        The image folder the views are keyed against (default: the
        ``transforms.json`` folder). A ``file_path`` outside it is refused.
    """
    path = Path(path)
    base = path.parent.resolve()
    images = Path(images).resolve() if images is not None else base
    meta, frames = _read_transforms(path)
    model = meta.get("camera_model", "OPENCV")
    distortion = [meta.get(k, 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2")]
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE") or any(distortion):
        raise InputError(
            f"camera model {model} with distortion {distortion} is not supported; undistort the images first", path
        )
    views: dict[str, CameraView] = {}
    for index, frame in enumerate(frames):
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            raise InputError(f"frame {index} has no 'file_path'", path)
        name = _relative_name(base / frame["file_path"], images, path, frame["file_path"])
        where = f"frame {frame['file_path']!r}"

        def value(key, kind=float):
            raw = frame.get(key, meta.get(key))  # per-frame keys override top-level ones
            try:
                number = kind(raw)
            except (TypeError, ValueError):
                raise InputError(f"{where} has no usable {key!r} (got {raw!r})", path) from None
            if not math.isfinite(number):
                raise InputError(f"{where} has a non-finite {key!r}", path)
            return number

        try:
            K = Intrinsics(
                value("fl_x"), value("fl_y"), value("cx"), value("cy"), value("w", int), value("h", int)
            ).from_half_pixel()
        except ValueError as error:
            if isinstance(error, InputError):
                raise
            raise InputError(f"{where}: {error}", path) from None
        try:
            c2w = np.array(frame.get("transform_matrix"), dtype=np.float64)
        except (TypeError, ValueError):
            c2w = np.zeros(0)
        if not is_rigid(c2w):
            raise InputError(f"{where} needs a finite rigid 4x4 'transform_matrix'", path)
        _check_camera(K, c2w, where, path)
        if name in views:
            raise InputError(f"two frames are the image {name!r}", path)
        views[name] = CameraView(K, opengl_c2w(c2w))
    if not views:
        raise InputError("the 'frames' list is empty", path)
    return CameraSource(views)


def _check_camera(K: Intrinsics, c2w: np.ndarray, where: str, path) -> None:
    from recon.core.plausibility import camera_problem

    problem = camera_problem(K, c2w)
    if problem is not None:
        raise InputError(f"{where} has {problem}: no camera a photo comes from", path)


#: A transforms.json larger than this is refused (10,000 frames take about 5 MB).
MAX_JSON_BYTES = 1 << 30


def _read_transforms(path: Path) -> tuple[dict, Iterator]:
    """A transforms.json's top-level scalar members and its frames, parsed one at a time: a long video's
    file of frames is never held parsed (:func:`recon.io.structured.stream_json`)."""
    if not path.is_file():
        raise InputError("no such transforms.json" if not path.exists() else "not a regular file", path)
    return stream_json(path, "frames", max_bytes=MAX_JSON_BYTES)


def _relative_name(target: Path, images: Path, path: Path, raw: str) -> str:
    """``target``'s path relative to ``images`` ('/' separators); outside it is refused."""
    resolved = target.resolve()
    try:
        return PurePosixPath(resolved.relative_to(images).as_posix()).as_posix()
    except ValueError:
        raise InputError(f"file_path {raw!r} lies outside the image folder {images}", path) from None
