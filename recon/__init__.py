"""geowizard-recon: single-image 3D reconstruction from depth and normal cues.

The main job and the stage functions are importable from here::

    import recon

    result = recon.reconstruct("photo.jpg")            # cues, camera, pseudo-metric depth, fusion, mesh
    result.export("photo.glb")

Names load on first use (PEP 562), so ``import recon`` and ``import recon.core.camera``
cost no torch, numba or diffusers import.

Conventions used everywhere inside the package:

* Normals: (H, W, 3) float, OpenCV camera frame (x right, y down, z forward),
  unit length, facing the camera. Other conventions are converted at the
  edges with :func:`recon.core.conventions.convert_normals`.
* Depth: (H, W) z-depth along the optical axis (never ray length); each
  function says whether it expects affine-invariant or metric depth.
* Intrinsics: pixels, integer pixel centres (OpenCV); see :mod:`recon.core.camera`.
"""

from __future__ import annotations

from importlib import metadata

from recon._lazy import lazy_exports

try:
    __version__ = metadata.version("geowizard-recon")
except metadata.PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

#: Public name -> the module that defines it.
_EXPORTS = {
    # the main job
    "reconstruct": "recon.pipeline",
    "Reconstruction": "recon.pipeline",
    "ReconstructionConfig": "recon.pipeline",
    # stages
    "Intrinsics": "recon.core.camera",
    "backproject": "recon.core.camera",
    "CONVENTIONS": "recon.core.conventions",
    "convert_normals": "recon.core.conventions",
    "normals_from_depth": "recon.core.normals",
    "normals_from_depth_torch": "recon.core.normals_torch",
    "angular_error_deg": "recon.core.normals",
    "fit_depth_geometry": "recon.core.scale_shift",
    "GeometryFit": "recon.core.scale_shift",
    "ScaleShiftConfig": "recon.core.scale_shift",
    "integrate": "recon.core.bini",
    "BiniResult": "recon.core.bini",
    "fuse": "recon.core.fusion",
    "FusionReport": "recon.core.fusion",
    "depth_to_mesh": "recon.core.mesh",
    "GridMesh": "recon.core.mesh",
    "MeshConfig": "recon.core.mesh",
    "export_mesh": "recon.io.meshes",
    "export_points": "recon.io.meshes",
    # readers and writers
    "read_image": "recon.io.images",
    "read_mask": "recon.io.images",
    "read_depth": "recon.io.maps",
    "write_depth": "recon.io.maps",
    "read_normals": "recon.io.maps",
    "write_normals": "recon.io.maps",
    "read_bini_folder": "recon.io.maps",
    "InputError": "recon.errors",
    # many inputs: resumable, on this machine or on Ray
    "run_batch": "recon.batch",
    "BatchItem": "recon.batch",
    "BatchOptions": "recon.batch",
    "BatchSummary": "recon.batch",
    "BatchTask": "recon.batch",
}

__all__ = sorted([*_EXPORTS, "__version__"])
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
