"""nerfstudio ``transforms.json`` folders, plain and for dn-splatter (``../shared/specs/cue-formats.md`` §4, §5.1).

Frames are named ``frame_NNNNNN`` in the natural order of the images
(``frames.json`` maps them back): nerfstudio sorts frames by file name and
dn-splatter pairs its normals by natural sort, so user names such as
``hall_3 ... hall_10`` would pair normals with the wrong views.
``transforms.json`` holds OpenGL camera-to-world poses (camera looks along
-z) in the input world's units, intrinsics with nerfstudio's +0.5
pixel-centre convention (cx + 0.5, cy + 0.5 of the toolkit's K), and, when
the scene has points (COLMAP's), ``ply_file_path`` naming
``sparse_pc.ply`` (colours included, same world) so that splatting starts
from them. Depth:
metric depth goes to ``depths/<stem>.png`` as uint16 millimetres (0 =
unknown), which nerfstudio reads with its default
``--depth-unit-scale-factor 0.001``; beyond 65.535 m, or for affine depth,
``depths/<stem>.npy`` float32 and ``--depth-unit-scale-factor 1.0``.
dn-splatter additionally reads ``normals_from_pretrain/<stem>.png``
(image resolution, uint8): the OpenCV camera-frame normals as (n + 1) / 2
(``--normal-format omnidata``) or, with ``normal_encoding="opengl"``,
diag(1, -1, -1)·n (``--normal-format dsine``).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from recon.cues._io import write_npy
from recon.cues.frames import FRAME_NAMES_FILE, CueScene, encode_unit, frame_stem, write_frame_names
from recon.io.atomic import write_bytes_atomic, write_json_list_atomic, write_png_atomic
from recon.io.outputs import make_folder

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0])


def opengl_c2w(c2w_cv: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world -> OpenGL (negate the camera's y and z axes). Its own inverse."""
    out = np.array(c2w_cv, dtype=np.float64)
    out[:3, 1:3] *= -1
    return out


def nerfstudio_stem(index: int) -> str:
    """``frame_NNNNNN``: zero-padded, so nerfstudio's sorted file names and dn-splatter's natural sort agree."""
    return f"frame_{frame_stem(index)}"


def write_nerfstudio(scene: CueScene, out: "str | Path") -> tuple[Sequence[Path], str]:
    """Write ``transforms.json``, ``images/``, ``depths/`` and the points; returns the files and the next command."""
    written, scale_factor = _write_transforms(scene, Path(out))
    loss = "" if scene.depth_kind == "metric" else " --pipeline.model.depth-loss-type SPARSENERF_RANKING"
    next_step = f"ns-train depth-nerfacto{loss} --data {out} nerfstudio-data --depth-unit-scale-factor {scale_factor:g}"
    if _has_points(scene):
        next_step += f" (splatfacto starts from the COLMAP points in {Path(out) / POINTS_FILE})"
    return written, next_step


def write_dnsplatter(
    scene: CueScene, out: "str | Path", *, normal_encoding: Literal["omnidata", "opengl"] = "omnidata"
) -> tuple[Sequence[Path], str]:
    """nerfstudio layout plus ``normals_from_pretrain/<stem>.png`` for dn-splatter's normal-nerfstudio parser."""
    folder = Path(out)
    written, scale_factor = _write_transforms(scene, folder)
    make_folder(folder / "normals_from_pretrain")
    for i, frame in enumerate(scene.frames):
        normals = frame.normals if normal_encoding == "omnidata" else frame.normals @ OPENCV_TO_OPENGL
        pixels = np.round(encode_unit(normals) * 255).astype(np.uint8)
        written.append(
            os.fspath(write_png_atomic(folder / "normals_from_pretrain" / f"{nerfstudio_stem(i)}.png", pixels))
        )
    normal_format = "omnidata" if normal_encoding == "omnidata" else "dsine"
    points = "" if _has_points(scene) else " --load-3D-points False"
    next_step = (
        f"ns-train dn-splatter --pipeline.model.use-normal-loss True "
        f"--pipeline.model.normal-supervision mono normal-nerfstudio --data {folder} "
        f"--normal-format {normal_format}{points} --load-pcd-normals False "
        f"--depth-unit-scale-factor {scale_factor:g}"
    )
    return written, next_step


def planned_nerfstudio(out: "str | Path", n_frames: int, *, dn_splatter: bool = False, **_) -> Iterator[Path]:
    """Every file :func:`write_nerfstudio` (or :func:`write_dnsplatter`) may write for ``n_frames`` frames."""
    folder = Path(out)
    yield from (folder / "transforms.json", folder / POINTS_FILE, folder / FRAME_NAMES_FILE)
    for i in range(n_frames):
        stem = nerfstudio_stem(i)
        yield from (
            folder / "images" / f"{stem}.png",
            folder / "depths" / f"{stem}.png",
            folder / "depths" / f"{stem}.npy",
        )
        if dn_splatter:
            yield folder / "normals_from_pretrain" / f"{stem}.png"


#: The COLMAP points, in the poses' world, for splatting to start from (``ply_file_path``).
POINTS_FILE = "sparse_pc.ply"


def _has_points(scene: CueScene) -> bool:
    return scene.points is not None and len(scene.points) > 0


def _write_transforms(scene: CueScene, folder: Path) -> tuple[Sequence[Path], float]:
    """Images, depths, points and transforms.json; returns the files and the depth unit factor nerfstudio needs."""
    for sub in ("images", "depths"):
        make_folder(folder / sub)
    max_depth = max(float(np.nanmax(f.depth)) for f in scene.frames)
    millimetres = scene.depth_kind == "metric" and max_depth * 1000 <= 65535
    meta = {
        "camera_model": "OPENCV",
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "depth_unit": "millimetres (uint16 PNG, 0 = unknown)"
        if millimetres
        else ("metres (float32 .npy)" if scene.depth_kind == "metric" else "affine-invariant, no unit (float32 .npy)"),
    }
    written: list[str] = []  # strings: a long video's export writes 40,000 files, a Path costs 5 times more
    if _has_points(scene):
        write_bytes_atomic(folder / POINTS_FILE, _points_ply(scene))
        written.append(os.fspath(folder / POINTS_FILE))
        meta["ply_file_path"] = POINTS_FILE

    def entries():  # each frame's image and depth, then its entry in transforms.json
        for i, frame in enumerate(scene.frames):
            stem = nerfstudio_stem(i)
            written.append(os.fspath(write_png_atomic(folder / "images" / f"{stem}.png", frame.image)))
            valid = np.isfinite(frame.depth) & (frame.depth > 0)
            if frame.mask is not None:
                valid &= frame.mask
            if millimetres:
                stored = np.where(valid, np.rint(frame.depth * 1000), 0).astype(np.uint16)
                depth_file = write_png_atomic(folder / "depths" / f"{stem}.png", stored)
            else:
                stored = np.where(valid, frame.depth, 0).astype(np.float32)
                depth_file = write_npy(folder / "depths" / f"{stem}.npy", stored)
            written.append(os.fspath(depth_file))
            K = frame.intrinsics.to_half_pixel()
            yield {
                "file_path": f"images/{stem}.png",
                "depth_file_path": f"depths/{depth_file.name}",
                "transform_matrix": opengl_c2w(frame.c2w).tolist(),
                "fl_x": K.fx,
                "fl_y": K.fy,
                "cx": K.cx,
                "cy": K.cy,
                "w": K.width,
                "h": K.height,
            }

    written.append(os.fspath(write_json_list_atomic(folder / "transforms.json", meta, "frames", entries())))
    written.append(os.fspath(write_frame_names(folder, scene, nerfstudio_stem)))
    return written, 1e-3 if millimetres else 1.0


def _points_ply(scene: CueScene) -> bytes:
    """Binary PLY of the scene points (world frame of the poses, the frame nerfstudio's parser expects) and colours."""
    from recon.io.meshes import ply_bytes

    points = np.asarray(scene.points, dtype=np.float64)
    colors = scene.point_colors if scene.point_colors is not None else np.full((len(points), 3), 128, np.uint8)
    return ply_bytes(points, colors=np.asarray(colors, dtype=np.uint8))
