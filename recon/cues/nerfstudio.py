"""nerfstudio ``transforms.json`` folders, plain and for dn-splatter (``../shared/specs/cue-formats.md`` §4, §5.1).

``transforms.json`` holds OpenGL camera-to-world poses (camera looks along
-z) in the input world's units, and intrinsics with nerfstudio's +0.5
pixel-centre convention (cx + 0.5, cy + 0.5 of the toolkit's K). Depth:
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

from pathlib import Path
from typing import Literal

import numpy as np

from recon.cues._io import write_json, write_npy
from recon.io import write_png_atomic
from recon.cues.frames import CueScene, encode_unit

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0])


def opengl_c2w(c2w_cv: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world -> OpenGL (negate the camera's y and z axes). Its own inverse."""
    out = np.array(c2w_cv, dtype=np.float64)
    out[:3, 1:3] *= -1
    return out


def write_nerfstudio(scene: CueScene, out: "str | Path") -> tuple[list[Path], str]:
    """Write ``transforms.json``, ``images/`` and ``depths/``; returns the files and the next command."""
    written, scale_factor = _write_transforms(scene, Path(out))
    loss = "" if scene.depth_kind == "metric" else " --pipeline.model.depth-loss-type SPARSENERF_RANKING"
    next_step = (f"ns-train depth-nerfacto{loss} --data {out} nerfstudio-data "
                 f"--depth-unit-scale-factor {scale_factor:g}")
    return written, next_step


def write_dnsplatter(scene: CueScene, out: "str | Path", *,
                     normal_encoding: Literal["omnidata", "opengl"] = "omnidata") -> tuple[list[Path], str]:
    """nerfstudio layout plus ``normals_from_pretrain/<stem>.png`` for dn-splatter's normal-nerfstudio parser."""
    folder = Path(out)
    written, scale_factor = _write_transforms(scene, folder)
    (folder / "normals_from_pretrain").mkdir(exist_ok=True)
    for frame in scene.frames:
        normals = frame.normals if normal_encoding == "omnidata" else frame.normals @ OPENCV_TO_OPENGL
        pixels = np.round(encode_unit(normals) * 255).astype(np.uint8)
        written.append(write_png_atomic(folder / "normals_from_pretrain" / f"{frame.name}.png", pixels))
    normal_format = "omnidata" if normal_encoding == "omnidata" else "dsine"
    next_step = (f"ns-train dn-splatter --pipeline.model.use-normal-loss True "
                 f"--pipeline.model.normal-supervision mono normal-nerfstudio --data {folder} "
                 f"--normal-format {normal_format} --load-3D-points False --load-pcd-normals False "
                 f"--depth-unit-scale-factor {scale_factor:g}")
    return written, next_step


def _write_transforms(scene: CueScene, folder: Path) -> tuple[list[Path], float]:
    """Images, depths and transforms.json; returns the files and the depth unit factor nerfstudio needs."""
    for sub in ("images", "depths"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    max_depth = max(float(np.nanmax(f.depth)) for f in scene.frames)
    millimetres = scene.depth_kind == "metric" and max_depth * 1000 <= 65535
    written, entries = [], []
    for frame in scene.frames:
        written.append(write_png_atomic(folder / "images" / f"{frame.name}.png", frame.image))
        valid = np.isfinite(frame.depth) & (frame.depth > 0)
        if frame.mask is not None:
            valid &= frame.mask
        if millimetres:
            stored = np.where(valid, np.rint(frame.depth * 1000), 0).astype(np.uint16)
            depth_file = write_png_atomic(folder / "depths" / f"{frame.name}.png", stored)
        else:
            depth_file = write_npy(folder / "depths" / f"{frame.name}.npy",
                                   np.where(valid, frame.depth, 0).astype(np.float32))
        written.append(depth_file)
        K = frame.intrinsics.to_half_pixel()
        entries.append({
            "file_path": f"images/{frame.name}.png",
            "depth_file_path": f"depths/{depth_file.name}",
            "transform_matrix": opengl_c2w(frame.c2w).tolist(),
            "fl_x": K.fx, "fl_y": K.fy, "cx": K.cx, "cy": K.cy, "w": K.width, "h": K.height,
        })
    meta = {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": entries,
            "depth_unit": "millimetres (uint16 PNG, 0 = unknown)" if millimetres else
            ("metres (float32 .npy)" if scene.depth_kind == "metric" else "affine-invariant, no unit (float32 .npy)")}
    written.append(write_json(folder / "transforms.json", meta))
    return written, 1e-3 if millimetres else 1.0
