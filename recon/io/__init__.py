"""Files in and out: bounded readers, atomic writers, the exporters and the output sets.

=======================  =========================================================
:mod:`recon.io.files`    the bounded-reader base (``.npy`` headers, pixel limits)
:mod:`recon.io.images`   images, masks, EXIF, the PNG arrays maps are stored in
:mod:`recon.io.maps`     normal and depth maps, EXR channels, BiNI folders
:mod:`recon.io.atomic`   atomic writes of bytes, JSON, PNG and ``.npy``
:mod:`recon.io.outputs`  output paths checked against the inputs, sets written together
:mod:`recon.io.meshes`   the mesh and point formats, behind one registry
:mod:`recon.io.colmap`   COLMAP text and binary models
:mod:`recon.io.structured`  the bounded JSON and YAML reader
=======================  =========================================================

The readers and writers users call are importable from here; names load on
first use, so ``from recon.io import IMAGE_SUFFIXES`` costs no numpy import.
"""

from __future__ import annotations

from recon._lazy import lazy_exports

#: What the tools take for an image when they list a folder (compared in lower case).
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"})

_EXPORTS = {
    "read_image": "recon.io.images",
    "read_mask": "recon.io.images",
    "open_image": "recon.io.images",
    "image_size": "recon.io.images",
    "read_npy": "recon.io.files",
    "read_depth": "recon.io.maps",
    "write_depth": "recon.io.maps",
    "read_normals": "recon.io.maps",
    "write_normals": "recon.io.maps",
    "read_bini_folder": "recon.io.maps",
    "BiniInput": "recon.io.maps",
    "atomic_output": "recon.io.outputs",
    "write_bytes_atomic": "recon.io.atomic",
    "write_json_atomic": "recon.io.atomic",
    "export_mesh": "recon.io.meshes",
    "export_points": "recon.io.meshes",
}

__all__ = sorted([*_EXPORTS, "IMAGE_SUFFIXES"])
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
