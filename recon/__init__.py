"""geowizard-recon: single-image 3D reconstruction from depth and normal cues.

The main job and the stage functions are importable from here::

    import recon

    result = recon.reconstruct("photo.jpg")            # cues, camera, pseudo-metric depth, fusion, mesh
    result.export("photo.glb")

Names load on first use (PEP 562), so ``import recon`` and ``import recon.camera``
cost no torch, numba or diffusers import.

Conventions used everywhere inside the package:

* Normals: (H, W, 3) float, OpenCV camera frame (x right, y down, z forward),
  unit length, facing the camera. Other conventions are converted at the
  edges with :func:`recon.conventions.convert_normals`.
* Depth: (H, W) z-depth along the optical axis (never ray length); each
  function says whether it expects affine-invariant or metric depth.
* Intrinsics: pixels, integer pixel centres (OpenCV); see :mod:`recon.camera`.
"""

from __future__ import annotations

import importlib
from importlib import metadata

try:
    __version__ = metadata.version("geowizard-recon")
except metadata.PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

#: Public name -> the module that defines it.
_EXPORTS = {
    # the main job
    "reconstruct": "recon.reconstruction",
    "Reconstruction": "recon.reconstruction",
    "ReconstructionConfig": "recon.reconstruction",
    # stages
    "Intrinsics": "recon.camera",
    "backproject": "recon.camera",
    "CONVENTIONS": "recon.conventions",
    "convert_normals": "recon.conventions",
    "normals_from_depth": "recon.normals",
    "normals_from_depth_torch": "recon.normals",
    "angular_error_deg": "recon.normals",
    "fit_depth_geometry": "recon.scale_shift",
    "GeometryFit": "recon.scale_shift",
    "ScaleShiftConfig": "recon.scale_shift",
    "integrate": "recon.bini",
    "BiniResult": "recon.bini",
    "fuse": "recon.fusion",
    "FusionReport": "recon.fusion",
    "depth_to_mesh": "recon.mesh",
    "GridMesh": "recon.mesh",
    "MeshConfig": "recon.mesh",
    "export_mesh": "recon.export",
    "export_points": "recon.export",
    # readers and writers
    "read_image": "recon.io",
    "read_mask": "recon.io",
    "read_depth": "recon.io",
    "write_depth": "recon.io",
    "read_normals": "recon.io",
    "write_normals": "recon.io",
    "read_bini_folder": "recon.io",
    "InputError": "recon.errors",
    # many inputs: resumable, on this machine or on Ray
    "run_batch": "recon.batch",
    "BatchItem": "recon.batch",
    "BatchOptions": "recon.batch",
    "BatchSummary": "recon.batch",
    "BatchTask": "recon.batch",
}

__all__ = sorted([*_EXPORTS, "__version__"])


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # later lookups skip this hook
        return value
    raise AttributeError(f"module 'recon' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
