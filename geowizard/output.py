"""What the GeoWizard pipeline returns, how its depth is coloured for viewing, and the files of one prediction.

Per image ``<stem>``, :func:`write_prediction` writes ``<stem>_depth.npy`` (float32,
affine [0, 1], 0 near), ``<stem>_depth.png`` (16-bit, depth × 65535),
``<stem>_depth_colored.png``, ``<stem>_normal.npy`` and ``<stem>_normal.png`` (16-bit,
(n + 1) / 2) in the named normal convention, and the reference's layout
(:data:`REFERENCE_FOLDERS`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.core.colormap import colorize_depth


@dataclass(frozen=True)
class Prediction:
    """One image's GeoWizard prediction.

    Attributes
    ----------
    depth : (H, W) float32
        Affine-invariant z-depth in [0, 1], 0 = nearest, 1 = farthest (not
        disparity), min-max normalised per image, at the input resolution.
    normal : (H, W, 3) float32
        Unit normals (up to resizing) in the toolkit's OpenCV camera frame
        (x right, y down, z forward), facing the camera.
    normal_raw : (H, W, 3) float32
        The same normals in GeoWizard's own convention (x left, y up,
        z toward the viewer; ``convert_normals(..., "geowizard", ...)``).
    uncertainty : (H, W) float32 or None
        Depth ensemble spread (median absolute deviation over the range);
        None for a single member.
    depth_processing, normal_raw_processing : arrays or None
        The maps at processing resolution (8·floor(h/8) × 8·floor(w/8)),
        when requested with ``return_processing_res=True``.
    depth_members, normal_raw_members : arrays or None
        (N, h, w) depth and (N, 3, h, w) raw normals of every member before
        ensembling, at processing resolution, with ``return_members=True``.
    unet_evaluations : int
        UNet forward calls made for this image (batched calls count once).
    """

    depth: np.ndarray
    normal: np.ndarray
    normal_raw: np.ndarray
    uncertainty: np.ndarray | None = None
    depth_processing: np.ndarray | None = None
    normal_raw_processing: np.ndarray | None = None
    depth_members: np.ndarray | None = None
    normal_raw_members: np.ndarray | None = None
    unet_evaluations: int = 0

    def __repr__(self) -> str:
        height, width = self.depth.shape
        members = "" if self.depth_members is None else f", {len(self.depth_members)} members"
        spread = "" if self.uncertainty is None else ", uncertainty"
        return (
            f"Prediction({width}x{height}, affine depth, normals in the opencv frame{spread}{members}, "
            f"{self.unet_evaluations} UNet calls)"
        )


#: The reference implementation's output folders, written beside the toolkit's own files.
REFERENCE_FOLDERS = ("depth_npy", "normal_npy", "depth_colored", "normal_colored")


def output_files(out: Path, stem: str) -> list[Path]:
    """Every file :func:`write_prediction` writes for ``stem``."""
    return [
        out / f"{stem}{tail}"
        for tail in ("_depth.npy", "_depth.png", "_depth_colored.png", "_normal.npy", "_normal.png")
    ] + [
        out / "depth_npy" / f"{stem}_pred.npy",
        out / "normal_npy" / f"{stem}_pred.npy",
        out / "depth_colored" / f"{stem}_pred_colored.png",
        out / "normal_colored" / f"{stem}_pred_colored.png",
    ]


def write_prediction(out: Path, stem: str, prediction, normal_convention: str) -> list[Path]:
    """All output files of one image, as one set (each atomic; all appear or none)."""
    from recon.core.conventions import convert_normals
    from recon.io.atomic import png_bytes, save_npy_atomic, write_bytes_atomic
    from recon.io.maps import write_normals
    from recon.io.outputs import make_folder, output_set

    files = output_files(out, stem)
    with output_set():
        for folder in REFERENCE_FOLDERS:
            make_folder(out / folder)
        (
            depth_npy,
            depth_png,
            depth_colored,
            normal_npy,
            normal_png,
            ref_depth,
            ref_normal,
            ref_depth_colored,
            ref_normal_colored,
        ) = files
        save_npy_atomic(depth_npy, prediction.depth)
        # Affine depth includes an exact 0 (the nearest pixel), so this is not a metric depth PNG (0 = invalid).
        write_bytes_atomic(depth_png, png_bytes(np.rint(prediction.depth * 65535).astype(np.uint16)))
        colored = png_bytes(colorize_depth(prediction.depth))
        write_bytes_atomic(depth_colored, colored)
        save_npy_atomic(normal_npy, convert_normals(prediction.normal, "opencv", normal_convention))
        write_normals(normal_png, prediction.normal, normal_convention, bits=16)
        # The reference's folders and names.
        save_npy_atomic(ref_depth, prediction.depth)
        save_npy_atomic(ref_normal, prediction.normal_raw)
        write_bytes_atomic(ref_depth_colored, colored)
        normal_rgb = ((prediction.normal_raw + 1.0) / 2.0 * 255.0).astype(np.uint8)  # truncation, as the reference
        write_bytes_atomic(ref_normal_colored, png_bytes(normal_rgb))
    return files
