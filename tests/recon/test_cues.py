"""Cue export: a synthetic multi-view scene, written in every format and read back by readers written
here from ``../shared/specs/cue-formats.md`` (not from the writers' code)."""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from PIL import Image
from scipy.spatial.transform import Rotation

from recon.core.camera import Intrinsics, backproject
from recon.cues import CueFrame, CueScene, export_cues
from recon.cues.cameras import cameras_from_colmap, cameras_from_transforms
from recon.cues.cli import main as recon_cues
from recon.testing.synthetic import Plane, Sphere, render
from tests.conftest import tiny_predictor_options

WIDTH, HEIGHT = 64, 48
K = Intrinsics(fx=70.0, fy=72.0, cx=30.3, cy=25.1, width=WIDTH, height=HEIGHT)  # off-centre, fx != fy


def look_at(centre, target):
    """OpenCV camera-to-world looking from ``centre`` at ``target`` (world y is down)."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], axis=1)
    c2w[:3, 3] = centre
    return c2w


def surfaces_in_camera(c2w):
    """The world scene (sphere on a floor before a wall) expressed in one camera's frame."""
    R, C = c2w[:3, :3], c2w[:3, 3]
    w2c_R = R.T

    def plane(normal, offset):
        n = np.asarray(normal, float)
        return Plane(tuple(w2c_R @ n), offset - n @ C)

    sphere_centre = w2c_R @ (np.array([0.0, 0.3, 4.0]) - C)
    return (Sphere(tuple(sphere_centre), 0.7), plane((0, 1, 0), 1.0), plane((0, 0, 1), 7.0))


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    frames, truth = [], {}
    for name, x in (("view_b", 0.0), ("view_a", -0.6), ("view_c", 0.5)):  # deliberately unsorted
        c2w = look_at(np.array([x, -0.2, 0.0]), [0.0, 0.3, 4.0])
        depth, normals_cam, hit = render(K, surfaces_in_camera(c2w))
        image = (rng.random((HEIGHT, WIDTH, 3)) * 255).astype(np.uint8)
        points = backproject(np.where(hit, depth, 0.0), K) @ c2w[:3, :3].T + c2w[:3, 3]
        frames.append(CueFrame(name, image, depth.astype(np.float32), normals_cam.astype(np.float32), K, c2w))
        truth[name] = dict(
            c2w=c2w,
            depth=depth,
            normals_cam=normals_cam,
            normals_world=normals_cam @ c2w[:3, :3].T,
            points=points,
            image=image,
            hit=hit,
        )
    return CueScene.create(frames, "metric"), truth


# --------------------------------------------------------------------------- readers from the spec


def read_monosdf(folder):
    """SceneDatasetDN's view of a scan folder: K, normalised c2w, scale_mat, cues (spec §2)."""
    rgb = sorted(folder.glob("*_rgb.png"))
    depth = sorted(folder.glob("*_depth.npy"))
    normal = sorted(folder.glob("*_normal.npy"))
    assert [p.name[:6] for p in rgb] == [p.name[:6] for p in depth] == [p.name[:6] for p in normal]
    cameras = np.load(folder / "cameras.npz")
    assert sorted(cameras.files) == sorted(
        [f"world_mat_{i}" for i in range(len(rgb))] + [f"scale_mat_{i}" for i in range(len(rgb))]
    )
    frames = []
    for i in range(len(rgb)):
        P = (cameras[f"world_mat_{i}"] @ cameras[f"scale_mat_{i}"])[:3]
        Kr, R = scipy.linalg.rq(P[:, :3])
        signs = np.diag(np.sign(np.diag(Kr)))
        Kr, R = Kr @ signs, signs @ R
        Kr /= Kr[2, 2]
        centre = -np.linalg.solve(P[:, :3], P[:, 3])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R.T, centre
        image = np.asarray(Image.open(rgb[i]))
        frames.append(
            dict(
                K=Kr,
                pose=pose,
                scale_mat=cameras[f"scale_mat_{i}"],
                image=image,
                depth=np.load(depth[i]),
                normal=np.load(normal[i]),
            )
        )
    return frames


def points_from_integer_pixels(K3, depth, c2w):
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K3).T
    return (rays * depth[..., None]) @ c2w[:3, :3].T + c2w[:3, 3]


# --------------------------------------------------------------------------- MonoSDF


def test_monosdf_round_trip(scene, tmp_path):
    cue_scene, truth = scene
    _written, next_step = export_cues(cue_scene, tmp_path / "mydata", "monosdf", size=(48, 48))  # crop only: exact
    assert "exp_runner.py" in next_step and "--scan_id 1" in next_step
    folder = tmp_path / "mydata" / "scan1"
    frames = read_monosdf(folder)
    assert len(frames) == 3
    expected_K = K.crop(8, 0, 48, 48).matrix
    for frame, name in zip(frames, ["view_a", "view_b", "view_c"]):  # sorted order
        t = truth[name]
        np.testing.assert_allclose(frame["K"], expected_K, atol=1e-9)
        assert frame["image"].shape == (48, 48, 3) and frame["image"].dtype == np.uint8
        np.testing.assert_array_equal(frame["image"], t["image"][:, 8:56])
        assert frame["depth"].shape == (48, 48) and frame["normal"].shape == (3, 48, 48)
        assert np.isfinite(frame["depth"]).all() and frame["depth"].std() > 0
        assert frame["normal"].min() >= 0 and frame["normal"].max() <= 1
        lengths = np.linalg.norm(frame["normal"] * 2 - 1, axis=0)[t["hit"][:, 8:56]]
        np.testing.assert_allclose(lengths, 1.0, atol=1e-5)
        # Back-project through the decomposed camera, then scale_mat: the true world points.
        normalised = points_from_integer_pixels(frame["K"], frame["depth"], frame["pose"])
        world = normalised @ frame["scale_mat"][:3, :3].T + frame["scale_mat"][:3, 3]
        hit = t["hit"][:, 8:56]
        np.testing.assert_allclose(world[hit], t["points"][:, 8:56][hit], atol=1e-3)
        decoded = frame["normal"].transpose(1, 2, 0) * 2 - 1
        np.testing.assert_allclose(decoded[hit], t["normals_cam"][:, 8:56][hit], atol=1e-5)
        np.testing.assert_allclose(decoded[hit] @ frame["pose"][:3, :3].T, t["normals_world"][:, 8:56][hit], atol=1e-5)
        # Camera centres lie inside the bounding sphere of radius 1.
        assert np.linalg.norm(frame["pose"][:3, 3]) < 1.0
    conf = (folder / "monosdf_dataset.conf").read_text()
    assert "center_crop_type = no_crop" in conf and "img_res = [48, 48]" in conf


def test_monosdf_default_size_resizes_and_adjusts_intrinsics(scene, tmp_path):
    cue_scene, _ = scene
    export_cues(cue_scene, tmp_path / "d", "monosdf")
    frame = read_monosdf(tmp_path / "d" / "scan1")[0]
    assert frame["image"].shape == (384, 384, 3)
    expected = K.crop(8, 0, 48, 48).resize(384, 384)
    np.testing.assert_allclose(frame["K"], expected.matrix, atol=1e-6)


# --------------------------------------------------------------------------- SDFStudio


def test_sdfstudio_round_trip(scene, tmp_path):
    cue_scene, truth = scene
    export_cues(cue_scene, tmp_path / "s", "sdfstudio")
    meta = json.loads((tmp_path / "s" / "meta_data.json").read_text())
    for key in ("camera_model", "height", "width", "has_mono_prior", "worldtogt", "scene_box", "frames"):
        assert key in meta
    assert (meta["height"], meta["width"]) == (HEIGHT, WIDTH) and meta["has_mono_prior"] is True
    to_world = np.array(meta["worldtogt"])
    aabb = np.array(meta["scene_box"]["aabb"])
    for entry, name in zip(meta["frames"], ["view_a", "view_b", "view_c"]):
        t = truth[name]
        c2w = np.array(entry["camtoworld"])
        assert np.isclose(np.linalg.det(c2w[:3, :3]), 1) and np.allclose(c2w[3], [0, 0, 0, 1])
        assert np.all(c2w[:3, 3] > aabb[0]) and np.all(c2w[:3, 3] < aabb[1])
        intr = np.array(entry["intrinsics"])
        # SDFStudio casts rays through (u + 0.5, v + 0.5).
        v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
        rays = np.stack(
            [(u + 0.5 - intr[0, 2]) / intr[0, 0], (v + 0.5 - intr[1, 2]) / intr[1, 1], np.ones(u.shape)], -1
        )
        depth = np.load(tmp_path / "s" / entry["mono_depth_path"])
        normal = np.load(tmp_path / "s" / entry["mono_normal_path"])
        assert depth.shape == (HEIGHT, WIDTH) and normal.shape == (3, HEIGHT, WIDTH)
        normalised = (rays * depth[..., None]) @ c2w[:3, :3].T + c2w[:3, 3]
        world = normalised @ to_world[:3, :3].T + to_world[:3, 3]
        np.testing.assert_allclose(world[t["hit"]], t["points"][t["hit"]], atol=1e-3)
        # The parser decodes, normalises and rotates by the OpenCV camtoworld: world normals.
        n = normal.transpose(1, 2, 0) * 2 - 1
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        np.testing.assert_allclose((n @ c2w[:3, :3].T)[t["hit"]], t["normals_world"][t["hit"]], atol=1e-5)
        assert np.asarray(Image.open(tmp_path / "s" / entry["rgb_path"])).shape == (HEIGHT, WIDTH, 3)


# --------------------------------------------------------------------------- nerfstudio and dn-splatter


def exported_stem(folder, source):
    """The stem the export gave the frame that came from ``source`` (its frames.json mapping)."""
    frames = json.loads((folder / "frames.json").read_text())["frames"]
    return next(f["frame"] for f in frames if f["source"] == source)


def read_nerfstudio_points(folder, frame, depth_unit_scale_factor):
    meta = json.loads((folder / "transforms.json").read_text())
    stem = exported_stem(folder, frame)
    entry = next(e for e in meta["frames"] if e["file_path"] == f"images/{stem}.png")
    c2w = np.array(entry["transform_matrix"])  # OpenGL: the camera looks along -z
    raw = np.asarray(Image.open(folder / entry["depth_file_path"]))
    assert raw.dtype == np.uint16
    depth = raw * depth_unit_scale_factor
    v, u = np.mgrid[0 : entry["h"], 0 : entry["w"]]
    x = (u + 0.5 - entry["cx"]) / entry["fl_x"]
    y = -(v + 0.5 - entry["cy"]) / entry["fl_y"]
    points = np.stack([x, y, -np.ones_like(x)], -1) * depth[..., None]
    return points @ c2w[:3, :3].T + c2w[:3, 3], raw > 0, c2w


def test_nerfstudio_round_trip(scene, tmp_path):
    cue_scene, truth = scene
    _written, next_step = export_cues(cue_scene, tmp_path / "n", "nerfstudio")
    assert "--depth-unit-scale-factor 0.001" in next_step
    meta = json.loads((tmp_path / "n" / "transforms.json").read_text())
    assert [e["file_path"] for e in meta["frames"]] == [f"images/frame_00000{i}.png" for i in range(3)]
    assert [exported_stem(tmp_path / "n", name) for name in ("view_a", "view_b", "view_c")] == [
        f"frame_00000{i}" for i in range(3)
    ]
    assert all(set(e) == set(meta["frames"][0]) for e in meta["frames"])
    for name in ("view_a", "view_b", "view_c"):
        t = truth[name]
        world, valid, c2w = read_nerfstudio_points(tmp_path / "n", name, 1e-3)
        np.testing.assert_array_equal(valid, t["hit"])
        np.testing.assert_allclose(world[valid], t["points"][valid], atol=1e-3)  # mm quantisation: 0.5 mm
        R = c2w[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        # -column 2 points toward the scene centre.
        assert (-R[:, 2]) @ (np.array([0.0, 0.3, 4.0]) - c2w[:3, 3]) > 0


def test_dnsplatter_normals(scene, tmp_path):
    cue_scene, truth = scene
    _written, next_step = export_cues(cue_scene, tmp_path / "d", "dn-splatter")
    assert "--normal-format omnidata" in next_step
    stems = sorted(p.stem for p in (tmp_path / "d" / "normals_from_pretrain").glob("*.png"))
    assert stems == sorted(p.stem for p in (tmp_path / "d" / "images").glob("*.png"))
    for name in ("view_a", "view_b", "view_c"):
        stem = exported_stem(tmp_path / "d", name)
        png = np.asarray(Image.open(tmp_path / "d" / "normals_from_pretrain" / f"{stem}.png"))
        assert png.shape == (HEIGHT, WIDTH, 3) and png.dtype == np.uint8
        # dn-splatter's omnidata path: decode, then diag(1, -1, -1) into the OpenGL camera frame.
        loaded_gl = (png / 255.0 * 2 - 1) * np.array([1.0, -1.0, -1.0])
        expected_gl = truth[name]["normals_cam"] * np.array([1.0, -1.0, -1.0])
        hit = truth[name]["hit"]
        assert np.abs(loaded_gl[hit] - expected_gl[hit]).max() < 0.008
    export_cues(cue_scene, tmp_path / "g", "dn-splatter", normal_encoding="opengl")
    png = np.asarray(
        Image.open(tmp_path / "g" / "normals_from_pretrain" / f"{exported_stem(tmp_path / 'g', 'view_a')}.png")
    )
    hit = truth["view_a"]["hit"]
    expected_gl = truth["view_a"]["normals_cam"] * np.array([1.0, -1.0, -1.0])
    assert np.abs((png / 255.0 * 2 - 1)[hit] - expected_gl[hit]).max() < 0.008


def test_affine_depth_goes_to_npy_with_unit_factor_one(scene, tmp_path):
    cue_scene, _ = scene
    affine = CueScene.create(list(cue_scene.frames), "affine")
    _written, next_step = export_cues(affine, tmp_path / "a", "nerfstudio")
    assert "--depth-unit-scale-factor 1" in next_step and "SPARSENERF_RANKING" in next_step
    assert (tmp_path / "a" / "depths" / f"{exported_stem(tmp_path / 'a', 'view_a')}.npy").is_file()


# --------------------------------------------------------------------------- camera sources and the CLI


def write_colmap_text(folder, scene, truth, points_per_image=200):
    folder.mkdir(parents=True)
    Kh = K.to_half_pixel()
    (folder / "cameras.txt").write_text(f"# cameras\n1 PINHOLE {WIDTH} {HEIGHT} {Kh.fx} {Kh.fy} {Kh.cx} {Kh.cy}\n")
    lines, points, next_id = ["# images"], [], 1
    rng = np.random.default_rng(1)
    for i, frame in enumerate(scene.frames, start=1):
        w2c = np.linalg.inv(truth[frame.name]["c2w"])
        x, y, z, w = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        t = w2c[:3, 3]
        lines.append(f"{i} {w} {x} {y} {z} {t[0]} {t[1]} {t[2]} 1 {frame.name}.png")
        hit_points = truth[frame.name]["points"][truth[frame.name]["hit"]]
        chosen = hit_points[rng.choice(len(hit_points), points_per_image, replace=False)]
        observations = []
        for p in chosen:
            points.append(f"{next_id} {p[0]} {p[1]} {p[2]} 128 128 128 0.1")
            observations.append(f"0 0 {next_id}")
            next_id += 1
        lines.append(" ".join(observations))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("# points\n" + "\n".join(points) + "\n")


def test_colmap_and_transforms_camera_sources(scene, tmp_path):
    cue_scene, truth = scene
    write_colmap_text(tmp_path / "sparse", cue_scene, truth)
    source = cameras_from_colmap(tmp_path / "sparse")
    assert sorted(source.views) == ["view_a.png", "view_b.png", "view_c.png"] and len(source.points) == 600
    assert source.point_colors.shape == (600, 3) and (source.point_colors == 128).all()
    for name, view in source.views.items():
        assert view.intrinsics == K
        np.testing.assert_allclose(view.c2w, truth[name[:-4]]["c2w"], atol=1e-9)
    export_cues(cue_scene, tmp_path / "n", "nerfstudio")
    from_json = cameras_from_transforms(tmp_path / "n" / "transforms.json", tmp_path / "n" / "images")
    assert sorted(from_json.views) == [f"frame_00000{i}.png" for i in range(3)]
    for name in ("view_a", "view_b", "view_c"):
        view = from_json.views[exported_stem(tmp_path / "n", name) + ".png"]
        assert view.intrinsics == K
        np.testing.assert_allclose(view.c2w, truth[name]["c2w"], atol=1e-9)


def save_images_and_cues(scene, truth, folder, affine=False):
    (folder / "images").mkdir(parents=True)
    (folder / "depth").mkdir()
    (folder / "normal").mkdir()
    for frame in scene.frames:
        Image.fromarray(frame.image).save(folder / "images" / f"{frame.name}.png")
        depth = np.where(truth[frame.name]["hit"], frame.depth, 7.5)
        np.save(folder / "depth" / f"{frame.name}.npy", (0.2 * depth + 0.7 if affine else depth).astype(np.float32))
        np.save(folder / "normal" / f"{frame.name}.npy", frame.normals)


def test_cli_with_colmap_aligns_affine_depth_to_scene_units(scene, tmp_path, capsys):
    cue_scene, truth = scene
    write_colmap_text(tmp_path / "sparse", cue_scene, truth)
    save_images_and_cues(cue_scene, truth, tmp_path, affine=True)
    code = recon_cues(
        [
            str(tmp_path / "images"),
            str(tmp_path / "out"),
            "--format",
            "sdfstudio",
            "--colmap",
            str(tmp_path / "sparse"),
            "--depth-dir",
            str(tmp_path / "depth"),
            "--normal-dir",
            str(tmp_path / "normal"),
            "--quiet",
        ]
    )
    assert code == 0
    meta = json.loads((tmp_path / "out" / "meta_data.json").read_text())
    to_world = np.array(meta["worldtogt"])
    for entry, name in zip(meta["frames"], ["view_a", "view_b", "view_c"]):
        depth_normalised = np.load(tmp_path / "out" / entry["mono_depth_path"])
        depth_world = depth_normalised * to_world[0, 0]  # aligned to COLMAP, written in normalised units
        hit = truth[name]["hit"]
        np.testing.assert_allclose(depth_world[hit], truth[name]["depth"][hit], rtol=1e-4)


def test_cli_errors_name_the_frame(scene, tmp_path, capsys):
    cue_scene, truth = scene
    save_images_and_cues(cue_scene, truth, tmp_path)
    np.save(tmp_path / "depth" / "view_b.npy", np.zeros((10, 10), np.float32))
    args = [
        str(tmp_path / "images"),
        str(tmp_path / "out"),
        "--format",
        "monosdf",
        "--depth-dir",
        str(tmp_path / "depth"),
        "--normal-dir",
        str(tmp_path / "normal"),
        "--depth-kind",
        "metric",
        "--quiet",
    ]
    assert recon_cues(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "frame view_b.png: the depth cue is 10x10" in err[0] and err[0].endswith("view_b.npy")
    (tmp_path / "depth" / "view_b.npy").unlink()
    assert recon_cues(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such depth cue file" in err[0] and err[0].endswith("view_b.npy")


def test_end_to_end_tiny_checkpoint_to_monosdf(scene, tmp_path):
    from geowizard.testing import save_tiny_checkpoint

    cue_scene, truth = scene
    write_colmap_text(tmp_path / "sparse", cue_scene, truth)
    (tmp_path / "images").mkdir()
    for frame in cue_scene.frames:
        Image.fromarray(frame.image).save(tmp_path / "images" / f"{frame.name}.png")
    checkpoint = save_tiny_checkpoint(tmp_path / "tiny")
    args = [
        str(tmp_path / "images"),
        str(tmp_path / "out"),
        "--format",
        "monosdf",
        "--colmap",
        str(tmp_path / "sparse"),
        *tiny_predictor_options(checkpoint),
        "--size",
        "48",
        "48",
        "--no-align",  # random weights predict no real depth: their fit to the points is refused as implausible
        "--quiet",
    ]
    assert recon_cues(args) == 0
    frames = read_monosdf(tmp_path / "out" / "scan1")
    assert len(frames) == 3 and frames[0]["normal"].shape == (3, 48, 48)
    np.testing.assert_allclose(frames[0]["K"], K.crop(8, 0, 48, 48).matrix, atol=1e-9)
    cached = sorted(p.name for p in (tmp_path / "out" / ".cue_cache").iterdir())
    assert len(cached) == 3 and all(name.endswith(".npz") for name in cached)
    # Resuming: with every prediction cached for these settings, the model is not loaded again ...
    from geowizard.config import PredictorConfig

    real_load = PredictorConfig.load_pipeline
    PredictorConfig.load_pipeline = lambda self: pytest.fail("loaded the model although every frame was cached")
    try:
        assert recon_cues(args) == 0
    finally:
        PredictorConfig.load_pipeline = real_load
    # ... and other settings predict again instead of reusing them.
    assert recon_cues(args + ["--seed", "7"]) == 0
    assert len(list((tmp_path / "out" / ".cue_cache").iterdir())) == 6


def write_colmap_binary(folder, scene, truth):
    """The same model as write_colmap_text, in COLMAP's binary layout (little-endian)."""
    import struct

    folder.mkdir(parents=True)
    Kh = K.to_half_pixel()
    with open(folder / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", 1))
        f.write(struct.pack("<iiQQ", 1, 1, WIDTH, HEIGHT))  # camera 1, model 1 = PINHOLE
        f.write(struct.pack("<4d", Kh.fx, Kh.fy, Kh.cx, Kh.cy))
    points = {}
    with open(folder / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", len(scene.frames)))
        for i, frame in enumerate(scene.frames, start=1):
            w2c = np.linalg.inv(truth[frame.name]["c2w"])
            x, y, z, w = Rotation.from_matrix(w2c[:3, :3]).as_quat()
            f.write(struct.pack("<i7di", i, w, x, y, z, *w2c[:3, 3], 1))
            f.write(f"{frame.name}.png".encode() + b"\0")
            hit_points = truth[frame.name]["points"][truth[frame.name]["hit"]][::37]
            f.write(struct.pack("<Q", len(hit_points)))
            for p in hit_points:
                point_id = len(points) + 1
                points[point_id] = p
                f.write(struct.pack("<ddq", 0.0, 0.0, point_id))
    with open(folder / "points3D.bin", "wb") as f:
        f.write(struct.pack("<Q", len(points)))
        for point_id, p in points.items():
            f.write(struct.pack("<QdddBBBd", point_id, *p, 128, 128, 128, 0.5))
            f.write(struct.pack("<Q", 1))
            f.write(struct.pack("<ii", 1, 0))


def test_colmap_binary_model_reads_like_the_text_one(scene, tmp_path):
    cue_scene, truth = scene
    write_colmap_binary(tmp_path / "bin", cue_scene, truth)
    source = cameras_from_colmap(tmp_path / "bin")
    assert sorted(source.views) == ["view_a.png", "view_b.png", "view_c.png"] and len(source.points) > 30
    for name, view in source.views.items():
        assert view.intrinsics == K
        np.testing.assert_allclose(view.c2w, truth[name[:-4]]["c2w"], atol=1e-9)
        assert len(view.points) > 10


def test_distorted_colmap_cameras_are_refused(tmp_path):
    from recon.io.colmap import read_colmap_model

    (tmp_path / "cameras.txt").write_text("1 OPENCV 64 48 70 72 32 24 0.1 0 0 0\n")
    (tmp_path / "images.txt").write_text("")
    with pytest.raises(ValueError, match="undistort"):
        read_colmap_model(tmp_path)


# --------------------------------------------------------------------------- frame orders of the consumers


def natural_sorted(names):
    from natsort import natsorted

    return natsorted(names)


@pytest.fixture(scope="module")
def renamed_scene(scene):
    """The test scene with names whose alphabetical and natural orders differ, and COLMAP-like points."""
    from dataclasses import replace

    cue_scene, truth = scene
    names = {"view_a": "view_2", "view_b": "view_10", "view_c": "view_1b"}
    frames = [replace(f, name=names[f.name]) for f in cue_scene.frames]
    points = np.concatenate([truth[name]["points"][truth[name]["hit"]][::7] for name in names])
    colors = (np.arange(len(points))[:, None] % 256 * np.ones(3)).astype(np.uint8)
    renamed_truth = {names[name]: t for name, t in truth.items()}
    return CueScene.create(frames, "metric", points, colors), renamed_truth


def consumer_orders(files):
    """The orders a consumer may list files in: alphabetical (glob + sorted) and natural (natsort)."""
    names = [p.name for p in files]
    return {"alphabetical": sorted(names), "natural": natural_sorted(names)}


@pytest.mark.parametrize("fmt", ["monosdf", "sdfstudio", "nerfstudio", "dn-splatter"])
def test_every_frame_keeps_its_own_cues_whatever_order_the_consumer_sorts_in(renamed_scene, tmp_path, fmt):
    cue_scene, truth = renamed_scene
    options = {"size": None} if fmt in ("monosdf", "sdfstudio") else {}
    export_cues(cue_scene, tmp_path / "out", fmt, **options)
    root = tmp_path / "out" / "scan1" if fmt == "monosdf" else tmp_path / "out"
    mapping = {f["frame"]: f["source"] for f in json.loads((root / "frames.json").read_text())["frames"]}
    assert sorted(mapping.values()) == ["view_10", "view_1b", "view_2"]
    if fmt in ("monosdf", "sdfstudio"):
        groups = {tail: sorted(root.glob(f"*{tail}")) for tail in ("_rgb.png", "_depth.npy", "_normal.npy")}
    else:
        groups = {"image": sorted((root / "images").iterdir()), "depth": sorted((root / "depths").iterdir())}
        if fmt == "dn-splatter":
            groups["normal"] = sorted((root / "normals_from_pretrain").iterdir())
    for order in ("alphabetical", "natural"):
        listed = {kind: consumer_orders(files)[order] for kind, files in groups.items()}
        stems = [
            [name.split("_rgb")[0].split("_depth")[0].split("_normal")[0].split(".")[0] for name in names]
            for names in listed.values()
        ]
        assert all(s == stems[0] for s in stems), (order, listed)  # paired by position = paired by name
        for position, stem in enumerate(stems[0]):
            source = truth[mapping[stem]]
            image_file = next(iter(listed.values()))[position]
            folder = root if fmt in ("monosdf", "sdfstudio") else root / "images"
            np.testing.assert_array_equal(np.asarray(Image.open(folder / image_file)), source["image"])
            if fmt == "dn-splatter":
                normal = (
                    np.asarray(Image.open(root / "normals_from_pretrain" / listed["normal"][position])) / 255 * 2 - 1
                )
                hit = source["hit"]
                assert np.abs(normal[hit] - source["normals_cam"][hit]).max() < 0.008
            if fmt in ("nerfstudio", "dn-splatter"):
                depth = np.asarray(Image.open(root / "depths" / listed["depth"][position])) * 1e-3
                hit = source["hit"]
                np.testing.assert_allclose(depth[hit], source["depth"][hit], atol=6e-4)


def test_dnsplatter_export_of_view_2_view_10_view_1b_pairs_each_frame_with_its_own_normals(renamed_scene, tmp_path):
    cue_scene, _truth = renamed_scene
    export_cues(cue_scene, tmp_path / "d", "dn-splatter")
    images = sorted(p.name for p in (tmp_path / "d" / "images").iterdir())  # nerfstudio's order
    normals = natural_sorted(p.name for p in (tmp_path / "d" / "normals_from_pretrain").iterdir())  # dn-splatter's
    assert [Path(n).stem for n in images] == [Path(n).stem for n in normals]
    mapping = {f["frame"]: f["source"] for f in json.loads((tmp_path / "d" / "frames.json").read_text())["frames"]}
    assert [mapping[Path(n).stem] for n in images] == ["view_1b", "view_2", "view_10"]  # natural order of the sources


def test_nerfstudio_points_lie_on_the_surfaces_and_are_loaded_by_splatting(renamed_scene, tmp_path):
    import trimesh

    cue_scene, _truth = renamed_scene
    _written, next_step = export_cues(cue_scene, tmp_path / "n", "nerfstudio")
    meta = json.loads((tmp_path / "n" / "transforms.json").read_text())
    assert meta["ply_file_path"] == "sparse_pc.ply" and "sparse_pc.ply" in next_step
    cloud = trimesh.load(tmp_path / "n" / meta["ply_file_path"], process=False)
    np.testing.assert_allclose(cloud.vertices, cue_scene.points, atol=1e-6)
    np.testing.assert_array_equal(cloud.visual.vertex_colors[:, :3], cue_scene.point_colors)
    # Project every point into every frame through the written cameras: it lies on the depth map of at least
    # the view it was sampled from (nerfstudio: OpenGL poses, pixel centres at +0.5).
    gaps = np.full(len(cloud.vertices), np.inf)
    for entry in meta["frames"]:
        c2w = np.array(entry["transform_matrix"])
        camera = (cloud.vertices - c2w[:3, 3]) @ c2w[:3, :3]  # world -> OpenGL camera
        z = -camera[:, 2]
        u = entry["fl_x"] * camera[:, 0] / z + entry["cx"] - 0.5
        v = -entry["fl_y"] * camera[:, 1] / z + entry["cy"] - 0.5
        depth = np.asarray(Image.open(tmp_path / "n" / entry["depth_file_path"])) * 1e-3
        inside = (z > 0) & (u > -0.5) & (u < entry["w"] - 0.5) & (v > -0.5) & (v < entry["h"] - 0.5)
        rows, cols = np.rint(v[inside]).astype(int), np.rint(u[inside]).astype(int)
        found = depth[rows, cols]
        gap = np.where(found > 0, np.abs(found - z[inside]), np.inf)
        gaps[inside] = np.minimum(gaps[inside], gap)
    assert np.median(gaps) < 2e-3 and np.mean(gaps < 0.02) > 0.98  # a pixel's footprint at 4 m is about 6 cm
    _dn_written, dn_next = export_cues(cue_scene, tmp_path / "d", "dn-splatter")
    assert "--load-3D-points False" not in dn_next


# --------------------------------------------------------------------------- frames kept on disk


@pytest.mark.parametrize("fmt", ["monosdf", "sdfstudio", "nerfstudio", "dn-splatter"])
def test_a_scene_kept_on_disk_writes_the_same_bytes_and_holds_one_frame_at_a_time(renamed_scene, tmp_path, fmt):
    import hashlib
    import weakref
    from dataclasses import replace

    from recon.cues.frames import FrameStore, FrameView

    in_memory, _ = renamed_scene
    frames = [f if i % 2 else replace(f, mask=f.depth < np.median(f.depth)) for i, f in enumerate(in_memory.frames)]
    by_name = {f.name: f for f in frames}
    loaded, alive = [], []

    def load(view):  # a fresh copy per load, as a reader from disk gives; records how many are still referenced
        loaded.append(view.name)
        alive[:] = [ref for ref in alive if ref() is not None]
        frame = by_name[view.name]
        copy = replace(frame, image=frame.image.copy(), depth=frame.depth.copy(), normals=frame.normals.copy())
        alive.append(weakref.ref(copy.depth))
        return copy

    store = FrameStore([FrameView.of(f) for f in reversed(frames)], load)  # any order: the scene sorts
    on_disk = CueScene.create(store, "metric", in_memory.points, in_memory.point_colors)
    reference = CueScene.create(frames, "metric", in_memory.points, in_memory.point_colors)
    assert [v.name for v in on_disk.views] == [f.name for f in reference.frames] and not loaded

    def export(scene, where):
        out = tmp_path / where / "out"
        export_cues(scene, out, fmt, **({"size": (40, 32)} if fmt == "monosdf" else {}))
        files = [p for p in out.rglob("*") if p.is_file()]
        return {p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}

    assert export(on_disk, "disk") == export(reference, "memory")
    assert set(loaded) == set(by_name) and len(alive) <= 2  # loaded pass by pass, never all held at once


def test_the_one_string_natural_key_orders_as_the_tuple_key():
    import random
    import re

    from recon.cues.frames import natural_key

    def tuple_key(name):  # the plain definition: digit runs by value before text, text case-blind
        parts = re.split(r"(\d+)", name)
        return [(0, int(p), "") if p.isdecimal() else (1, 0, p.lower()) for p in parts if p]

    rng = random.Random(0)
    names = ["".join(rng.choice("ab_B1029.x/-") for _ in range(rng.randint(0, 9))) for _ in range(5000)]
    names += ["view_10", "view_010", "view_2", "View_10b", "view_", "٣x"]  # leading zeros, Arabic-Indic digits
    assert sorted(names, key=natural_key) == sorted(names, key=tuple_key)


def test_first_repeat_names_the_earliest_second_occurrence():
    from recon.cues.frames import first_repeat

    assert first_repeat(zip("abcbad", range(6))) == (1, 3)  # "b" repeats at 3, before "a" at 4
    assert first_repeat(zip("abcd", range(4))) is None


def test_the_image_folder_orders_by_path_parts_and_finds_each_name(tmp_path):
    from recon.cues.cli import ImageFolder

    names = ["a-b.png", "a/b.png", "b.png", "a/a/c.png", "A.png", "a.png", "\udcff.png"]
    folder = ImageFolder(tmp_path, names)
    expected = sorted(names, key=lambda name: name.split("/"))  # the order pathlib sorts relative paths in
    assert list(folder) == expected and names[0] == "a-b.png"  # the caller's list is left as it was
    for name in names:
        assert folder[name] == tmp_path / name
    for missing in ("a", "a/b", "c.png", "a/b.png/x"):
        assert missing not in folder


def test_the_streamed_npz_is_read_as_np_savez_files_are(tmp_path):
    from recon.cues._io import npz_writer

    arrays = {f"world_mat_{i}": np.random.default_rng(i).normal(size=(4, 4)) for i in range(3)}
    with npz_writer(tmp_path / "cameras.npz") as add:
        for name, array in arrays.items():
            add(name, array)
    with np.load(tmp_path / "cameras.npz") as loaded:  # read as MonoSDF reads np.savez's files
        assert sorted(loaded.files) == sorted(arrays)
        for name, array in arrays.items():
            np.testing.assert_array_equal(loaded[name], array)


def test_a_scene_orders_its_frames_naturally_and_refuses_a_name_twice(scene):
    from dataclasses import replace

    cue_scene, _ = scene
    names = ["View_10", "view_2", "view_1b"]
    frames = [replace(f, name=name) for f, name in zip(cue_scene.frames, names)]
    assert [f.name for f in CueScene.create(frames, "metric").frames] == ["view_1b", "view_2", "View_10"]
    twice = [replace(frames[0], name="view_2"), *frames[1:]]
    with pytest.raises(ValueError, match="frame names must be unique \\('view_2' appears twice\\)"):
        CueScene.create(twice, "metric")
