"""The generic folder dataset (spec R2) on synthetic scenes written by the test: T5's data checks and T13's errors."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from PIL import Image

from geowizard.training.data.folder import FolderDataset
from recon.core.camera import pixel_rays
from recon.core.conventions import convert_normals
from recon.errors import InputError
from recon.io.maps import write_depth
from recon.testing.example import example_scene

SCENES = ("floor", "room")


def write_folder(root, *, manifest=None, normals="opencv", depth_type="planar", depth_format="npy", camera=True):
    """The R2 layout of two synthetic scenes at 64x48; returns the scenes."""
    scenes = {name: example_scene(64, 48, scene=name) for name in SCENES}
    for sub in ("rgb", "depth") + (("normal",) if normals else ()) + (("camera",) if camera else ()):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for name, scene in scenes.items():
        Image.fromarray(scene.image).save(root / "rgb" / f"{name}.png")
        depth = scene.depth_true
        if depth_type == "ray":
            depth = depth * np.linalg.norm(pixel_rays(scene.intrinsics), axis=2)
        if depth_format == "png":
            write_depth(root / "depth" / f"{name}.png", depth, scale=1000.0)
        else:
            np.save(root / "depth" / f"{name}.npy", depth.astype(np.float32))
        if normals:
            np.save(root / "normal" / f"{name}.npy", convert_normals(scene.normals_cv, "opencv", normals))
        if camera:
            K = scene.intrinsics
            (root / "camera" / f"{name}.json").write_text(json.dumps({"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}))
    values = {"domain": "indoor", "depth_type": depth_type, "normal_convention": normals or "opencv"}
    (root / "geowizard_dataset.json").write_text(json.dumps({**values, **(manifest or {})}))
    return scenes


def on_one_plane(normals: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) bool: pixels whose (2 radius + 1)² neighbourhood has one normal (within 0.01°), inside the image."""
    height, width, _ = normals.shape
    same = np.zeros((height, width), bool)
    same[radius : height - radius, radius : width - radius] = True
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            shifted = np.roll(normals, (dy, dx), axis=(0, 1))
            same &= angle_deg(normals, shifted) < 0.01
    return same


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


@pytest.mark.parametrize("convention", ["opencv", "geowizard", "opengl"])
def test_samples_come_back_in_the_toolkits_conventions(tmp_path, convention):
    scenes = write_folder(tmp_path, normals=convention)
    dataset = FolderDataset(tmp_path)
    assert len(dataset) == 2 and dataset.stems == sorted(SCENES)
    for sample in dataset:
        scene = scenes[sample.name]
        hit = np.isfinite(scene.depth_true)
        np.testing.assert_array_equal(sample.valid, hit)
        np.testing.assert_allclose(sample.depth[hit], scene.depth_true[hit], rtol=1e-6)
        np.testing.assert_allclose(sample.normal[hit], scene.normals_cv[hit], atol=1e-6)
        assert dataset.flipped[sample.name] == 0


def test_ray_length_becomes_planar_depth(tmp_path):
    scenes = write_folder(tmp_path, depth_type="ray")
    for sample in FolderDataset(tmp_path):
        hit = np.isfinite(scenes[sample.name].depth_true)
        np.testing.assert_allclose(sample.depth[hit], scenes[sample.name].depth_true[hit], rtol=1e-5)


def test_missing_normals_are_derived_from_the_depth_within_a_degree_on_planes_and_cached(tmp_path):
    scenes = write_folder(tmp_path, normals=None)
    dataset = FolderDataset(tmp_path)
    sample = dataset[dataset.stems.index("room")]  # walls, floor and ceiling: planes
    truth = scenes["room"].normals_cv
    planar = sample.valid & on_one_plane(truth, radius=2)  # the fit's 5x5 window sees a single plane
    error = angle_deg(sample.normal[planar], truth[planar])
    assert planar.mean() > 0.3 and error.max() < 1.0, error.max()
    cached = list((tmp_path / ".derived_normals").glob("room.*.npy"))
    assert len(cached) == 1
    np.testing.assert_array_equal(FolderDataset(tmp_path)[dataset.stems.index("room")].normal, sample.normal)


def test_normals_facing_away_are_turned_around_and_counted(tmp_path):
    scenes = write_folder(tmp_path)
    np.save(tmp_path / "normal" / "floor.npy", -scenes["floor"].normals_cv)  # a wrong sign convention
    dataset = FolderDataset(tmp_path)
    sample = dataset[dataset.stems.index("floor")]
    hit = np.isfinite(scenes["floor"].depth_true)
    np.testing.assert_allclose(sample.normal[hit], scenes["floor"].normals_cv[hit], atol=1e-6)
    assert dataset.flipped["floor"] == hit.sum()


def test_valid_range_and_mask_limit_the_valid_pixels(tmp_path):
    scenes = write_folder(tmp_path, manifest={"valid_range": [0, 3.0]})
    (tmp_path / "mask").mkdir()
    for name in SCENES:
        mask = np.zeros((48, 64), np.uint8)
        mask[:, :32] = 255
        Image.fromarray(mask).save(tmp_path / "mask" / f"{name}.png")
    for sample in FolderDataset(tmp_path):
        depth = scenes[sample.name].depth_true
        expected = np.isfinite(depth) & (np.nan_to_num(depth, nan=np.inf) <= 3.0)
        expected[:, 32:] = False
        np.testing.assert_array_equal(sample.valid, expected)


@pytest.mark.parametrize(
    "case, message, culprit",
    [
        ("missing depth", "1 samples have no depth/ file: room", "depth"),
        ("unknown convention", "unknown normal_convention 'blender'", "geowizard_dataset.json"),
        ("png without scale", "depth PNGs need 'depth_scale'", "depth/floor.png"),
        ("no camera to derive normals", "no camera for this sample", "rgb/floor.png"),
        ("unknown key", "unknown manifest keys depth_unit", "geowizard_dataset.json"),
    ],
)
def test_bad_folders_are_one_line_errors_naming_the_file(tmp_path, case, message, culprit):
    if case == "missing depth":
        write_folder(tmp_path)
        (tmp_path / "depth" / "room.npy").unlink()
    elif case == "unknown convention":
        write_folder(tmp_path, manifest={"normal_convention": "blender"})
    elif case == "png without scale":
        write_folder(tmp_path, depth_format="png")
    elif case == "no camera to derive normals":
        write_folder(tmp_path, normals=None, camera=False)
    else:
        write_folder(tmp_path, manifest={"depth_unit": "mm"})
    with pytest.raises(InputError) as raised:
        FolderDataset(tmp_path)
    text = str(raised.value)
    assert message in text and str(tmp_path / culprit) in text and "\n" not in text


def test_png_depth_with_its_scale(tmp_path):
    scenes = write_folder(tmp_path, depth_format="png", manifest={"depth_scale": 1000.0})
    sample = FolderDataset(tmp_path)[0]
    hit = np.isfinite(scenes[sample.name].depth_true)
    np.testing.assert_allclose(sample.depth[hit], scenes[sample.name].depth_true[hit], atol=0.6e-3)  # mm steps


def test_the_manifests_far_plane_is_what_invalid_pixels_are_trained_as(tmp_path, tiny_config):
    from geowizard.training.step import encode_batch, training_pipeline

    write_folder(tmp_path / "far", manifest={"far_plane": 7.5})
    write_folder(tmp_path / "default")
    far, default = FolderDataset(tmp_path / "far")[1], FolderDataset(tmp_path / "default")[1]
    assert far.fill_depth() == 7.5 and default.fill_depth() == default.depth[default.valid].max()
    pipe = training_pipeline(tiny_config)
    holed = dataclasses.replace(far, valid=far.valid & (np.arange(64) >= 16))  # the left 16 columns unmeasured
    per_sample = encode_batch(pipe, [holed]).geometry_latent
    torch.testing.assert_close(per_sample, encode_batch(pipe, [holed], far_plane=7.5).geometry_latent)
    assert not torch.allclose(per_sample, encode_batch(pipe, [holed], far_plane=20.0).geometry_latent)


@pytest.mark.parametrize(
    "manifest, message",
    [
        ({"depth_scale": "abc"}, "the field depth_scale must be a number or null, got 'abc'"),
        ({"depth_scale": -2}, "the field depth_scale must be a positive number, got -2"),
        ({"valid_range": 5}, "the field valid_range must be a list or null, got 5"),
        ({"valid_range": [5, 1]}, "the field valid_range must be [min, max] with 0 <= min < max, got [5, 1]"),
        ({"valid_range": [0, "x"]}, "the field valid_range must be [min, max]"),
        ({"weight": True}, "the field weight must be a number, got True"),
        ({"assume_fov_deg": 1e300}, "the field assume_fov_deg must lie strictly between 0 and 180"),
        ({"intrinsics": [1, 2]}, "the field intrinsics must be a mapping or null, got [1, 2]"),
    ],
)
def test_every_manifest_field_is_typed_and_bounded(tmp_path, manifest, message):
    write_folder(tmp_path, manifest=manifest)
    with pytest.raises(InputError) as raised:
        FolderDataset(tmp_path)
    text = str(raised.value)
    assert message in text and text.endswith(str(tmp_path / "geowizard_dataset.json")), text
