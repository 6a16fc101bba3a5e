"""Mesh and point-cloud files: one writer per suffix, each returning the bytes of every file it makes.

=========  ==============================================================================
suffix     what is written
=========  ==============================================================================
``.ply``   binary PLY: vertices, faces, vertex colours and normals; metadata as comments
``.glb``   binary glTF: textured (or vertex-coloured) PBR material with base colour
           factor 1 and metallic 0 (glTF's default material is fully metallic and renders
           dark), the input camera as a glTF camera, metadata in the scene's ``extras``
``.obj``   OBJ with ``<stem>.mtl`` and ``<stem>_texture.png`` beside it; metadata as comments
``.stl``   binary STL, geometry only; the frame in its 80-byte header
=========  ==============================================================================

glTF fixes its frame (y up, camera looking along -z), so a GLB is always
written in the OpenGL frame. :func:`mesh_files` lists the files an export
will write, so callers can check them against their inputs first;
:func:`export_mesh` writes them as one set (all or none).
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

    from recon.core.mesh import GridMesh

#: What a mesh file says about itself, written by every format (see :func:`mesh_metadata`).
Metadata = dict


def mesh_files(path: "str | os.PathLike[str]", *, textured: bool = False) -> list[Path]:
    """Every file :func:`export_mesh` writes for ``path`` (the mesh last)."""
    path = Path(path)
    _writer(path)
    if path.suffix.lower() == ".obj" and textured:
        return [path.with_name(f"{path.stem}_texture.png"), path.with_suffix(".mtl"), path]
    return [path]


def export_mesh(
    mesh: "GridMesh",
    path: "str | os.PathLike[str]",
    *,
    texture: "np.ndarray | None" = None,
    metadata: Metadata | None = None,
) -> list[Path]:
    """Write ``mesh`` in the format of ``path``'s suffix, atomically and as a set; returns the files.

    Parameters
    ----------
    mesh : GridMesh
    path : path-like
        ``.ply``, ``.glb``, ``.obj`` or ``.stl``.
    texture : (H, W, 3) uint8, optional
        The image the mesh's UVs index (GLB, OBJ); vertex colours otherwise.
    metadata : dict, optional
        JSON-serialisable description (frame, units, gauge, intrinsics);
        see :func:`mesh_metadata`.
    """
    from recon.io.atomic import write_bytes_atomic
    from recon.io.outputs import output_set

    path = Path(path)
    files = _writer(path)(mesh, path, texture, metadata or {})
    with output_set():
        for target, data in files.items():
            write_bytes_atomic(target, data)
    return list(files)


def export_points(mesh: "GridMesh", path: "str | os.PathLike[str]", *, metadata: Metadata | None = None) -> list[Path]:
    """Write the vertices as a coloured point cloud (with normals) to a binary ``.ply``."""
    from recon.io.atomic import write_bytes_atomic

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ValueError(f"{path.name}: point clouds are written as .ply")
    data = ply_bytes(mesh.vertices, normals=mesh.normals, colors=mesh.colors, comments=_comment_lines(metadata or {}))
    write_bytes_atomic(path, data)
    return [path]


def ply_bytes(
    vertices: "np.ndarray",
    faces: "np.ndarray | None" = None,
    *,
    normals: "np.ndarray | None" = None,
    colors: "np.ndarray | None" = None,
    comments: "list[str] | tuple[str, ...]" = (),
) -> bytes:
    """A binary little-endian PLY: float32 positions (and normals), RGBA colours, faces as int32 triples.

    Hand-written because the layout is a header and two packed numpy records: trimesh's exporter gives the
    same bytes but costs its import (about 0.6 s) and per-array copies on the way of every ``recon-mesh``.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int, optional
        Triangles; without them the file is a point cloud (no face element).
    normals : (V, 3) float, optional
    colors : (V, 3) or (V, 4) uint8, optional
        Written as RGBA (alpha 255 when not given).
    comments : sequence of str
        ASCII header comments, one line each.
    """
    import numpy as np

    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")] if normals is not None else []
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")] if colors is not None else []
    records = np.empty(len(vertices), dtype=fields)
    for axis, name in enumerate("xyz"):
        records[name] = vertices[:, axis]
        if normals is not None:
            records[f"n{name}"] = normals[:, axis]
    if colors is not None:
        for channel, name in enumerate(("red", "green", "blue")):
            records[name] = colors[:, channel]
        records["alpha"] = colors[:, 3] if colors.shape[1] == 4 else 255
    ply_types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", *(f"comment {line}" for line in comments)]
    header += [f"element vertex {len(vertices)}", *(f"property {ply_types[t]} {name}" for name, t in fields)]
    body = [records.tobytes()]
    if faces is not None:
        triangles = np.empty(len(faces), dtype=[("count", "u1"), ("corners", "<i4", (3,))])
        triangles["count"], triangles["corners"] = 3, faces
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
        body.append(triangles.tobytes())
    return "\n".join([*header, "end_header", ""]).encode("ascii") + b"".join(body)


def mesh_metadata(mesh: "GridMesh", *, units: str, gauge: str, intrinsics=None, **extra) -> Metadata:
    """The self-description every exported file carries.

    Parameters
    ----------
    mesh : GridMesh
        Its frame is recorded with what it means.
    units : str
        E.g. "metres under the scale gauge".
    gauge : str
        How the absolute scale was fixed.
    intrinsics : Intrinsics, optional
        The input camera (pixels, integer pixel centres).
    **extra
        Further JSON-serialisable entries (e.g. ``camera_source``).
    """
    from recon import __version__

    frames = {
        "opengl": "opengl: x right, y up, z toward the viewer; the input camera at the origin looking along -z",
        "opencv": "opencv: x right, y down, z forward; the input camera at the origin looking along +z",
    }
    record: Metadata = {
        "generator": f"geowizard-recon {__version__}",
        "frame": frames[mesh.frame],
        "units": units,
        "gauge": gauge,
    }
    if intrinsics is not None:
        record["intrinsics"] = {
            "fx": intrinsics.fx,
            "fy": intrinsics.fy,
            "cx": intrinsics.cx,
            "cy": intrinsics.cy,
            "width": intrinsics.width,
            "height": intrinsics.height,
            "pixel_centers": "integer (OpenCV): the top-left pixel's centre is (0, 0)",
        }
    record.update(extra)
    return record


# --------------------------------------------------------------------------- writers: path -> {file: bytes}


def _writer(path: Path) -> Callable:
    suffix = path.suffix.lower()
    if suffix not in WRITERS:
        raise ValueError(f"{path.name}: unknown mesh format {suffix or '(none)'}; use one of {', '.join(WRITERS)}")
    return WRITERS[suffix]


def _to_trimesh(mesh: "GridMesh", texture: "np.ndarray | None" = None):
    from recon.core.mesh import to_trimesh

    return to_trimesh(mesh, texture)


def _ply(mesh: "GridMesh", path: Path, texture, metadata: Metadata) -> dict:
    comments = _comment_lines(metadata)
    return {path: ply_bytes(mesh.vertices, mesh.faces, normals=mesh.normals, colors=mesh.colors, comments=comments)}


def _stl(mesh: "GridMesh", path: Path, texture, metadata: Metadata) -> dict:
    data = bytearray(_to_trimesh(mesh).export(file_type="stl"))
    # Binary STL headers are free text, but must not start with "solid" (the ASCII format's keyword).
    header = f"geowizard-recon mesh; {metadata.get('frame', mesh.frame).split(';')[0]} frame".encode("ascii", "replace")
    data[:80] = header[:80].ljust(80, b" ")
    return {path: bytes(data)}


def _obj(mesh: "GridMesh", path: Path, texture, metadata: Metadata) -> dict:
    from recon.io.atomic import png_bytes

    stem = path.stem
    lines = [f"# {line}" for line in _comment_lines(metadata)]
    if texture is not None:
        lines += [f"mtllib {stem}.mtl", "usemtl material0"]
    lines += [_rows("v %.6g %.6g %.6g", mesh.vertices), _rows("vt %.6g %.6g", mesh.uv)]
    # Face lines are formatted from Python lists: faster than from numpy rows, and than %-formatting ints.
    if mesh.normals is not None:
        lines.append(_rows("vn %.5g %.5g %.5g", mesh.normals))
        lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in (mesh.faces + 1).tolist()]
    else:
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in (mesh.faces + 1).tolist()]
    files = {}
    if texture is not None:
        texture_name = f"{stem}_texture.png"
        files[path.with_name(texture_name)] = png_bytes(texture[..., :3])
        # Kd 1 and no specular: the texture is the colour (some viewers default to a dark or shiny material).
        files[path.with_suffix(".mtl")] = (
            f"newmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {texture_name}\n"
        ).encode()
    files[path] = ("\n".join(lines) + "\n").encode()
    return files


def _rows(line: str, values: "np.ndarray") -> str:
    """One ``line % row`` per row of ``values``, joined by newlines; one %-format over the whole array is
    several times faster than formatting row by row."""
    if not len(values):
        return ""
    return "\n".join([line] * len(values)) % tuple(values.astype("float64", copy=False).ravel().tolist())


def _glb(mesh: "GridMesh", path: Path, texture, metadata: Metadata) -> dict:
    if mesh.frame != "opengl":
        raise ValueError(
            f"{path.name}: glTF fixes the frame (y up, camera looking along -z); write GLB in the 'opengl' frame"
        )
    data = _to_trimesh(mesh, texture).export(file_type="glb")
    gltf, binary = _split_glb(data)
    _matte_materials(gltf)
    intrinsics = metadata.get("intrinsics")
    if intrinsics is not None:
        _add_input_camera(gltf, intrinsics)
    gltf["asset"]["generator"] = metadata.get("generator", gltf["asset"].get("generator", ""))
    if metadata:
        gltf["scenes"][gltf.get("scene", 0)]["extras"] = metadata
    return {path: _join_glb(gltf, binary)}


#: The mesh formats by suffix: the one list that ``recon-mesh --format``, its output check and
#: :func:`export_mesh` read. A new format is a writer ``(mesh, path, texture, metadata) -> {file: bytes}``
#: and its entry here.
WRITERS: dict[str, Callable] = {".ply": _ply, ".glb": _glb, ".obj": _obj, ".stl": _stl}


# --------------------------------------------------------------------------- glTF and PLY details


def _matte_materials(gltf: dict) -> None:
    """Base colour factor 1, metallic 0, roughness 1, double-sided on every material; a default one where a
    primitive has none.

    glTF's default material is fully metallic (metallicFactor 1), which
    renders a vertex-coloured mesh nearly black in PBR viewers; and a surface
    seen from one view has no back, so without ``doubleSided`` it vanishes
    when the model is turned around.
    """
    materials = gltf.setdefault("materials", [])
    for material in materials:
        pbr = material.setdefault("pbrMetallicRoughness", {})
        pbr.update(baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0, roughnessFactor=1.0)
        material["doubleSided"] = True
    default = None
    for gltf_mesh in gltf.get("meshes", []):
        for primitive in gltf_mesh["primitives"]:
            if "material" not in primitive:
                if default is None:
                    materials.append(
                        {
                            "name": "matte",
                            "doubleSided": True,
                            "pbrMetallicRoughness": {
                                "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                                "metallicFactor": 0.0,
                                "roughnessFactor": 1.0,
                            },
                        }
                    )
                    default = len(materials) - 1
                primitive["material"] = default


def _add_input_camera(gltf: dict, intrinsics: dict) -> None:
    """A perspective camera node at the origin, looking along -z with y up: the input view of an OpenGL-frame mesh.

    glTF cameras have a centred principal point and one aspect ratio; the
    exact intrinsics are in the scene's ``extras``.
    """
    width, height = intrinsics["width"], intrinsics["height"]
    tan_half_x = 0.5 * width / intrinsics["fx"]
    tan_half_y = 0.5 * height / intrinsics["fy"]
    camera = {
        "name": "input_camera",
        "type": "perspective",
        "perspective": {
            "yfov": 2.0 * math.atan(tan_half_y),
            "aspectRatio": tan_half_x / tan_half_y,
            "znear": 0.01,
        },
    }
    gltf.setdefault("cameras", []).append(camera)
    gltf.setdefault("nodes", []).append({"name": "input_camera", "camera": len(gltf["cameras"]) - 1})
    gltf["scenes"][gltf.get("scene", 0)].setdefault("nodes", []).append(len(gltf["nodes"]) - 1)


def _split_glb(data: bytes) -> tuple[dict, bytes]:
    """(JSON document, binary chunk) of a GLB file."""
    magic, version, _ = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2:
        raise ValueError("not a glTF 2.0 binary")
    json_length, _json_type = struct.unpack_from("<I4s", data, 12)
    document = json.loads(data[20 : 20 + json_length])
    offset = 20 + json_length
    binary = b""
    if offset < len(data):
        bin_length, _ = struct.unpack_from("<I4s", data, offset)
        binary = data[offset + 8 : offset + 8 + bin_length]
    return document, binary


def _join_glb(document: dict, binary: bytes) -> bytes:
    """A GLB file from its JSON document and binary chunk (each padded to 4 bytes, as the spec requires)."""
    text = json.dumps(document, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    chunks = struct.pack("<I4s", len(text), b"JSON") + text
    if binary:
        chunks += struct.pack("<I4s", len(binary), b"BIN\0") + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


#: How the symbols the toolkit's messages use are spelled in ASCII comments (PLY and OBJ headers are ASCII).
_ASCII = str.maketrans({"°": " deg", "×": "x", "–": "-", "—": "-", "−": "-", "²": "^2", "±": "+/-", "→": "->"})


def _comment_lines(metadata: Metadata) -> list[str]:
    """One ``key: value`` line per entry (nested dicts as compact JSON), ASCII only.

    The toolkit's symbols are spelled out (60° as "60 deg"); any other character is escaped (``\\xe9``),
    so no text is lost.
    """
    lines = []
    for key, value in metadata.items():
        text = json.dumps(value, separators=(",", ":")) if isinstance(value, dict) else str(value)
        line = f"{key}: {text}".translate(_ASCII).encode("ascii", "backslashreplace").decode()
        lines.append(line.replace("\n", " "))
    return lines
