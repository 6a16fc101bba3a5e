"""Pinhole intrinsics and back-projection.

Pixel convention
----------------
Pixel centres sit at **integer** coordinates (OpenCV): the centre of the
top-left pixel is (u, v) = (0, 0), so a W-pixel-wide image spans
u ∈ [-0.5, W - 0.5] and its exact centre is cx = (W - 1) / 2.

COLMAP, nerfstudio and sdfstudio put the centre of the top-left pixel at
(0.5, 0.5). Convert explicitly::

    K_colmap = K.to_half_pixel()        # cx + 0.5, cy + 0.5
    K        = K_colmap.from_half_pixel()  # cx - 0.5, cy - 0.5

Focal lengths do not change between the two conventions.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from recon.core.checks import check_intrinsics, check_shape

#: Diagonal of a 36 x 24 mm full-frame sensor, in mm.
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)

# EXIF tag ids (EXIF 2.3): FocalLength, FocalLengthIn35mmFilm,
# FocalPlaneXResolution, FocalPlaneResolutionUnit, PixelXDimension.
_EXIF_FOCAL_LENGTH = 0x920A
_EXIF_FOCAL_35MM = 0xA405
_EXIF_FOCAL_PLANE_X_RES = 0xA20E
_EXIF_FOCAL_PLANE_UNIT = 0xA210
_EXIF_PIXEL_X_DIMENSION = 0xA002
_EXIF_IFD = 0x8769
_EXIF_ORIENTATION = 0x0112
# FocalPlaneResolutionUnit: 2 = inch, 3 = cm, 4 = mm, 5 = um (1 = none).
_MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}

#: Horizontal fields of view (degrees) a real camera can have: from long telephoto and
#: lab lenses (DiLiGenT: 9.3°) to fisheye-like action cameras. EXIF focal lengths outside
#: it are ignored, and the focal search of :mod:`recon.core.scale_shift` spans it.
PLAUSIBLE_FOV_DEG = (3.0, 160.0)

_log = logging.getLogger("recon")


@dataclass(frozen=True, slots=True)  # slots: a long video holds one per frame
class Intrinsics:
    """Pinhole camera intrinsics in pixels, integer pixel centres (OpenCV).

    Attributes
    ----------
    fx, fy : float
        Focal lengths in pixels.
    cx, cy : float
        Principal point in pixels; (0, 0) is the centre of the top-left pixel.
    width, height : int
        Image size in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_focal(cls, width: int, height: int, focal_px: float) -> "Intrinsics":
        """Square pixels, focal ``focal_px`` (pixels), principal point at the image centre."""
        return cls(focal_px, focal_px, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    @classmethod
    def from_fov(cls, width: int, height: int, fov_x_deg: float) -> "Intrinsics":
        """Square pixels with horizontal field of view ``fov_x_deg`` across the full width.

        Examples
        --------
        >>> K = Intrinsics.from_fov(width=640, height=480, fov_x_deg=90.0)
        >>> round(K.fx, 6), K.cx, K.cy
        (320.0, 319.5, 239.5)
        >>> round(K.fov_x_deg, 6)
        90.0
        """
        if not 0.0 < fov_x_deg < 180.0:
            raise ValueError(f"fov_x_deg must lie in (0, 180), got {fov_x_deg}")
        focal = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2.0)
        return cls.from_focal(width, height, focal)

    @classmethod
    def from_focal_35mm(cls, width: int, height: int, focal_35mm: float) -> "Intrinsics":
        """From a 35 mm-equivalent focal length (mm), matched on the image diagonal.

        The 35 mm equivalent is defined by the diagonal field of view of a
        36 x 24 mm frame, so f_px = f35 * sqrt(W² + H²) / 43.27 mm.
        """
        if not focal_35mm > 0:
            raise ValueError(f"focal_35mm must be positive, got {focal_35mm}")
        focal = focal_35mm * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM
        return cls.from_focal(width, height, focal)

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        """From a 3 x 3 OpenCV matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]; skew must be 0."""
        K = np.asarray(K, dtype=np.float64)
        check_shape(K, "3 3", name="K")
        if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or not np.allclose(K[2], [0.0, 0.0, 1.0]):
            raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @classmethod
    def from_exif(cls, image: "str | Path | object") -> "Intrinsics | None":
        """Intrinsics from an image's EXIF, or None when it holds no usable focal length.

        Uses FocalLengthIn35mmFilm when present (diagonal match, see
        :meth:`from_focal_35mm`); otherwise FocalLength (mm) times
        FocalPlaneXResolution (pixels per unit), rescaled from the EXIF
        PixelXDimension to the actual width when the image was resized. The
        size is the upright one: an EXIF orientation that turns the image by
        90° swaps width and height, as the pixels are turned when read
        (:func:`recon.io.read_image`).

        A focal length that cannot be parsed, or whose horizontal field of
        view lies outside :data:`PLAUSIBLE_FOV_DEG` (a damaged or invented
        tag), is ignored with a warning on the ``recon`` logger.

        Parameters
        ----------
        image : path or PIL.Image.Image
            An image as stored (not yet turned upright).
        """
        from PIL import Image

        img = Image.open(image) if isinstance(image, (str, Path)) else image
        width, height = img.size
        try:
            exif = img.getexif()
            tags = dict(exif.items())
            tags.update(exif.get_ifd(_EXIF_IFD))
        except Exception:  # a damaged EXIF block is as good as none
            return None
        if _exif_number(tags.get(_EXIF_ORIENTATION)) in (5, 6, 7, 8):
            upright = (height, width)
        else:
            upright = (width, height)
        focal_px, source = _exif_focal_px(tags, width, height)
        if focal_px is None:
            if source:
                _log.warning("ignoring the EXIF focal length (%s); the focal length will be estimated", source)
            return None
        candidate = cls.from_focal(*upright, focal_px)
        lo, hi = PLAUSIBLE_FOV_DEG
        if not lo <= candidate.fov_x_deg <= hi:
            _log.warning(
                "ignoring the EXIF focal length (%s gives a %.2f° horizontal field of view, outside "
                "%g-%g°); the focal length will be estimated",
                source,
                candidate.fov_x_deg,
                lo,
                hi,
            )
            return None
        return candidate

    # ------------------------------------------------------------------ views
    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 OpenCV intrinsic matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    @property
    def fov_x_deg(self) -> float:
        """Horizontal field of view across the full image width, in degrees."""
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.fx))

    @property
    def fov_y_deg(self) -> float:
        """Vertical field of view across the full image height, in degrees."""
        return math.degrees(2.0 * math.atan(0.5 * self.height / self.fy))

    # ------------------------------------------------------------------ transforms
    def resize(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the same camera after resampling the image to ``width`` x ``height``.

        Pixel edges map to pixel edges, so with integer centres
        cx' = (cx + 0.5)·W'/W - 0.5 (and likewise for cy).

        Examples
        --------
        >>> K = Intrinsics.from_focal(640, 480, 500.0).resize(320, 240)
        >>> K.fx, K.cx, K.cy
        (250.0, 159.5, 119.5)
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height
        )

    def crop(self, left: int, top: int, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the sub-image ``[top:top+height, left:left+width]``."""
        if left < 0 or top < 0 or left + width > self.width or top + height > self.height:
            raise ValueError(
                f"crop ({left}, {top}, {width}, {height}) lies outside the {self.width}x{self.height} image"
            )
        return replace(self, cx=self.cx - left, cy=self.cy - top, width=width, height=height)

    def subsample(self, stride: int) -> "Intrinsics":
        """Intrinsics of ``image[::stride, ::stride]`` (pixel (0, 0) kept, no resampling).

        Sub-image pixel u' is original pixel stride·u', so cx' = cx / stride.
        """
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        return Intrinsics(
            self.fx / stride,
            self.fy / stride,
            self.cx / stride,
            self.cy / stride,
            -(-self.width // stride),
            -(-self.height // stride),
        )

    def to_half_pixel(self) -> "Intrinsics":
        """Return cx, cy in the COLMAP / nerfstudio convention (top-left pixel centre at 0.5).

        Examples
        --------
        >>> K = Intrinsics.from_focal(4, 2, 10.0)
        >>> K.cx, K.to_half_pixel().cx, K.to_half_pixel().from_half_pixel() == K
        (1.5, 2.0, True)
        """
        return replace(self, cx=self.cx + 0.5, cy=self.cy + 0.5)

    def from_half_pixel(self) -> "Intrinsics":
        """Inverse of :meth:`to_half_pixel`: read cx, cy given in the +0.5 convention."""
        return replace(self, cx=self.cx - 0.5, cy=self.cy - 0.5)


def pixel_rays(intrinsics: Intrinsics) -> np.ndarray:
    """Viewing rays with unit z, K⁻¹ [u, v, 1]ᵀ, for every pixel.

    Returns
    -------
    rays : (H, W, 3) float64
        ((u - cx)/fx, (v - cy)/fy, 1), OpenCV camera frame. Multiplying by a
        z-depth map gives the 3D points.
    """
    u = (np.arange(intrinsics.width) - intrinsics.cx) / intrinsics.fx
    v = (np.arange(intrinsics.height) - intrinsics.cy) / intrinsics.fy
    rays = np.empty((intrinsics.height, intrinsics.width, 3))
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    rays[..., 2] = 1.0
    return rays


def backproject(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Back-project a z-depth map to camera-frame points.

    Parameters
    ----------
    depth : (H, W) float
        z-depth along the optical axis (not ray length), any unit; NaN and
        inf propagate to the points.
    intrinsics : Intrinsics
        Must match the depth map's size.

    Returns
    -------
    points : (H, W, 3) float64
        OpenCV camera frame (x right, y down, z forward), same unit as depth.
    """
    depth = np.asarray(depth)
    check_shape(depth, "H W", name="depth")
    check_intrinsics(intrinsics, depth.shape, name="depth")
    return pixel_rays(intrinsics) * depth[..., None]


# --------------------------------------------------------------------------- EXIF parsing


def _exif_number(value) -> "float | None":
    """A finite number from an EXIF value (int, rational, (num, den) tuple or numeric text), else None."""
    if isinstance(value, (tuple, list)) and len(value) == 2:
        numerator, denominator = (_exif_number(v) for v in value)
        value = None if numerator is None or not denominator else numerator / denominator
    elif isinstance(value, bytes):
        value = value.rstrip(b"\0").decode("ascii", "replace")
    if isinstance(value, str):
        text = value.strip().lower().removesuffix("mm").strip()
        try:
            value = float(text)
        except ValueError:
            return None
    try:
        number = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if math.isfinite(number) else None


def _exif_focal_px(tags: dict, width: int, height: int) -> "tuple[float | None, str]":
    """Focal length in stored pixels from EXIF tags, and a description of its source ('' when absent)."""
    raw_35mm = tags.get(_EXIF_FOCAL_35MM)
    if raw_35mm is not None and raw_35mm != 0:
        focal_35mm = _exif_number(raw_35mm)
        if focal_35mm is None or focal_35mm <= 0:
            return None, f"FocalLengthIn35mmFilm = {raw_35mm!r} is not a positive number"
        return focal_35mm * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM, f"35 mm equivalent {focal_35mm:g} mm"
    raw_mm, raw_res = tags.get(_EXIF_FOCAL_LENGTH), tags.get(_EXIF_FOCAL_PLANE_X_RES)
    if raw_mm is None or raw_res is None:
        return None, ""
    focal_mm, x_res = _exif_number(raw_mm), _exif_number(raw_res)
    mm_per_unit = _MM_PER_UNIT.get(int(_exif_number(tags.get(_EXIF_FOCAL_PLANE_UNIT, 2)) or 0))
    if focal_mm is None or x_res is None or not (focal_mm > 0 and x_res > 0) or mm_per_unit is None:
        return None, (
            f"FocalLength = {raw_mm!r}, FocalPlaneXResolution = {raw_res!r}, unit = "
            f"{tags.get(_EXIF_FOCAL_PLANE_UNIT, 2)!r} are not usable"
        )
    exif_width = _exif_number(tags.get(_EXIF_PIXEL_X_DIMENSION)) or width
    if not exif_width > 0:
        exif_width = width
    focal_px = focal_mm * x_res / mm_per_unit * width / exif_width
    return focal_px, f"{focal_mm:g} mm at {x_res:g} pixels per {mm_per_unit:g} mm"
