"""Normal benchmarks in DSINE's layout (NYUv2, ScanNet, iBims-1, Sintel) and Marigold's copy of them.

DSINE (``dsine_eval/<set>/``), per sample ``<name>_img.png`` and

* ``<name>_normal.png``: 8-bit, n = v/255·2 − 1 (not renormalised), valid where
  any channel is nonzero; or, for iBims-1, ``<name>_normal.exr`` (float RGB),
  valid where ‖n‖ > 0.5;
* ``<name>_intrins.npy``: the 3×3 camera.

The stored vector is in the ``dsine`` convention (x left, y up, z toward the
viewer). Marigold's copy stores ``<name>_normal.npy`` (H, W, 3) float, valid
where ‖n‖ > 0, presumably in the ``opengl`` convention (unverified: the
runner's frame self-check catches a wrong guess). Split lines start with the
``_img`` path relative to the set's folder.
"""

from __future__ import annotations

import numpy as np

from recon.core.camera import Intrinsics
from recon.core.conventions import convert_normals
from recon.errors import InputError
from recon.evaluation.datasets import RootReader, strip_suffix
from recon.evaluation.datasets.archive import DataRoot, decode_exr_rgb
from recon.evaluation.samples import Sample

DSINE_CONVENTION = "dsine"
MARIGOLD_CONVENTION = "opengl"


#: Each 8-bit code v of a DSINE normal PNG decoded, v/255·2 − 1, and converted to the OpenCV frame, per channel:
#: looking codes up costs a third of decoding and converting whole images.
_PNG_LEVELS = convert_normals(
    np.repeat((np.arange(256) / 255.0 * 2.0 - 1.0)[:, None], 3, axis=1), DSINE_CONVENTION, "opencv"
)


def png_normals(raw: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 OpenCV normals of a DSINE normal PNG's (H, W, 3) uint8 codes."""
    return np.stack([_PNG_LEVELS[raw[..., c], c] for c in range(3)], axis=-1)


def _stem(rgb_path: str) -> str:
    """The prefix of the sample's files: ``<name>`` of ``<name>_img.png`` (DIODE's copy: the path without suffix)."""
    return rgb_path.rsplit("_img.", 1)[0] if "_img." in rgb_path else strip_suffix(rgb_path)


def _intrinsics(root: DataRoot, path: str, shape: tuple[int, int]) -> Intrinsics | None:
    if not root.exists(path):
        return None
    K = root.read_npy(path, ndim=(2,))
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"expected a 3x3 camera matrix with positive focals, got {K.tolist()}", root.where(path))
    return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), shape[1], shape[0])


class DsineNormals(RootReader):
    """DSINE's evaluation sets; ``domain`` is the set's (Sintel: outdoor, the rest indoor)."""

    def __init__(self, root: DataRoot, domain: str = "indoor") -> None:
        super().__init__(root)
        self.domain = domain

    def load(self, line: str) -> Sample:
        rgb_path = self.columns_of(line)[0]
        stem = _stem(rgb_path)
        rgb = self.read_rgb(rgb_path)
        png, exr = f"{stem}_normal.png", f"{stem}_normal.exr"
        if self.root.exists(exr) and not self.root.exists(png):
            stored = decode_exr_rgb(self.root.read(exr, expect="exr"), self.root.where(exr), what="normal map")
            valid = np.linalg.norm(stored, axis=-1) > 0.5
            normal, where = convert_normals(stored, DSINE_CONVENTION, "opencv"), self.root.where(exr)
        else:
            image = self.root.read_image(png)
            if image.mode != "RGB":
                raise InputError(f"expected an 8-bit RGB normal PNG, got mode {image.mode}", self.root.where(png))
            raw = np.asarray(image)
            valid = raw.any(axis=-1)
            normal, where = png_normals(raw), self.root.where(png)
        if normal.shape != (*rgb.shape[:2], 3):
            raise InputError(f"normals are {normal.shape}, the RGB {rgb.shape[:2]}", where)
        intrinsics = _intrinsics(self.root, f"{stem}_intrins.npy", rgb.shape[:2])
        return Sample(
            strip_suffix(rgb_path), rgb, self.domain, normal_gt=normal, normal_valid=valid, intrinsics=intrinsics
        )


class MarigoldNormals(RootReader):
    """Marigold's normals evaluation copy: ``<name>_img.png`` + ``<name>_normal.npy`` (H, W, 3)."""

    def __init__(self, root: DataRoot, domain: str | None = "indoor", convention: str = MARIGOLD_CONVENTION) -> None:
        super().__init__(root)
        self.domain, self.convention = domain, convention

    def load(self, line: str) -> Sample:
        from recon.evaluation.datasets.diode import path_domain

        rgb_path = self.columns_of(line)[0]
        stem = _stem(rgb_path)
        rgb = self.read_rgb(rgb_path)
        normal_path = f"{stem}_normal.npy"
        stored = self.root.read_npy(normal_path, ndim=(3,)).astype(np.float64)
        if stored.shape != (*rgb.shape[:2], 3):
            raise InputError(f"normals are {stored.shape}, the RGB {rgb.shape[:2]}", self.root.where(normal_path))
        valid = np.linalg.norm(stored, axis=-1) > 0
        domain = self.domain or path_domain(rgb_path)
        normal = convert_normals(stored, self.convention, "opencv")
        return Sample(strip_suffix(rgb_path), rgb, domain, normal_gt=normal, normal_valid=valid)
