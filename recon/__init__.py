"""geowizard-recon: single-image 3D reconstruction from depth and normal cues.

Conventions used everywhere inside the package:

* Normals: (H, W, 3) float, OpenCV camera frame (x right, y down, z forward),
  unit length, facing the camera. Other conventions are converted at the
  edges with :func:`recon.conventions.convert_normals`.
* Depth: (H, W) z-depth along the optical axis (never ray length); each
  function says whether it expects affine-invariant or metric depth.
* Intrinsics: pixels, integer pixel centres (OpenCV); see :mod:`recon.camera`.
"""

from recon.camera import Intrinsics, backproject
from recon.conventions import CONVENTIONS, convert_normals
from recon.normals import angular_error_deg, normals_from_depth, normals_from_depth_torch

__all__ = [
    "CONVENTIONS",
    "Intrinsics",
    "angular_error_deg",
    "backproject",
    "convert_normals",
    "normals_from_depth",
    "normals_from_depth_torch",
]
__version__ = "0.1.0"
