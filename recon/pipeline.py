"""From a photo (and/or its depth and normal cues) to a mesh: the toolkit's main job.

Stages (GeoWizard §3.3, with the toolkit's own parts):

1. cues: GeoWizard's affine depth and normals, predicted or read from files;
2. camera: given, from EXIF, or estimated with the depth-normal fitter;
3. pseudo-metric depth: t/s (and focal) from depth-normal consistency, scale by a gauge;
4. integration: perspective BiNI of the normals with the aligned depth as prior;
5. mask: alpha channel, a user mask, and for outdoor scenes the sky
   (GeoWizard puts it at the far end of the depth range, facing the camera);
6. mesh: grid triangulation with discontinuity cuts (:mod:`recon.core.mesh`).
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from recon.core.bini import BiniResult
from recon.core.camera import Intrinsics
from recon.core.checks import ShapeError, check_intrinsics, check_shape
from recon.core.colormap import depth_picture
from recon.core.config import ReconstructionConfig
from recon.core.fusion import FusionReport, fuse
from recon.core.mesh import GridMesh, depth_to_mesh
from recon.core.plausibility import UNIT_TOLERANCE, diagnose_normals, normalize_normals
from recon.core.scale_shift import GeometryFit, fit_depth_geometry
from recon.errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    from geowizard.config import PredictorConfig

__all__ = [
    "Reconstruction",
    "ReconstructionConfig",
    "as_predictor",
    "check_cues",
    "find_predictor",
    "load_rgb",
    "reconstruct",
    "sky_mask",
]

log = logging.getLogger(__name__)

#: Files ``--save-cues DIR`` writes.
CUE_FILES = (
    "depth.npy",
    "depth_aligned.npy",
    "depth_mm.png",
    "depth_preview.png",
    "normal_opencv.npy",
    "normal_opengl.png",
    "mask.png",
    "bini_weight_right.npy",
    "bini_weight_up.npy",
    "discontinuity.png",
    "intrinsics.json",
)


@dataclass(frozen=True)
class Reconstruction:
    """Everything :func:`reconstruct` produced.

    Attributes
    ----------
    mesh : GridMesh
    image : (H, W, 3) uint8
    depth : (H, W) float64
        Integrated (BiNI) z-depth in metres under the gauge; NaN outside ``mask``.
    depth_aligned : (H, W) float32
        The pseudo-metric depth cue (the BiNI prior).
    normals : (H, W, 3) float32
        Normal cue, OpenCV frame.
    intrinsics : Intrinsics
    camera_source : str
        'given', 'exif' or 'estimated'; when the cues do not determine the focal length,
        'default 60° (...)' or 'estimated (not determined by the cues)' (``config.undetermined_focal``).
    mask : (H, W) bool
        Pixels reconstructed.
    fit : GeometryFit or None
        The scale/shift fit (None for metric depth with known intrinsics).
    bini : BiniResult
    timings : dict of str to float
        Seconds per stage.
    predicted : bool
        Whether GeoWizard predicted any cue.
    focal_search : GeometryFit or None
        The fit that estimated the focal length, when it was estimated (its
        interval and "determined" flag), even when a default was used instead.
    fusion : FusionReport
        How the depth cue and the normals were combined.
    """

    mesh: GridMesh
    image: np.ndarray
    depth: np.ndarray
    depth_aligned: np.ndarray
    normals: np.ndarray
    intrinsics: Intrinsics
    camera_source: str
    mask: np.ndarray
    fit: GeometryFit | None
    bini: BiniResult
    timings: dict
    predicted: bool
    focal_search: GeometryFit | None = None
    fusion: FusionReport | None = None

    @property
    def gauge(self) -> str:
        """What fixes the scale: the fit's gauge, or the metric depth cue itself."""
        return self.fit.gauge if self.fit is not None else "the metric depth cue"

    def metadata(self) -> dict:
        """What exported files record about this reconstruction (:func:`recon.io.meshes.mesh_metadata`)."""
        from recon.io.meshes import mesh_metadata

        return mesh_metadata(
            self.mesh,
            units="metres under the scale gauge",
            gauge=self.gauge,
            intrinsics=self.intrinsics,
            camera_source=self.camera_source,
        )

    def surface(self, *, watertight: bool = False) -> tuple:
        """The surface to write and its texture: the grid mesh and the photo, or with ``watertight`` the
        screened Poisson surface (:func:`recon.core.mesh.poisson_mesh`, open3d; vertex colours, no texture)."""
        if watertight:
            from recon.core.mesh import poisson_mesh

            return poisson_mesh(self.mesh), None
        return self.mesh, self.image

    def export(self, path: "str | os.PathLike[str]", *, textured: bool = True) -> list[Path]:
        """Write the mesh by suffix (:func:`~recon.io.meshes.export_mesh`), textured; returns the files."""
        from recon.io.meshes import export_mesh

        return export_mesh(self.mesh, path, texture=self.image if textured else None, metadata=self.metadata())

    def save_cues(self, folder: "str | os.PathLike[str]") -> list[Path]:
        """Write :data:`CUE_FILES` into ``folder``: depth, normals (npy and 16-bit PNG), the camera (JSON), masks
        and BiNI discontinuity maps; returns the files."""
        from recon.io.atomic import save_npy_atomic, write_bytes_atomic, write_png_atomic
        from recon.io.maps import write_depth, write_normals
        from recon.io.outputs import make_folder

        folder = make_folder(folder)
        depth_mm = np.where(self.mask, self.depth * 1000.0, np.nan)
        too_far = depth_mm > 65535
        if too_far.any():
            log.warning(
                "%d pixels lie beyond 65.535 m: depth_mm.png stores them as 0 (unknown); depth.npy holds them",
                int(too_far.sum()),
            )
        files = {
            "depth.npy": lambda p: save_npy_atomic(p, self.depth.astype(np.float32)),
            "depth_aligned.npy": lambda p: save_npy_atomic(p, self.depth_aligned.astype(np.float32)),
            "depth_mm.png": lambda p: write_depth(p, np.where(too_far, np.nan, depth_mm) / 1000.0, scale=1000.0),
            # depth_mm.png looks black in an image viewer (millimetres in 16 bits): a picture to look at beside it
            "depth_preview.png": lambda p: write_png_atomic(p, depth_picture(self.depth, self.mask)),
            "normal_opencv.npy": lambda p: save_npy_atomic(p, self.normals),
            "normal_opengl.png": lambda p: write_normals(
                p, np.where(self.mask[..., None], self.normals, [0, 0, -1]), "opengl", bits=16
            ),
            "mask.png": lambda p: write_png_atomic(p, self.mask.astype(np.uint8) * 255),
            "bini_weight_right.npy": lambda p: save_npy_atomic(p, self.bini.weight_right.astype(np.float32)),
            "bini_weight_up.npy": lambda p: save_npy_atomic(p, self.bini.weight_up.astype(np.float32)),
            "discontinuity.png": lambda p: write_png_atomic(p, self.bini.discontinuity().astype(np.uint8) * 255),
            "intrinsics.json": lambda p: write_bytes_atomic(p, json.dumps(self.camera_record(), indent=2).encode()),
        }
        for name in CUE_FILES:  # the names the plan checked against the inputs
            files[name](folder / name)
        return [folder / name for name in CUE_FILES]

    def camera_record(self) -> dict:
        """The camera, the gauge, the focal search and the fusion: the ``intrinsics.json`` of :meth:`save_cues`."""
        K = self.intrinsics
        record = {
            "fx": K.fx,
            "fy": K.fy,
            "cx": K.cx,
            "cy": K.cy,
            "width": K.width,
            "height": K.height,
            "pixel_centers": "integer (OpenCV): the top-left pixel's centre is (0, 0)",
            "source": self.camera_source,
            "depth_unit": "metres under the scale gauge",
            "gauge": self.gauge,
        }
        search = self.focal_search
        if search is not None:
            record["focal_estimate"] = {
                "fov_x_deg": search.intrinsics.fov_x_deg,
                "fov_x_interval_deg": list(search.fov_interval_deg),
                "determined": search.focal_determined,
                "at_search_bound": search.at_bound,
                "fit_error_deg": search.error_deg,
            }
        if self.fusion is not None:
            record["fusion"] = {
                "regime": self.fusion.fusion,
                "prior_weight": self.fusion.prior_weight,
                "cue_noise_ratio": self.fusion.cue_noise_ratio,
            }
        return record

    def to_trimesh(self, *, textured: bool = True):
        """The mesh as a ``trimesh.Trimesh`` (textured with the image, or with vertex colours)."""
        from recon.core.mesh import to_trimesh

        return to_trimesh(self.mesh, self.image if textured else None)

    def __repr__(self) -> str:
        height, width = self.mask.shape
        return (
            f"Reconstruction({width}x{height}, {int(self.mask.sum())} pixels, {len(self.mesh.vertices)} vertices, "
            f"{len(self.mesh.faces)} faces, camera {self.camera_source} fx={self.intrinsics.fx:.1f}, "
            f"frame {self.mesh.frame})"
        )


def load_rgb(
    image: "str | os.PathLike[str] | np.ndarray", *, max_pixels: int | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W, 3) uint8 colours and the alpha mask ((H, W) bool, alpha > 127) when the image has one.

    Paths are read with :func:`recon.io.read_image` (size checked from the
    header, EXIF orientation applied); arrays must be uint8.
    """
    if isinstance(image, (str, os.PathLike)):
        from recon.core.config import DEFAULT_MAX_PIXELS
        from recon.io.images import read_image

        return read_image(image, max_pixels=max_pixels or DEFAULT_MAX_PIXELS)
    array = np.asarray(image)
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=2)
    check_shape(array, "H W C", name="image")
    if array.dtype != np.uint8 or array.shape[2] not in (3, 4):
        raise ValueError(f"image arrays must be (H, W), (H, W, 3) or (H, W, 4) uint8, got {array.dtype} {array.shape}")
    alpha = array[..., 3] > 127 if array.shape[2] == 4 else None
    return np.ascontiguousarray(array[..., :3]), alpha


def sky_mask(depth_affine: np.ndarray, normals_cv: np.ndarray, config: ReconstructionConfig) -> np.ndarray:
    """(H, W) bool: GeoWizard's sky/far background (far end of the depth range, facing the camera axis).

    The test is per pixel, so a far wall seen head-on leaves specks of
    "sky" in it and the sky leaves specks of "scene": pieces of either
    smaller than ``config.sky_min_piece`` of the image are given to the
    other side, instead of becoming holes in the mesh and fragments floating
    in the sky.
    """
    facing = -normals_cv[..., 2] / np.maximum(np.linalg.norm(normals_cv, axis=-1), 1e-12)
    sky = (depth_affine >= config.sky_min_depth) & (facing >= np.cos(np.radians(config.sky_max_angle_deg)))
    smallest = max(1, int(config.sky_min_piece * sky.size))
    sky = _without_small_pieces(sky, smallest)
    return ~_without_small_pieces(~sky, smallest)


def _without_small_pieces(mask: np.ndarray, max_size: int) -> np.ndarray:
    """``mask`` without its 4-connected pieces of at most ``max_size`` pixels (scikit-image's remove_small_objects)."""
    from scipy import ndimage

    labels, _ = ndimage.label(mask)
    small = np.bincount(labels.ravel()) <= max_size
    small[0] = False  # the background
    return mask & ~small[labels]


def reconstruct(
    image: "str | os.PathLike[str] | np.ndarray",
    *,
    depth: np.ndarray | None = None,
    normal: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
    mask: np.ndarray | None = None,
    config: ReconstructionConfig = ReconstructionConfig(),
    predictor: "Callable | PredictorConfig | None" = None,
    stage: Callable[[str], None] | None = None,
    step: Callable[[int, int], None] | None = None,
    max_pixels: int | None = None,
) -> Reconstruction:
    """Reconstruct a mesh from one image.

    Parameters
    ----------
    image : path or (H, W, 3|4) uint8 array
        Colours; an alpha channel becomes the foreground mask.
    depth : (H, W) float, optional
        Depth cue (``config.depth_kind`` says affine or metric); predicted when None.
    normal : (H, W, 3) float, optional
        Normal cue in the OpenCV frame (convert with ``recon.core.conventions``); predicted when None.
    intrinsics : Intrinsics, optional
        Known camera; else EXIF (for a path), else estimated.
    mask : (H, W) bool, optional
        Pixels to reconstruct (combined with the alpha mask).
    config : ReconstructionConfig
    predictor : callable(image, domain=...) -> Prediction, or PredictorConfig, optional
        What predicts a missing cue: a loaded :class:`geowizard.GeoWizardPipeline`
        (or anything with its call signature), or the settings of one
        (loaded once per process and reused). None: the released checkpoint
        at the default settings (see :func:`as_predictor`).
    stage : callable(name), optional
        Called as each stage starts (progress reporting).
    step : callable(done, total), optional
        Called within the integration, after each of BiNI's iterations:
        ``done`` of at most ``total`` (it usually converges sooner).
    max_pixels : int, optional
        Largest image accepted (default :data:`recon.io.DEFAULT_MAX_PIXELS`).
    """
    timings: dict[str, float] = {}
    clock = functools.partial(_timed, timings, stage)
    with clock("load"):
        rgb, alpha = load_rgb(image, max_pixels=max_pixels)
        shape = rgb.shape[:2]
        check_cues(shape, depth, normal, mask)
    predicted = depth is None or normal is None
    if predicted:
        with clock("predict"):
            prediction = as_predictor(predictor)(
                image if isinstance(image, (str, os.PathLike)) else rgb, domain=config.domain
            )
            depth = prediction.depth if depth is None else depth
            normal = prediction.normal if normal is None else normal
    depth = np.asarray(depth, dtype=np.float32)
    wanted = (
        np.isfinite(depth) & (True if alpha is None else alpha) & (True if mask is None else np.asarray(mask, bool))
    )
    normal, has_normal, deviation = normalize_normals(normal, wanted)
    if deviation > UNIT_TOLERANCE:
        log.warning(
            "the normals are not unit length (lengths off by up to %.3g): renormalised%s",
            deviation,
            "; zero or non-finite ones are left out" if not has_normal.all() else "",
        )

    with clock("mask"):
        foreground = np.isfinite(depth) & has_normal
        if alpha is not None:
            foreground &= alpha
        if mask is not None:
            foreground &= np.asarray(mask, dtype=bool)
        if config.domain == "outdoor" and config.depth_kind == "affine" and not config.keep_background:
            foreground &= ~sky_mask(depth, normal, config)
        if foreground.sum() < 16:
            raise ValueError("fewer than 16 pixels left to reconstruct after masking")
        problem = diagnose_normals(normal, "opencv", foreground, depth=depth)
        if problem is not None:
            raise ValueError(f"normal cue: {problem}; convert it with recon.core.conventions.convert_normals")

    camera_source = "given"
    if intrinsics is None and isinstance(image, (str, os.PathLike)):
        from recon.io.images import exif_intrinsics

        intrinsics = exif_intrinsics(image)
        camera_source = "exif"
    if intrinsics is not None:
        check_intrinsics(intrinsics, shape, name="the image")
    with clock("scale/shift"):
        fit = focal_search = None
        if config.depth_kind == "affine" or intrinsics is None:
            fit = _fit_geometry(depth, normal, intrinsics, foreground, config)
            if intrinsics is None:
                focal_search = fit
                fit, camera_source = _settle_focal(fit, depth, normal, foreground, config)
            intrinsics = fit.intrinsics
        depth_aligned = fit.depth if config.depth_kind == "affine" else depth
    log.info(
        "camera (%s): fx=%.1f fy=%.1f cx=%.1f cy=%.1f, horizontal FOV %.1f deg",
        camera_source,
        intrinsics.fx,
        intrinsics.fy,
        intrinsics.cx,
        intrinsics.cy,
        intrinsics.fov_x_deg,
    )

    with clock("integrate"):
        usable = foreground & np.isfinite(depth_aligned) & (depth_aligned > 0)
        bini, fusion = fuse(
            normal,
            usable,
            intrinsics,
            depth_aligned,
            fusion=config.fusion,
            prior_weight=config.prior_weight,
            k=config.k,
            max_iter=config.bini_max_iter,
            tol=config.bini_tol,
            callback=None if step is None else lambda done, _: step(done + 1, config.bini_max_iter),
        )
    with clock("mesh"):
        mesh = depth_to_mesh(
            bini.depth,
            intrinsics,
            usable,
            normals_cv=normal,
            colors=rgb,
            weight_right=bini.weight_right,
            weight_up=bini.weight_up,
            frame=config.frame,
            config=config.mesh,
        )
    return Reconstruction(
        mesh,
        rgb,
        bini.depth,
        depth_aligned,
        normal,
        intrinsics,
        camera_source,
        usable,
        fit,
        bini,
        timings,
        predicted,
        focal_search,
        fusion,
    )


def _settle_focal(fit: GeometryFit, depth, normal, foreground, config: ReconstructionConfig) -> tuple[GeometryFit, str]:
    """The fit to use when the focal length was estimated, and where its camera comes from.

    An estimate on a search bound, or one the data do not determine, is
    said (a warning with the fit's interval and error). When it is not
    determined, ``config.undetermined_focal == "default"`` refits with the
    documented ``config.default_fov_deg``: the cues cannot tell the focal
    lengths of their interval apart, so a fixed, predictable choice beats
    whichever one their errors happen to favour.
    """
    lo, hi = fit.fov_interval_deg
    found = (
        f"estimated {fit.intrinsics.fov_x_deg:.1f}°, 95 % interval {lo:.1f}-{hi:.1f}°, fit error {fit.error_deg:.1f}°"
    )
    if fit.at_bound:
        log.warning(
            "the focal length estimate lies on a bound of the search (%s): the cues may not fit a "
            "pinhole camera; give the camera (--fov/--focal, or intrinsics=) if you know it",
            found,
        )
    if fit.focal_determined:
        return fit, "estimated"
    if config.undetermined_focal == "estimate":
        log.warning("the cues do not determine the focal length (%s); keeping the estimate", found)
        return fit, "estimated (not determined by the cues)"
    log.warning(
        "the cues do not determine the focal length (%s): using the default %g° field of view; give the "
        "camera (--fov/--focal, or intrinsics=) if you know it",
        found,
        config.default_fov_deg,
    )
    K = Intrinsics.from_fov(depth.shape[1], depth.shape[0], config.default_fov_deg)
    return _fit_geometry(
        depth, normal, K, foreground, config
    ), f"default {config.default_fov_deg:g}° (the focal length is not determined by the cues)"


def _fit_geometry(
    depth, normal, intrinsics: Intrinsics | None, foreground, config: ReconstructionConfig
) -> GeometryFit:
    """:func:`fit_depth_geometry` with the config's domain and scale gauge."""
    return fit_depth_geometry(
        depth,
        normal,
        intrinsics,
        foreground,
        domain=config.domain,
        median_depth=config.median_depth,
        anchor=config.anchor,
    )


def check_cues(shape: tuple[int, int], depth=None, normal=None, mask=None) -> None:
    """Raise ShapeError unless the given cues are (H, W), (H, W, 3) and (H, W) for an image of ``shape``."""
    for name, cue, layout in (("depth", depth, "H W"), ("normal", normal, "H W 3"), ("mask", mask, "H W")):
        if cue is None:
            continue
        check_shape(cue, layout, name=name)
        if tuple(cue.shape[:2]) != tuple(shape):
            raise ShapeError(f"{name} is {cue.shape[1]}x{cue.shape[0]} but the image is {shape[1]}x{shape[0]}")


@contextlib.contextmanager
def _timed(timings: dict, stage: Callable[[str], None] | None, name: str):
    """Time the ``with`` block into ``timings[name]``, announcing it to ``stage`` first."""
    if stage is not None:
        stage(name)
    start = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - start


def as_predictor(predictor: "Callable | PredictorConfig | None") -> Callable:
    """A callable ``predictor(image, domain=...)`` for what :func:`reconstruct` was given.

    A callable (a :class:`geowizard.GeoWizardPipeline`, or anything called as
    ``predictor(image, domain=...)`` that returns a prediction with ``depth`` and
    ``normal``) is used as it is; a :class:`geowizard.config.PredictorConfig`, or
    None for the released checkpoint at the default settings, is loaded once per
    process and reused. This is the library's one edge to :mod:`geowizard`.
    """
    from geowizard.config import PredictorConfig

    if predictor is None:
        predictor = PredictorConfig()
    if not isinstance(predictor, PredictorConfig):
        return predictor
    return _loaded_predictor(predictor)


def find_predictor(
    config: "PredictorConfig | None",
    *,
    required: bool,
    reuse: bool = False,
    progress: bool = False,
    hint: str = "",
) -> "tuple[Callable | None, str | None]":
    """The predictor of ``config`` (None: the released checkpoint), or None and the reason there is none.

    The checkpoint is located before the model code is imported (diffusers, transformers: about 5 s), so a
    run without one stops, or falls back to its cues, at once.

    Parameters
    ----------
    required : bool
        Raise when there is no predictor (the ``predict`` extra missing, no checkpoint) instead of
        returning None and the reason.
    reuse : bool
        Keep the loaded model for the next call with the same settings (:func:`as_predictor`; a server's
        worker, a folder's photos).
    progress : bool
        A bar over the denoising steps on a terminal.
    hint : str
        Added to the message of a missing extra: what the caller could give instead.

    Raises
    ------
    recon.extras.MissingExtraError, InputError
        When ``required`` and there is no predictor.
    """
    from recon.extras import MissingExtraError, missing_extra

    not_installed = missing_extra("predict", "predicting cues with GeoWizard")
    if not_installed is not None:
        if required:
            raise MissingExtraError(f"{not_installed}{hint}")
        return None, not_installed
    from geowizard.config import PredictorConfig
    from geowizard.loading import CheckpointNotFoundError

    config = config or PredictorConfig()
    try:
        config.locate()
    except CheckpointNotFoundError as error:
        if required:
            raise InputError(str(error)) from None
        return None, str(error)
    return (as_predictor(config) if reuse else config.load_predictor(progress=progress)), None


@functools.lru_cache(maxsize=2)
def _loaded_predictor(config: "PredictorConfig") -> Callable:
    """The predictor of ``config`` (a frozen, hashable PredictorConfig), loaded on first use."""
    return config.load_predictor(progress=False)
