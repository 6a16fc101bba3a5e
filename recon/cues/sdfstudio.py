"""SDFStudio ``sdfstudio-data`` folders (``meta_data.json``; ``../shared/specs/cue-formats.md`` §3).

Per frame (zero-padded; ``frames.json`` maps them back to the images):
``NNNNNN_rgb.png``, ``NNNNNN_depth.npy`` (H, W; metric depth in normalised
units, affine depth as is) and ``NNNNNN_normal.npy`` (3, H, W) in (n + 1) / 2, OpenCV camera frame (the
parser rotates them to the world). ``camtoworld`` is the OpenCV pose in
normalised coordinates (scene inside the unit sphere, cameras inside the
±1 box); ``worldtogt`` maps normalised back to the input world. SDFStudio
shifts pixel centres by 0.5 when casting rays, so the intrinsics are
written with cx + 0.5, cy + 0.5 (the same rays as the toolkit's K).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from recon.cues.frames import (
    FRAME_NAMES_FILE,
    MONOSDF_STYLE_TAILS,
    CueScene,
    frame_stem,
    normalisation_matrix,
    normalised_c2w,
    normalised_frames,
    write_frame_names,
    write_monosdf_style_cues,
)
from recon.io.atomic import write_json_list_atomic, write_png_atomic
from recon.io.outputs import make_folder

SceneType = Literal["indoor", "object"]


def write_sdfstudio(
    scene: CueScene, out: "str | Path", *, scene_type: SceneType = "indoor", size: tuple[int, int] | None = None
) -> tuple[Sequence[Path], str]:
    """Write an sdfstudio-data folder; ``size`` = (width, height) centre crop (None: native)."""
    folder = make_folder(out)
    prepared = normalised_frames(scene, size, "sdfstudio-data")
    frames, width, height = prepared.frames, prepared.width, prepared.height
    centre, radius, depth_unit = prepared.centre, prepared.radius, prepared.depth_unit
    has_mask = all(view.has_mask for view in scene.views)
    box = {"aabb": [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], "near": 0.05, "radius": 1.0}
    box.update(
        {"far": 2.5, "collider_type": "box"} if scene_type == "indoor" else {"far": 2.0, "collider_type": "near_far"}
    )
    meta = {
        "camera_model": "OPENCV",
        "height": height,
        "width": width,
        "has_mono_prior": True,
        "has_sensor_depth": False,
        "has_foreground_mask": has_mask,
        "has_sparse_sfm_points": False,
        "pairs": None,
        "worldtogt": normalisation_matrix(centre, radius).tolist(),
        "scene_box": box,
    }
    written: list[str] = []  # strings: a long video's export writes 40,000 files, a Path costs 5 times more

    def entries():  # each frame's files, then its entry in meta_data.json
        for i, frame in enumerate(frames):
            stem = frame_stem(i)
            written.extend(map(os.fspath, write_monosdf_style_cues(folder, stem, frame, depth_unit)))
            K = frame.intrinsics.to_half_pixel()
            entry = {
                "rgb_path": f"{stem}_rgb.png",
                "camtoworld": normalised_c2w(frame.c2w, centre, radius).tolist(),
                "intrinsics": [
                    [K.fx, 0.0, K.cx, 0.0],
                    [0.0, K.fy, K.cy, 0.0],
                    [0.0, 0.0, 1.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0],
                ],
                "mono_depth_path": f"{stem}_depth.npy",
                "mono_normal_path": f"{stem}_normal.npy",
            }
            if has_mask:
                mask = frame.mask.astype(np.uint8) * 255
                written.append(os.fspath(write_png_atomic(folder / f"{stem}_foreground_mask.png", mask)))
                entry["foreground_mask"] = f"{stem}_foreground_mask.png"
            yield entry

    written.append(os.fspath(write_json_list_atomic(folder / "meta_data.json", meta, "frames", entries())))
    written.append(os.fspath(write_frame_names(folder, scene, frame_stem)))
    inside = "True" if scene_type == "indoor" else "False"
    next_step = (
        f"ns-train monosdf --pipeline.model.sdf-field.inside-outside {inside} "
        f"--pipeline.datamanager.train-num-images-to-sample-from 1 "
        f"sdfstudio-data --data {folder} --include-mono-prior True"
    )
    return written, next_step


def planned_sdfstudio(out: "str | Path", n_frames: int, **_) -> Iterator[Path]:
    """Every file :func:`write_sdfstudio` may write for ``n_frames`` frames."""
    folder = Path(out)
    yield from (folder / "meta_data.json", folder / FRAME_NAMES_FILE)
    for i in range(n_frames):
        yield from (folder / f"{frame_stem(i)}{tail}" for tail in MONOSDF_STYLE_TAILS + ("_foreground_mask.png",))
