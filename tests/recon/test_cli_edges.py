"""recon-mesh at its edges: inputs are never touched, bad input is one line and exit 2, outputs describe themselves.

Every case writes its own small fixture (a 96x72 synthetic scene and its cues).
"""

import json
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from recon.cli.recon_mesh import main
from recon.core.conventions import convert_normals
from recon.testing.example import example_scene


@pytest.fixture(scope="module")
def scene():
    return example_scene(96, 72, scene="object")


@pytest.fixture
def files(scene, tmp_path):
    """An RGBA photo (alpha = the object) with its depth and OpenCV normal cues, in tmp_path."""
    hit = np.isfinite(scene.depth_true)
    rgba = np.concatenate([scene.image, (hit * 255).astype(np.uint8)[..., None]], axis=2)
    Image.fromarray(rgba).save(tmp_path / "photo.png")
    np.save(tmp_path / "depth.npy", scene.depth_affine)
    np.save(tmp_path / "normal.npy", scene.normals_cv)
    return tmp_path


def args(folder, out, *extra):
    return [
        str(folder / "photo.png"),
        str(out),
        "--depth",
        str(folder / "depth.npy"),
        "--normal",
        str(folder / "normal.npy"),
        "--domain",
        "object",
        "--fov",
        "60",
        "--quiet",
        *extra,
    ]


def snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def one_error_line(capsys, *fragments):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("recon-mesh: error: "), err
    for fragment in fragments:
        assert fragment in err[0], err[0]
    return err[0]


def exit_code(argv):
    """main()'s status, also when argparse exits."""
    try:
        return main(argv)
    except SystemExit as stop:
        return stop.code


# --------------------------------------------------------------------------- inputs are sacred


def test_obj_texture_never_replaces_the_photo(files):
    photo = (files / "photo.png").read_bytes()
    assert main(args(files, files / "photo.obj")) == 0
    assert (files / "photo.png").read_bytes() == photo
    assert (files / "photo_texture.png").is_file() and (files / "photo.mtl").is_file()
    assert "map_Kd photo_texture.png" in (files / "photo.mtl").read_text()


@pytest.mark.parametrize(
    "extra, out, message",
    [
        (["--preview", "{f}/photo.png"], "m.ply", "refusing to overwrite the input"),
        (["--save-cues", "{f}"], "m.ply", "refusing to overwrite the input"),  # {f}/depth.npy is an input
        (["--preview", "{f}/m_texture.png"], "m.obj", "two outputs would be the same file"),
        ([], "normal.npy", "unknown output format"),
        ([], "photo.ply/", "existing folder"),
    ],
)
def test_outputs_that_would_destroy_an_input_or_collide_are_refused_before_any_work(files, capsys, extra, out, message):
    (files / "photo.ply").mkdir()
    before = snapshot(files)
    extra = [e.replace("{f}", str(files)) for e in extra]
    assert main(args(files, files / out, *extra)) == 2
    one_error_line(capsys, message)
    assert snapshot(files) == before


def test_an_obj_and_its_preview_are_separate_files(files):
    assert main(args(files, files / "m.obj", "--preview", str(files / "m.png"))) == 0
    texture = np.asarray(Image.open(files / "m_texture.png"))
    preview = np.asarray(Image.open(files / "m.png"))
    assert texture.shape == (72, 96, 3) and preview.shape != texture.shape


def test_the_outputs_appear_as_a_set_or_not_at_all(files, monkeypatch):
    import recon.cli.preview

    def fail(*args, **kwargs):
        raise RuntimeError("renderer crashed")

    monkeypatch.setattr(recon.cli.preview, "save_preview", fail)
    before = snapshot(files)
    assert (
        main(args(files, files / "m.obj", "--save-cues", str(files / "cues"), "--preview", str(files / "m.png"))) == 1
    )
    assert snapshot(files) == before and not (files / "cues").exists()  # no mesh, no material, no cues


def _numba_interrupt():
    """How an interrupt inside a compiled kernel surfaces."""
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as error:
        raise SystemError("<built-in function pcg> returned a result with an exception set") from error


def _interrupt_during_cleanup():
    """An interrupt in a kernel, then a cleanup on the way out that fails in turn."""
    try:
        _numba_interrupt()
    except SystemError:
        raise RuntimeError("could not release the worker") from None


@pytest.mark.parametrize("interrupt", ["plain", "numba", "cleanup"])
def test_ctrl_c_exits_130_quietly_with_nothing_written(files, capsys, monkeypatch, interrupt):
    import recon.core.bini

    def interrupted(*args, **kwargs):
        if interrupt == "numba":
            _numba_interrupt()
        elif interrupt == "cleanup":
            _interrupt_during_cleanup()
        raise KeyboardInterrupt

    monkeypatch.setattr(recon.core.bini, "_irls", interrupted)
    before = snapshot(files)
    assert main(args(files, files / "m.ply", "--save-cues", str(files / "cues"))) == 130
    assert capsys.readouterr().err == "" and snapshot(files) == before


def test_ctrl_c_in_a_kernel_in_folder_mode_exits_130(files, tmp_path, capsys, monkeypatch):
    import recon.core.bini

    for kind, source in (("photos", "photo.png"), ("depths", "depth.npy"), ("normals", "normal.npy")):
        (tmp_path / kind).mkdir()
        for stem in ("a", "b"):
            (tmp_path / kind / f"{stem}{Path(source).suffix}").write_bytes((files / source).read_bytes())
    monkeypatch.setattr(recon.core.bini, "_irls", lambda *a, **k: _numba_interrupt())
    cues = ["--depth-dir", str(tmp_path / "depths"), "--normal-dir", str(tmp_path / "normals")]
    options = [*cues, "--normal-convention", "opencv", "--domain", "object", "--quiet"]
    assert main([str(tmp_path / "photos"), str(tmp_path / "meshes"), *options]) == 130
    assert capsys.readouterr().err == "" and not list(tmp_path.glob("meshes/*.ply"))


def test_sigterm_unwinds_as_ctrl_c_does_and_exits_143(capsys):
    import os
    import signal

    from recon.cli.common import run_cli

    unwound = []

    def work() -> int:
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(60)  # interrupted by the signal: the handler raises in this thread
            return 0
        finally:
            unwound.append(True)

    before = signal.getsignal(signal.SIGTERM)
    assert run_cli("tool", work) == 143
    assert unwound == [True] and capsys.readouterr().err == ""
    assert signal.getsignal(signal.SIGTERM) is before  # restored for the caller


def test_unexpected_errors_are_one_line_with_exit_1_and_debug_shows_the_traceback(files, capsys, monkeypatch):
    import recon.core.mesh

    monkeypatch.setattr(recon.core.mesh, "_grid_faces", lambda *a: 1 / 0)
    assert main(args(files, files / "m.ply")) == 1
    one_error_line(capsys, "unexpected ZeroDivisionError", "--debug")
    assert main(args(files, files / "m.ply", "--debug")) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("recon-mesh: error: unexpected")


# --------------------------------------------------------------------------- options refused at parse time


@pytest.mark.parametrize(
    "option",
    [
        ["--fov", "0"],
        ["--fov", "180"],
        ["--fov", "-30"],
        ["--fov", "nan"],
        ["--focal", "0"],
        ["--focal", "inf"],
        ["--focal-35mm", "nan"],
        ["--prior-weight", "inf"],
        ["--prior-weight", "-1"],
        ["-k", "nan"],
        ["--median-depth", "0"],
        ["--depth-scale", "0"],
        ["--steps", "0"],
        ["--ensemble", "0"],
        ["--processing-res", "-1"],
        ["--max-pixels", "0"],
        ["--steps", "two"],
    ],
)
def test_bad_option_values_are_refused_at_parse_time(files, capsys, option):
    argv = args(files, files / "m.ply")
    argv[argv.index("--fov") : argv.index("--fov") + 2] = []
    assert exit_code(argv + option) == 2
    one_error_line(capsys, option[0])
    assert not (files / "m.ply").exists()


@pytest.mark.parametrize(
    "anchor", [["nan", "1", "1"], ["1", "1", "nan"], ["1", "1", "-2"], ["1.5", "1", "2"], ["500", "1", "2"]]
)
def test_bad_anchors(files, capsys, anchor):
    assert main(args(files, files / "m.ply", "--anchor", *anchor)) == 2
    one_error_line(capsys, "--anchor")


def test_options_may_come_anywhere(files):
    argv = args(files, files / "m.ply")
    reordered = argv[2:] + argv[:2]  # options first, then IMAGE OUT
    assert main(reordered) == 0 and (files / "m.ply").is_file()


# --------------------------------------------------------------------------- bounded, checked inputs


def test_damaged_and_hostile_cue_files(files, capsys):
    from tests.recon.test_io import npy_header_only, png_header_only

    cases = {
        "missing.exr": ("--depth", "no such depth map file"),
        "empty.npy": ("--depth", "not a readable .npy file"),
        "huge.npy": ("--depth", "truncated or damaged"),
        "pickled.npy": ("--normal", "pickled"),
        "bomb.png": ("--normal", "over the limit"),
    }
    (files / "empty.npy").write_bytes(b"")
    npy_header_only(files / "huge.npy", (100000, 100000))
    np.save(files / "pickled.npy", np.array([None]), allow_pickle=True)
    png_header_only(files / "bomb.png", 30000, 30000)
    for name, (option, message) in cases.items():
        argv = args(files, files / "m.ply")
        argv[argv.index(option) + 1] = str(files / name)
        assert main(argv) == 2, name
        line = one_error_line(capsys, message)
        assert line.endswith(name)
    png_header_only(files / "photo.png", 10000, 10000)  # a 100-megapixel photo of a few hundred bytes
    assert main(args(files, files / "m.ply")) == 2
    one_error_line(capsys, "100.0 megapixels, over the limit of 64")


def test_normals_in_the_wrong_convention_are_named(files, scene, capsys):
    np.save(files / "normal.npy", convert_normals(scene.normals_cv, "opencv", "geowizard"))
    assert main(args(files, files / "m.ply")) == 2
    one_error_line(
        capsys, "face the camera in the 'opencv' convention", "try --normal-convention geowizard", "normal.npy"
    )
    assert main(args(files, files / "m.ply", "--normal-convention", "geowizard")) == 0
    np.save(files / "normal.npy", convert_normals(scene.normals_cv, "opencv", "omnidata"))
    assert main(args(files, files / "m2.ply")) == 2
    one_error_line(capsys, "omnidata", "try --normal-convention omnidata")
    # Unit vectors read as omnidata: the hint names the signed conventions, never the one already given.
    np.save(files / "normal.npy", scene.normals_cv)
    assert main(args(files, files / "m3.ply", "--normal-convention", "omnidata")) == 2
    line = one_error_line(capsys, "look like unit vectors", "try 'opencv'")
    assert "--normal-convention omnidata" not in line


def test_non_unit_normals_are_renormalised_and_said_once(files, scene, capsys):
    import trimesh

    assert main(args(files, files / "unit.ply")) == 0
    np.save(files / "normal.npy", scene.normals_cv * 10.0)
    argv = args(files, files / "scaled.ply")
    argv.remove("--quiet")
    assert main(argv) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and "not unit length" in warnings[0]
    unit = trimesh.load(files / "unit.ply", process=False)
    scaled = trimesh.load(files / "scaled.ply", process=False)
    assert len(unit.faces) == len(scaled.faces)
    np.testing.assert_allclose(unit.vertices, scaled.vertices, rtol=1e-5)


def exif_photo(path, image, tags, orientation=None):
    exif = Image.Exif()
    exif.get_ifd(0x8769).update(tags)
    if orientation is not None:
        exif[0x0112] = orientation
    Image.fromarray(image).save(path, exif=exif, format="JPEG", quality=95)


@pytest.mark.parametrize("tags", [{0xA405: 65535}, {0xA405: 1}, {0x920A: 4.0, 0xA20E: 1e-9, 0xA210: 4}])
def test_absurd_exif_focals_are_ignored_with_a_warning(files, scene, capsys, tags):
    exif_photo(files / "photo.jpg", scene.image, tags)
    argv = args(files, files / "m.ply", "--save-cues", str(files / "cues"))
    argv[0] = str(files / "photo.jpg")
    argv[argv.index("--fov") : argv.index("--fov") + 2] = []
    argv.remove("--quiet")
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "ignoring the EXIF focal length" in err
    record = json.loads((files / "cues" / "intrinsics.json").read_text())
    assert not record["source"].startswith("exif") and 3 <= np.degrees(2 * np.arctan(48 / record["fx"])) <= 160


def test_an_exif_focal_stored_as_text_is_read(tmp_path):
    from recon.core.camera import Intrinsics

    exif_photo(tmp_path / "text.jpg", np.zeros((30, 40, 3), np.uint8), {0x920A: "4.5 mm", 0xA20E: "1000", 0xA210: 3})
    K = Intrinsics.from_exif(tmp_path / "text.jpg")
    assert K is not None and K.fx == pytest.approx(4.5 * 1000 / 10)


def test_a_portrait_phone_photo_is_reconstructed_upright(files, scene, capsys):
    """Stored landscape with EXIF Orientation 6 (turn 90° clockwise): mesh and intrinsics in the upright frame."""
    upright = scene.image  # (72, 96): what the viewer shows ...
    stored = np.ascontiguousarray(np.rot90(upright, k=1))  # ... is stored turned back (96, 72)
    exif_photo(files / "phone.jpg", stored, {0xA405: 26}, orientation=6)
    argv = args(files, files / "m.glb", "--save-cues", str(files / "cues"))
    argv[0] = str(files / "phone.jpg")
    argv[argv.index("--fov") : argv.index("--fov") + 2] = []
    assert main(argv) == 0
    record = json.loads((files / "cues" / "intrinsics.json").read_text())
    assert (record["width"], record["height"]) == (96, 72) and record["source"] == "exif"
    np.testing.assert_array_equal(np.asarray(Image.open(files / "cues" / "mask.png")).shape, (72, 96))
    # Cues in the stored frame are refused with the reason.
    np.save(files / "depth.npy", np.ascontiguousarray(np.rot90(scene.depth_affine, k=1)))
    assert main(argv) == 2
    one_error_line(capsys, "EXIF orientation", "depth.npy")


# --------------------------------------------------------------------------- self-describing meshes


def test_glb_is_matte_textured_with_the_input_camera_and_metadata(files):
    import pygltflib

    assert main(args(files, files / "m.glb")) == 0
    gltf = pygltflib.GLTF2().load(str(files / "m.glb"))
    material = gltf.materials[gltf.meshes[0].primitives[0].material]
    pbr = material.pbrMetallicRoughness
    assert pbr.baseColorFactor == [1.0, 1.0, 1.0, 1.0] and pbr.metallicFactor == 0.0
    assert material.doubleSided  # a one-view surface has no back faces: seen from behind, it must not vanish
    assert pbr.baseColorTexture is not None and len(gltf.images) == 1
    (camera,) = gltf.cameras
    assert camera.type == "perspective"
    assert camera.perspective.yfov == pytest.approx(2 * np.arctan(36 / (48 / np.tan(np.radians(30)))), rel=1e-6)
    assert any(node.camera == 0 for node in gltf.nodes)
    extras = gltf.scenes[gltf.scene].extras
    assert extras["frame"].startswith("opengl") and extras["intrinsics"]["width"] == 96
    assert "gauge" in extras and "units" in extras


def test_vertex_coloured_glb_gets_a_matte_material_too(scene, tmp_path):
    import pygltflib

    from recon.core.mesh import depth_to_mesh
    from recon.io.meshes import export_mesh

    mesh = depth_to_mesh(scene.depth_true, scene.intrinsics, colors=scene.image)
    export_mesh(mesh, tmp_path / "v.glb")
    gltf = pygltflib.GLTF2().load(str(tmp_path / "v.glb"))
    material = gltf.materials[gltf.meshes[0].primitives[0].material]
    pbr = material.pbrMetallicRoughness
    assert pbr.metallicFactor == 0.0 and pbr.baseColorFactor == [1.0, 1.0, 1.0, 1.0] and material.doubleSided


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_mesh_comments_keep_their_text_in_ascii(scene, tmp_path, suffix):
    from recon.core.mesh import depth_to_mesh
    from recon.io.meshes import export_mesh

    mesh = depth_to_mesh(scene.depth_true, scene.intrinsics, colors=scene.image)
    export_mesh(mesh, tmp_path / f"m{suffix}", metadata={"camera": "fov 60° (28–114°)", "note": "café"})
    head = (tmp_path / f"m{suffix}").read_bytes().split(b"end_header")[0][:2000]  # the PLY's text header
    head.decode("ascii")  # every comment byte is ASCII
    assert b"camera: fov 60 deg (28-114 deg)" in head and b"note: caf\\xe9" in head and b"?" not in head


def test_glb_refuses_the_opencv_frame_and_ply_records_its_frame(files, capsys):
    assert main(args(files, files / "m.glb", "--frame", "opencv")) == 2
    one_error_line(capsys, "glTF fixes the frame")
    assert main(args(files, files / "m.ply", "--frame", "opencv")) == 0
    header = (files / "m.ply").read_bytes().split(b"end_header")[0].decode()
    assert "comment frame: opencv: x right, y down, z forward" in header and "comment gauge: " in header


def test_quiet_prints_nothing_on_success(files, capsys):
    assert main(args(files, files / "m.ply")) == 0
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""


def test_saved_cues_include_a_depth_picture_near_warm_far_cool(files):
    assert main(args(files, files / "m.ply", "--save-cues", str(files / "cues"))) == 0
    picture = np.asarray(Image.open(files / "cues" / "depth_preview.png")).astype(int)
    depth, mask = np.load(files / "cues" / "depth.npy"), np.asarray(Image.open(files / "cues" / "mask.png")) > 0
    assert picture.shape == (*depth.shape, 3)
    near = np.unravel_index(np.argmin(np.where(mask, depth, np.inf)), depth.shape)
    far = np.unravel_index(np.argmax(np.where(mask, depth, -np.inf)), depth.shape)
    assert picture[near][0] > picture[near][2] and picture[far][2] > picture[far][0]  # Spectral: red near, blue far
    assert (picture[~mask] == 255).all()
