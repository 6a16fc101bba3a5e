"""The training transforms against independent expectations (spec R8, T5: the parts built so far)."""

import numpy as np
import pytest

from geowizard.training.data.sample import Sample
from geowizard.training.data.transforms import depth_target, fill_invalid, flip, normal_target, random_crop
from recon.core.camera import Intrinsics, pixel_rays
from recon.testing.example import example_scene


@pytest.fixture(scope="module")
def scene_sample():
    scene = example_scene(64, 48, scene="object")
    valid = np.isfinite(scene.depth_true)
    return Sample(
        scene.image, np.nan_to_num(scene.depth_true).astype(np.float32), scene.normals_cv, valid, "object", "scene"
    )


def test_flip_negates_the_normals_x_only_and_mirrors_every_map(scene_sample):
    flipped = flip(scene_sample)
    np.testing.assert_array_equal(flipped.rgb, scene_sample.rgb[:, ::-1])
    np.testing.assert_array_equal(flipped.depth, scene_sample.depth[:, ::-1])
    np.testing.assert_array_equal(flipped.valid, scene_sample.valid[:, ::-1])
    mirrored = scene_sample.normal[:, ::-1]
    np.testing.assert_array_equal(flipped.normal[..., 0], -mirrored[..., 0])
    np.testing.assert_array_equal(flipped.normal[..., 1:], mirrored[..., 1:])
    # The mirror image of a scene seen by a centred camera: its normals still face the camera (n · ray < 0).
    rays = pixel_rays(Intrinsics.from_fov(64, 48, 60.0))
    facing = np.einsum("hwc,hwc->hw", flipped.normal, rays)[flipped.valid]
    assert np.all(facing < 1e-6)
    np.testing.assert_array_equal(flip(flipped).normal, scene_sample.normal)


def test_invalid_pixels_become_far_and_face_the_camera(scene_sample):
    filled = fill_invalid(scene_sample, far_plane=5.0)
    holes = ~scene_sample.valid
    assert holes.any() and np.all(filled.depth[holes] == 5.0)
    np.testing.assert_array_equal(filled.normal[holes], np.tile([0.0, 0.0, -1.0], (holes.sum(), 1)))
    np.testing.assert_array_equal(filled.depth[~holes], scene_sample.depth[~holes])


def test_depth_target_maps_the_2nd_and_98th_percentiles_to_minus_and_plus_one():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 10, (40, 50)).astype(np.float32)
    target = depth_target(depth)
    p2, p98 = np.percentile(depth, [2, 98])
    expected = np.clip(2 * (depth - p2) / (p98 - p2 + 1e-5) - 1, -1, 1)
    np.testing.assert_allclose(target, expected, atol=1e-6)
    assert np.isclose((target == -1).mean(), 0.02, atol=0.005) and np.isclose((target == 1).mean(), 0.02, atol=0.005)
    assert target[np.unravel_index(depth.argmin(), depth.shape)] == -1  # near = -1
    # The "mask" policy ignores the fills: the percentiles of the valid pixels alone.
    valid = rng.random(depth.shape) > 0.3
    filled = np.where(valid, depth, 80.0)
    p2, p98 = np.percentile(depth[valid], [2, 98])
    np.testing.assert_allclose(
        depth_target(filled, valid)[valid], np.clip(2 * (depth[valid] - p2) / (p98 - p2 + 1e-5) - 1, -1, 1), atol=1e-6
    )
    assert np.all(depth_target(filled, valid)[~valid] == 1)  # the far fill lands on +1


def test_random_crop_windows_every_map_together_and_refuses_a_small_sample(scene_sample):
    rng = np.random.default_rng(3)
    crop = random_crop(scene_sample, 32, 40, rng)
    assert crop.size == (32, 40)
    # Find the window by the depth map, then check every map came from the same window.
    for top in range(48 - 32 + 1):
        for left in range(64 - 40 + 1):
            if np.array_equal(scene_sample.depth[top : top + 32, left : left + 40], crop.depth):
                window = (slice(top, top + 32), slice(left, left + 40))
    np.testing.assert_array_equal(crop.rgb, scene_sample.rgb[window])
    np.testing.assert_array_equal(crop.normal, scene_sample.normal[window])
    np.testing.assert_array_equal(crop.valid, scene_sample.valid[window])
    with pytest.raises(ValueError, match="smaller than the 768x576 training crop"):
        random_crop(scene_sample, 576, 768, rng)


def test_normal_target_keeps_the_opencv_axes():
    normal = np.array([[[0.6, -0.8, 0.0], [1.2, 0.0, -1.5]]], dtype=np.float32)
    np.testing.assert_allclose(normal_target(normal), [[[0.6, -0.8, 0.0], [1.0, 0.0, -1.0]]], rtol=0, atol=1e-7)


def test_a_sample_checks_its_maps():
    with pytest.raises(ValueError, match="normal is"):
        Sample(np.zeros((4, 5, 3), np.uint8), np.zeros((4, 5)), np.zeros((5, 4, 3)), np.ones((4, 5), bool), "indoor")
    with pytest.raises(ValueError, match="domain must be"):
        Sample(np.zeros((4, 5, 3), np.uint8), np.zeros((4, 5)), None, np.ones((4, 5), bool), "kitchen")


def test_photometric_changes_follow_their_formulas():
    from geowizard.training.data.transforms import _hsv, photometric

    rgb = np.random.default_rng(0).integers(0, 256, (8, 10, 3), dtype=np.uint8)
    assert np.array_equal(photometric(rgb, np.random.default_rng(1), p_photo=0.0, p_grey=0.0), rgb)
    for seed in range(4):  # both orders of contrast
        draws = np.random.default_rng(seed)
        beta, contrast, saturation = draws.uniform(-32, 32), draws.uniform(0.5, 1.5), draws.uniform(0.5, 1.5)
        hue, contrast_last = int(draws.integers(-18, 18)), draws.random() < 0.5
        clip = lambda x: np.clip(x, 0, 255).astype(np.uint8)
        expected = clip(rgb.astype(float) + beta)
        expected = expected if contrast_last else clip(expected.astype(float) * contrast)
        expected = _hsv(_hsv(expected, saturation=saturation), hue=hue)
        expected = clip(expected.astype(float) * contrast) if contrast_last else expected
        np.testing.assert_array_equal(photometric(rgb, np.random.default_rng(seed), p_photo=1.0, p_grey=0.0), expected)
    grey = photometric(rgb, np.random.default_rng(2), p_photo=1.0, p_grey=1.0)  # the grey blend alone
    spread = grey.astype(int).max(axis=2) - grey.astype(int).min(axis=2)
    assert spread.mean() < 0.25 * (rgb.astype(int).max(axis=2) - rgb.astype(int).min(axis=2)).mean()  # α ≥ 0.8


def test_photometric_hue_and_saturation_keep_grey_pixels_grey():
    from geowizard.training.data.transforms import _hsv

    grey = np.full((4, 4, 3), 120, np.uint8)
    assert np.array_equal(_hsv(grey, saturation=1.5, hue=10), grey)  # no saturation: hue and S change nothing
    red = np.zeros((1, 1, 3), np.uint8)
    red[..., 0] = 200
    np.testing.assert_array_equal(_hsv(red, hue=60)[0, 0], [0, 200, 0])  # 60 steps of 2° = 120°: red to green


def test_the_camera_follows_crops_and_flips():
    """Every pixel back-projects to the same 3-D point after a crop, and to its mirror image after a flip."""
    from recon.core.camera import backproject

    scene = example_scene(64, 48, scene="room")
    rows, columns = np.indices((48, 64))
    pixel_code = np.stack([rows, columns, np.zeros_like(rows)], axis=2).astype(np.uint8)  # says where a pixel was
    sample = Sample(
        pixel_code,
        scene.depth_true.astype(np.float32),
        scene.normals_cv,
        np.isfinite(scene.depth_true),
        "indoor",
        "room",
        Intrinsics(50.0, 52.0, 30.5, 22.0, 64, 48),
    )
    points = backproject(sample.depth, sample.intrinsics)
    cropped = random_crop(sample, 32, 40, np.random.default_rng(3))
    top, left, _ = cropped.rgb[0, 0]
    assert top > 0 and left > 0  # a real shift of the principal point
    np.testing.assert_array_equal(sample.depth[top : top + 32, left : left + 40], cropped.depth)
    np.testing.assert_allclose(backproject(cropped.depth, cropped.intrinsics), points[top : top + 32, left : left + 40])
    mirrored = backproject(flip(sample).depth, flip(sample).intrinsics)[:, ::-1]
    np.testing.assert_allclose(mirrored[..., 0], -points[..., 0], atol=1e-9)
    np.testing.assert_allclose(mirrored[..., 1:], points[..., 1:])
    with pytest.raises(ValueError, match="camera is for"):
        Sample(sample.rgb, sample.depth, None, sample.valid, "indoor", "room", Intrinsics.from_fov(32, 24, 60.0))


@pytest.mark.parametrize("damage", ["no valid pixel", "nan marked valid", "negative marked valid"])
def test_a_sample_that_would_train_on_the_fill_value_alone_is_refused_naming_it(damage):
    from dataclasses import replace

    from geowizard.training.data.order import MicroBatches
    from recon.errors import InputError
    from tests.geowizard.training.conftest import scene_samples

    sample = scene_samples()[0]
    if damage == "no valid pixel":
        sample = replace(sample, valid=np.zeros_like(sample.valid))
    else:
        bad = np.float32(np.nan if damage == "nan marked valid" else -1.0)
        sample = replace(sample, depth=np.full_like(sample.depth, bad), valid=np.ones_like(sample.valid))
    draws = MicroBatches([sample], seed=0, batch_size=1, resolution=(32, 48))
    with pytest.raises(InputError, match=r"holds valid depth|marked valid") as refused:
        draws[0]
    assert str(refused.value).endswith(sample.name)
    assert len(MicroBatches(scene_samples(), seed=0, batch_size=2, resolution=(32, 48))[0]) == 2  # valid ones pass
