import math

import numpy as np
import pytest
from PIL import Image

from recon.core.camera import Intrinsics, backproject, pixel_rays


def test_from_fov_matches_definition():
    K = Intrinsics.from_fov(640, 480, 90.0)
    assert K.fx == pytest.approx(320.0)
    assert K.fy == K.fx
    assert (K.cx, K.cy) == (319.5, 239.5)
    assert K.fov_x_deg == pytest.approx(90.0)
    assert K.fov_y_deg == pytest.approx(math.degrees(2 * math.atan(240 / 320)))


def test_from_focal_35mm_diagonal_match():
    # A 36x24 image at f35 = 43.27 mm (the diagonal) sees a 2·atan(0.5) diagonal field of view.
    K = Intrinsics.from_focal_35mm(3600, 2400, math.hypot(36, 24))
    assert K.fx == pytest.approx(math.hypot(3600, 2400))
    # For a 3:2 image the diagonal match equals the width match: 50 mm over 36 mm of 3600 px.
    assert Intrinsics.from_focal_35mm(3600, 2400, 50.0).fx == pytest.approx(5000.0)


def test_matrix_round_trip_and_bad_input():
    K = Intrinsics(500.0, 510.0, 300.2, 200.7, 640, 400)
    assert Intrinsics.from_matrix(K.matrix, 640, 400) == K
    with pytest.raises(ValueError, match="focal"):
        Intrinsics(0.0, 1.0, 0, 0, 10, 10)
    with pytest.raises(ValueError):
        Intrinsics.from_matrix(np.eye(3) + np.array([[0, 0.5, 0], [0, 0, 0], [0, 0, 0]]), 10, 10)
    with pytest.raises(ValueError, match="fov"):
        Intrinsics.from_fov(10, 10, 180.0)


def test_resize_keeps_projection_of_pixel_edges():
    K = Intrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)
    half = K.resize(320, 240)
    assert (half.fx, half.cx, half.cy) == (250.0, 159.5, 119.5)
    # A 3D point projects to the same relative position (edges map to edges).
    X = np.array([0.3, -0.2, 2.0])
    u = K.fx * X[0] / X[2] + K.cx
    u_half = half.fx * X[0] / X[2] + half.cx
    assert (u_half + 0.5) / 320 == pytest.approx((u + 0.5) / 640)


def test_crop_and_half_pixel_conversions():
    K = Intrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)
    crop = K.crop(100, 40, 200, 300)
    assert (crop.cx, crop.cy, crop.width, crop.height) == (219.5, 199.5, 200, 300)
    with pytest.raises(ValueError, match="outside"):
        K.crop(600, 0, 100, 10)
    colmap = K.to_half_pixel()
    assert (colmap.cx, colmap.cy) == (320.0, 240.0)
    assert colmap.from_half_pixel() == K


def test_backproject_reprojects_to_pixels():
    K = Intrinsics(400.0, 380.0, 50.3, 40.1, 100, 80)
    depth = np.random.default_rng(0).uniform(1, 5, (80, 100))
    points = backproject(depth, K)
    assert points.shape == (80, 100, 3)
    np.testing.assert_allclose(points[..., 2], depth)
    u = K.fx * points[..., 0] / points[..., 2] + K.cx
    v = K.fy * points[..., 1] / points[..., 2] + K.cy
    np.testing.assert_allclose(u, np.broadcast_to(np.arange(100), (80, 100)), atol=1e-9)
    np.testing.assert_allclose(v, np.broadcast_to(np.arange(80)[:, None], (80, 100)), atol=1e-9)
    np.testing.assert_allclose(pixel_rays(K)[..., 2], 1.0)
    with pytest.raises(ValueError, match="intrinsics"):
        backproject(depth[:10], K)


def _jpeg_with_exif(path, size, tags):
    img = Image.new("RGB", size, (128, 128, 128))
    exif = Image.Exif()
    ifd = exif.get_ifd(0x8769)
    ifd.update(tags)
    img.save(path, exif=exif)
    return path


def test_from_exif_35mm(tmp_path):
    path = _jpeg_with_exif(tmp_path / "a.jpg", (400, 300), {0xA405: 28, 0x920A: 4.5})
    K = Intrinsics.from_exif(path)
    assert Intrinsics.from_focal_35mm(400, 300, 28.0) == K


def test_from_exif_focal_plane_resolution_rescaled(tmp_path):
    # 5 mm lens, 1000 px per cm on a sensor imaged at 4000 px, file resized to 400 px wide.
    path = _jpeg_with_exif(tmp_path / "b.jpg", (400, 300), {0x920A: 5.0, 0xA20E: 1000.0, 0xA210: 3, 0xA002: 4000})
    K = Intrinsics.from_exif(path)
    assert K.fx == pytest.approx(5.0 * 1000.0 / 10.0 * 400 / 4000)


def test_from_exif_missing_returns_none(tmp_path):
    path = tmp_path / "c.png"
    Image.new("RGB", (10, 10)).save(path)
    assert Intrinsics.from_exif(path) is None


def test_subsample_projects_kept_pixels_exactly():
    K = Intrinsics(500.0, 480.0, 320.2, 239.7, 641, 481)
    sub = K.subsample(4)
    assert (sub.width, sub.height) == (161, 121)
    depth = np.random.default_rng(1).uniform(1, 3, (481, 641))
    np.testing.assert_allclose(backproject(depth[::4, ::4], sub), backproject(depth, K)[::4, ::4], atol=1e-12)
