"""Your own data: a folder of RGB images with ``<stem>_depth.npy`` and/or ``<stem>_normal.npy`` beside them.

Layout (any depth of sub-folders)::

    ROOT/eval.json                  optional settings, below
    ROOT/<path>/<stem>.png|.jpg     the image a predictor sees
    ROOT/<path>/<stem>_depth.npy    (H, W) metric z-depth, metres; 0, negative or non-finite = none
    ROOT/<path>/<stem>_normal.npy   (H, W, 3) normals; all-zero or non-finite = none
    ROOT/<path>/<stem>_mask.png     optional: nonzero = evaluate here

``eval.json`` (all keys optional): ``{"domain": "indoor", "min_depth": 1e-3,
"max_depth": 10, "normal_convention": "opencv", "fx": ..., "fy": ..., "cx":
..., "cy": ...}``. Without a split file every image with ground truth is a
sample, in sorted order.
"""

from __future__ import annotations

from pathlib import PurePosixPath

import numpy as np

from recon.core.camera import Intrinsics
from recon.core.conventions import check_convention, convert_normals
from recon.errors import InputError
from recon.evaluation.datasets import RootReader, strip_suffix
from recon.evaluation.datasets.archive import DataRoot
from recon.evaluation.samples import Sample
from recon.io import IMAGE_SUFFIXES
from recon.io.structured import parse_json

SETTINGS_FILE = "eval.json"
DEFAULTS = {"domain": "indoor", "min_depth": 1e-3, "max_depth": float("inf"), "normal_convention": "opencv"}


def read_settings(root: DataRoot) -> dict:
    """``eval.json`` merged over :data:`DEFAULTS`, checked."""
    settings = dict(DEFAULTS)
    if root.exists(SETTINGS_FILE):
        given = parse_json(root.read(SETTINGS_FILE, expect="json"), root.where(SETTINGS_FILE))
        if not isinstance(given, dict):
            raise InputError("expected a JSON object", root.where(SETTINGS_FILE))
        settings.update(given)
    try:
        check_convention(settings["normal_convention"])
        settings["min_depth"], settings["max_depth"] = float(settings["min_depth"]), float(settings["max_depth"])
    except (ValueError, TypeError) as error:
        raise InputError(str(error), root.where(SETTINGS_FILE)) from None
    if settings["domain"] not in ("indoor", "outdoor", "object"):
        raise InputError(
            f"domain must be indoor, outdoor or object, got {settings['domain']!r}", root.where(SETTINGS_FILE)
        )
    return settings


def list_samples(root: DataRoot) -> list[str]:
    """Every image with a ``_depth.npy`` or ``_normal.npy`` beside it, as split lines."""
    files = set(root.files())
    lines = []
    for name in sorted(files):
        path = PurePosixPath(name)
        if path.suffix.lower() not in IMAGE_SUFFIXES or path.stem.endswith("_mask"):
            continue
        stem = str(path.with_suffix(""))
        if f"{stem}_depth.npy" in files or f"{stem}_normal.npy" in files:
            lines.append(name)
    return lines


class Folder(RootReader):
    """The generic folder layout of the module docstring; split lines are image paths."""

    def __init__(self, root: DataRoot) -> None:
        super().__init__(root)
        self.settings = read_settings(root)

    @property
    def depth_range(self) -> tuple[float, float]:
        return self.settings["min_depth"], self.settings["max_depth"]

    def load(self, line: str) -> Sample:
        rgb_path = self.columns_of(line)[0]
        stem = strip_suffix(rgb_path)
        rgb = self.read_rgb(rgb_path)
        shape = rgb.shape[:2]
        mask = np.ones(shape, dtype=bool)
        if self.root.exists(f"{stem}_mask.png"):
            where = self.root.where(f"{stem}_mask.png")
            mask = np.asarray(self.root.read_image(f"{stem}_mask.png").convert("L")) > 0
            if mask.shape != shape:
                raise InputError(f"the mask is {mask.shape}, the image {shape}", where)
        fields = {}
        if self.root.exists(f"{stem}_depth.npy"):
            where = self.root.where(f"{stem}_depth.npy")
            depth = self.root.read_npy(f"{stem}_depth.npy", ndim=(2,)).astype(np.float64)
            if depth.shape != shape:
                raise InputError(f"the depth is {depth.shape}, the image {shape}", where)
            low, high = self.depth_range
            valid = mask & np.isfinite(depth) & (depth > max(low, 0.0)) & (depth < high)
            fields.update(depth_gt=np.where(valid, depth, 0.0), depth_valid=valid)
        if self.root.exists(f"{stem}_normal.npy"):
            where = self.root.where(f"{stem}_normal.npy")
            stored = self.root.read_npy(f"{stem}_normal.npy", ndim=(3,)).astype(np.float64)
            if stored.shape != (*shape, 3):
                raise InputError(f"the normals are {stored.shape}, the image {shape}", where)
            finite = np.all(np.isfinite(stored), axis=-1)
            stored = np.where(finite[..., None], stored, 0.0)
            normal = convert_normals(stored, self.settings["normal_convention"], "opencv")
            fields.update(normal_gt=normal, normal_valid=mask & finite & (np.linalg.norm(normal, axis=-1) > 0))
        if not fields:
            raise InputError("no _depth.npy or _normal.npy beside the image", self.root.where(rgb_path))
        return Sample(stem, rgb, self.settings["domain"], intrinsics=self._intrinsics(shape), **fields)

    def _intrinsics(self, shape: tuple[int, int]) -> Intrinsics | None:
        s = self.settings
        if "fx" not in s:
            return None
        height, width = shape
        fy = s.get("fy", s["fx"])
        cx, cy = s.get("cx", (width - 1) / 2), s.get("cy", (height - 1) / 2)
        return Intrinsics(float(s["fx"]), float(fy), float(cx), float(cy), width, height)
