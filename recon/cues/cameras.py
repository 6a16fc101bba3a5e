"""Where the cameras of a cue export come from: COLMAP, a nerfstudio transforms.json, or nothing.

All sources give integer-centre intrinsics and OpenCV camera-to-world
poses, keyed by image stem.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from recon.camera import Intrinsics
from recon.colmap import read_colmap_model
from recon.cues.nerfstudio import opengl_c2w


@dataclass(frozen=True)
class CameraView:
    """intrinsics (integer pixel centres), c2w (4, 4) OpenCV, points (N, 3) world points it observes."""

    intrinsics: Intrinsics
    c2w: np.ndarray
    points: Optional[np.ndarray] = None


def cameras_from_colmap(folder: "str | Path") -> tuple[dict[str, CameraView], np.ndarray]:
    """Views by image stem and all 3-D points of a COLMAP sparse model (text or binary)."""
    model = read_colmap_model(folder)
    views = {Path(image.name).stem: CameraView(model.cameras[image.camera_id], image.c2w, model.points_of(image))
             for image in model.images}
    points = np.array(list(model.points.values())).reshape(-1, 3)
    return views, points


def cameras_from_transforms(path: "str | Path") -> dict[str, CameraView]:
    """Views by image stem from a nerfstudio transforms.json (OpenGL poses, +0.5 pixel centres)."""
    path = Path(path)
    meta = json.loads(path.read_text())
    model = meta.get("camera_model", "OPENCV")
    distortion = [meta.get(k, 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2")]
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE") or any(distortion):
        raise ValueError(f"{path.name}: camera model {model} with distortion {distortion} is not supported; "
                         "undistort the images first")
    views = {}
    for frame in meta["frames"]:
        get = lambda key: frame.get(key, meta.get(key))  # noqa: E731  (per-frame keys override top-level ones)
        K = Intrinsics(float(get("fl_x")), float(get("fl_y")), float(get("cx")), float(get("cy")),
                       int(get("w")), int(get("h"))).from_half_pixel()
        views[Path(frame["file_path"]).stem] = CameraView(K, opengl_c2w(np.array(frame["transform_matrix"], float)))
    return views
