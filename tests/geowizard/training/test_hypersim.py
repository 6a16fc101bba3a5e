"""The Hypersim adapter on a fixture in the official release layout, written from exact synthetic scenes."""

import csv
import re

import h5py
import numpy as np
import pytest
from PIL import Image

from geowizard.training.data.hypersim import HypersimDataset, hypersim_intrinsics
from recon.core.camera import pixel_rays
from recon.core.conventions import convert_normals
from recon.errors import InputError
from recon.testing.example import example_scene

CAMERA = [f"M_cam_from_uv_{i}{j}" for i in range(3) for j in range(3)]


def camera_row(scene: str, K, *, shift: float = 0.0) -> dict:
    """A metadata_camera_parameters.csv row whose M_cam_from_uv is K's (a tilt-shift term when ``shift``)."""
    matrix = np.diag([K.width / (2 * K.fx), K.height / (2 * K.fy), -1.0])
    matrix[0, 2] = shift
    row = {"scene_name": scene, "settings_output_img_height": K.height, "settings_output_img_width": K.width}
    return {**row, "settings_units_info_meters_scale": 0.0254, **dict(zip(CAMERA, matrix.ravel()))}


def write_hypersim(root, frames=(("ai_001_001", "floor"), ("ai_001_001", "room"), ("ai_002_001", "room"))):
    """Frames 0000, 0001, ... of camera 00 per scene; ai_002_001 has a tilt-shift camera. Returns the scenes."""
    scenes, rows, counters = {}, {}, {}
    for scene_name, shape in frames:
        rendered = example_scene(64, 48, scene=shape)
        index = f"{counters.setdefault(scene_name, 0):04d}"
        counters[scene_name] += 1
        images = root / scene_name / "images"
        (images / "scene_cam_00_final_preview").mkdir(parents=True, exist_ok=True)
        (images / "scene_cam_00_geometry_hdf5").mkdir(parents=True, exist_ok=True)
        Image.fromarray(rendered.image).save(images / "scene_cam_00_final_preview" / f"frame.{index}.tonemap.jpg")
        distance = rendered.depth_true * np.linalg.norm(pixel_rays(rendered.intrinsics), axis=2)  # a ray length
        normal_gl = convert_normals(rendered.normals_cv, "opencv", "opengl").astype(np.float16)
        normal_gl[:, :8] *= -1  # back faces: Hypersim's normals of these pixels point away from the camera
        geometry = images / "scene_cam_00_geometry_hdf5"
        with h5py.File(geometry / f"frame.{index}.depth_meters.hdf5", "w") as f:
            f["dataset"] = distance.astype(np.float16)
        with h5py.File(geometry / f"frame.{index}.normal_cam.hdf5", "w") as f:
            f["dataset"] = normal_gl
        scenes[(scene_name, "cam_00", index)] = rendered
        rows[scene_name] = camera_row(scene_name, rendered.intrinsics, shift=0.1 if scene_name == "ai_002_001" else 0)
    with open(root / "metadata_camera_parameters.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(next(iter(rows.values()))))
        writer.writeheader()
        writer.writerows(rows.values())
    return scenes


def test_samples_have_planar_depth_opencv_normals_facing_the_camera_and_the_scene_camera(tmp_path):
    scenes = write_hypersim(tmp_path)
    dataset = HypersimDataset(tmp_path, tmp_path / "metadata_camera_parameters.csv")
    assert dataset.skipped_scenes == ["ai_002_001"] and len(dataset) == 2  # the tilt-shift scene is left out
    for index, frame in enumerate(dataset.frames):
        sample, truth = dataset[index], scenes[frame]
        assert sample.domain == "indoor" and sample.intrinsics == truth.intrinsics
        assert sample.valid.all()
        np.testing.assert_allclose(sample.depth, truth.depth_true, rtol=2e-3)  # float16 storage
        angle = np.degrees(np.arccos(np.clip(np.sum(sample.normal * truth.normals_cv, axis=2), -1, 1)))
        assert angle.max() < 0.2
        facing = np.einsum("hwc,hwc->hw", sample.normal, pixel_rays(sample.intrinsics))
        assert (facing < 0).all() and dataset.flipped[sample.name] == 8 * 48


def test_the_intrinsics_of_the_releases_standard_camera():
    row = {"settings_output_img_width": "1024.0", "settings_output_img_height": "768.0"}
    standard = [0.5773502886169104, 0, 0, 0, 0.4330127164626828, 0, 0, 0, -1]  # ai_001_001's row
    K = hypersim_intrinsics({**row, **dict(zip(CAMERA, map(str, standard)))})
    assert (K.fx, K.fy) == pytest.approx((886.81, 886.81), abs=0.01) and (K.cx, K.cy) == (511.5, 383.5)
    assert hypersim_intrinsics({**row, **dict(zip(CAMERA, map(str, standard[:2] + [0.1] + standard[3:])))}) is None


def test_the_official_split_selects_frames(tmp_path):
    write_hypersim(tmp_path)
    split = tmp_path / "metadata_images_split_scene_v1.csv"
    rows = [
        ("ai_001_001", "cam_00", 0, "True", "", "train"),
        ("ai_001_001", "cam_00", 1, "True", "", "val"),
        ("ai_002_001", "cam_00", 0, "False", "tilt", "train"),
    ]
    header = "scene_name,camera_name,frame_id,included_in_public_release,exclude_reason,split_partition_name\n"
    split.write_text(header + "".join(",".join(map(str, r)) + "\n" for r in rows))
    train = HypersimDataset(tmp_path, tmp_path / "metadata_camera_parameters.csv", split_file=split)
    val = HypersimDataset(tmp_path, tmp_path / "metadata_camera_parameters.csv", split_file=split, split="val")
    assert train.frames == [("ai_001_001", "cam_00", "0000")] and val.frames == [("ai_001_001", "cam_00", "0001")]


@pytest.mark.parametrize(
    ("damage", "message", "culprit"),
    [
        ("no_camera_row", "no camera for the scenes ai_002_001", "metadata_camera_parameters.csv"),
        ("no_normals", "frames lack their image or normals", "frame.0000.normal_cam.hdf5"),
        ("wrong_shape", "its camera needs (48, 64)", "frame.0001.depth_meters.hdf5"),
        ("not_hdf5", "not a Hypersim HDF5 file", "frame.0001.depth_meters.hdf5"),
        ("not_csv", "not a Hypersim metadata file", "metadata_camera_parameters.csv"),
    ],
)
def test_bad_downloads_are_one_line_errors_naming_the_file(tmp_path, damage, message, culprit):
    write_hypersim(tmp_path)
    geometry = tmp_path / "ai_001_001" / "images" / "scene_cam_00_geometry_hdf5"
    cameras = tmp_path / "metadata_camera_parameters.csv"
    if damage == "no_camera_row":
        cameras.write_text("\n".join(cameras.read_text().splitlines()[:2]) + "\n")
    elif damage == "no_normals":
        (geometry / "frame.0000.normal_cam.hdf5").unlink()
    elif damage == "wrong_shape":
        with h5py.File(geometry / "frame.0001.depth_meters.hdf5", "w") as f:
            f["dataset"] = np.ones((48, 63), np.float16)
    elif damage == "not_hdf5":
        (geometry / "frame.0001.depth_meters.hdf5").write_bytes(b"\x89HDF not really")
    else:
        cameras.write_text("hello,world\n1,2\n")
    with pytest.raises(InputError, match=re.escape(message)) as raised:
        dataset = HypersimDataset(tmp_path, cameras)
        dataset[1]
    assert str(raised.value).count("\n") == 0 and str(raised.value).endswith(culprit)
