"""The reference trainer's own data layout (spec §3.2, §3.3), for users who hold data in it.

Under ``root``, one annotation file per dataset lists its samples::

    Hypersim/annotations/annos_all.json       {"files": [{"meta_data": "<pickle path>"}, ...]}
    replica/annotations/annos_all.json        the same
    3d_ken_burns/annotations/annos_all.json   the same
    simulation_disparity/annos_all.json       {"files": [{"meta_data": {...}}, ...]} (inline)
    objaverse/annos_all.json                  ["<G-Objaverse object folder>", ...]

Paths are relative to ``root``. Each sample's metadata names its image, depth and normal files and
its camera ``cam_in`` = [fx, fy, cx, cy]. The decoding is the reference's, per dataset (depth units,
invalid values, normal axes, the scale factor applied before cropping); far fills are its own.
Depths are not divided by the scale factor as the reference does: the training targets are
normalised per sample, so only the ratio of the fill to the scene depth matters, and it is kept.

The metadata are pickles; they are read with an unpickler that admits plain containers and numpy
arrays only, so a metadata file cannot run code. Every sample's normals are checked on its data: a
sample whose normals mostly face away from the camera is refused (its frame is not the assumed one);
the few that do are turned around.
"""

from __future__ import annotations

import io
import os
import pickle
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geowizard.training.data.sample import Sample
from recon.errors import InputError, one_line
from recon.io.structured import read_json

__all__ = ["REFERENCE_DATASETS", "ReferenceDataset", "read_metadata", "reference_datasets"]


@dataclass(frozen=True)
class _Kind:
    """How the reference reads one dataset."""

    annotations: str  # relative to the root
    domain: str
    scale: float  # resize factor before cropping
    far: float | None  # fill of invalid pixels (None: the sample's farthest valid depth)


#: The datasets of the reference mixture (spec §3.1); the objaverse list is read by the G-Objaverse adapter.
REFERENCE_DATASETS = {
    "hypersim": _Kind("Hypersim/annotations/annos_all.json", "indoor", 1.0, None),
    "replica": _Kind("replica/annotations/annos_all.json", "indoor", 1.5, 10.0),
    "3d_ken_burns": _Kind("3d_ken_burns/annotations/annos_all.json", "outdoor", 1.5, 80.0),
    "simulation_disparity": _Kind("simulation_disparity/annos_all.json", "outdoor", 0.4, 510.0),
}

#: The only globals a metadata pickle may name: numpy's array and scalar reconstruction.
_ALLOWED_GLOBALS = {
    (module, name)
    for module in ("numpy.core.multiarray", "numpy._core.multiarray")
    for name in ("_reconstruct", "scalar")
} | {("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict")}


class _MetadataUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}")
        return super().find_class(module, name)


def read_metadata(path: Path) -> dict:
    """A sample's metadata pickle, read without running code."""
    try:
        value = _MetadataUnpickler(io.BytesIO(path.read_bytes())).load()
    except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as error:
        raise InputError(f"not a metadata pickle ({one_line(error)})", path) from None
    if not isinstance(value, dict):
        raise InputError("the metadata pickle holds no dict", path)
    return value


class ReferenceDataset(Sequence):
    """One dataset of the reference layout (``kind`` one of :data:`REFERENCE_DATASETS`)."""

    def __init__(self, root: "str | os.PathLike[str]", kind: str) -> None:
        if kind not in REFERENCE_DATASETS:
            raise ValueError(f"kind must be one of {', '.join(REFERENCE_DATASETS)}, got {kind!r}")
        self.root, self.kind, self.spec = Path(root), kind, REFERENCE_DATASETS[kind]
        self.annotations = self.root / self.spec.annotations
        try:
            files = read_json(self.annotations)["files"]
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise InputError(f"not a reference annotation file ({one_line(error)})", self.annotations) from None
        if not isinstance(files, list) or not all(isinstance(f, dict) and "meta_data" in f for f in files):
            raise InputError("the annotation's files must be a list of {'meta_data': ...}", self.annotations)
        self.entries = [entry["meta_data"] for entry in files]
        if kind in ("hypersim", "replica"):  # the frames the reference skips (it reads every pickle to know)
            try:
                kept = [entry for entry in self.entries if _usable(kind, self._read(entry))]
            except InputError:
                raise
            except (TypeError, ValueError, AttributeError) as error:
                raise InputError(f"unusable is_complete or invalid_num ({one_line(error)})", self.annotations) from None
            self.skipped, self.entries = len(self.entries) - len(kept), kept
        else:
            self.skipped = 0
        # Ken Burns pairs: the reference draws left or right per access; here each view is a sample.
        self.views = ("left", "right") if kind == "3d_ken_burns" else ("left",)
        self.flipped: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self.entries) * len(self.views)

    def metadata(self, index: int) -> tuple[dict, str]:
        """The metadata of sample ``index`` and a name for it."""
        entry = self.entries[index // len(self.views)]
        return self._read(entry), (f"[{index}]" if isinstance(entry, dict) else str(entry))

    def _read(self, entry) -> dict:
        if isinstance(entry, dict):
            return entry
        if not isinstance(entry, str):
            raise InputError("a meta_data entry must be a pickle path or a dict", self.annotations)
        return read_metadata(self.root / entry)

    def __getitem__(self, index: int) -> Sample:
        from recon.core.camera import Intrinsics

        meta, name = self.metadata(index)
        right = self.views[index % len(self.views)] == "right"
        try:
            rgb_key = "rgb_right" if right else "rgb"
            rgb_file = meta["rgbs"]["rgb_tonemap"] if self.kind == "hypersim" else meta[rgb_key]
            depth_file, normal_file = (
                (meta["depth_right"], meta["normal_right"]) if right else (meta["depth"], meta["normal"])
            )
            fx, fy, cx, cy = (float(v) for v in meta["cam_in"])
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"the metadata lacks a key or a camera ({one_line(error)})", self.root / name) from None
        rgb, depth, normal, invalid = _DECODERS[self.kind](self.root, rgb_file, depth_file, normal_file)
        if depth.shape != rgb.shape[:2] or normal.shape != (*rgb.shape[:2], 3):
            raise InputError(
                f"the depth or normals are not {rgb.shape[1]}x{rgb.shape[0]} like the image", self.root / name
            )
        length = np.linalg.norm(np.nan_to_num(normal), axis=2)
        invalid = invalid | ~np.isfinite(depth) | (depth <= 0) | ~np.isfinite(normal).all(axis=2) | (length < 1e-6)
        depth = np.where(invalid, 0.0, depth).astype(np.float32)
        normal = np.where(invalid[..., None], 0.0, np.nan_to_num(normal) / np.maximum(length, 1e-6)[..., None])
        normal = normal.astype(np.float32)
        height, width = depth.shape
        # cam_in is the reference's [fx, fy, cx, cy] with half-pixel centres (Hypersim's 512, 384 at 1024x768).
        K = Intrinsics(fx, fy, cx - 0.5, cy - 0.5, width, height)
        sample = Sample(rgb, depth, normal, ~invalid, self.spec.domain, f"{self.kind}/{name}", K, self.spec.far)
        sample = self._facing_camera(_cropped(sample, meta) if self.kind == "hypersim" else sample)
        return sample if self.spec.scale == 1.0 else _rescaled(sample, self.spec.scale)

    def _facing_camera(self, sample: Sample) -> Sample:
        from dataclasses import replace

        from geowizard.training.data.transforms import turned_to_camera
        from recon.core.camera import pixel_rays

        normal, away = turned_to_camera(sample.normal, sample.valid, pixel_rays(sample.intrinsics))
        if sample.valid.any() and away.sum() > 0.5 * sample.valid.sum():
            raise InputError("most normals face away from the camera: not the frame this dataset assumes", sample.name)
        self.flipped[sample.name] = int(away.sum())
        return replace(sample, normal=normal)

    def __repr__(self) -> str:
        return f"ReferenceDataset({str(self.root)!r}, {self.kind!r}, {len(self)} samples)"


def reference_datasets(root: "str | os.PathLike[str]", kinds: Sequence[str] | None = None) -> list[Sequence[Sample]]:
    """The datasets of the reference layout found under ``root`` (or ``kinds``), objaverse included."""
    from geowizard.training.data.gobjaverse import GObjaverseDataset

    root = Path(root)
    chosen = kinds or [k for k, spec in REFERENCE_DATASETS.items() if (root / spec.annotations).is_file()]
    datasets: list[Sequence[Sample]] = [ReferenceDataset(root, kind) for kind in chosen if kind != "objaverse"]
    listing = root / "objaverse" / "annos_all.json"
    if (kinds is None and listing.is_file()) or (kinds and "objaverse" in kinds):
        try:
            folders = read_json(listing)
        except (OSError, ValueError) as error:
            raise InputError(f"not an objaverse listing ({one_line(error)})", listing) from None
        if not isinstance(folders, list) or not all(isinstance(f, str) for f in folders):
            raise InputError("the objaverse listing must be a list of folders", listing)
        views = ("00000", "00010", "00020", "00030")  # the reference's four views
        datasets += [GObjaverseDataset(root / folder, views=views) for folder in folders]
    if not datasets:
        raise InputError("no reference annotation files here (e.g. Hypersim/annotations/annos_all.json)", root)
    return datasets


# --------------------------------------------------------------------------- per-dataset decoding (spec §3.3)


def _hypersim(root: Path, rgb_file, depth_file, normal_file):
    from geowizard.training.data.hypersim import read_hdf5
    from recon.core.conventions import convert_normals
    from recon.io.images import read_image

    rgb, _ = read_image(root / rgb_file)
    depth = read_hdf5(root / depth_file, rgb.shape[:2])
    normal = convert_normals(read_hdf5(root / normal_file, (*rgb.shape[:2], 3)), "opengl", "opencv")
    return rgb, depth, normal, depth > 60000


def _replica(root: Path, rgb_file, depth_file, normal_file):
    from recon.io.images import read_image
    from recon.io.maps import read_depth

    rgb, _ = read_image(root / rgb_file)
    depth = read_depth(root / depth_file, scale=512.0)
    coded, _ = read_image(root / normal_file)
    invalid = (coded == 128).all(axis=2) | (depth > 60000 / 512)  # (128, 128, 128): no normal
    return rgb, depth, coded / 255.0 * 2 - 1, invalid


def _ken_burns(root: Path, rgb_file, depth_file, normal_file):
    from recon.io.files import read_npy
    from recon.io.images import read_image
    from recon.io.maps import read_depth, read_exr_channels

    rgb, _ = read_image(root / rgb_file)
    path = root / depth_file
    stored = read_depth(path, scale=1.0) if path.suffix.lower() == ".png" else read_depth(path)
    depth = np.where(stored > 50000, 0.0, stored) / 100.0  # centimetres
    path = root / normal_file
    if path.suffix.lower() == ".exr":
        channels = read_exr_channels(path, what="normal map")
        normal = np.stack([channels[c] for c in "RGB"], axis=2)
    else:
        normal = read_npy(path, "H W 3", name="normal map")
    normal = normal * np.array([1.0, -1.0, 1.0])  # the reference negates y
    return rgb, np.minimum(depth, 80.0), normal, np.zeros(depth.shape, bool)


def _city(root: Path, rgb_file, depth_file, normal_file):
    from recon.io.images import read_image
    from recon.io.maps import read_depth

    rgb, _ = read_image(root / rgb_file)
    depth = read_depth(root / depth_file, scale=128.0)
    coded, _ = read_image(root / normal_file)  # RGB order: the reference's BGR read, reversed
    return rgb, depth, coded / 255.0 * 2 - 1, depth > 510  # beyond 510: the sky and far plane


#: (rgb, depth, normals, invalid) of a sample, from its files; validity and unit length are settled after.
_DECODERS = {"hypersim": _hypersim, "replica": _replica, "3d_ken_burns": _ken_burns, "simulation_disparity": _city}


def _usable(kind: str, meta: dict) -> bool:
    """Whether the reference trains on a frame: incomplete Hypersim frames need a complete window, and
    incomplete Replica frames may have at most 50 invalid pixels."""
    complete = meta.get("is_complete", True)
    if kind == "hypersim":
        return not isinstance(complete, dict) or bool(complete.get("state", True) or complete.get("is_crop"))
    return bool(complete) or int(meta.get("invalid_num", 0)) <= 50


def _cropped(sample: Sample, meta: dict) -> Sample:
    """Hypersim frames marked incomplete: their complete window (``crop_size`` = [h0, h1, w0, w1]), then ×1.2,
    as the reference does (:func:`_usable` left out those without a window)."""
    from dataclasses import replace

    complete = meta.get("is_complete", {"state": True})
    if not isinstance(complete, dict) or complete.get("state", True):
        return sample
    try:
        h0, h1, w0, w1 = (int(v) for v in complete["crop_size"])
        K = sample.intrinsics.crop(w0, h0, w1 - w0, h1 - h0)
    except (KeyError, TypeError, ValueError) as error:
        raise InputError(f"the complete window crop_size is unusable ({one_line(error)})", sample.name) from None
    window = (slice(h0, h1), slice(w0, w1))
    cropped = replace(
        sample, rgb=sample.rgb[window], depth=sample.depth[window], normal=sample.normal[window],
        valid=sample.valid[window], intrinsics=K,
    )  # fmt: skip
    return _rescaled(cropped, 1.2)


def _rescaled(sample: Sample, factor: float) -> Sample:
    from geowizard.training.data.transforms import rescale

    return rescale(sample, factor)
