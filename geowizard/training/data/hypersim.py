"""Hypersim (Roberts et al., ICCV 2021) in its official release layout, as training samples.

The files read, per frame ``IIII`` of camera ``XX`` of scene ``ai_VVV_NNN`` under ``root``::

    ai_VVV_NNN/images/scene_cam_XX_final_preview/frame.IIII.tonemap.jpg       the release's tone-mapped image
    ai_VVV_NNN/images/scene_cam_XX_geometry_hdf5/frame.IIII.depth_meters.hdf5 distance to the optical centre (m)
    ai_VVV_NNN/images/scene_cam_XX_geometry_hdf5/frame.IIII.normal_cam.hdf5   camera-space normals

and the per-scene cameras of ``metadata_camera_parameters.csv`` (ml-hypersim, ``contrib/mikeroberts3000``),
optionally filtered by the official split (``metadata_images_split_scene_v1.csv``).

Conversions to the toolkit's conventions:

* ``depth_meters`` is a ray length, not z-depth (apple/ml-hypersim#9): divided by the length of each
  pixel's ray at unit depth;
* ``normal_cam`` is in Hypersim's camera frame (x right, y up, z backward: the ``opengl`` convention),
  and normals of back faces point away from the camera: they are turned around and counted in
  :attr:`HypersimDataset.flipped` (the reference does the same);
* the camera is read from ``M_cam_from_uv``, which maps (u, v, 1), u and v in [-1, 1] at the image
  edges, to a camera-space ray. Scenes whose matrix is not diagonal use V-Ray's tilt-shift parameters
  (their image plane is not perpendicular to the optical axis, so "z-depth" has no pinhole meaning):
  they are skipped and listed in :attr:`HypersimDataset.skipped_scenes`, as the spec recommends.
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path

import numpy as np

from geowizard.training.data.sample import Sample
from geowizard.training.data.transforms import turned_to_camera
from recon.errors import InputError, one_line

__all__ = ["HypersimDataset", "hypersim_intrinsics", "read_hdf5"]

_DEPTH = re.compile(r"^(ai_\d{3}_\d{3})/images/scene_(cam_\d{2})_geometry_hdf5/frame\.(\d{4})\.depth_meters\.hdf5$")
_CAMERA_KEYS = [f"M_cam_from_uv_{i}{j}" for i in range(3) for j in range(3)]


def hypersim_intrinsics(row: dict[str, str]):
    """The :class:`recon.core.camera.Intrinsics` of a ``metadata_camera_parameters.csv`` row, or None for a
    tilt-shift camera (a ``M_cam_from_uv`` that is not diag(a, b, -1))."""
    from recon.core.camera import Intrinsics

    matrix = np.array([float(row[key]) for key in _CAMERA_KEYS]).reshape(3, 3)
    width, height = int(float(row["settings_output_img_width"])), int(float(row["settings_output_img_height"]))
    if not (np.allclose(matrix - np.diag(np.diag(matrix)), 0, atol=1e-9) and np.isclose(matrix[2, 2], -1)):
        return None
    # x/z at column c is a·u with u = (2c + 1)/W - 1 (integer pixel centres): fx = W / 2a, cx = (W - 1) / 2.
    return Intrinsics(width / (2 * matrix[0, 0]), height / (2 * matrix[1, 1]), (width - 1) / 2, (height - 1) / 2,
                      width, height)  # fmt: skip


class HypersimDataset:
    """The frames of a Hypersim download as :class:`Sample` objects (indoor, planar depth, OpenCV normals).

    Parameters
    ----------
    root : path
        The folder holding the ``ai_VVV_NNN`` scene folders.
    camera_parameters : path
        ``metadata_camera_parameters.csv``.
    split_file : path, optional
        ``metadata_images_split_scene_v1.csv``: keep only the frames of ``split`` in the public release.
    split : {'train', 'val', 'test'}
    """

    def __init__(
        self,
        root: "str | os.PathLike[str]",
        camera_parameters: "str | os.PathLike[str]",
        *,
        split_file: "str | os.PathLike[str] | None" = None,
        split: str = "train",
    ) -> None:
        self.root = Path(root)
        cameras = {row["scene_name"]: row for row in _read_csv(Path(camera_parameters), ["scene_name", *_CAMERA_KEYS])}
        frames = self._frames()
        if split_file is not None:
            chosen = {
                (row["scene_name"], row["camera_name"], f"{int(row['frame_id']):04d}")
                for row in _read_csv(Path(split_file), ["scene_name", "camera_name", "frame_id"])
                if row.get("included_in_public_release", "True") == "True" and row.get("split_partition_name") == split
            }
            frames = [frame for frame in frames if frame in chosen]
        missing = sorted({scene for scene, _, _ in frames} - set(cameras))
        if missing:
            raise InputError(f"no camera for the scenes {', '.join(missing[:3])}", camera_parameters)
        self.intrinsics = {scene: hypersim_intrinsics(cameras[scene]) for scene in {s for s, _, _ in frames}}
        self.skipped_scenes = sorted(scene for scene, K in self.intrinsics.items() if K is None)
        self.frames = [frame for frame in frames if self.intrinsics[frame[0]] is not None]
        if not self.frames:
            raise InputError("no Hypersim frame with a pinhole camera here", self.root)
        self.flipped: dict[str, int] = {}

    def _frames(self) -> list[tuple[str, str, str]]:
        found = []
        for path in sorted(self.root.glob("ai_*/images/scene_cam_*_geometry_hdf5/frame.*.depth_meters.hdf5")):
            match = _DEPTH.match(path.relative_to(self.root).as_posix())
            if match:
                found.append(match.groups())
        if not found:
            raise InputError("no Hypersim depth_meters.hdf5 files (ai_*/images/scene_cam_*_geometry_hdf5/)", self.root)
        lacking = [f for f in found if not all(p.is_file() for p in self.files(f).values())]
        if lacking:
            scene, camera, frame = lacking[0]
            absent = next(p for p in self.files(lacking[0]).values() if not p.is_file())
            raise InputError(
                f"{len(lacking)} frames lack their image or normals, e.g. {scene} {camera} {frame}", absent
            )
        return found

    def files(self, frame: tuple[str, str, str]) -> dict[str, Path]:
        """The image, depth and normal files of ``frame`` = (scene, camera, frame id)."""
        scene, camera, index = frame
        images = self.root / scene / "images"
        geometry = images / f"scene_{camera}_geometry_hdf5"
        return {
            "rgb": images / f"scene_{camera}_final_preview" / f"frame.{index}.tonemap.jpg",
            "depth": geometry / f"frame.{index}.depth_meters.hdf5",
            "normal": geometry / f"frame.{index}.normal_cam.hdf5",
        }

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> Sample:
        from recon.core.camera import pixel_rays
        from recon.core.conventions import convert_normals
        from recon.io.images import read_image

        frame = self.frames[index]
        files, K = self.files(frame), self.intrinsics[frame[0]]
        name = "/".join(frame)
        rgb, _ = read_image(files["rgb"])
        distance = read_hdf5(files["depth"], (K.height, K.width))
        normal_gl = read_hdf5(files["normal"], (K.height, K.width, 3))
        if rgb.shape[:2] != (K.height, K.width):
            raise InputError(
                f"the image is {rgb.shape[1]}x{rgb.shape[0]}, its camera {K.width}x{K.height}", files["rgb"]
            )
        rays = pixel_rays(K)
        with np.errstate(invalid="ignore"):
            depth = (distance / np.linalg.norm(rays, axis=2)).astype(np.float32)
            normal = convert_normals(np.nan_to_num(normal_gl), "opengl", "opencv")
            valid = np.isfinite(depth) & (depth > 0) & np.isfinite(normal_gl).all(axis=2)
            length = np.linalg.norm(normal, axis=2)
            valid &= length > 0.5
            normal = normal / np.where(valid, length, 1.0)[..., None]  # unit length again after float16 storage
        normal, away = turned_to_camera(normal, valid, rays)
        self.flipped[name] = int(away.sum())
        return Sample(rgb, np.where(valid, depth, 0.0).astype(np.float32), normal, valid, "indoor", name, K)

    def __repr__(self) -> str:
        return f"HypersimDataset({str(self.root)!r}, {len(self)} frames, {len(self.skipped_scenes)} tilt-shift skipped)"


def _read_csv(path: Path, required: list[str]) -> list[dict[str, str]]:
    """The rows of a Hypersim metadata CSV, which must have the ``required`` columns."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise InputError(f"cannot read the Hypersim metadata ({one_line(error)})", path) from None
    absent = [key for key in required if not rows or key not in rows[0]]
    if absent:
        raise InputError(f"not a Hypersim metadata file (no column {absent[0]})", path)
    return rows


def read_hdf5(path: Path, shape: tuple[int, ...]) -> np.ndarray:
    """The ``dataset`` array of a Hypersim HDF5 file as float32, checked against ``shape``."""
    from recon.extras import require

    require("train", "reading Hypersim")
    import h5py

    try:
        with h5py.File(path, "r") as f:
            data = f["dataset"]
            found = data.shape
            array = np.asarray(data, dtype=np.float32) if found == shape else None
    except (OSError, KeyError, TypeError, ValueError) as error:
        raise InputError(f"not a Hypersim HDF5 file ({one_line(error)})", path) from None
    if array is None:
        raise InputError(f"the array is {found}, its camera needs {shape}", path)
    return array
