"""Where predictions come from: a folder written by any predictor, or a Python callable.

A prediction folder holds one file per sample and map, and a
``predictions.json`` manifest that says how to read them::

    {"depth_kind": "depth", "normal_convention": "geowizard", "layout": "toolkit",
     "predictor": "GeoWizard v1", "settings": {...}}

``depth_kind``
    ``depth`` (affine-invariant depth, aligned by least squares),
    ``disparity`` (aligned in disparity) or ``metric`` (not aligned).
``normal_convention``
    A name of :mod:`recon.core.conventions`.
``layout``
    ========================  ============================================================
    ``toolkit`` (default)     ``<id>_depth.npy`` (H, W), ``<id>_normal.npy`` (H, W, 3)
    ``marigold``              Marigold's own output: depth ``<dir>/pred_<stem>.npy``
                              (NYU ``rgb_NNNN`` → ``pred_NNNN``), normals ``<id>.npy`` (3, H, W)
    ``geowizard-ref``         the reference CLI's flat ``depth_npy/<stem>_pred.npy`` and
                              ``normal_npy/<stem>_pred.npy`` (refused when stems repeat)
    ========================  ============================================================

``<id>`` is the sample id: the RGB path relative to the benchmark root without
its extension. A file that does not exist is a missing prediction (a
``missing`` row), not an error; a file that exists but cannot be used is an
error that names it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from recon.core.config import DEFAULT_MAX_PIXELS
from recon.core.conventions import check_convention, convert_normals
from recon.errors import InputError
from recon.io.files import read_npy
from recon.io.structured import field, read_json

MANIFEST = "predictions.json"
DEPTH_KINDS = ("depth", "disparity", "metric")
LAYOUTS = ("toolkit", "marigold", "geowizard-ref")
#: The alignment each kind of depth is scored with, unless the user asks for another.
ALIGNMENT_OF_KIND = {"depth": "least_square", "disparity": "least_square_disparity", "metric": "none"}


@dataclass(frozen=True, repr=False)
class Maps:
    """One sample's prediction.

    Attributes
    ----------
    depth : (H, W) float or None
        As stored (see ``depth_kind``).
    normal : (H, W, 3) float or None
        Canonical OpenCV frame.
    """

    depth: np.ndarray | None = None
    normal: np.ndarray | None = None

    def __repr__(self) -> str:
        parts = [
            f"{name} {getattr(self, name).shape}" for name in ("depth", "normal") if getattr(self, name) is not None
        ]
        return f"Maps({', '.join(parts) or 'empty'})"


@dataclass(frozen=True)
class PredictionInfo:
    """What a prediction source declares: its depth kind, normal convention and provenance."""

    depth_kind: str = "depth"
    normal_convention: str = "opencv"
    layout: str = "toolkit"
    predictor: str = "unknown"
    settings: dict | None = None

    def __post_init__(self) -> None:
        if self.depth_kind not in DEPTH_KINDS:
            raise ValueError(f"depth_kind must be one of {', '.join(DEPTH_KINDS)}, got {self.depth_kind!r}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        check_convention(self.normal_convention)

    def to_json(self) -> dict:
        return {
            "depth_kind": self.depth_kind,
            "normal_convention": self.normal_convention,
            "layout": self.layout,
            "predictor": self.predictor,
            "settings": self.settings or {},
        }


def read_prediction_info(folder: "str | os.PathLike[str]") -> PredictionInfo:
    """The folder's ``predictions.json`` (defaults when there is none), checked."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        return PredictionInfo()
    given = read_json(path)
    if not isinstance(given, dict):
        raise InputError("not a usable prediction manifest (expected a JSON object)", path)
    kinds = {
        "depth_kind": str,
        "normal_convention": str,
        "layout": str,
        "predictor": str,
        "settings": (dict, type(None)),
    }
    known = {name: field(given, name, kind, path) for name, kind in kinds.items() if name in given}
    try:
        return PredictionInfo(**known)
    except ValueError as error:
        raise InputError(f"not a usable prediction manifest ({error})", path) from None


class PredictionFolder:
    """Predictions stored as files (module docstring), read on demand.

    Parameters
    ----------
    folder : path-like
    info : PredictionInfo, optional
        Overrides the folder's ``predictions.json``.
    max_pixels : int
        Largest H × W of a prediction file, checked from its header (``--max-pixels``).
    """

    def __init__(
        self,
        folder: "str | os.PathLike[str]",
        info: PredictionInfo | None = None,
        *,
        max_pixels: int = DEFAULT_MAX_PIXELS,
    ) -> None:
        self.folder = Path(folder)
        self.max_pixels = max_pixels
        if not self.folder.is_dir():
            raise InputError("the predictions folder does not exist", self.folder)
        self.info = info or read_prediction_info(self.folder)

    def __repr__(self) -> str:
        return f"PredictionFolder({str(self.folder)!r}, layout={self.info.layout})"

    def check_ids(self, sample_ids: list[str]) -> None:
        """Refuse the flat ``geowizard-ref`` layout when two samples share a file stem."""
        if self.info.layout != "geowizard-ref":
            return
        seen: dict[str, str] = {}
        for sample_id in sample_ids:
            stem = PurePosixPath(sample_id).name
            if stem in seen:
                raise InputError(
                    f"the geowizard-ref layout is flat, and samples {seen[stem]!r} and {sample_id!r} share the "
                    f"stem {stem!r}: it cannot tell them apart (write predictions in the toolkit layout)",
                    self.folder,
                )
            seen[stem] = sample_id

    def paths(self, sample_id: str) -> tuple[Path, Path]:
        """(depth file, normal file) of a sample in this layout."""
        rel = PurePosixPath(sample_id)
        if self.info.layout == "toolkit":
            return self.folder / f"{sample_id}_depth.npy", self.folder / f"{sample_id}_normal.npy"
        if self.info.layout == "marigold":
            stem = rel.name
            depth_name = "pred_" + (stem[4:] if stem.startswith("rgb_") else stem) + ".npy"
            return self.folder / rel.parent / depth_name, self.folder / f"{sample_id}.npy"
        return self.folder / "depth_npy" / f"{rel.name}_pred.npy", self.folder / "normal_npy" / f"{rel.name}_pred.npy"

    def predict(self, sample_id: str) -> Maps | None:
        """The sample's maps, or None when no file exists for it."""
        depth_path, normal_path = self.paths(sample_id)
        if not depth_path.is_file() and not normal_path.is_file():
            return None
        depth = normal = None
        if depth_path.is_file():
            depth = read_npy(depth_path, name="depth prediction", max_pixels=self.max_pixels)
            depth = depth[0] if depth.ndim == 3 and depth.shape[0] == 1 else depth
            if depth.ndim != 2:
                raise InputError(f"a depth prediction is (H, W), got {depth.shape}", depth_path)
        if normal_path.is_file():
            # a (3, H, W) Marigold file checks 3 × H against the limit: its header still bounds what is read
            stored = read_npy(normal_path, name="normal prediction", max_pixels=self.max_pixels)
            if self.info.layout == "marigold" and stored.ndim == 3 and stored.shape[0] == 3:
                stored = stored.transpose(1, 2, 0)
            if stored.ndim != 3 or stored.shape[2] != 3:
                raise InputError(f"a normal prediction is (H, W, 3), got {stored.shape}", normal_path)
            # kept in the file's float dtype (scoring converts the pixels it uses to float64)
            normal = convert_normals(stored, self.info.normal_convention, "opencv")
        return Maps(depth, normal)


class CallablePredictions:
    """Predictions computed by a Python function ``fn(rgb) -> {"depth": ..., "normal": ...}``.

    Parameters
    ----------
    fn : callable
        Takes the (H, W, 3) uint8 image a benchmark gives and returns a mapping
        with ``depth`` (H, W) and/or ``normal`` (H, W, 3) in ``info``'s kind and convention.
    info : PredictionInfo
    """

    def __init__(self, fn: Callable[[np.ndarray], dict], info: PredictionInfo) -> None:
        self.fn, self.info = fn, info

    def __repr__(self) -> str:
        return f"CallablePredictions({getattr(self.fn, '__name__', self.fn)!r})"

    def __call__(self, sample) -> Maps:
        out = self.fn(sample.rgb)
        depth, normal = out.get("depth"), out.get("normal")
        if normal is not None:
            normal = convert_normals(np.asarray(normal, dtype=np.float64), self.info.normal_convention, "opencv")
        return Maps(None if depth is None else np.asarray(depth), normal)
