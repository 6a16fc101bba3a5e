"""Reading COLMAP sparse models (text or binary): cameras, image poses, 3-D points.

Conventions on the way in: COLMAP stores world-to-camera poses in the
OpenCV camera frame and intrinsics with the centre of the top-left pixel at
(0.5, 0.5); :class:`ColmapImage.c2w` is camera-to-world (OpenCV) and the
intrinsics are converted to the toolkit's integer-centre convention.
Supported camera models: SIMPLE_PINHOLE, PINHOLE, and OPENCV without
distortion (an undistorted model); distorted cameras must be undistorted
first (``colmap image_undistorter``). Hand-written (about a hundred lines)
rather than a dependency on pycolmap, a large compiled package, for three
file formats that have not changed in years.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.camera import Intrinsics

# COLMAP camera model ids and parameter counts (colmap/src/colmap/sensor/models.h).
_MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
           4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
           8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12)}


@dataclass(frozen=True)
class ColmapImage:
    """One registered image: ``c2w`` (4, 4) OpenCV camera-to-world, observed 3-D point ids."""

    name: str
    camera_id: int
    c2w: np.ndarray
    point3d_ids: np.ndarray


@dataclass(frozen=True)
class ColmapModel:
    cameras: dict[int, Intrinsics]
    images: list[ColmapImage]
    points: dict[int, np.ndarray]

    def image(self, name: str) -> ColmapImage:
        for image in self.images:
            if image.name == name or Path(image.name).stem == name:
                return image
        raise KeyError(f"image {name!r} is not in the COLMAP model")

    def points_of(self, image: ColmapImage) -> np.ndarray:
        """(N, 3) world points observed by ``image``."""
        ids = [i for i in image.point3d_ids if i >= 0 and i in self.points]
        return np.array([self.points[i] for i in ids]).reshape(-1, 3)


def read_colmap_model(folder: "str | Path") -> ColmapModel:
    """Read ``cameras``, ``images`` and ``points3D`` from ``folder`` (``.bin`` preferred over ``.txt``)."""
    folder = Path(folder)
    if (folder / "cameras.bin").is_file():
        return ColmapModel(_cameras_bin(folder / "cameras.bin"), _images_bin(folder / "images.bin"),
                           _points_bin(folder / "points3D.bin") if (folder / "points3D.bin").is_file() else {})
    if (folder / "cameras.txt").is_file():
        return ColmapModel(_cameras_txt(folder / "cameras.txt"), _images_txt(folder / "images.txt"),
                           _points_txt(folder / "points3D.txt") if (folder / "points3D.txt").is_file() else {})
    raise FileNotFoundError(f"{folder}: no COLMAP model (cameras.bin or cameras.txt)")


def _intrinsics(model: str, width: int, height: int, params: np.ndarray) -> Intrinsics:
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = params
        fx = fy = f
    elif model == "PINHOLE":
        fx, fy, cx, cy = params
    elif model == "OPENCV" and np.allclose(params[4:], 0.0):
        fx, fy, cx, cy = params[:4]
    else:
        raise ValueError(f"COLMAP camera model {model} with parameters {list(params)} is not supported: "
                         "undistort the images first (colmap image_undistorter) to get PINHOLE cameras")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(width), int(height)).from_half_pixel()


def _c2w(qvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    w, x, y, z = qvec / np.linalg.norm(qvec)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ tvec
    return c2w


def _data_lines(path: Path):
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            yield line.split()


def _cameras_txt(path: Path) -> dict[int, Intrinsics]:
    return {int(f[0]): _intrinsics(f[1], int(f[2]), int(f[3]), np.array(f[4:], float)) for f in _data_lines(path)}


def _images_txt(path: Path) -> list[ColmapImage]:
    lines = [line for line in path.read_text().splitlines() if not line.startswith("#")]
    images = []
    # Two lines per image: pose line, then the 2-D observations (possibly empty).
    for pose, observations in zip(lines[0::2], lines[1::2]):
        f = pose.split()
        if not f:
            continue
        obs = np.array(observations.split(), float).reshape(-1, 3)
        images.append(ColmapImage(" ".join(f[9:]), int(f[8]), _c2w(np.array(f[1:5], float), np.array(f[5:8], float)),
                                  obs[:, 2].astype(np.int64)))
    return images


def _points_txt(path: Path) -> dict[int, np.ndarray]:
    return {int(f[0]): np.array(f[1:4], float) for f in _data_lines(path)}


def _read(f, fmt: str):
    return struct.unpack("<" + fmt, f.read(struct.calcsize("<" + fmt)))


def _cameras_bin(path: Path) -> dict[int, Intrinsics]:
    cameras = {}
    with open(path, "rb") as f:
        (count,) = _read(f, "Q")
        for _ in range(count):
            camera_id, model_id, width, height = _read(f, "iiQQ")
            model, n_params = _MODELS[model_id]
            cameras[camera_id] = _intrinsics(model, width, height, np.array(_read(f, "d" * n_params)))
    return cameras


def _images_bin(path: Path) -> list[ColmapImage]:
    images = []
    with open(path, "rb") as f:
        (count,) = _read(f, "Q")
        for _ in range(count):
            values = _read(f, "idddddddi")
            name = b""
            while (char := f.read(1)) != b"\0":
                name += char
            (n_points,) = _read(f, "Q")
            obs = np.array(_read(f, "ddq" * n_points)).reshape(-1, 3)
            images.append(ColmapImage(name.decode(), values[8], _c2w(np.array(values[1:5]), np.array(values[5:8])),
                                      obs[:, 2].astype(np.int64)))
    return images


def _points_bin(path: Path) -> dict[int, np.ndarray]:
    points = {}
    with open(path, "rb") as f:
        (count,) = _read(f, "Q")
        for _ in range(count):
            values = _read(f, "QdddBBBd")
            (track,) = _read(f, "Q")
            f.read(8 * track)
            points[values[0]] = np.array(values[1:4])
    return points
