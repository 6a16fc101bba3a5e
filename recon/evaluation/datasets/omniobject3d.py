"""OmniObject3D's Blender renders (object domain).

Layout of the release (``blender_renders/`` of OpenDataLab's
``OpenXD-OmniObject3D-New``), per object ``<category>/<object_id>/render/``:

* ``images/r_<i>.png``: RGBA, transparent background;
* ``depths/r_<i>_depth.exr``: the Depth pass of Blender's EEVEE engine, which
  is planar z-depth (Cycles would give ray length; both public render
  scripts select EEVEE). The background holds half-float's largest value,
  65504. The depth is the colour channel (R, else Y or V);
* ``normals/r_<i>_normal.{exr,png}``: Blender's Normal pass, which is in
  **world** axes; a PNG stores v = (n + 1) / 2;
* ``transforms.json``: ``camera_angle_x`` and, per frame, ``file_path``
  (``r_<i>``, bare or as a full path) and the Blender camera-to-world
  ``transform_matrix`` (camera axes x right, y up, z backward).

Blender's own frame-numbered names (``r_<i>_depth0001.exr``) are read too.
Split lines are ``<category>/<object_id>/render/images/r_<i>.png``; without a
split file every view of the root is scored (GeoWizard's 300 views are
unpublished: pass yours with ``--sample-list``).

The released normal files' encoding is not documented anywhere we could
read, so every normal view is checked against its own depth: the normals
fitted to the ground-truth depth must agree with the decoded ones (median
angle under :data:`MAX_DISAGREEMENT_DEG`), or the view is refused with the
decoding that would agree, if any. Normals that face away from the camera
after the rotation are flipped.
"""

from __future__ import annotations

import functools
import re
from pathlib import PurePosixPath

import numpy as np

from recon.core.camera import Intrinsics
from recon.core.conventions import convert_normals
from recon.errors import InputError
from recon.evaluation.datasets import RootReader
from recon.evaluation.datasets.archive import DataRoot, decode_image, exr_rgb
from recon.evaluation.samples import Sample
from recon.io.maps import decode_exr_channels
from recon.io.structured import parse_json

#: Half-float's largest value: what the Depth pass holds where no surface is.
BACKGROUND_DEPTH = 65504.0
#: Largest median angle (°) between the decoded normals and the normals of the ground-truth depth.
MAX_DISAGREEMENT_DEG = 20.0
_VIEW = re.compile(r"^(?P<object>.+)/render/images/(?P<view>r_\d+)\.png$")


def list_views(root: DataRoot) -> list[str]:
    """Every ``<category>/<object>/render/images/r_<i>.png`` with a ``transforms.json``, in object then view order."""
    files = root.files()
    have_cameras = {name.removesuffix("/transforms.json") for name in files if name.endswith("render/transforms.json")}
    views = []
    for name in files:
        match = _VIEW.match(name)
        if match and f"{match['object']}/render" in have_cameras:
            views.append((match["object"], int(match["view"][2:]), name))
    return [name for *_, name in sorted(views)]


class OmniObject3D(RootReader):
    """OmniObject3D views: ground-truth depth, or (``normals=True``) ground-truth normals in the camera frame."""

    def __init__(self, root: DataRoot, *, normals: bool = False) -> None:
        super().__init__(root)
        self.normals = normals
        # One transforms.json serves an object's 100 views.
        self._cameras = functools.lru_cache(maxsize=64)(self._read_cameras)

    def sample_id(self, line: str) -> str:
        return self._view(line).group(0).removesuffix(".png")

    def load(self, line: str) -> Sample:
        match = self._view(line)
        rgb_path, render, view = match.group(0), f"{match['object']}/render", match["view"]
        rgba = self._read_rgba(rgb_path)
        shape = rgba.shape[:2]
        angle_x, poses = self._cameras(render)
        if view not in poses:
            raise InputError(f"no frame {view!r}", self.root.where(f"{render}/transforms.json"))
        # Blender's 'auto' sensor fit spans camera_angle_x across the longer side; pixel centres are integers.
        intrinsics = Intrinsics.from_focal(shape[1], shape[0], 0.5 * max(shape) / np.tan(0.5 * angle_x))
        depth_path = self._find(f"{render}/depths/{view}_depth", (".exr",))
        depth = self._read_depth(depth_path, shape)
        valid = (rgba[..., 3] > 0) & np.isfinite(depth) & (depth > 0) & (depth < BACKGROUND_DEPTH)
        sample_id = self.sample_id(line)
        if not self.normals:
            return Sample(sample_id, rgba[..., :3], "object", np.where(valid, depth, 0.0), valid, intrinsics=intrinsics)
        normal_path = self._find(f"{render}/normals/{view}_normal", (".exr", ".png"))
        stored, normal_valid = self._read_normals(normal_path, shape)
        normal_valid &= valid
        normal_cv = camera_normals(stored, poses[view], intrinsics)
        where = self.root.where(normal_path)
        check_against_depth(stored, normal_cv, normal_valid, depth, poses[view], intrinsics, where)
        return Sample(
            sample_id,
            rgba[..., :3],
            "object",
            normal_gt=np.where(normal_valid[..., None], normal_cv, 0.0),
            normal_valid=normal_valid,
            intrinsics=intrinsics,
        )

    # ------------------------------------------------------------------ files

    def _view(self, line: str) -> re.Match:
        """The split line's RGB path, matched against the layout (a line of another layout is refused up front)."""
        rgb_path = self.columns_of(line)[0].removeprefix("./")
        match = _VIEW.match(rgb_path)
        if match is None:
            raise InputError(f"expected <category>/<object>/render/images/r_<i>.png, got {rgb_path!r}", self.root.path)
        return match

    def _find(self, stem: str, suffixes: tuple[str, ...]) -> str:
        """The one of ``stem{suffix}`` and Blender's frame-numbered ``stem0001{suffix}`` that exists.

        Two of them for one view are refused: which one the renders mean cannot be told.
        """
        candidates = [f"{stem}{frame}{suffix}" for suffix in suffixes for frame in ("", "0001")]
        present = [candidate for candidate in candidates if self.root.exists(candidate)]
        if not present:
            raise InputError("missing from the dataset", self.root.where(candidates[0]))
        if len(present) > 1:
            names = " and ".join(PurePosixPath(name).name for name in present)
            raise InputError(f"two files for one view ({names}): remove one", self.root.where(present[0]))
        return present[0]

    def _read_rgba(self, relative: str) -> np.ndarray:
        image = self.root.read_image(relative)
        if image.mode not in ("RGBA", "RGB", "LA", "L", "P"):
            raise InputError(f"expected an 8-bit RGBA render, got mode {image.mode}", self.root.where(relative))
        return np.asarray(image.convert("RGBA"))

    def _read_cameras(self, render: str) -> tuple[float, dict[str, np.ndarray]]:
        """``camera_angle_x`` (radians) and each frame's (4, 4) camera-to-world matrix, by view name."""
        path = f"{render}/transforms.json"
        where = self.root.where(path)
        try:
            meta = parse_json(self.root.read(path, expect="json"), where)
            angle_x = float(meta["camera_angle_x"])
            poses = {}
            for frame in meta["frames"]:
                name = PurePosixPath(str(frame["file_path"]).replace("\\", "/")).name.removesuffix(".png")
                poses[name] = np.asarray(frame["transform_matrix"], dtype=np.float64)
        except (ValueError, TypeError, KeyError, UnicodeDecodeError) as error:
            raise InputError(f"not a Blender transforms.json ({type(error).__name__}: {error})", where) from None
        if not 0.0 < angle_x < np.pi:
            raise InputError(f"camera_angle_x must lie in (0, pi), got {angle_x}", where)
        for name, pose in poses.items():
            rotation = pose[:3, :3] if pose.shape == (4, 4) else None
            if rotation is None or not np.all(np.isfinite(pose)) or np.linalg.det(rotation) <= 0:
                raise InputError(f"frame {name!r} has no 4x4 rigid camera-to-world matrix", where)
        return angle_x, poses

    def _read_depth(self, relative: str, shape: tuple[int, int]) -> np.ndarray:
        where = self.root.where(relative)
        channels = decode_exr_channels(
            self.root.read(relative, expect="exr"), where, what="depth map", max_pixels=self.root.max_pixels
        )
        name = next((c for c in ("R", "Y", "V", "Z") if c in channels), None)
        if name is None:
            raise InputError(f"no depth channel (R, Y, V or Z) among {sorted(channels)}", where)
        depth = channels[name].astype(np.float64)
        if depth.shape != shape:
            raise InputError(f"depth is {depth.shape}, the render {shape}", where)
        return depth

    def _read_normals(self, relative: str, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) stored world normals and where the file holds one."""
        where = self.root.where(relative)
        if relative.endswith(".exr"):
            channels = decode_exr_channels(
                self.root.read(relative, expect="exr"), where, what="normal map", max_pixels=self.root.max_pixels
            )
            stored = exr_rgb(channels, where)
            held = channels["A"] > 0 if "A" in channels else np.ones(stored.shape[:2], dtype=bool)
        else:
            image = decode_image(self.root.read(relative, expect="image"), where, max_pixels=self.root.max_pixels)
            if image.mode not in ("RGB", "RGBA"):
                raise InputError(f"expected an 8-bit RGB(A) normal PNG, got mode {image.mode}", where)
            codes = np.asarray(image, dtype=np.float64)
            held = codes[..., 3] > 0 if codes.shape[-1] == 4 else np.ones(codes.shape[:2], dtype=bool)
            stored = codes[..., :3] / 255.0 * 2.0 - 1.0
        if stored.shape[:2] != shape:
            raise InputError(f"normals are {stored.shape[:2]}, the render {shape}", where)
        length = np.linalg.norm(stored, axis=-1)
        return stored, held & np.isfinite(length) & (length > 0.5) & (length < 1.5)


def camera_normals(world: np.ndarray, c2w: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(H, W, 3) world-axis normals turned into the OpenCV camera frame, facing the camera.

    ``c2w`` is Blender's camera-to-world matrix (OpenGL camera axes); its
    rotation is re-orthonormalised, so a matrix written with float rounding
    or a uniform scale rotates exactly.
    """
    from recon.core.normals import orient_toward_camera

    u, _, vt = np.linalg.svd(c2w[:3, :3])
    rotation = u @ vt
    normal_gl = world @ rotation  # R^T n per pixel, as row vectors
    return orient_toward_camera(convert_normals(normal_gl, "opengl", "opencv"), intrinsics)


def check_against_depth(
    stored: np.ndarray,
    normal_cv: np.ndarray,
    valid: np.ndarray,
    depth: np.ndarray,
    c2w: np.ndarray,
    intrinsics: Intrinsics,
    where: str,
) -> None:
    """Refuse normals that disagree with the normals fitted to the ground-truth depth.

    Raises
    ------
    InputError
        With the median disagreement and, when one agrees, the decoding that
        would have fit (normals stored in camera axes, or gamma-encoded).
    """
    fitted, fitted_valid = _depth_normals(depth, valid, intrinsics)
    both = valid & fitted_valid
    if both.sum() < 16:  # too little surface to judge (a sliver of an object)
        return
    disagreement = _median_angle(normal_cv, fitted, both)
    if disagreement <= MAX_DISAGREEMENT_DEG:
        return
    raise InputError(
        f"the normals disagree with the depth: median {disagreement:.1f}° between them and the depth's own "
        f"normals (at most {MAX_DISAGREEMENT_DEG:g}° expected), so the file is not world-space n = 2v - 1; "
        + _likely_decoding(stored, valid, depth, c2w, intrinsics, fitted, both),
        where,
    )


def _likely_decoding(
    stored: np.ndarray,
    valid: np.ndarray,
    depth: np.ndarray,
    c2w: np.ndarray,
    intrinsics: Intrinsics,
    fitted: np.ndarray,
    both: np.ndarray,
) -> str:
    """What the normal file more likely holds, for the refusal's message."""
    # Blender's Normal pass linked straight to a PNG output clips every negative component to code 0.
    clipped = float((stored[valid] <= -1.0 + 1e-9).any(axis=-1).mean())
    if clipped > 0.25:
        return (
            f"{100 * clipped:.0f} % of its normals have a component at code 0, as when the pass is written to PNG "
            "without the (n + 1) / 2 remap: negative components are lost and the file cannot be scored"
        )
    alternatives = {
        "stored in camera (OpenGL) axes": camera_normals(stored, np.eye(4), intrinsics),
        "gamma (sRGB) encoded": camera_normals(_linearised(stored), c2w, intrinsics),
    }
    scores = {name: _median_angle(normal, fitted, both) for name, normal in alternatives.items()}
    best = min(scores, key=scores.get)
    if scores[best] <= MAX_DISAGREEMENT_DEG:
        return f"it agrees ({scores[best]:.1f}°) if {best}"
    return "no other known decoding agrees either"


def _depth_normals(depth: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    from recon.core.normals import normals_from_depth

    # Off-object pixels are masked out; the few fits across self-occlusions move the median little, and
    # ungated fits cost a fifth of gated ones.
    return normals_from_depth(np.where(valid, depth, 0.0), intrinsics, window=5)


def _median_angle(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    from recon.core.normals import angular_error_deg

    return float(np.median(angular_error_deg(a[mask], b[mask])))


def _linearised(stored: np.ndarray) -> np.ndarray:
    """The normals had their codes v = (n + 1) / 2 gone through the sRGB transfer curve."""
    encoded = np.clip((stored + 1.0) / 2.0, 0.0, 1.0)
    linear = np.where(encoded <= 0.04045, encoded / 12.92, ((encoded + 0.055) / 1.055) ** 2.4)
    return linear * 2.0 - 1.0
