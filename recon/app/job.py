"""One reconstruction asked for on recon-app's page: the form's values in, the files to show and download out.

A request becomes the library's own arguments: a
:class:`~recon.core.config.ReconstructionConfig`, the cue files of
:mod:`recon.inputs` (read and checked as ``recon-mesh`` reads them), the
camera, and :func:`recon.reconstruct`. What the page adds is written beside
the mesh: the other mesh formats, the cues as MonoSDF and nerfstudio
folders (zip files), and pictures of the depth and normal maps. Every
message names the page's fields, never a command-line flag.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from recon.argtypes import face_fraction, fov_degrees, nonnegative_float, positive_float
from recon.core.config import DEFAULT_MAX_PIXELS, declared_options, option_flag
from recon.errors import InputError

__all__ = [
    "CAMERA_MODES",
    "DECLARED",
    "PAGE_LABELS",
    "AppRequest",
    "AppResult",
    "page_number",
    "page_setting",
    "run_request",
]

#: How the page gives the camera: for each mode, the Intrinsics constructor and the check of its value.
CAMERA_MODES = {
    "EXIF, else estimated": None,
    "horizontal field of view (degrees)": ("from_fov", fov_degrees),
    "focal length (pixels)": ("from_focal", positive_float),
    "35 mm equivalent focal length (mm)": ("from_focal_35mm", positive_float),
}


def _declared():
    from recon.core.config import ReconstructionConfig

    return {declared.name: declared for declared in declared_options(ReconstructionConfig)}


#: The options :class:`~recon.core.config.ReconstructionConfig` declares, by field name: the page shows each
#: one (but the mesh frame, which glTF fixes) with the declaration's label, choices or check.
DECLARED = _declared()

#: The page's label of each command-line option the library's messages may name ("--anchor pixel ...
#: lies outside"), and of each field of the page: a message is shown in the page's words.
PAGE_LABELS = {
    "--depth": "Depth cue",
    "--normal": "Normal cue",
    "--mask": "Mask",
    "--depth-scale": "16-bit depth PNG: stored value per metre",
    "--normal-convention": "Normal convention",
    "--fov": "Camera value",
    "--focal": "Camera value",
    "--focal-35mm": "Camera value",
    "--median-depth": "Median depth, metres",
    "--anchor": "Known depth",
    "--fusion": "Fusion of the depth cue and the normals",
    "--prior-weight": "Prior weight",
    "--decimate": "Keep this fraction of the faces",
    "--watertight": "Watertight",
    **{option_flag(d): d.metadata["option"]["label"] for d in DECLARED.values()},
}
_OPTION = re.compile(r"(?:argument )?(?<![\w-])(--[a-z0-9][a-z0-9-]*|-k)(?![\w-])")

#: The request's numbers: the option whose page label names each, and its check (the command line's own).
NUMBERS = {
    "depth_scale": ("--depth-scale", positive_float),
    "median_depth": ("--median-depth", positive_float),
    "prior_weight": ("--prior-weight", nonnegative_float),
    "decimate": ("--decimate", face_fraction),
}

#: What the page adds when GeoWizard is needed and missing.
PREDICTOR_HINT = f" (or give the {PAGE_LABELS['--depth']!r} and the {PAGE_LABELS['--normal']!r})"

#: The files of a run folder, by what the page does with them.
MESH_GLB, MESH_PLY, MESH_OBJ_ZIP, MESH_VIEW = "mesh.glb", "mesh.ply", "mesh_obj.zip", "view.glb"
#: The most faces the 3-D view loads. The example's mesh (877,639 faces, a 24.7 MB GLB) takes seconds to send,
#: parse and render in a browser; a larger mesh is shown on every second (third, ...) pixel, and downloaded whole.
VIEW_MAX_FACES = 250_000
CUE_ZIPS = {"monosdf": "cues_monosdf.zip", "nerfstudio": "cues_nerfstudio.zip"}
PICTURES = ("photo.png", "depth.png", "normals.png")


@dataclass(frozen=True)
class AppRequest:
    """The page's inputs: uploaded files (server paths; None when not given) and the form's settings.

    ``photo=None`` asks for the built-in example. Numbers left empty on the page are None and take the
    library's defaults. ``settings`` holds the values of the options the configuration declares
    (:data:`DECLARED`), by field name; those not given keep their defaults.
    """

    photo: str | None = None
    depth: str | None = None
    normal: str | None = None
    mask: str | None = None
    depth_scale: float | None = None
    normal_convention: str = "geowizard"
    camera: str = "EXIF, else estimated"
    camera_value: float | None = None
    median_depth: float | None = None
    anchor: tuple[float, float, float] | None = None  # (row, col, metres)
    fusion: str = "auto"
    prior_weight: float | None = None
    decimate: float = 1.0
    watertight: bool = False
    settings: tuple[tuple[str, object], ...] = field(default=())

    def uploads(self) -> dict[str, str]:
        """The uploaded files, by what they are."""
        files = {"photo": self.photo, "depth cue": self.depth, "normal cue": self.normal, "mask": self.mask}
        return {name: path for name, path in files.items() if path is not None}

    def config(self):
        """The :class:`~recon.core.config.ReconstructionConfig` of the form, every value checked."""
        from recon.core.config import FUSIONS, MeshConfig, ReconstructionConfig

        numbers = {name: _checked(getattr(self, name), *NUMBERS[name]) for name in NUMBERS}
        if self.median_depth is not None and self.anchor is not None:
            raise InputError(
                f"{PAGE_LABELS['--anchor']!r} is not allowed with {PAGE_LABELS['--median-depth']!r}: "
                f"give one of the two scale gauges"
            )
        if self.fusion not in FUSIONS:
            raise InputError(f"{PAGE_LABELS['--fusion']!r} is one of {', '.join(FUSIONS)}, got {self.fusion!r}")
        settings = {name: page_setting(name, value) for name, value in self.settings}
        fusion = "prior" if self.fusion == "auto" and numbers["prior_weight"] is not None else self.fusion
        return ReconstructionConfig(
            **settings,
            median_depth=numbers["median_depth"],
            anchor=_anchor(self.anchor),
            fusion=fusion,
            prior_weight=numbers["prior_weight"],
            mesh=MeshConfig(face_fraction=numbers["decimate"]),
        )

    def cue_files(self):
        """The uploaded cues and how to read them (:class:`recon.inputs.CueFiles`)."""
        from recon.core.conventions import CONVENTIONS
        from recon.inputs import CueFiles

        if self.normal_convention not in CONVENTIONS:
            raise InputError(
                f"{PAGE_LABELS['--normal-convention']!r} is one of {', '.join(sorted(CONVENTIONS))}, "
                f"got {self.normal_convention!r}"
            )
        scale = _checked(self.depth_scale, *NUMBERS["depth_scale"])
        return CueFiles(self.depth, self.normal, self.mask, scale, self.normal_convention)

    def intrinsics(self, size: tuple[int, int]):
        """The camera the form gives for a (W, H) image, or None (EXIF, else estimated)."""
        from recon.core.camera import Intrinsics

        if self.camera not in CAMERA_MODES:
            raise InputError(f"unknown camera mode {self.camera!r}; use one of {', '.join(CAMERA_MODES)}")
        if CAMERA_MODES[self.camera] is None:
            return None
        constructor, check = CAMERA_MODES[self.camera]
        if self.camera_value is None:
            raise InputError(f"give the camera's {self.camera}, or choose 'EXIF, else estimated'")
        return getattr(Intrinsics, constructor)(*size, _checked(self.camera_value, "--fov", check))


def _checked(value, option: str, check: Callable):
    """``value`` through the command line's check of ``option``, refused in the page's words (None passes)."""
    if value is None:
        return None
    try:
        return check(str(value))
    except argparse.ArgumentTypeError as reason:
        raise InputError(f"{PAGE_LABELS[option]!r}: {reason}") from None


def page_setting(name: str, value):
    """The value of the declared option ``name`` (:data:`DECLARED`) the page gives, checked as its declaration
    says: one of its choices, a yes/no, or a text its ``type`` reads (empty: the default)."""
    if name not in DECLARED:
        raise InputError(f"unknown setting {name!r}")
    declared = DECLARED[name]
    option, label = declared.metadata["option"], declared.metadata["option"]["label"]
    if "choices" in option:
        if value not in option["choices"]:
            raise InputError(f"{label!r} is one of {', '.join(option['choices'])}, got {value!r}")
        return value
    if option.get("action") == "store_true":
        return bool(value)
    if value is None or str(value).strip().lower() in ("", "auto"):
        return declared.default
    return _checked(str(value).strip(), option_flag(declared), option["type"])


def _anchor(anchor: tuple[float, float, float] | None):
    """((row, col), metres) of the known-depth field, or None."""
    if anchor is None:
        return None
    row, col, metres = anchor
    where = _pixel(row, "row"), _pixel(col, "column")
    if not (math.isfinite(metres) and metres > 0):
        raise InputError(f"{PAGE_LABELS['--anchor']!r} needs a positive finite depth in metres, got {metres:g}")
    return where, float(metres)


def _pixel(value: float, name: str) -> int:
    if not math.isfinite(value) or float(value) != int(value) or value < 0:
        raise InputError(f"the anchor {name} must be a whole number of pixels >= 0, got {value:g}")
    return int(value)


def page_number(text: "str | None", label: str) -> float | None:
    """A number field of the page: None when empty (or "auto"), else a finite number.

    The page's numbers are text fields because Gradio's number field sends 0 for an empty one once its
    panel has been opened, and 0 is a value (refused, or used) where the user asked for the default.
    """
    if text is None or text.strip().lower() in ("", "auto"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{label!r} expects a number (or nothing, for the default), got {text.strip()!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{label!r} expects a finite number, got {text.strip()!r}")
    return value


def in_page_words(message: str) -> str:
    """``message`` with each recon-mesh option it names replaced by the page's field ("argument --depth-scale:
    must be positive" -> "'16-bit depth PNG: stored value per metre': must be positive")."""

    def label(match: re.Match) -> str:
        name = PAGE_LABELS.get(match.group(1))
        return match.group(0) if name is None else repr(name)

    return _OPTION.sub(label, message)


@dataclass(frozen=True)
class AppResult:
    """What the page shows and offers for download after a run (files in the run's folder).

    Attributes
    ----------
    mesh : Path
        The GLB the 3-D view shows: the textured mesh, or where it has more than :data:`VIEW_MAX_FACES` faces
        a lighter one (:func:`view_mesh`).
    downloads : tuple of Path
        GLB, PLY, the OBJ as a zip (with its material and texture), the cue folders as zips.
    pictures : tuple of Path
        The photo, its depth and its normals as PNG pictures.
    report : str
        Markdown: the camera, the fit, the mesh, the notes of the run.
    timings : tuple of (str, float)
        Seconds per stage, the writing of the files included.
    view : tuple of float
        The 3-D view's camera at the input camera, as Gradio's ``Model3D`` takes it: (alpha, beta) in degrees
        and the radius, metres from the input camera to the centre of the mesh's bounding box.
    """

    mesh: Path
    downloads: tuple[Path, ...]
    pictures: tuple[Path, ...]
    report: str
    timings: tuple[tuple[str, float], ...]
    view: tuple[float, float, float] = (90.0, 90.0, 1.0)


def input_view(vertices: np.ndarray) -> tuple[float, float, float]:
    """The orbit camera of the page's 3-D view placed at the input camera, looking at the mesh.

    Gradio's ``Model3D`` viewer (Babylon.js, right-handed) orbits the centre c of the bounding box, its eye at
    ``c + radius * (cos a sin b, cos b, sin a sin b)``. The input camera is the origin of the glTF frame, so
    the eye is put there: radius = |c| and (a, b) the direction from c to the origin.

    Parameters
    ----------
    vertices : (V, 3) array
        The mesh in the glTF frame (y up, input camera at the origin looking along -z), metres.

    Returns
    -------
    (alpha, beta, radius) : degrees, degrees, metres
    """
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2 if len(vertices) else np.array([0.0, 0.0, -1.0])
    radius = float(np.linalg.norm(centre))
    if radius == 0:  # the box is centred on the camera: look along -z from a unit distance
        return 90.0, 90.0, 1.0
    x, y, z = -centre / radius
    return float(np.degrees(np.arctan2(z, x))), float(np.degrees(np.arccos(np.clip(y, -1, 1)))), radius


def run_request(
    request: AppRequest,
    folder: "str | Path",
    *,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    find_predictor: Callable | None = None,
    stage: Callable[[str], None] | None = None,
    shown: Callable[[AppResult], None] | None = None,
) -> AppResult:
    """Reconstruct ``request`` into ``folder`` (an empty folder of this run) with the library's own functions.

    Parameters
    ----------
    request : AppRequest
    folder : path
        Where the files are written.
    max_pixels : int
        Largest image or cue map the server accepts (height x width).
    find_predictor : callable(required), optional
        What predicts missing cues (:data:`recon.inputs.PredictorFinder`); default: the released checkpoint.
    stage : callable(name), optional
        Called as each stage starts (:func:`recon.reconstruct`'s stage names, then "write" and "downloads").
    shown : callable(AppResult), optional
        Called as soon as the mesh and the pictures are written, before the downloads (no downloads yet),
        so the page can show them while the other formats are written.
    """
    from recon.inputs import read_inputs
    from recon.io.meshes import export_mesh
    from recon.io.outputs import check_outputs
    from recon.pipeline import find_predictor as released
    from recon.testing.example import example_inputs

    folder = Path(folder)
    stage = stage or (lambda name: None)
    find_predictor = find_predictor or (lambda required: released(None, required=required, hint=PREDICTOR_HINT))
    mesh_path, view_path = folder / MESH_GLB, folder / MESH_VIEW
    check_outputs([mesh_path, view_path], request.uploads().values())
    config = request.config()
    with _collected_warnings() as notes:
        if request.photo is None:
            inputs = example_inputs(config, find_predictor=find_predictor)
            if inputs.note is not None:
                notes.append(f"GeoWizard was not used, so the example's rendered cues were: {inputs.note}")
        else:
            files = request.cue_files()
            inputs = read_inputs(request.photo, files, config, find_predictor=find_predictor, max_pixels=max_pixels)
        result = inputs.reconstruct(intrinsics=request.intrinsics(inputs.size), max_pixels=max_pixels, stage=stage)
    stage("write")
    start = time.perf_counter()
    mesh, texture = result.surface(watertight=request.watertight)
    metadata = result.metadata()
    view, view_texture = view_mesh(result, mesh, texture)
    shown_path = mesh_path if view is mesh else view_path
    export_mesh(view, shown_path, texture=view_texture, metadata=metadata)
    pictures = write_pictures(result, folder)
    timings = (*result.timings.items(), ("write", time.perf_counter() - start))
    partial = AppResult(shown_path, (), pictures, report(result, mesh, notes, view), timings, input_view(view.vertices))
    if shown is not None:
        shown(partial)
    stage("downloads")
    start = time.perf_counter()
    if view is not mesh:
        export_mesh(mesh, mesh_path, texture=texture, metadata=metadata)
    downloads = (mesh_path, *write_other_formats(mesh, texture, metadata, folder), *write_cue_zips(result, folder))
    return replace(partial, downloads=downloads, timings=(*timings, ("downloads", time.perf_counter() - start)))


def view_mesh(result, mesh, texture) -> tuple:
    """The mesh the 3-D view shows and its texture: ``mesh`` itself when it has at most :data:`VIEW_MAX_FACES`
    faces or is not the grid mesh (a watertight surface), else the grid mesh of every stride-th pixel.

    Sampling the integrated depth is a hundred times faster than decimating the full mesh (0.01 s against
    1 s for the example); its vertices are pixels of the full mesh (:meth:`Intrinsics.subsample`), with the
    default cuts of :class:`~recon.core.config.MeshConfig` (the BiNI weights belong to the full grid). It is
    textured with the photo sampled at the same pixels, whose pixel centres its texture coordinates are:
    vertex colours would look washed out (glTF reads them as linear, a texture as sRGB).
    """
    from recon.core.mesh import depth_to_mesh

    if mesh is not result.mesh or len(mesh.faces) <= VIEW_MAX_FACES:
        return mesh, texture
    stride = math.ceil(math.sqrt(len(mesh.faces) / VIEW_MAX_FACES))
    every = (slice(None, None, stride), slice(None, None, stride))
    view = depth_to_mesh(
        result.depth[every],
        result.intrinsics.subsample(stride),
        result.mask[every],
        normals_cv=result.normals[every],
        frame=mesh.frame,
    )
    return view, np.ascontiguousarray(result.image[every])


class _collected_warnings:
    """Collect the warnings the reconstruction logs (logger ``recon``) into a list, for the page."""

    def __enter__(self) -> list[str]:
        self.notes: list[str] = []
        self.handler = logging.Handler(logging.WARNING)
        self.handler.emit = lambda record: self.notes.append(record.getMessage())
        logging.getLogger("recon").addHandler(self.handler)
        return self.notes

    def __exit__(self, *exc) -> None:
        logging.getLogger("recon").removeHandler(self.handler)


def write_other_formats(mesh, texture, metadata: dict, folder: Path) -> list[Path]:
    """``mesh.ply`` and ``mesh_obj.zip`` (the OBJ, its material and its texture) beside the GLB."""
    from recon.io.meshes import export_mesh
    from recon.io.outputs import make_folder

    ply = export_mesh(mesh, folder / MESH_PLY, texture=texture, metadata=metadata)[-1]
    obj_files = export_mesh(mesh, make_folder(folder / "obj") / "mesh.obj", texture=texture, metadata=metadata)
    return [ply, zip_files(folder / MESH_OBJ_ZIP, obj_files, obj_files[0].parent)]


def write_cue_zips(result, folder: Path) -> list[Path]:
    """The reconstruction's metric depth and normals as a one-frame MonoSDF scan and nerfstudio folder, zipped."""
    from recon.cues import CueFrame, CueScene, export_cues

    depth = np.where(result.mask, result.depth, 0.0).astype(np.float32)
    frame = CueFrame("photo", result.image, depth, result.normals, result.intrinsics, np.eye(4), result.mask)
    scene = CueScene.create([frame], "metric")
    zips = []
    for format, name in CUE_ZIPS.items():
        files, _ = export_cues(scene, folder / format, format)
        zips.append(zip_files(folder / name, files, folder / format))
    return zips


def zip_files(target: Path, files: "Sequence[str | Path]", root: Path) -> Path:
    """Write ``files`` (named relative to ``root``) into the zip file ``target``, atomically; returns it."""
    from recon.io.outputs import atomic_output

    with atomic_output(target) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for path in files:
            archive.write(path, Path(path).relative_to(root).as_posix())
    return target


def write_pictures(result, folder: Path) -> tuple[Path, ...]:
    """The photo, the depth (near warm, far cool: GeoWizard's colours) and the normals (OpenGL colours) as PNGs."""
    from recon.core.colormap import depth_picture
    from recon.io.atomic import write_png_atomic
    from recon.io.maps import write_normals

    photo, depth, normals = (folder / name for name in PICTURES)
    write_png_atomic(photo, result.image)
    write_png_atomic(depth, depth_picture(result.depth, result.mask))
    write_normals(normals, np.where(result.mask[..., None], result.normals, [0.0, 0.0, -1.0]), "opengl", bits=8)
    return photo, depth, normals


def report(result, mesh, notes: Sequence[str], view) -> str:
    """Markdown: the camera and where it came from, the fit error, the fusion, the mesh size (and the 3-D view's,
    when it shows a lighter ``view``) and the run's notes."""
    K = result.intrinsics
    lines = [
        f"**Camera** ({result.camera_source}): fx = {K.fx:.1f} px, fy = {K.fy:.1f} px, "
        f"horizontal field of view {K.fov_x_deg:.1f}°, principal point ({K.cx:.1f}, {K.cy:.1f})",
    ]
    if result.focal_search is not None:
        lo, hi = result.focal_search.fov_interval_deg
        lines.append(f"**Focal length**: the cues allow {lo:.1f}–{hi:.1f}° (95 % interval)")
    if result.fit is not None:
        lines.append(
            f"**Depth–normal fit**: error {result.fit.error_deg:.2f}°; scale gauge: {result.gauge}",
        )
    lines.append(
        f"**Cues**: {'predicted by GeoWizard' if result.predicted else 'given / the example'}; "
        f"fusion: {result.fusion.fusion}; pixels reconstructed: {int(result.mask.sum())}"
    )
    lines.append(f"**Mesh**: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces (units: metres under the gauge)")
    if view is not mesh:
        lines.append(f"**3-D view**: a lighter mesh of {len(view.faces)} faces; the downloads hold the whole one")
    lines += [f"**Note**: {note}" for note in notes]
    return "\n\n".join(lines)
