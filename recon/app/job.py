"""One reconstruction asked for on recon-app's page: the form's values in, the files to show and download out.

The request becomes a ``recon-mesh`` command line that :mod:`recon.cli.recon_mesh`'s
own functions plan, read, check and reconstruct, so the page and the
command accept the same inputs, refuse the same ones with the same
messages, and give the same mesh. What the page adds is written beside
the mesh: the other mesh formats, the cues as MonoSDF and nerfstudio
folders (zip files), and pictures of the depth and normal maps.
"""

from __future__ import annotations

import logging
import math
import re
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from recon.errors import InputError

__all__ = ["CAMERA_MODES", "PAGE_LABELS", "AppRequest", "AppResult", "page_number", "run_request"]

#: How the page gives the camera: the recon-mesh option each mode stands for (None: EXIF, else estimated).
CAMERA_MODES = {
    "EXIF, else estimated": None,
    "horizontal field of view (degrees)": "--fov",
    "focal length (pixels)": "--focal",
    "35 mm equivalent focal length (mm)": "--focal-35mm",
}

#: The page's label of each recon-mesh option it sets: the page shows these, and an error that names an
#: option is reworded with the label, so a message on the page names a field the user can see.
PAGE_LABELS = {
    "--depth": "Depth cue",
    "--normal": "Normal cue",
    "--mask": "Mask",
    "--depth-kind": "Depth kind",
    "--depth-scale": "16-bit depth PNG: stored value per metre",
    "--normal-convention": "Normal convention",
    "--domain": "Scene domain",
    "--fov": "Camera value",
    "--focal": "Camera value",
    "--focal-35mm": "Camera value",
    "--median-depth": "Median depth, metres",
    "--anchor": "Known depth",
    "--fusion": "Fusion of the depth cue and the normals",
    "--prior-weight": "Prior weight",
    "-k": "Discontinuity sharpness k",
    "--decimate": "Keep this fraction of the faces",
    "--watertight": "Watertight",
}
_OPTION = re.compile(r"(?:argument )?(?<![\w-])(--[a-z0-9][a-z0-9-]*|-k)(?![\w-])")

#: The files of a run folder, by what the page does with them.
MESH_GLB, MESH_PLY, MESH_OBJ_ZIP = "mesh.glb", "mesh.ply", "mesh_obj.zip"
CUE_ZIPS = {"monosdf": "cues_monosdf.zip", "nerfstudio": "cues_nerfstudio.zip"}
PICTURES = ("photo.png", "depth.png", "normals.png")


@dataclass(frozen=True)
class AppRequest:
    """The page's inputs: uploaded files (server paths; None when not given) and the form's settings.

    ``photo=None`` asks for the built-in example. Numbers left empty on the
    page are None and take recon-mesh's defaults.
    """

    photo: str | None = None
    depth: str | None = None
    normal: str | None = None
    mask: str | None = None
    depth_kind: str = "affine"
    depth_scale: float | None = None
    normal_convention: str = "geowizard"
    domain: str = "indoor"
    camera: str = "EXIF, else estimated"
    camera_value: float | None = None
    median_depth: float | None = None
    anchor: tuple[float, float, float] | None = None  # (row, col, metres)
    fusion: str = "auto"
    prior_weight: float | None = None
    k: float = 2.0
    decimate: float = 1.0
    watertight: bool = False

    def uploads(self) -> dict[str, str]:
        """The uploaded files, by what they are."""
        files = {"photo": self.photo, "depth cue": self.depth, "normal cue": self.normal, "mask": self.mask}
        return {name: path for name, path in files.items() if path is not None}

    def argv(self, mesh: Path) -> list[str]:
        """The recon-mesh command line of this request, writing the mesh to ``mesh``."""
        if self.camera not in CAMERA_MODES:
            raise InputError(f"unknown camera mode {self.camera!r}; use one of {', '.join(CAMERA_MODES)}")
        flag = CAMERA_MODES[self.camera]
        if flag is not None and self.camera_value is None:
            raise InputError(f"give the camera's {self.camera}, or choose 'EXIF, else estimated'")
        argv = ["--example", str(mesh)] if self.photo is None else [self.photo, str(mesh)]
        options = {
            "--depth": self.depth,
            "--normal": self.normal,
            "--mask": self.mask,
            "--depth-scale": self.depth_scale,
            "--median-depth": self.median_depth,
            "--prior-weight": self.prior_weight,
            flag: self.camera_value,
        }
        argv += [text for option, value in options.items() if option and value is not None for text in (option, value)]
        if self.anchor is not None:
            row, col, metres = self.anchor
            argv += ["--anchor", _integral(row, "anchor row"), _integral(col, "anchor column"), metres]
        argv += ["--depth-kind", self.depth_kind, "--normal-convention", self.normal_convention]
        argv += ["--domain", self.domain, "--fusion", self.fusion, "-k", self.k, "--decimate", self.decimate]
        argv += ["--watertight"] if self.watertight else []
        return [str(text) for text in argv]


def _integral(value: float, name: str) -> str:
    if not math.isfinite(value) or float(value) != int(value):
        raise InputError(f"the {name} must be a whole number of pixels, got {value:g}")
    return str(int(value))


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
        The textured GLB the 3-D view shows.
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


def parse_args(argv: Sequence[str]):
    """recon-mesh's arguments, with a refused option raised as :class:`InputError` instead of an exit."""
    from recon.cli.recon_mesh import build_parser

    parser = build_parser()

    def refuse(message: str):
        raise InputError(in_page_words(message))

    parser.error = refuse
    return parser.parse_intermixed_args(list(argv))


def run_request(
    request: AppRequest,
    folder: "str | Path",
    *,
    options: Sequence[str] = (),
    stage: Callable[[str], None] | None = None,
    shown: Callable[[AppResult], None] | None = None,
    get_predictor: Callable | None = None,
) -> AppResult:
    """Reconstruct ``request`` into ``folder`` (an empty folder of this run) through recon-mesh's own functions.

    Parameters
    ----------
    request : AppRequest
    folder : path
        Where the files are written.
    options : sequence of str
        Further recon-mesh options the server sets for every request (predictor, ``--max-pixels``).
    stage : callable(name), optional
        Called as each stage starts (recon-mesh's stage names, then "downloads").
    shown : callable(AppResult), optional
        Called as soon as the mesh and the pictures are written, before the downloads (no downloads yet),
        so the page can show them while the other formats are written.
    get_predictor : callable, optional
        ``get_predictor(args, required)`` as :func:`recon.cli.recon_mesh.make_predictor` (which is the default).
    """
    from recon.cli.recon_mesh import job_inputs, make_jobs, output_mesh, reconstruct_job, reconstruction_config
    from recon.io.meshes import export_mesh

    folder = Path(folder)
    stage = stage or (lambda name: None)
    args = parse_args([*request.argv(folder / MESH_GLB), *options, "--quiet"])
    (job,) = make_jobs(args)  # recon-mesh's plan: every output checked against every input
    with _collected_warnings() as notes:
        inputs = job_inputs(job, args, reconstruction_config(args), get_predictor)
        if inputs.note is not None:
            notes.append(f"GeoWizard was not used, so the example's rendered cues were: {inputs.note}")
        result = reconstruct_job(inputs, args, stage=stage)
    stage("write")
    start = time.perf_counter()
    mesh, texture = output_mesh(result, args)
    metadata = result.metadata()
    export_mesh(mesh, job.out, texture=texture, metadata=metadata)
    pictures = write_pictures(result, folder)
    timings = (*result.timings.items(), ("write", time.perf_counter() - start))
    partial = AppResult(job.out, (), pictures, report(result, mesh, notes), timings, input_view(mesh.vertices))
    if shown is not None:
        shown(partial)
    stage("downloads")
    start = time.perf_counter()
    downloads = (job.out, *write_other_formats(mesh, texture, metadata, folder), *write_cue_zips(result, folder))
    return replace(partial, downloads=downloads, timings=(*timings, ("downloads", time.perf_counter() - start)))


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


def report(result, mesh, notes: Sequence[str]) -> str:
    """Markdown: the camera and where it came from, the fit error, the fusion, the mesh size and the run's notes."""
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
    lines += [f"**Note**: {note}" for note in notes]
    return "\n\n".join(lines)
