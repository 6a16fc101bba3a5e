"""One photo's inputs from files, read bounded and checked against each other, ready for :func:`recon.reconstruct`.

``recon-mesh`` (one photo or a folder) and ``recon-app`` read their inputs
here, so the command and the page accept the same files and refuse the
same ones with the same messages::

    from recon.inputs import CueFiles, read_inputs

    inputs = read_inputs("photo.jpg", CueFiles(depth="depth.npy", normal="normal.png", normal_convention="opengl"))
    result = inputs.reconstruct()
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.core.camera import Intrinsics
from recon.core.config import DEFAULT_MAX_PIXELS, ReconstructionConfig
from recon.errors import InputError

__all__ = ["CueFiles", "PhotoInputs", "PredictorFinder", "check_anchor", "convention_message", "read_inputs"]

#: ``find(required)`` -> (predictor or None, why there is none): what predicts the cues a photo lacks.
#: :func:`recon.pipeline.find_predictor` with the settings bound is one.
PredictorFinder = Callable[[bool], "tuple[Callable | None, str | None]"]


@dataclass(frozen=True)
class CueFiles:
    """A photo's cue files (None: not given, predicted) and how to read them.

    Attributes
    ----------
    depth : path, optional
        ``.npy``, 16-bit ``.png`` (with ``depth_scale``) or ``.exr``; affine or metric as the
        :class:`~recon.core.config.ReconstructionConfig` says.
    normal : path, optional
        ``.npy`` or ``.png`` in ``normal_convention``.
    mask : path, optional
        ``.png`` (nonzero in) or ``.npy``.
    depth_scale : float, optional
        Stored value per depth unit of a 16-bit PNG.
    normal_convention : str
        A name of :data:`recon.core.conventions.CONVENTIONS`.
    """

    depth: Path | None = None
    normal: Path | None = None
    mask: Path | None = None
    depth_scale: float | None = None
    normal_convention: str = "geowizard"

    def paths(self) -> list[Path]:
        return [Path(p) for p in (self.depth, self.normal, self.mask) if p is not None]


@dataclass(frozen=True)
class PhotoInputs:
    """What :func:`recon.reconstruct` gets for one photo: its image, its cues, its settings and its predictor.

    Attributes
    ----------
    image : path or (H, W, 3) uint8 array
        The photo (a path: read upright, EXIF applied) or the built-in example's image.
    depth, normal, mask : arrays or None
        (H, W) float32 depth, (H, W, 3) float32 normals in the OpenCV frame, (H, W) bool; None: not given.
    size : (int, int)
        (W, H) of the upright image.
    config : ReconstructionConfig
    predictor : callable or None
        Predicts the missing cues; None when every cue is given.
    note : str or None
        Why the example's rendered cues are used instead of GeoWizard's (no checkpoint, no torch).
    """

    image: object
    depth: np.ndarray | None
    normal: np.ndarray | None
    mask: np.ndarray | None
    size: tuple[int, int]
    config: ReconstructionConfig
    predictor: Callable | None = None
    note: str | None = None

    def reconstruct(self, *, intrinsics: Intrinsics | None = None, max_pixels: int | None = None, **callbacks):
        """:func:`recon.reconstruct` on these inputs (``callbacks``: its ``stage`` and ``step``)."""
        from recon.pipeline import reconstruct

        return reconstruct(
            self.image,
            depth=self.depth,
            normal=self.normal,
            intrinsics=intrinsics,
            mask=self.mask,
            config=self.config,
            predictor=self.predictor,
            max_pixels=max_pixels,
            **callbacks,
        )


def read_inputs(
    image: "str | os.PathLike[str]",
    cues: CueFiles = CueFiles(),
    config: ReconstructionConfig = ReconstructionConfig(),
    *,
    find_predictor: PredictorFinder | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> PhotoInputs:
    """Read a photo's size and its cue files (bounded), check them against it, and pick its predictor.

    A cue must have the upright photo's size; one with the stored size of a photo that EXIF turns is
    refused with that reason. Normals that fit another convention than ``cues.normal_convention`` are
    refused with the one they fit. A photo without both cues asks ``find_predictor(True)`` for its predictor
    (default: :func:`recon.pipeline.find_predictor` of the released checkpoint).

    Raises
    ------
    InputError
        Naming the file: unreadable, too large, the wrong size or convention; an anchor outside the image.
    """
    from recon.io.images import image_size, read_mask
    from recon.io.maps import read_depth, read_normals

    size = image_size(image, max_pixels=max_pixels)
    check_anchor(config, size)  # before any cue is read or a model loaded
    depth = normal = mask = None
    if cues.depth is not None:
        depth = read_depth(cues.depth, scale=cues.depth_scale, max_pixels=max_pixels)
    if cues.normal is not None:
        normal = read_normals(cues.normal, cues.normal_convention, max_pixels=max_pixels)
    if cues.mask is not None:
        mask = read_mask(cues.mask, max_pixels=max_pixels)
    for name, path, cue in (("depth", cues.depth, depth), ("normal", cues.normal, normal), ("mask", cues.mask, mask)):
        if cue is not None and (cue.shape[1], cue.shape[0]) != size:
            stored_size = image_size(image, max_pixels=max_pixels, upright=False)
            raise _size_error(name, path, (cue.shape[1], cue.shape[0]), size, stored_size)
    if normal is not None:
        from recon.core.plausibility import diagnose_normals

        problem = diagnose_normals(normal, cues.normal_convention, mask, depth=depth)
        if problem is not None:
            raise InputError(convention_message(problem), cues.normal)
    predictor = None
    if depth is None or normal is None:
        predictor = (find_predictor or released_checkpoint)(True)[0]
    return PhotoInputs(Path(image), depth, normal, mask, size, config, predictor)


def _size_error(name: str, path, found: tuple[int, int], size: tuple[int, int], stored: tuple[int, int]) -> InputError:
    """The refusal of a cue of (W, H) ``found`` for a photo seen ``size`` and stored ``stored``."""
    if found == stored:
        return InputError(
            f"the {name} cue is {found[0]}x{found[1]}, the photo's stored size, but the photo is seen "
            f"{size[0]}x{size[1]} (its EXIF orientation turns it): give cues for the upright image",
            path,
        )
    return InputError(f"the {name} cue is {found[0]}x{found[1]} but the image is {size[0]}x{size[1]}", path)


def convention_message(problem) -> str:
    """A :class:`recon.core.plausibility.ConventionProblem` with the option that fixes it.

    It names the command lines' ``--normal-convention``; the app shows its own field's label instead.
    """
    hint = "" if problem.suggestion is None else f" (try --normal-convention {problem.suggestion})"
    return f"{problem.message}{hint}"


def check_anchor(config: ReconstructionConfig, size: tuple[int, int]) -> None:
    """Refuse a known-depth anchor that lies outside the (W, H) image."""
    if config.anchor is None:
        return
    (row, col), _ = config.anchor
    if not (0 <= row < size[1] and 0 <= col < size[0]):
        raise InputError(f"--anchor pixel (row {row}, col {col}) lies outside the {size[0]}x{size[1]} image")


def released_checkpoint(required: bool):
    """The default :data:`PredictorFinder`: the released checkpoint at the default settings."""
    from recon.pipeline import find_predictor

    return find_predictor(None, required=required)
