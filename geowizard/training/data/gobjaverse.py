"""G-Objaverse renders (the release's ``campos_512_v4`` views) as training samples, as the reference reads them.

Each view ``V`` of an object is a folder ``V/`` holding ``V.png`` (RGBA), ``V.json`` (the camera:
axes ``x``, ``y``, ``z`` and ``origin`` in world space, ``x_fov`` and ``y_fov`` in radians) and
``V_nd.exr`` (world-space normals and depth). The decoding follows spec §3.3, which itself is partly
**inferred** from the reference code (there is no format document):

* the EXR's first three channels, in OpenCV's reading order (B, G, R), are a world normal in Unity's
  axes; Blender's are (x, y, z) = (−n₂, −n₀, n₁); the camera-frame normal is its components along
  the JSON axes, which are the OpenCV camera axes (x right, y down, z forward);
* the fourth channel (A) is z-depth; values nearer than the unit cube allows (‖origin‖ − √3/2) are
  background;
* background, back-facing (n · ray ≥ 0) and transparent pixels are invalid: white in the image, and
  trained as the reference's background depth 5, facing the camera.

Because the axes are inferred, every view is checked on its data: if most of the object's normals
face away from the camera after decoding, the file is not in the frame assumed here, and the view is
refused with an error naming it instead of being trained on silently.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from geowizard.training.data.sample import Sample
from recon.errors import InputError, one_line
from recon.io.structured import read_json

__all__ = ["BACKGROUND_DEPTH", "GObjaverseDataset", "decode_normals"]

#: The depth the reference gives background pixels (spec §3.1).
BACKGROUND_DEPTH = 5.0
#: Half the diagonal of the unit cube the objects are normalised into.
_HALF_DIAGONAL = 0.867


def decode_normals(bgr: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame normals (OpenCV) from the EXR's normal channels in B, G, R order.

    ``axes``: (3, 3), rows the JSON's ``x``, ``y``, ``z`` camera axes in world coordinates.
    """
    length = np.linalg.norm(bgr, axis=2, keepdims=True)
    unity = np.divide(bgr, length, out=np.zeros_like(bgr), where=length > 0)
    blender = np.stack([-unity[..., 2], -unity[..., 0], unity[..., 1]], axis=2)
    return np.einsum("ij,hwj->hwi", axes, blender)


class GObjaverseDataset:
    """Every view of every object under ``root`` (folders ``.../<view>/<view>.json``), as object samples.

    Parameters
    ----------
    root : path
        A folder of objects, each holding its view folders (e.g. its ``campos_512_v4/``), at any depth.
    views : sequence of str, optional
        The view names to use (the reference draws one of 00000, 00010, 00020, 00030 per access; here
        each chosen view is its own sample, so the data order stays keyed to counters). Default: all.
    fit : (height, width), optional
        Scale and pad each view to this size as the reference does (512² → 576 × 768 by default);
        None keeps the render size.
    """

    def __init__(
        self,
        root: "str | os.PathLike[str]",
        *,
        views: "tuple[str, ...] | None" = None,
        fit: "tuple[int, int] | None" = (576, 768),
    ) -> None:
        self.root, self.fit = Path(root), fit
        cameras = sorted(self.root.rglob("*.json"))
        self.views = [c.parent for c in cameras if c.stem == c.parent.name and (views is None or c.stem in views)]
        if not self.views:
            raise InputError("no G-Objaverse views here (<view>/<view>.json, .png and _nd.exr)", self.root)
        for view in self.views:
            for suffix in (".png", "_nd.exr"):
                if not (view / f"{view.name}{suffix}").is_file():
                    raise InputError(f"the view has no {view.name}{suffix}", view)

    def __len__(self) -> int:
        return len(self.views)

    def __getitem__(self, index: int) -> Sample:
        from recon.core.camera import Intrinsics, pixel_rays
        from recon.io.images import read_image
        from recon.io.maps import read_exr_channels

        view = self.views[index]
        camera = self._camera(view / f"{view.name}.json")
        rgb, alpha = read_image(view / f"{view.name}.png")
        exr_path = view / f"{view.name}_nd.exr"
        channels = read_exr_channels(exr_path, what="G-Objaverse normal-depth file")
        if not {"R", "G", "B", "A"} <= set(channels):
            raise InputError(f"expected R, G, B, A channels, found {', '.join(sorted(channels))}", exr_path)
        height, width = rgb.shape[:2]
        if channels["A"].shape != (height, width):
            raise InputError(f"the file is {channels['A'].shape[::-1]}, the image {width}x{height}", exr_path)
        K = Intrinsics(
            width / 2 / np.tan(camera["x_fov"] / 2), height / 2 / np.tan(camera["y_fov"] / 2),
            (width - 1) / 2, (height - 1) / 2, width, height,
        )  # fmt: skip
        depth = np.nan_to_num(channels["A"].astype(np.float32))
        normal = decode_normals(np.stack([channels[c] for c in "BGR"], axis=2).astype(np.float32), camera["axes"])
        on_object = depth >= np.linalg.norm(camera["origin"]) - _HALF_DIAGONAL
        if alpha is not None:
            on_object &= alpha
        facing = np.einsum("hwc,hwc->hw", normal, pixel_rays(K)) < 0
        if on_object.any() and facing[on_object].mean() < 0.5:
            raise InputError("most normals face away from the camera after decoding: not the frame assumed", exr_path)
        valid = on_object & facing  # the reference's back-facing test is n_z >= 0; n · ray >= 0 is exact off-axis
        rgb = np.where(valid[..., None], rgb, 255).astype(np.uint8)
        name = f"{view.parent.name}/{view.name}"
        depth = np.where(valid, depth, 0.0)
        sample = Sample(rgb, depth, normal.astype(np.float32), valid, "object", name, K, far_plane=BACKGROUND_DEPTH)
        if self.fit is None:
            return sample
        from geowizard.training.data.transforms import resize_and_pad

        return resize_and_pad(sample, *self.fit)

    @staticmethod
    def _camera(path: Path) -> dict:
        try:
            values = read_json(path)
            axes = np.array([values["x"], values["y"], values["z"]], dtype=np.float64)
            camera = {"axes": axes, "origin": np.array(values["origin"], dtype=np.float64)}
            camera |= {key: float(values[key]) for key in ("x_fov", "y_fov")}
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise InputError(f"not a G-Objaverse camera ({one_line(error)})", path) from None
        if axes.shape != (3, 3) or camera["origin"].shape != (3,) or not 0 < camera["x_fov"] < np.pi:
            raise InputError("not a G-Objaverse camera (axes, origin or field of view)", path)
        return camera

    def __repr__(self) -> str:
        return f"GObjaverseDataset({str(self.root)!r}, {len(self)} views)"
