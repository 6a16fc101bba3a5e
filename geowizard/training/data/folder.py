"""The generic folder dataset (spec R2): your own images with depth, and normals when you have them.

::

    my_data/
      geowizard_dataset.json      {"domain": "indoor", "depth_type": "planar", ...}
      rgb/<stem>.png|jpg          required
      depth/<stem>.npy|png|exr    required (recon.io.read_depth; PNGs need "depth_scale")
      normal/<stem>.npy|png       optional, in the manifest's "normal_convention"
      mask/<stem>.png|npy         optional, non-zero = valid
      camera/<stem>.json          optional {"fx", "fy", "cx", "cy"} at the RGB resolution

Manifest keys: ``domain`` (required), ``depth_type`` ("planar" z-depth, or "ray" length, converted),
``depth_scale``, ``valid_range`` [min, max], ``far_plane`` (default: the largest valid depth),
``normal_convention`` (default "opencv"), ``intrinsics`` (when there are no camera files),
``assume_fov_deg`` (the horizontal field of view to assume when neither gives the camera), ``weight``
(the dataset's share in a weighted mixture, :class:`geowizard.training.data.mixture.MixtureDataset`).

Without ``normal/`` the normals are derived from the depth by the least-squares fit
(:func:`recon.core.normals.normals_from_depth`, 5×5 windows, fits across depth jumps over 5 % left out),
which needs the camera, and cached in ``.derived_normals/`` beside the data. Normals that face away
from the camera are turned around and counted (:attr:`FolderDataset.flipped`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geowizard.config import DOMAINS
from geowizard.training.data.sample import Sample
from recon.errors import InputError, shown
from recon.io import IMAGE_SUFFIXES
from recon.io.structured import field, read_json

__all__ = ["MANIFEST", "FolderDataset", "FolderManifest"]

MANIFEST = "geowizard_dataset.json"
#: The settings of the normal fit that derives missing normals (they key the cache).
DERIVE = {"window": 5, "max_rel_depth_jump": 0.05}


@dataclass(frozen=True)
class FolderManifest:
    """``geowizard_dataset.json`` (see the module's documentation for each key)."""

    domain: str
    depth_type: str = "planar"
    depth_scale: float | None = None
    valid_range: tuple[float, float] | None = None
    far_plane: float | None = None
    normal_convention: str = "opencv"
    intrinsics: dict | None = None
    assume_fov_deg: float | None = None
    weight: float = 1.0

    @classmethod
    def read(cls, path: Path) -> "FolderManifest":
        if not path.is_file():
            raise InputError(f"no {MANIFEST} (make one with geowizard make-dataset-manifest)", path)
        return cls.from_values(read_json(path), path)

    @classmethod
    def from_values(cls, values, path: Path) -> "FolderManifest":
        """The manifest of parsed JSON ``values``; errors name ``path``."""
        from recon.core.conventions import CONVENTIONS

        values = dict(values) if isinstance(values, dict) else values
        if not isinstance(values, dict):
            raise InputError("the manifest must be a JSON object", path)
        unknown = sorted(set(values) - set(cls.__dataclass_fields__))
        if unknown:
            raise InputError(f"unknown manifest keys {', '.join(unknown)}", path)
        if values.get("domain") not in DOMAINS:
            raise InputError(f"the manifest's domain must be one of {', '.join(DOMAINS)}", path)
        if values.get("depth_type", "planar") not in ("planar", "ray"):
            raise InputError(f"unknown depth_type {values['depth_type']!r}; use 'planar' or 'ray'", path)
        if values.get("normal_convention", "opencv") not in CONVENTIONS:
            raise InputError(
                f"unknown normal_convention {values['normal_convention']!r}; use one of {', '.join(CONVENTIONS)}", path
            )
        number_or_null = (float, type(None))
        for name, kinds in (("depth_scale", number_or_null), ("far_plane", number_or_null), ("weight", float)):
            value = field(values, name, kinds, path, default=None)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise InputError(f"the field {name} must be a positive number, got {shown(value)}", path)
        fov = field(values, "assume_fov_deg", number_or_null, path, default=None)
        if fov is not None and not 0 < fov < 180:
            raise InputError(f"the field assume_fov_deg must lie strictly between 0 and 180, got {shown(fov)}", path)
        field(values, "intrinsics", (dict, type(None)), path, default=None)
        valid_range = field(values, "valid_range", (list, type(None)), path, default=None)
        if valid_range is not None:
            numbers = len(valid_range) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in valid_range
            )
            if not (numbers and 0 <= valid_range[0] < valid_range[1]):
                raise InputError(
                    f"the field valid_range must be [min, max] with 0 <= min < max, got {shown(valid_range)}", path
                )
            values["valid_range"] = tuple(valid_range)
        return cls(**values)


class FolderDataset(Sequence):
    """The samples of a folder in the layout above, read (and checked) when indexed.

    Parameters
    ----------
    root : path
        The dataset folder.
    manifest : FolderManifest, optional
        Instead of the folder's ``geowizard_dataset.json``.

    Raises :class:`InputError` naming the file at fault, at construction, for what can be checked
    without reading the maps: the manifest, unpaired stems, depth PNGs without a scale, and normals
    to derive without a camera.
    """

    def __init__(self, root: "str | os.PathLike[str]", *, manifest: FolderManifest | None = None) -> None:
        self.root = Path(root)
        self.manifest = manifest or FolderManifest.read(self.root / MANIFEST)
        self.files = _paired_files(self.root)
        self.stems = sorted(self.files)
        self.flipped: dict[str, int] = {}
        pngs = [self.files[s]["depth"] for s in self.stems if self.files[s]["depth"].suffix.lower() == ".png"]
        if pngs and self.manifest.depth_scale is None:
            raise InputError("depth PNGs need 'depth_scale' in the manifest (stored value per depth unit)", pngs[0])
        if not (self.root / "normal").is_dir() or self.manifest.depth_type == "ray":
            for stem in self.stems:
                if not self._has_camera(stem):
                    raise InputError(
                        "no camera for this sample: its normals must be derived (or its ray depth converted); give "
                        "camera/<stem>.json, 'intrinsics' or 'assume_fov_deg' in the manifest",
                        self.files[stem]["rgb"],
                    )

    def __len__(self) -> int:
        return len(self.stems)

    def __getitem__(self, index: int) -> Sample:
        from recon.core.camera import pixel_rays
        from recon.core.plausibility import MIN_USABLE_SPARSE_FRACTION, camera_problem, depth_problem
        from recon.io.images import read_image, read_mask
        from recon.io.maps import read_depth, read_normals

        stem = self.stems[index]
        files = self.files[stem]
        rgb, _ = read_image(files["rgb"])
        depth = read_depth(files["depth"], scale=self.manifest.depth_scale).astype(np.float32)
        if depth.shape != rgb.shape[:2]:
            raise InputError(f"the depth is {depth.shape[1]}x{depth.shape[0]}, the image is not", files["depth"])
        # The camera is read once per sample; __init__ made sure one exists where ray depth or derived normals need it.
        K = self.camera(stem, rgb.shape[:2]) if self._has_camera(stem) else None
        rays = None if K is None else pixel_rays(K)
        if self.manifest.depth_type == "ray":
            depth = depth / np.linalg.norm(rays, axis=2).astype(np.float32)
        mask = read_mask(files["mask"]) if "mask" in files else None
        problem = depth_problem(depth, mask, metric=True, min_fraction=MIN_USABLE_SPARSE_FRACTION)
        if problem is not None:  # it would train on the fill value alone
            raise InputError(f"the depth is not usable: {problem}", files["depth"])
        camera = None if K is None else camera_problem(K, np.eye(4))
        if camera is not None:
            raise InputError(f"the camera has {camera}", self._camera_file(stem))
        valid = np.isfinite(depth) & (depth > 0)
        if self.manifest.valid_range is not None:
            low, high = self.manifest.valid_range
            valid &= (depth >= low) & (depth <= high)
        if mask is not None:
            valid &= mask
        if "normal" in files:
            normal = read_normals(files["normal"], self.manifest.normal_convention)
        else:
            normal, fitted = self._derived_normals(stem, depth, valid, K)
            valid &= fitted
        if rays is not None:
            normal = self._facing_camera(stem, normal, valid, rays)
        return Sample(
            rgb, depth, normal.astype(np.float32), valid, self.manifest.domain, stem, K, self.manifest.far_plane
        )

    def camera(self, stem: str, size: tuple[int, int]):
        """The sample's :class:`~recon.core.camera.Intrinsics`: its camera file, the manifest's, or the view angle."""
        from recon.core.camera import Intrinsics

        height, width = size
        path = self.root / "camera" / f"{stem}.json"
        values = None
        if path.is_file():
            values = read_json(path)
        values = values or self.manifest.intrinsics
        if values is not None:
            try:
                fx, fy, cx, cy = (float(values[key]) for key in ("fx", "fy", "cx", "cy"))
                return Intrinsics(fx, fy, cx, cy, width, height)
            except (KeyError, TypeError, ValueError) as error:
                raise InputError(f"a camera is {{fx, fy, cx, cy}} in pixels ({error})", path) from None
        return Intrinsics.from_fov(width, height, self.manifest.assume_fov_deg)

    def _camera_file(self, stem: str) -> Path:
        """Where the sample's camera comes from: its camera file, else the manifest."""
        path = self.root / "camera" / f"{stem}.json"
        return path if path.is_file() else self.root / MANIFEST

    def _has_camera(self, stem: str) -> bool:
        return (
            (self.root / "camera" / f"{stem}.json").is_file()
            or self.manifest.intrinsics is not None
            or self.manifest.assume_fov_deg is not None
        )

    def _derived_normals(self, stem: str, depth: np.ndarray, valid: np.ndarray, K):
        """Normals fitted to the depth (:data:`DERIVE`), cached per sample and fit settings."""
        from recon.core.normals import normals_from_depth
        from recon.io.atomic import save_npy_atomic
        from recon.io.files import read_npy

        key = "w{window}_j{max_rel_depth_jump:g}".format(**DERIVE)
        cache = self.root / ".derived_normals" / f"{stem}.{key}.npy"
        if cache.is_file():
            normal = read_npy(cache, "H W 3", name="derived normals")
            return normal, np.linalg.norm(normal, axis=2) > 0.5
        normal, fitted = normals_from_depth(depth, K, mask=valid, **DERIVE)
        normal = np.where(fitted[..., None], normal, 0.0).astype(np.float32)
        cache.parent.mkdir(exist_ok=True)
        save_npy_atomic(cache, normal)
        return normal, fitted

    def _facing_camera(self, stem: str, normal, valid, rays) -> np.ndarray:
        """The normals turned to face the camera where they face away, counted in :attr:`flipped`."""
        from geowizard.training.data.transforms import turned_to_camera

        normal, away = turned_to_camera(normal, valid, rays)
        self.flipped[stem] = int(away.sum())
        return normal

    def __repr__(self) -> str:
        return f"FolderDataset({str(self.root)!r}, {len(self)} samples, {self.manifest.domain})"


def _paired_files(root: Path) -> dict[str, dict[str, Path]]:
    """Each stem's files by folder; a stem missing from rgb/ or depth/ (or from normal/ or mask/, when they
    exist) is an error naming the first ones."""
    folders = {}
    for name in ("rgb", "depth", "normal", "mask"):
        folder = root / name
        if not folder.is_dir():
            if name in ("rgb", "depth"):
                raise InputError(f"no {name}/ folder", root)
            continue
        paths = [p for p in sorted(folder.iterdir()) if p.is_file() and not p.name.startswith(".")]
        if name == "rgb":
            paths = [p for p in paths if p.suffix.lower() in IMAGE_SUFFIXES]
        files = {p.stem: p for p in paths}
        if len(files) < len(paths):  # e.g. room.png and room.jpg: which one pairs with depth/room.npy?
            twice = sorted({p.stem for p in paths if sum(q.stem == p.stem for q in paths) > 1})
            raise InputError(f"several files share the stem {twice[0]!r}; keep one per sample", folder)
        folders[name] = files
    stems = set(folders["rgb"])
    for name, files in folders.items():
        for missing, other in ((sorted(stems - set(files)), name), (sorted(set(files) - stems), "rgb")):
            if missing:
                shown = ", ".join(missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
                raise InputError(f"{len(missing)} samples have no {other}/ file: {shown}", root / other)
    if not stems:
        raise InputError("no images in rgb/", root / "rgb")
    return {stem: {name: files[stem] for name, files in folders.items()} for stem in stems}
