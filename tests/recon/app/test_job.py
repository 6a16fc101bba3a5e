"""recon-app's requests without a browser: the same files as recon-mesh, every download readable, errors in one line."""

import json
import threading
import zipfile

import numpy as np
import pytest
import trimesh
from PIL import Image

from recon.app.job import AppRequest, run_request
from recon.app.pool import RunFailed, Worker, page_message
from recon.cli.recon_mesh import build_parser, main
from recon.errors import InputError
from recon.testing.example import example_scene


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    """A 64x48 render of the example scene: the photo and its cues as files (normals in the OpenCV convention)."""
    folder = tmp_path_factory.mktemp("scene")
    scene = example_scene(64, 48)
    Image.fromarray(scene.image).save(folder / "photo.png")
    np.save(folder / "depth.npy", scene.depth_affine)
    np.save(folder / "normal.npy", scene.normals_cv)
    return folder


def scene_request(folder, **settings) -> AppRequest:
    files = dict(photo=str(folder / "photo.png"), depth=str(folder / "depth.npy"), normal=str(folder / "normal.npy"))
    return AppRequest(**{**files, "normal_convention": "opencv", **settings})


def load_mesh(source, file_type: str | None = None) -> trimesh.Trimesh:
    """The one mesh of a file (a path, or bytes with ``file_type``), as written.

    Not ``force="mesh"``: its concatenation drops the vertex attributes where trimesh keeps the COLOR_0
    of a glTF primitive that also has a material (the watertight GLB).
    """
    loaded = trimesh.load(source, file_type=file_type, process=False)
    if isinstance(loaded, trimesh.Scene):
        (loaded,) = loaded.geometry.values()
    return loaded


def vertex_colors(mesh: trimesh.Trimesh) -> np.ndarray:
    """(V, 4) uint8 colours of a loaded mesh: its vertex colours, or its texture's at the vertices."""
    if mesh.visual.kind == "vertex":
        return np.asarray(mesh.visual.vertex_colors)
    if getattr(mesh.visual.material, "baseColorTexture", None) is None and "color" in mesh.visual.vertex_attributes:
        return np.asarray(mesh.visual.vertex_attributes["color"])
    return np.asarray(mesh.visual.to_color().vertex_colors)


def test_a_request_is_the_configuration_recon_mesh_builds_from_the_same_options():
    from recon.cli.recon_mesh import intrinsics_from_args, reconstruction_config

    request = AppRequest(
        photo="p.jpg",
        camera="horizontal field of view (degrees)",
        camera_value=55.0,
        anchor=(10.0, 20.0, 2.5),
        prior_weight=0.02,
        decimate=0.5,
        settings=(("domain", "object"), ("k", "3"), ("bini_max_iter", "40"), ("keep_background", True)),
    )
    argv = ["p.jpg", "m.glb", "--fov", "55", "--anchor", "10", "20", "2.5", "--prior-weight", "0.02"]
    argv += ["--decimate", "0.5", "--domain", "object", "-k", "3", "--bini-max-iter", "40", "--keep-background"]
    args = build_parser().parse_intermixed_args(argv)
    assert request.config() == reconstruction_config(args)
    assert request.intrinsics((640, 480)) == intrinsics_from_args(args, 640, 480)
    assert AppRequest().config() == reconstruction_config(build_parser().parse_intermixed_args(["p.jpg", "m.glb"]))
    for bad, words in (
        (AppRequest(camera="focal length (pixels)"), "give the camera's"),
        (AppRequest(anchor=(1.5, 2.0, 1.0)), "whole number of pixels"),
        (AppRequest(anchor=(1.0, 2.0, 1.0), median_depth=2.0), "'Known depth' is not allowed with"),
        (AppRequest(settings=(("domain", "space"),)), "'Scene domain' is one of indoor, outdoor, object"),
        (AppRequest(settings=(("bini_max_iter", "0"),)), "'BiNI iteration limit': must be >= 1"),
        (AppRequest(settings=(("colour", "red"),)), "unknown setting 'colour'"),
    ):
        with pytest.raises(InputError, match=words):
            bad.config()
            bad.intrinsics((64, 48))


def test_the_page_writes_what_recon_mesh_writes_and_every_download_opens(small_scene, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    seen = []
    result = run_request(scene_request(small_scene), run, stage=seen.append)
    assert seen == ["load", "mask", "scale/shift", "integrate", "mesh", "write", "downloads"]
    # The same command on the command line gives the same bytes: one code path.
    cues = ["--depth", str(small_scene / "depth.npy"), "--normal", str(small_scene / "normal.npy")]
    for suffix in ("glb", "ply"):
        cli_mesh = tmp_path / f"cli.{suffix}"
        argv = [str(small_scene / "photo.png"), str(cli_mesh), *cues, "--normal-convention", "opencv", "--quiet"]
        assert main(argv) == 0
        assert (run / f"mesh.{suffix}").read_bytes() == cli_mesh.read_bytes()
    names = [p.name for p in result.downloads]
    assert names == ["mesh.glb", "mesh.ply", "mesh_obj.zip", "cues_monosdf.zip", "cues_nerfstudio.zip"]
    for path in result.downloads[:2]:
        mesh = load_mesh(path)
        assert len(mesh.faces) > 1000 and len(vertex_colors(mesh)) == len(mesh.vertices)
    with zipfile.ZipFile(run / "mesh_obj.zip") as archive:
        assert sorted(archive.namelist()) == ["mesh.mtl", "mesh.obj", "mesh_texture.png"]
        archive.extractall(tmp_path / "obj")
    obj = trimesh.load(tmp_path / "obj" / "mesh.obj", force="mesh", process=False)
    assert len(obj.faces) == len(trimesh.load(run / "mesh.ply", process=False).faces)
    assert obj.visual.material.image.size == (64, 48)  # textured with the photo
    with zipfile.ZipFile(run / "cues_monosdf.zip") as archive:
        archive.extractall(tmp_path / "monosdf")
    cameras = np.load(tmp_path / "monosdf" / "scan1" / "cameras.npz")
    assert {"world_mat_0", "scale_mat_0"} <= set(cameras.files)
    with zipfile.ZipFile(run / "cues_nerfstudio.zip") as archive:
        transforms = json.loads(archive.read("transforms.json"))
    assert len(transforms["frames"]) == 1 and transforms["frames"][0]["w"] == 64
    photo, depth, normals = (np.asarray(Image.open(p)) for p in result.pictures)
    assert photo.shape == depth.shape == normals.shape == (48, 64, 3)
    np.testing.assert_array_equal(photo, np.asarray(Image.open(small_scene / "photo.png")))
    assert "**Camera** (estimated)" in result.report and "**Mesh**" in result.report
    assert [name for name, _ in result.timings][-2:] == ["write", "downloads"]


def test_the_settings_reach_the_mesh(small_scene, tmp_path):
    def run(name, **settings):
        (tmp_path / name).mkdir()
        return run_request(scene_request(small_scene, **settings), tmp_path / name)

    full, light = (trimesh.load(run(name, decimate=f).mesh, force="mesh") for name, f in (("a", 1), ("b", 0.25)))
    assert 0.2 * len(full.faces) <= len(light.faces) <= 0.35 * len(full.faces)
    given = run("fov", camera="horizontal field of view (degrees)", camera_value=60)
    assert "**Camera** (given)" in given.report and "horizontal field of view 60.0°" in given.report


def test_a_large_mesh_is_shown_on_every_second_pixel_and_downloaded_whole(small_scene, tmp_path, monkeypatch):
    from scipy.spatial import cKDTree

    import recon.app.job as job

    monkeypatch.setattr(job, "VIEW_MAX_FACES", 2000)  # the small scene's mesh has about 6000 faces
    seen = []
    result = run_request(scene_request(small_scene), tmp_path, shown=seen.append)
    assert seen[0].mesh == result.mesh == tmp_path / "view.glb" and seen[0].downloads == ()
    view, whole = load_mesh(result.mesh), load_mesh(tmp_path / "mesh.glb")
    assert result.downloads[0] == tmp_path / "mesh.glb" and "3-D view" in result.report
    assert len(view.faces) <= 2000 < len(whole.faces) and len(view.faces) > 0.2 * len(whole.faces) / 4
    # Its vertices are vertices of the whole mesh (pixels (2i, 2j) of the same depth), in the photo's colours.
    distance, nearest = cKDTree(whole.vertices).query(view.vertices)
    assert distance.max() < 1e-9 * np.abs(whole.vertices).max()
    np.testing.assert_array_equal(vertex_colors(view), vertex_colors(whole)[nearest])


def test_bad_input_is_one_line_naming_the_upload_not_the_server_path(tmp_path):
    broken = tmp_path / "uploads" / "abc123" / "holiday.png"
    broken.parent.mkdir(parents=True)
    broken.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    (tmp_path / "run").mkdir()
    request = AppRequest(photo=str(broken))
    with pytest.raises(InputError) as raised:
        run_request(request, tmp_path / "run")
    message = page_message(raised.value, request, tmp_path / "run")
    assert "holiday.png" in message and str(tmp_path) not in message and "\n" not in message
    assert not list((tmp_path / "run").iterdir())  # nothing written


def test_unexpected_errors_say_so_in_one_line(tmp_path):
    message = page_message(KeyError("boom"), AppRequest(), tmp_path)
    assert message == "the reconstruction failed: unexpected KeyError: 'boom'"


@pytest.mark.slow
def test_the_worker_enforces_the_time_limit_survives_a_crash_and_serves_the_next_request(small_scene, tmp_path):
    worker = Worker(time_limit_s=0.05)
    try:
        (tmp_path / "a").mkdir()
        with pytest.raises(RunFailed, match=r"longer than the 0\.05 s time limit"):
            worker.run(scene_request(small_scene), tmp_path / "a")
        assert worker._process is None  # killed
        worker.time_limit_s = 300
        (tmp_path / "b").mkdir()
        stages = []
        result = worker.run(scene_request(small_scene), tmp_path / "b", stage=stages.append)
        assert result.mesh.is_file() and stages[-1] == "downloads"
        # A child that dies mid-run (out of memory, a crash in a library) is a message, and the next run works.
        (tmp_path / "c").mkdir()
        threading.Timer(0.5, lambda: worker._process.kill()).start()
        with pytest.raises(RunFailed, match="stopped unexpectedly"):
            worker.run(AppRequest(), tmp_path / "c")  # the full-size example: still running after 0.5 s
        (tmp_path / "d").mkdir()
        assert worker.run(scene_request(small_scene), tmp_path / "d").mesh.is_file()
        # Bad input comes back as the page's one line; the worker stays up.
        (tmp_path / "e").mkdir()
        with pytest.raises(RunFailed, match="the depth cue is 48x64 but the image is 64x48"):
            np.save(tmp_path / "transposed.npy", np.zeros((64, 48), np.float32))
            worker.run(scene_request(small_scene, depth=str(tmp_path / "transposed.npy")), tmp_path / "e")
        assert worker._process.is_alive()
    finally:
        worker.stop()


def test_a_refused_setting_is_named_by_its_page_field_and_the_view_opens_at_the_input_camera(small_scene, tmp_path):
    from recon.app.job import PAGE_LABELS

    for setting, option in (("depth_scale", "--depth-scale"), ("median_depth", "--median-depth"), ("k", "-k")):
        refused_setting = {"settings": (("k", -1.0),)} if setting == "k" else {setting: -1.0}
        with pytest.raises(InputError) as refused:
            run_request(scene_request(small_scene, **refused_setting), tmp_path / setting)
        assert PAGE_LABELS[option] in str(refused.value) and option + " " not in str(refused.value)
    run = tmp_path / "run"
    run.mkdir()
    result = run_request(scene_request(small_scene), run)
    mesh = trimesh.load(result.mesh, force="mesh", process=False)
    alpha, beta, radius = result.view
    centre = (mesh.bounds[0] + mesh.bounds[1]) / 2  # what the viewer orbits
    # Gradio's viewer (Babylon.js, right-handed) puts the camera at centre + radius (cos a sin b, cos b, sin a sin b).
    a, b = np.radians([alpha, beta])
    eye = centre + radius * np.array([np.cos(a) * np.sin(b), np.cos(b), np.sin(a) * np.sin(b)])
    assert np.abs(eye).max() < 1e-6 * radius, (eye, centre)  # the input camera (float32 vertices): the glTF origin
    assert centre[2] < 0  # the scene lies in front of the input camera (glTF: along -z)
