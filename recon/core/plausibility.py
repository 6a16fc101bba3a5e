"""Checks that cues are what they claim to be, before they are trusted.

A normal map in the wrong convention, or stored (n + 1) / 2 when the
caller said n, does not fail anywhere downstream: it gives a confidently
wrong result (a 150° fit error, a focal length on its search bound). These
checks catch the cases that are detectable from the data itself:

* visible surfaces face the camera (n · ray < 0 for the viewing ray of
  their pixel); when most normals do not, the convention is wrong, and
  trying the others (they differ by axis flips) names the one that fits.
  The camera is not known yet at this point, so the rays are those of a
  generic 60° camera: only normals seen near grazing can come out wrong;
* the [0, 1] encoding of ``omnidata`` is recognisable from the values;
* with a depth cue, the normals fitted to it tell the x and y flips apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.core.checks import as_bool_mask, check_shape
from recon.core.conventions import CONVENTIONS, convert_normals, encodes_unit_range

#: Below this fraction of valid normals facing the camera, a normal map is refused.
MIN_FACING_FRACTION = 0.5
#: Normals whose length is off by more than this are renormalised, with a note.
UNIT_TOLERANCE = 1e-3


@dataclass(frozen=True)
class ConventionFit:
    """How well a normal map fits one convention.

    Attributes
    ----------
    convention : str
    facing : float
        Fraction of the valid pixels whose normal faces the camera.
    depth_angle_deg : float or None
        Mean angle to the normals fitted to the depth cue (None without one).
    """

    convention: str
    facing: float
    depth_angle_deg: float | None

    def describe(self) -> str:
        angle = "" if self.depth_angle_deg is None else f", {self.depth_angle_deg:.0f}° from the depth cue's normals"
        return f"{self.convention!r} ({100 * self.facing:.0f}% facing the camera{angle})"


@dataclass(frozen=True)
class ConventionProblem:
    """What :func:`diagnose_normals` found wrong with a normal map.

    Attributes
    ----------
    message : str
        What is wrong, in one sentence (``str(problem)``).
    suggestion : str or None
        The convention the map fits instead, when one does.
    """

    message: str
    suggestion: str | None = None

    def __str__(self) -> str:
        return self.message


def normalize_normals(normals: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Unit normals, the pixels that have one, and the largest deviation of a length from 1 in ``mask``.

    Parameters
    ----------
    normals : (H, W, 3) float
    mask : (H, W) bool, optional
        The pixels that matter (default all): only their lengths decide
        whether to renormalise, and are reported.

    Returns
    -------
    unit : (H, W, 3) float32
        ``normals`` divided by their length; (0, 0, 0) where invalid.
        Returned unchanged (as float32) when every valid length in ``mask``
        is within :data:`UNIT_TOLERANCE` of 1, so valid data passes through
        as given.
    valid : (H, W) bool
        Finite, non-zero normals.
    deviation : float
        max | |n| - 1 | over the valid pixels of ``mask`` (0 when none is valid).
    """
    check_shape(normals, "H W 3", name="normals")
    normals = np.asarray(normals, dtype=np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        length = np.linalg.norm(normals.astype(np.float64), axis=-1)
    valid = np.isfinite(length) & (length > 1e-6)
    counted = valid & as_bool_mask(mask, valid.shape)
    deviation = float(np.abs(length[counted] - 1).max()) if counted.any() else 0.0
    if deviation <= UNIT_TOLERANCE:
        return np.where(valid[..., None], normals, 0.0).astype(np.float32), valid, deviation
    unit = np.where(valid[..., None], normals / np.where(valid, length, 1.0)[..., None], 0.0)
    return unit.astype(np.float32), valid, deviation


def rank_conventions(
    normals_cv: np.ndarray, convention: str, mask: np.ndarray | None = None, *, depth: np.ndarray | None = None
) -> list[ConventionFit]:
    """Every sign convention the stored normals could be in, best first.

    Parameters
    ----------
    normals_cv : (H, W, 3) float
        The map as converted from ``convention`` to the OpenCV frame.
    convention : str
        The convention it was read with.
    mask : (H, W) bool, optional
    depth : (H, W) float, optional
        A depth cue (affine or metric, larger = farther) on the same pixels:
        the normals fitted to it break ties between conventions that face
        the camera equally (the x and y flips).

    Returns
    -------
    list of ConventionFit
        Sorted by facing fraction (rounded to 5 %), then by depth angle.
    """
    check_shape(normals_cv, "H W 3", name="normals")
    stored = convert_normals(np.asarray(normals_cv, dtype=np.float32), "opencv", convention)
    valid = as_bool_mask(mask, normals_cv.shape[:2]) & np.all(np.isfinite(normals_cv), axis=-1)
    valid &= np.linalg.norm(normals_cv, axis=-1) > 1e-6
    fitted = _depth_normals(depth, valid) if depth is not None else None
    fits = []
    for candidate in CONVENTIONS:
        if encodes_unit_range(candidate) != encodes_unit_range(convention):
            continue  # the [0, 1] encoding is checked from the values (see diagnose_normals)
        as_cv = convert_normals(stored, candidate, "opencv")
        facing = facing_fraction(as_cv, valid)
        angle = None
        if fitted is not None:
            normals_fit, fit_valid = fitted
            both = fit_valid & valid
            if both.sum() >= 16:
                unit = as_cv[both] / np.linalg.norm(as_cv[both], axis=-1, keepdims=True)
                angle = float(np.degrees(np.mean(np.arccos(np.clip(np.sum(unit * normals_fit[both], -1), -1, 1)))))
        fits.append(ConventionFit(candidate, facing, angle))
    # geowizard and dsine are the same flips: keep the first name of each distinct map.
    fits = list({(round(f.facing, 6), f.depth_angle_deg): f for f in reversed(fits)}.values())[::-1]
    return sorted(fits, key=lambda f: (-round(f.facing * 20), f.depth_angle_deg or 0.0))


def diagnose_normals(
    normals_cv: np.ndarray, convention: str, mask: np.ndarray | None = None, *, depth: np.ndarray | None = None
) -> ConventionProblem | None:
    """None when a normal map looks right for ``convention``; else what is wrong and the likely convention.

    Parameters are as for :func:`rank_conventions`. The map is wrong when
    its values cannot be in ``convention``'s encoding (negative values
    stored as [0, 1], or [0, 1] values stored as unit vectors), or when
    fewer than :data:`MIN_FACING_FRACTION` of its valid normals face the
    camera.
    """
    check_shape(normals_cv, "H W 3", name="normals")
    valid = as_bool_mask(mask, normals_cv.shape[:2]) & np.all(np.isfinite(normals_cv), axis=-1)
    valid &= np.linalg.norm(normals_cv, axis=-1) > 1e-6
    if valid.sum() < 16:
        return None
    stored = convert_normals(np.asarray(normals_cv, dtype=np.float32), "opencv", convention)[valid]
    if encodes_unit_range(convention):
        if stored.min() < -0.01:
            return ConventionProblem(
                f"the {convention!r} convention stores (n + 1) / 2 in [0, 1], but the values reach "
                f"{stored.min():.2f}: they look like unit vectors (try 'opencv', 'opengl' or 'geowizard')"
            )
    elif (
        stored.min() >= -0.01
        and abs(np.median(np.linalg.norm(2 * stored - 1, axis=-1)) - 1) < 0.05
        and abs(np.median(np.linalg.norm(stored, axis=-1)) - 1) > 0.05
    ):
        return ConventionProblem(
            "the values lie in [0, 1] and (2v - 1) has unit length: they look (n + 1) / 2-encoded, "
            "the 'omnidata' convention",
            "omnidata",
        )
    facing = facing_fraction(normals_cv, valid)
    if facing >= MIN_FACING_FRACTION:
        return None
    best = rank_conventions(normals_cv, convention, mask, depth=depth)[0]
    if best.facing < MIN_FACING_FRACTION:
        return ConventionProblem(
            f"only {100 * facing:.0f}% of the normals face the camera in the {convention!r} convention, "
            "and no other convention does better"
        )
    return ConventionProblem(
        f"only {100 * facing:.0f}% of the normals face the camera in the {convention!r} convention; "
        f"they fit {best.describe()}",
        best.convention,
    )


def facing_fraction(normals_cv: np.ndarray, valid: np.ndarray) -> float:
    """Fraction of the ``valid`` pixels whose normal faces a generic 60° camera (n · ray < 0)."""
    from recon.core.camera import Intrinsics, pixel_rays

    if not valid.any():
        return 0.0
    height, width = valid.shape
    rays = pixel_rays(Intrinsics.from_fov(width, height, 60.0))
    return float(np.mean(np.einsum("nc,nc->n", np.asarray(normals_cv, np.float64)[valid], rays[valid]) < 0))


def _depth_normals(depth: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Normals of the depth cue under a generic camera (60° FOV), on a map of at most 256 px."""
    from recon.core.camera import Intrinsics
    from recon.core.normals import normals_from_depth

    depth = np.asarray(depth, dtype=np.float64)
    stride = max(1, int(np.ceil(max(depth.shape) / 256)))
    small, small_valid = depth[::stride, ::stride], valid[::stride, ::stride]
    usable = small_valid & np.isfinite(small)
    if usable.sum() < 16:
        return None
    lo, hi = np.min(small[usable]), np.max(small[usable])
    if not hi > lo:
        return None
    relative = np.where(usable, (small - lo) / (hi - lo) + 1.0, np.nan)  # an affine map made positive
    camera = Intrinsics.from_fov(small.shape[1], small.shape[0], 60.0)
    normals, fit_valid = normals_from_depth(relative, camera, window=5, mask=usable, max_rel_depth_jump=0.05)
    full_normals = np.zeros(depth.shape + (3,), np.float32)
    full_valid = np.zeros(depth.shape, bool)
    full_normals[::stride, ::stride] = normals
    full_valid[::stride, ::stride] = fit_valid
    return full_normals, full_valid


# --------------------------------------------------------------------------- depth

#: A depth map is refused when fewer than this fraction of the pixels it should cover hold usable depth.
MIN_USABLE_DEPTH_FRACTION = 0.5
#: Training data may hold sparse depth (LiDAR): a sample is refused below this fraction of usable pixels.
MIN_USABLE_SPARSE_FRACTION = 1e-3
#: Depth of this magnitude or more is absurd in any unit a capture uses (metres: a thousand kilometres).
MAX_DEPTH_MAGNITUDE = 1e6


def depth_problem(
    depth: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    metric: bool,
    min_fraction: float = MIN_USABLE_DEPTH_FRACTION,
) -> str | None:
    """What makes ``depth`` unusable as a cue, or None: the rule shared by recon-cues, training and recon-eval.

    A pixel holds usable depth when it is finite, below :data:`MAX_DEPTH_MAGNITUDE` in magnitude and, for
    metric depth, positive (affine-invariant depth may be zero or negative: its shift is unknown). The map is
    refused when fewer than ``min_fraction`` of the pixels of ``mask`` (all, without one) are usable, or when
    its usable pixels hold one value (no shape to recover).

    Parameters
    ----------
    depth : (H, W) array
        z-depth.
    mask : (H, W) bool array, optional
        The pixels the depth should cover.
    metric : bool
        Whether the depth is metric (else affine-invariant).
    min_fraction : float
        :data:`MIN_USABLE_DEPTH_FRACTION` for dense cues; training data may be sparse (LiDAR: a few percent).
    """
    values = np.asarray(depth, dtype=np.float64)
    values = values[mask] if mask is not None else values.ravel()
    if values.size == 0:
        return "it covers no pixel"
    usable = np.isfinite(values) & (np.abs(values) < MAX_DEPTH_MAGNITUDE)
    if metric:
        usable &= values > 0
    share = float(usable.mean())
    if share < min_fraction or not usable.any():
        kind = "finite, positive" if metric else "finite"
        return (
            f"only {100 * share:.3g}% of its pixels hold usable depth ({kind}, below {MAX_DEPTH_MAGNITUDE:g}); "
            f"at least {100 * min_fraction:.3g}% must"
        )
    kept = values[usable]
    if kept.min() == kept.max():
        return f"it holds one value ({kept[0]:g}) on every usable pixel: there is no shape to use"
    return None


# --------------------------------------------------------------------------- cameras

#: Focal lengths outside these multiples of the image's longer side (fields of view of about 170° to
#: 0.06°) describe no pinhole camera a photo comes from.
FOCAL_RANGE = (0.05, 1000.0)
#: The largest image side a camera may declare, pixels.
MAX_IMAGE_SIDE = 1_000_000


def camera_problem(K, c2w: np.ndarray) -> str | None:
    """What makes a camera physically implausible, or None: the rule shared by the camera readers.

    Refused: an image side over :data:`MAX_IMAGE_SIDE`; a focal length outside :data:`FOCAL_RANGE` times
    the longer side; a principal point more than one image size outside the image; a camera centre
    :data:`MAX_DEPTH_MAGNITUDE` or more from the origin.

    Parameters
    ----------
    K : recon.core.camera.Intrinsics
    c2w : (4, 4) array
        Camera-to-world pose.
    """
    if not (0 < K.width <= MAX_IMAGE_SIDE and 0 < K.height <= MAX_IMAGE_SIDE):
        return f"an image of {K.width}x{K.height} pixels"
    side = max(K.width, K.height)
    low, high = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
    if not (low <= K.fx <= high and low <= K.fy <= high):
        size = f"{K.width}x{K.height}"
        return f"focal lengths fx={K.fx:.4g}, fy={K.fy:.4g} px for a {size} image (plausible: {low:g} to {high:g})"
    if not (-K.width <= K.cx <= 2 * K.width and -K.height <= K.cy <= 2 * K.height):
        return f"the principal point ({K.cx:.4g}, {K.cy:.4g}) far outside the {K.width}x{K.height} image"
    centre = np.asarray(c2w, dtype=np.float64)[:3, 3]
    if not (np.all(np.isfinite(centre)) and np.abs(centre).max() < MAX_DEPTH_MAGNITUDE):
        shown = np.array2string(centre, precision=3)
        return f"the camera centre {shown} (at most {MAX_DEPTH_MAGNITUDE:g} from the origin)"
    return None


def is_rigid(pose: np.ndarray, tolerance: float = 1e-4) -> bool:
    """Whether the (4, 4) ``pose`` is a finite rigid transform: an orthonormal rotation of determinant 1 (within
    ``tolerance``), any translation, and the last row (0, 0, 0, 1)."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return False
    R = pose[:3, :3]
    return (
        np.allclose(R @ R.T, np.eye(3), atol=tolerance)
        and abs(np.linalg.det(R) - 1) < tolerance
        and np.allclose(pose[3], [0, 0, 0, 1])
    )
