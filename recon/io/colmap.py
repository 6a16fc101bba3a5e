"""Reading COLMAP sparse models (text or binary): cameras, image poses, 3-D points.

Conventions on the way in: COLMAP stores world-to-camera poses in the
OpenCV camera frame and intrinsics with the centre of the top-left pixel at
(0.5, 0.5); :class:`ColmapImage.c2w` is camera-to-world (OpenCV) and the
intrinsics are converted to the toolkit's integer-centre convention.
Supported camera models: SIMPLE_PINHOLE, PINHOLE, and OPENCV without
distortion (an undistorted model); distorted cameras must be undistorted
first (``colmap image_undistorter``). Hand-written rather than a dependency
on pycolmap, a large compiled package, for three file formats that have not
changed in years.

The readers trust nothing in the files: every count of the binary format
is checked against the bytes that remain before anything is allocated,
every read is counted, and the end of the file is an error wherever a
record is incomplete. Non-finite or zero quaternions, non-finite
translations, points or intrinsics, unknown camera ids and duplicate ids or
image names are refused with the file and the record named
(:class:`recon.errors.InputError`).
"""

from __future__ import annotations

import mmap
import struct
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from recon.core.camera import Intrinsics
from recon.errors import InputError

# COLMAP camera model ids and parameter counts (colmap/src/colmap/sensor/models.h).
_MODELS = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
}
_PARAMS_BY_NAME = dict(_MODELS.values())


@dataclass(frozen=True)
class ColmapImage:
    """One registered image.

    Attributes
    ----------
    name : str
        Path relative to the image folder, with '/' separators, as COLMAP stores it.
    camera_id : int
    c2w : (4, 4) float64
        Camera-to-world, OpenCV camera axes.
    point3d_ids : (N,) int64
        Ids of the 3-D points it observes (-1: none).
    """

    name: str
    camera_id: int
    c2w: np.ndarray
    point3d_ids: np.ndarray


@dataclass(frozen=True)
class ColmapModel:
    """Cameras by id, images in file order, points by id ((3,) float64 world coordinates)."""

    cameras: dict[int, Intrinsics]
    images: list[ColmapImage]
    points: dict[int, np.ndarray]
    point_colors: dict[int, np.ndarray]

    def image(self, name: str) -> ColmapImage:
        """The image whose relative path is ``name`` ('/' separators)."""
        wanted = PurePosixPath(name)
        for image in self.images:
            if PurePosixPath(image.name) == wanted:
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
        cameras, images = _cameras_bin(folder / "cameras.bin"), _images_bin(folder / "images.bin")
        points, colors = _points_bin(folder / "points3D.bin") if (folder / "points3D.bin").is_file() else ({}, {})
        label = folder / "images.bin"
    elif (folder / "cameras.txt").is_file():
        cameras, images = _cameras_txt(folder / "cameras.txt"), _images_txt(folder / "images.txt")
        points, colors = _points_txt(folder / "points3D.txt") if (folder / "points3D.txt").is_file() else ({}, {})
        label = folder / "images.txt"
    else:
        raise InputError("no COLMAP model (cameras.bin or cameras.txt) in the folder", folder)
    for image in images:
        if image.camera_id not in cameras:
            raise InputError(
                f"image {image.name!r} uses camera id {image.camera_id}, which the model does not "
                f"define (cameras: {sorted(cameras)[:10]})",
                label,
            )
    return ColmapModel(cameras, images, points, colors)


# --------------------------------------------------------------------------- records


def _intrinsics(model: str, width: int, height: int, params: np.ndarray, path: Path, camera_id: int) -> Intrinsics:
    where = f"camera {camera_id}"
    if not np.all(np.isfinite(params)):
        raise InputError(f"{where} has non-finite parameters {list(params)}", path)
    if not (0 < width < 1 << 20 and 0 < height < 1 << 20):
        raise InputError(f"{where} has an implausible size {width}x{height}", path)
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = params
        fx = fy = f
    elif model == "PINHOLE":
        fx, fy, cx, cy = params
    elif model == "OPENCV" and np.allclose(params[4:], 0.0):
        fx, fy, cx, cy = params[:4]
    else:
        raise InputError(
            f"{where}: COLMAP camera model {model} with parameters {list(params)} is not supported; "
            "undistort the images first (colmap image_undistorter) to get PINHOLE cameras",
            path,
        )
    if not (fx > 0 and fy > 0):
        raise InputError(f"{where} has non-positive focal lengths {fx}, {fy}", path)
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(width), int(height)).from_half_pixel()


def _c2w(qvec: np.ndarray, tvec: np.ndarray, path: Path, name: str) -> np.ndarray:
    norm = float(np.linalg.norm(qvec))
    if not (np.all(np.isfinite(qvec)) and norm > 1e-8):
        raise InputError(f"image {name!r} has an unusable rotation quaternion {list(qvec)} (zero or non-finite)", path)
    if not np.all(np.isfinite(tvec)):
        raise InputError(f"image {name!r} has a non-finite translation {list(tvec)}", path)
    w, x, y, z = qvec / norm
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ tvec
    return c2w


def _image_name(raw: str, path: Path) -> str:
    """A relative image path with '/' separators; names that leave the image folder are refused."""
    name = raw.replace("\\", "/")
    parts = PurePosixPath(name).parts
    if not name or name.startswith("/") or ".." in parts or (parts and ":" in parts[0]):
        raise InputError(f"image name {raw!r} is not a path inside the image folder", path)
    return str(PurePosixPath(name))


def _add_unique(table: dict, key, value, what: str, path: Path) -> None:
    if key in table:
        raise InputError(f"{what} {key!r} appears twice", path)
    table[key] = value


def _unique_images(images: list[ColmapImage], path: Path) -> list[ColmapImage]:
    names: dict = {}
    for image in images:
        _add_unique(names, image.name, image, "image", path)
    return images


def _check_point(point_id: int, xyz: np.ndarray, path: Path) -> np.ndarray:
    if not np.all(np.isfinite(xyz)):
        raise InputError(f"3-D point {point_id} has non-finite coordinates {list(xyz)}", path)
    return xyz


# --------------------------------------------------------------------------- text format


def _text_lines(path: Path):
    """(line number, line) of a text file, streamed; refuses what is not a regular file or not text."""
    _check_model_file(path)
    try:
        with open(path, encoding="utf-8") as f:
            for number, line in enumerate(f, 1):
                yield number, line.rstrip("\n")
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"not a readable COLMAP text file ({error})", path) from None


def _text_records(path: Path):
    """(line number, fields) of every data line; comments and blank lines skipped."""
    for number, line in _text_lines(path):
        if line.strip() and not line.lstrip().startswith("#"):
            yield number, line.split()


def _check_model_file(path: Path) -> None:
    if not path.exists():
        raise InputError("missing file of the COLMAP model", path)
    if not path.is_file():
        raise InputError("not a regular file", path)  # a pipe or a device would block or never end


def _numbers(fields: list[str], kind, path: Path, number: int) -> list:
    try:
        return [kind(f) for f in fields]
    except ValueError:
        raise InputError(f"line {number}: expected numbers, got {' '.join(fields)[:80]!r}", path) from None


def _cameras_txt(path: Path) -> dict[int, Intrinsics]:
    cameras: dict[int, Intrinsics] = {}
    for number, f in _text_records(path):
        if len(f) < 4 or f[1] not in _PARAMS_BY_NAME or len(f) != 4 + _PARAMS_BY_NAME[f[1]]:
            raise InputError(
                f"line {number}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {' '.join(f)[:80]!r}", path
            )
        camera_id, width, height = _numbers([f[0], f[2], f[3]], int, path, number)
        params = np.array(_numbers(f[4:], float, path, number))
        _add_unique(cameras, camera_id, _intrinsics(f[1], width, height, params, path, camera_id), "camera id", path)
    return cameras


def _images_txt(path: Path) -> list[ColmapImage]:
    lines = list(_text_lines(path))
    # Two lines per image: the pose, then its 2-D observations (possibly empty). Comments may only
    # precede the records, so blank observation lines must keep their place.
    numbered = [(i, line) for i, line in lines if not line.lstrip().startswith("#")]
    while numbered and not numbered[-1][1].strip():
        numbered.pop()
    images = []
    for (number, pose), (obs_number, observations) in zip(numbered[0::2], numbered[1::2] + [(None, "")]):
        f = pose.split()
        if not f:  # each image is exactly two lines: a blank one here shifts every record after it
            raise InputError(
                f"line {number}: a blank line where an image record (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME) "
                "should be; every image takes exactly two lines, the second its observations (possibly empty)",
                path,
            )
        if len(f) < 10:
            raise InputError(
                f"line {number}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {pose.strip()[:80]!r}", path
            )
        values = _numbers(f[1:8], float, path, number)
        (camera_id,) = _numbers([f[8]], int, path, number)
        name = _image_name(" ".join(f[9:]), path)
        obs_fields = observations.split()
        if len(obs_fields) % 3:
            raise InputError(f"line {obs_number}: observations come in triples X Y POINT3D_ID", path)
        ids = np.array(_numbers(obs_fields[2::3], int, path, obs_number or number), dtype=np.int64)
        c2w = _c2w(np.array(values[:4]), np.array(values[4:7]), path, name)
        images.append(ColmapImage(name, camera_id, c2w, ids))
    return _unique_images(images, path)


def _points_txt(path: Path) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    points: dict[int, np.ndarray] = {}
    colors: dict[int, np.ndarray] = {}
    for number, f in _text_records(path):
        if len(f) < 8:
            raise InputError(
                f"line {number}: expected POINT3D_ID X Y Z R G B ERROR TRACK..., got {' '.join(f)[:80]!r}", path
            )
        (point_id,) = _numbers(f[:1], int, path, number)
        xyz = np.array(_numbers(f[1:4], float, path, number))
        rgb = np.clip(_numbers(f[4:7], int, path, number), 0, 255).astype(np.uint8)
        _add_unique(points, point_id, _check_point(point_id, xyz, path), "3-D point id", path)
        colors[point_id] = rgb
    return points, colors


# --------------------------------------------------------------------------- binary format


class _Reader:
    """Counted little-endian reads from the bytes of a file; reading past the end is an InputError."""

    def __init__(self, path: Path) -> None:
        _check_model_file(path)
        try:
            with open(path, "rb") as f:
                # Mapped, not read: a model file costs no memory beyond what its records hold.
                self.raw = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if path.stat().st_size else b""
        except OSError as error:
            raise InputError(f"not a readable file ({error})", path) from None
        self.path = path
        self.pos = 0

    @property
    def remaining(self) -> int:
        return len(self.raw) - self.pos

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if size > self.remaining:
            raise InputError(
                f"truncated at byte {self.pos} (a record needs {size} more bytes, {self.remaining} left)", self.path
            )
        values = struct.unpack_from("<" + fmt, self.raw, self.pos)
        self.pos += size
        return values

    def array(self, dtype: str, count: int, record_bytes: int) -> np.ndarray:
        """``count`` records of ``record_bytes`` each as a numpy array of ``dtype``, after checking they fit."""
        if count * record_bytes > self.remaining:
            raise InputError(
                f"at byte {self.pos} a count of {count} records ({count * record_bytes} bytes) exceeds "
                f"the {self.remaining} bytes left in the file",
                self.path,
            )
        array = np.frombuffer(self.raw, dtype=np.dtype(dtype), count=count, offset=self.pos).copy()
        self.pos += count * record_bytes
        return array

    def count(self, record_bytes: int, what: str) -> int:
        """A uint64 count of records of at least ``record_bytes`` each, checked against the bytes left."""
        (value,) = self.take("Q")
        if value * record_bytes > self.remaining:
            raise InputError(
                f"at byte {self.pos - 8} the file claims {value} {what}, more than its remaining "
                f"{self.remaining} bytes can hold",
                self.path,
            )
        return value

    def name(self) -> str:
        end = self.raw.find(b"\0", self.pos)
        if end < 0:
            raise InputError(f"truncated at byte {self.pos} (an image name without its terminating NUL)", self.path)
        raw = self.raw[self.pos : end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(f"image name at byte {self.pos} is not UTF-8", self.path) from None

    def finish(self) -> None:
        if self.remaining:
            raise InputError(f"{self.remaining} unexpected bytes after the last record", self.path)
        if isinstance(self.raw, mmap.mmap):
            self.raw.close()


def _cameras_bin(path: Path) -> dict[int, Intrinsics]:
    reader = _Reader(path)
    cameras: dict[int, Intrinsics] = {}
    for _ in range(reader.count(24, "cameras")):
        camera_id, model_id, width, height = reader.take("iiQQ")
        if model_id not in _MODELS:
            raise InputError(f"camera {camera_id} has an unknown model id {model_id}", path)
        model, n_params = _MODELS[model_id]
        params = np.array(reader.take("d" * n_params))
        _add_unique(cameras, camera_id, _intrinsics(model, width, height, params, path, camera_id), "camera id", path)
    reader.finish()
    return cameras


def _images_bin(path: Path) -> list[ColmapImage]:
    reader = _Reader(path)
    images = []
    for _ in range(reader.count(73, "images")):  # id, pose, camera id, a one-byte name and a point count
        values = reader.take("idddddddi")
        name = _image_name(reader.name(), path)
        n_points = reader.count(24, f"observations for image {name!r}")
        observations = reader.array("<f8,<f8,<i8", n_points, 24)
        ids = observations["f2"].astype(np.int64)
        c2w = _c2w(np.array(values[1:5]), np.array(values[5:8]), path, name)
        images.append(ColmapImage(name, values[8], c2w, ids))
    reader.finish()
    return _unique_images(images, path)


def _points_bin(path: Path) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    reader = _Reader(path)
    points: dict[int, np.ndarray] = {}
    colors: dict[int, np.ndarray] = {}
    for _ in range(reader.count(51, "3-D points")):
        values = reader.take("QdddBBBd")
        track = reader.count(8, f"track entries for point {values[0]}")
        reader.array("<i4,<i4", track, 8)
        xyz = np.array(values[1:4])
        _add_unique(points, values[0], _check_point(values[0], xyz, path), "3-D point id", path)
        colors[values[0]] = np.array(values[4:7], dtype=np.uint8)
    reader.finish()
    return points, colors
