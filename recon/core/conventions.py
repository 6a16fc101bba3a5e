"""Normal-map conventions and conversions between them.

Inside the toolkit every normal map is **canonical**: (H, W, 3) float, OpenCV
camera frame (x right, y down, z forward), unit length, facing the camera
(n · viewing ray < 0). Other conventions appear only at the boundaries, and
always by name:

============  ======================================================  =================
name          meaning of the stored vector                            stored range
============  ======================================================  =================
``opencv``    x right, y down, z forward (canonical)                  [-1, 1]
``opengl``    x right, y up, z toward the viewer (normal-map PNGs,    [-1, 1]
              BiNI, Marigold): (x, -y, -z) of opencv
``geowizard`` x left, y up, z toward the viewer (GeoWizard's raw      [-1, 1]
              output): (-x, -y, -z) of opencv
``omnidata``  opencv vector encoded as (n + 1) / 2 (Omnidata, MonoSDF  [0, 1]
              and SDFStudio cue files)
``dsine``     the negation of opencv (DSINE, StableNormal)             [-1, 1]
============  ======================================================  =================

Conversions are sign flips (and the affine encoding for ``omnidata``); they
never renormalise or reorient, so valid data passes through unchanged.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

#: Per-axis sign that maps each convention's vector to the OpenCV frame.
_SIGNS_TO_OPENCV: dict[str, tuple[float, float, float]] = {
    "opencv": (1.0, 1.0, 1.0),
    "opengl": (1.0, -1.0, -1.0),
    "geowizard": (-1.0, -1.0, -1.0),
    "omnidata": (1.0, 1.0, 1.0),
    "dsine": (-1.0, -1.0, -1.0),
}
#: Conventions whose stored values are (n + 1) / 2 rather than n.
_ENCODED_01 = frozenset({"omnidata"})

CONVENTIONS: tuple[str, ...] = tuple(_SIGNS_TO_OPENCV)


def check_convention(name: str) -> str:
    """Return ``name`` if it is a known convention, else raise ``ValueError``."""
    if name not in _SIGNS_TO_OPENCV:
        raise ValueError(f"unknown normal convention {name!r}; choose one of {', '.join(CONVENTIONS)}")
    return name


def convert_normals(normals: np.ndarray, src: str, dst: str) -> np.ndarray:
    """Convert a normal map between named conventions.

    Parameters
    ----------
    normals : (..., 3) float array
        Vectors in convention ``src`` (values in [0, 1] for ``omnidata``,
        in [-1, 1] otherwise).
    src, dst : {'opencv', 'opengl', 'geowizard', 'omnidata', 'dsine'}

    Returns
    -------
    (..., 3) float array
        The same normals in convention ``dst``. Floating dtype is kept
        (integer input becomes float32). No renormalisation, no reorientation.

    Examples
    --------
    A normal facing an OpenCV camera points along -z; OpenGL stores it along +z,
    and Omnidata's [0, 1] encoding stores (n + 1) / 2:

    >>> import numpy as np
    >>> facing = np.array([0.0, 0.6, -0.8])
    >>> convert_normals(facing, "opencv", "opengl").tolist()
    [0.0, -0.6, 0.8]
    >>> convert_normals(facing, "opencv", "omnidata").round(3).tolist()
    [0.5, 0.8, 0.1]
    """
    import numpy as np  # here, so that listing the conventions (a CLI's --help) does not start numpy

    from recon.core.checks import check_shape

    check_convention(src)
    check_convention(dst)
    check_shape(normals, "* 3", name="normals")
    normals = np.asarray(normals)
    if not np.issubdtype(normals.dtype, np.floating):
        normals = normals.astype(np.float32)
    if src == dst:
        return normals.copy()
    out = 2.0 * normals - 1.0 if src in _ENCODED_01 else normals
    signs = np.asarray(_SIGNS_TO_OPENCV[src], dtype=normals.dtype) * np.asarray(
        _SIGNS_TO_OPENCV[dst], dtype=normals.dtype
    )
    out = out * signs
    if dst in _ENCODED_01:
        out = (out + 1.0) / 2.0
    return out.astype(normals.dtype, copy=False)


def encodes_unit_range(name: str) -> bool:
    """True when the convention stores (n + 1) / 2 in [0, 1] rather than n in [-1, 1]."""
    return check_convention(name) in _ENCODED_01
