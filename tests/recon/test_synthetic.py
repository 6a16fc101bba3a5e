import numpy as np
import pytest

from recon.core.camera import Intrinsics, backproject
from recon.core.normals import angular_error_deg
from recon.testing.synthetic import SCENES, Box, Sphere, render, tilt_normals

K = Intrinsics.from_focal(65, 49, 60.0)  # odd size: the centre pixel looks along the optical axis


def test_sphere_depth_and_normal_at_the_centre_pixel():
    depth, normals, hit = render(K, [Sphere((0.0, 0.0, 3.0), 1.0)])
    assert depth[24, 32] == pytest.approx(2.0)
    np.testing.assert_allclose(normals[24, 32], [0, 0, -1], atol=1e-12)
    points = backproject(np.where(hit, depth, 0.0), K)
    radius = np.linalg.norm(points[hit] - [0.0, 0.0, 3.0], axis=-1)
    np.testing.assert_allclose(radius, 1.0, atol=1e-9)  # every hit lies on the sphere


def test_room_seen_from_inside_hits_everywhere_and_faces_camera():
    depth, normals, hit = render(K, [Box((-2, -1, -1), (2, 1, 5))])
    assert hit.all()
    assert depth[24, 32] == pytest.approx(5.0)
    from recon.core.camera import pixel_rays

    assert (np.einsum("hwc,hwc->hw", normals, pixel_rays(K)) < 0).all()


def test_scene_presets_render():
    for surfaces in SCENES.values():
        depth, _, hit = render(K, surfaces)
        assert hit.mean() > 0.3 and np.isfinite(depth[hit]).all()


def test_tilt_normals_by_exact_angle():
    n = np.random.default_rng(0).normal(size=(100, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    tilted = tilt_normals(n, 5.0, seed=1)
    np.testing.assert_allclose(angular_error_deg(n, tilted), 5.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(tilted, axis=-1), 1.0, atol=1e-12)
