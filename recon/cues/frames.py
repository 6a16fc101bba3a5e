"""Frames with monocular cues, as the cue writers take them, and the operations they share.

A :class:`CueFrame` holds one image with its cues in the toolkit's
conventions: z-depth (metric or affine-invariant, said by the scene),
normals in the OpenCV camera frame facing the camera, integer-centre
intrinsics and an OpenCV camera-to-world pose. Writers convert only at the
boundary, per ``../shared/specs/cue-formats.md`` §6.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from recon.core.camera import Intrinsics, backproject
from recon.core.checks import ShapeError, check_intrinsics, check_shape

DepthKind = Literal["affine", "metric"]


@dataclass(frozen=True)
class CueFrame:
    """One image and its cues.

    Attributes
    ----------
    name : str
        Where the frame came from (the image's path relative to its folder, for the command-line
        tool); unique in a scene. Writers name the files they write themselves, in the natural
        order of these names, and record the names in ``frames.json``.
    image : (H, W, 3) uint8
    depth : (H, W) float32
        z-depth; metric (scene units) or affine-invariant, see :class:`CueScene`.
    normals : (H, W, 3) float32
        Unit normals, OpenCV camera frame, facing the camera.
    intrinsics : Intrinsics
        Integer pixel centres.
    c2w : (4, 4) float64
        Camera-to-world, OpenCV camera axes.
    mask : (H, W) bool or None
        Valid pixels (None: all).
    """

    name: str
    image: np.ndarray
    depth: np.ndarray
    normals: np.ndarray
    intrinsics: Intrinsics
    c2w: np.ndarray
    mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        size = check_shape(self.image, "H W 3", name=f"{self.name}: image")
        for label, values, layout in (("depth", self.depth, "H W"), ("normals", self.normals, "H W 3")):
            check_shape(values, layout, name=f"{self.name}: {label}")
            if values.shape[:2] != (size["H"], size["W"]):
                raise ShapeError(
                    f"{self.name}: {label} is {values.shape[1]}x{values.shape[0]} but the image is "
                    f"{size['W']}x{size['H']}"
                )
        check_intrinsics(self.intrinsics, (size["H"], size["W"]), name=f"{self.name}: the image")

    @property
    def w2c(self) -> np.ndarray:
        return np.linalg.inv(self.c2w)

    def __repr__(self) -> str:
        height, width = self.depth.shape
        masked = "" if self.mask is None else f", {int(self.mask.sum())} mask pixels"
        return f"CueFrame({self.name!r}, {width}x{height}, fx={self.intrinsics.fx:.1f}{masked})"


@dataclass(frozen=True, slots=True)
class FrameView:
    """What the writers need of a frame without its pixels: its name, camera and whether it has a mask."""

    name: str
    intrinsics: Intrinsics
    c2w: np.ndarray
    has_mask: bool

    @classmethod
    def of(cls, frame: CueFrame) -> "FrameView":
        return cls(frame.name, frame.intrinsics, frame.c2w, frame.mask is not None)


class FrameStore(Sequence):
    """Frames kept on disk: ``store[i]`` loads frame ``i`` when asked, so a scene of any length fits in memory.

    Writers iterate a scene's frames once per pass, one frame at a time;
    what they need across frames (names, cameras, sizes) is in :attr:`views`.

    Parameters
    ----------
    views : sequence of FrameView
        One per frame, in the store's order.
    load : callable
        ``load(view) -> CueFrame``, the frame of a view (its name, camera and mask agreeing with the view).
    """

    def __init__(self, views: Iterable[FrameView], load: Callable[[FrameView], CueFrame]) -> None:
        self.views = list(views)
        self.load = load

    def __len__(self) -> int:
        return len(self.views)

    def __getitem__(self, index: int) -> CueFrame:
        if not isinstance(index, int):
            raise TypeError("a FrameStore is indexed by frame number")
        return self.load(self.views[index])

    def reordered(self, order: Sequence[int]) -> "FrameStore":
        return FrameStore([self.views[i] for i in order], self.load)

    def __repr__(self) -> str:
        return f"FrameStore({len(self)} frames)"


def frame_views(frames: Sequence[CueFrame]) -> Sequence[FrameView]:
    """The views of ``frames``: a :class:`FrameStore`'s own, else read off the frames."""
    return frames.views if isinstance(frames, FrameStore) else tuple(FrameView.of(f) for f in frames)


class _MappedFrames(Sequence):
    """``fn(frame)`` for each frame of ``frames``, computed when asked (a resized store stays on disk)."""

    def __init__(self, frames: Sequence[CueFrame], fn: Callable[[CueFrame], CueFrame]) -> None:
        self.frames, self.fn = frames, fn

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> CueFrame:
        return self.fn(self.frames[index])


@dataclass(frozen=True)
class CueScene:
    """Frames in natural order of their names, the kind of their depth, and optional world points.

    Attributes
    ----------
    frames : tuple of CueFrame, or FrameStore
        Sorted naturally by name (``view_2`` before ``view_10``); writers
        number them in this order. A :class:`FrameStore` keeps them on disk.
    depth_kind : {'affine', 'metric'}
    points : (N, 3) float64 or None
        World points (e.g. COLMAP's), in the frames' world.
    point_colors : (N, 3) uint8 or None
    """

    frames: Sequence[CueFrame]
    depth_kind: DepthKind
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None

    @classmethod
    def create(cls, frames: Sequence[CueFrame], depth_kind: DepthKind, points=None, point_colors=None) -> "CueScene":
        if depth_kind not in ("affine", "metric"):
            raise ValueError(f"depth_kind must be 'affine' or 'metric', got {depth_kind!r}")
        if not len(frames):
            raise ValueError("no frames to export")
        views = frame_views(frames)
        twice = first_repeat((view.name, view.name) for view in views)
        if twice is not None:
            raise ValueError(f"frame names must be unique ({twice[0]!r} appears twice)")
        if points is not None and point_colors is not None and len(points) != len(point_colors):
            raise ValueError(f"{len(points)} points but {len(point_colors)} colours")
        keys = np.array([natural_key(view.name) for view in views], dtype=object)
        order = np.argsort(keys, kind="stable")  # equal keys (View_1, view_1) keep their order
        ordered = frames.reordered(order) if isinstance(frames, FrameStore) else tuple(frames[i] for i in order)
        return cls(ordered, depth_kind, points, point_colors)

    @property
    def views(self) -> Sequence[FrameView]:
        """Each frame's name, camera and mask flag, without loading a frame of a :class:`FrameStore`."""
        return frame_views(self.frames)

    def __repr__(self) -> str:
        points = "" if self.points is None else f", {len(self.points)} points"
        return f"CueScene({len(self.frames)} frames, {self.depth_kind} depth{points})"


def first_repeat(pairs: Iterable[tuple[Hashable, object]]) -> tuple | None:
    """The first two items of (key, item) ``pairs`` whose keys are equal, as (earlier, later), or None."""
    first_with: dict = {}
    for key, item in pairs:
        if key in first_with:
            return first_with[key], item
        first_with[key] = item
    return None


def natural_key(name: str) -> str:
    """Sort key that orders the digits in a name by their value: view_2 < view_10 < view_10b.

    The key is one string (a scene of 10,000 names sorts without 10,000 lists of tuples): each run of
    digits becomes ``\\x01``, its length as a character and its value's digits, so fewer digits sort
    first; each other run becomes ``\\x02``, its lower-case text and ``\\x00``, so digits sort before
    text and a shorter text before a longer one.

    Examples
    --------
    >>> sorted(["view_10", "view_2", "View_10b", "view_1", "view_"], key=natural_key)
    ['view_', 'view_1', 'view_2', 'view_10', 'View_10b']
    """
    parts = []
    for part in re.split(r"(\d+)", name):
        if part.isdecimal():
            digits = str(int(part))
            parts.append(f"\x01{chr(len(digits))}{digits}")
        elif part:
            parts.append(f"\x02{part.lower()}\x00")
    return "".join(parts)


def write_frame_names(folder: "str | os.PathLike[str]", scene: CueScene, stem: Callable[[int], str]) -> Path:
    """``frames.json``: each written frame's stem (``stem(index)``) with the name it came from (the user's image)."""
    from recon.io.atomic import write_json_list_atomic

    entries = ({"index": i, "frame": stem(i), "source": view.name} for i, view in enumerate(scene.views))
    return write_json_list_atomic(Path(folder) / FRAME_NAMES_FILE, {}, "frames", entries)


#: The file, in every export, that maps the toolkit's frame names back to the user's names.
FRAME_NAMES_FILE = "frames.json"


def resize_frame(frame: CueFrame, width: int, height: int) -> CueFrame:
    """Resample a frame's image and cues to ``width`` x ``height`` (pixel edges kept; intrinsics follow).

    Image: bicubic; depth: bilinear; normals: bilinear then renormalised;
    mask: nearest. Resampling mixes neighbouring depths at discontinuities,
    as any resize does; for exact cues export at the native size or crop.
    """
    if (width, height) == frame.intrinsics.size:
        return frame
    image = np.asarray(Image.fromarray(frame.image).resize((width, height), Image.BICUBIC))
    depth = _resize_float(frame.depth, width, height)
    normals = np.stack([_resize_float(frame.normals[..., i], width, height) for i in range(3)], axis=-1)
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
    mask = None
    if frame.mask is not None:
        mask = np.asarray(Image.fromarray(frame.mask.astype(np.uint8)).resize((width, height), Image.NEAREST)) > 0
    return replace(
        frame,
        image=image,
        depth=depth,
        normals=normals.astype(np.float32),
        intrinsics=frame.intrinsics.resize(width, height),
        mask=mask,
    )


def _resize_float(values: np.ndarray, width: int, height: int) -> np.ndarray:
    return np.asarray(Image.fromarray(values.astype(np.float32)).resize((width, height), Image.BILINEAR), np.float32)


def crop_frame(frame: CueFrame, left: int, top: int, width: int, height: int) -> CueFrame:
    """The sub-image ``[top:top+height, left:left+width]`` with its cues and intrinsics (exact, no resampling)."""
    rows, cols = slice(top, top + height), slice(left, left + width)
    return replace(
        frame,
        image=frame.image[rows, cols],
        depth=frame.depth[rows, cols],
        normals=frame.normals[rows, cols],
        intrinsics=frame.intrinsics.crop(left, top, width, height),
        mask=None if frame.mask is None else frame.mask[rows, cols],
    )


def center_crop_resize(frame: CueFrame, width: int, height: int) -> CueFrame:
    """Omnidata/MonoSDF style: scale so the image covers ``width`` x ``height``, then crop the centre.

    The crop comes first (at the source resolution, on whole pixels) so that
    an export without resampling stays exact.
    """
    w, h = frame.intrinsics.size
    scale = max(width / w, height / h)
    crop_w, crop_h = min(w, round(width / scale)), min(h, round(height / scale))
    cropped = crop_frame(frame, (w - crop_w) // 2, (h - crop_h) // 2, crop_w, crop_h)
    return resize_frame(cropped, width, height)


def world_points(frame: CueFrame, stride: int = 4) -> np.ndarray:
    """(N, 3) world points of a frame's (metric) depth, every ``stride``-th pixel."""
    valid = np.isfinite(frame.depth) & (frame.depth > 0)
    if frame.mask is not None:
        valid &= frame.mask
    points = backproject(np.where(valid, frame.depth, 0.0), frame.intrinsics)[::stride, ::stride]
    points = points[valid[::stride, ::stride]]
    return points @ frame.c2w[:3, :3].T + frame.c2w[:3, 3]


def scene_normalisation(scene: CueScene, *, margin: float = 1.1) -> tuple[np.ndarray, float]:
    """(centre (3,), radius): a sphere holding the cameras and the scene geometry.

    Geometry comes from the metric depth maps, else from ``scene.points``,
    else only the cameras are used. The radius is grown by ``margin``.
    """

    def parts():  # one frame's points at a time: a FrameStore is read twice, never held
        views = scene.views
        yield np.fromiter((view.c2w[:3, 3] for view in views), np.dtype((np.float64, 3)), len(views))
        if scene.depth_kind == "metric":
            yield from (world_points(f) for f in scene.frames)
        elif scene.points is not None and len(scene.points):
            yield np.asarray(scene.points, float)

    low = high = None
    for points in parts():
        if len(points):
            low = points.min(0) if low is None else np.minimum(low, points.min(0))
            high = points.max(0) if high is None else np.maximum(high, points.max(0))
    centre = (low + high) / 2
    radius = max(float(np.linalg.norm(points - centre, axis=1).max()) for points in parts() if len(points)) * margin
    return centre, max(radius, 1e-6)


def normalisation_matrix(centre: np.ndarray, radius: float) -> np.ndarray:
    """(4, 4) mapping normalised coordinates to world: x_world = radius · x_norm + centre."""
    matrix = np.eye(4)
    matrix[:3, :3] *= radius
    matrix[:3, 3] = centre
    return matrix


def normalised_c2w(c2w: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Camera-to-world in normalised coordinates (rotation kept, centre moved and scaled)."""
    out = c2w.copy()
    out[:3, 3] = (c2w[:3, 3] - centre) / radius
    return out


def encode_unit(normals: np.ndarray) -> np.ndarray:
    """(n + 1) / 2, the [0, 1] encoding of Omnidata, MonoSDF and SDFStudio."""
    return (np.clip(normals, -1.0, 1.0) + 1.0) / 2.0


@dataclass(frozen=True)
class NormalisedFrames:
    """Frames cropped/resized to one size, and the normalisation into the unit sphere.

    ``depth_unit`` divides depth so it is in the normalised units of the
    poses (the radius for metric depth; 1 for affine depth, which has no unit).
    """

    frames: Sequence[CueFrame]
    width: int
    height: int
    centre: np.ndarray
    radius: float
    depth_unit: float


def normalised_frames(scene: CueScene, size: tuple[int, int] | None, consumer: str) -> NormalisedFrames:
    """Centre-crop/resize every frame to ``size`` (None: native) and normalise the scene into the unit sphere."""
    if size:
        frames, shapes = _MappedFrames(scene.frames, lambda f: center_crop_resize(f, *size)), {tuple(size)}
    else:
        frames, shapes = scene.frames, {view.intrinsics.size for view in scene.views}
    if len(shapes) != 1:
        raise ValueError(f"{consumer} needs one image size for all frames, got {sorted(shapes)}; pass a size")
    width, height = shapes.pop()
    centre, radius = scene_normalisation(scene)
    return NormalisedFrames(frames, width, height, centre, radius, radius if scene.depth_kind == "metric" else 1.0)


def frame_stem(index: int) -> str:
    """The zero-padded stem of the ``index``-th frame: alphabetical, natural and index order agree."""
    return f"{index:06d}"


#: The per-frame files of :func:`write_monosdf_style_cues`, after the frame's stem.
MONOSDF_STYLE_TAILS = ("_rgb.png", "_depth.npy", "_normal.npy")


def write_monosdf_style_cues(folder, stem: str, frame: CueFrame, depth_unit: float) -> list:
    """``<stem>_rgb.png``, ``<stem>_depth.npy`` (H, W; depth / depth_unit) and ``<stem>_normal.npy``
    ((3, H, W), (n + 1) / 2, OpenCV camera frame): the cue files MonoSDF and SDFStudio share."""
    from recon.cues._io import write_npy
    from recon.io.atomic import write_png_atomic

    rgb, depth, normal = (folder / f"{stem}{tail}" for tail in MONOSDF_STYLE_TAILS)
    return [
        write_png_atomic(rgb, frame.image),
        write_npy(depth, (frame.depth / depth_unit).astype(np.float32)),
        write_npy(normal, encode_unit(frame.normals).transpose(2, 0, 1).astype(np.float32)),
    ]
