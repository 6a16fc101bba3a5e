import itertools

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.ndimage import binary_dilation, binary_erosion

from recon.core.camera import Intrinsics
from recon.core.checks import ShapeError
from recon.core.conventions import convert_normals
from recon.core.normals import angular_error_deg, normals_from_depth, orient_toward_camera
from recon.core.normals_torch import normals_from_depth_torch
from recon.testing.synthetic import Paraboloid, Plane, Sphere, render
from tests.conftest import shared_path

K = Intrinsics(300.0, 310.0, 95.3, 70.6, 192, 144)  # off-centre principal point, fx != fy
SURFACES = {
    "sphere": [Sphere((0.15, -0.1, 2.2), 0.9)],
    "tilted_plane": [Plane((0.3, -0.4, -1.0), -2.5)],
    "paraboloid": [Paraboloid((0.1, 0.05, 1.6), 0.35)],
}


def interior(mask: np.ndarray, window: int) -> np.ndarray:
    """Pixels whose whole window (plus one pixel) lies inside ``mask``."""
    return binary_erosion(mask, np.ones((window + 2, window + 2)), border_value=0)


@pytest.mark.parametrize("name", SURFACES)
@pytest.mark.parametrize("window", [3, 5, 9])
def test_analytic_surfaces_below_0_1_degree(name, window):
    depth, normals_gt, hit = render(K, SURFACES[name])
    normals, valid = normals_from_depth(depth, K, window)  # NaN background is invalid by itself
    inner = interior(hit, window)
    assert valid[inner].all()
    assert not valid[~hit].any()
    err = angular_error_deg(normals, normals_gt)
    assert err[inner].mean() < 0.1
    assert normals.dtype == np.float32 and np.allclose(np.linalg.norm(normals[valid], axis=-1), 1, atol=1e-6)


def test_masks_and_nan_holes_do_not_leak():
    depth, normals_gt, _ = render(K, SURFACES["paraboloid"])
    rng = np.random.default_rng(1)
    holes = np.zeros(depth.shape, bool)
    holes[rng.integers(0, 144, 40), rng.integers(0, 192, 40)] = True
    holes[60:70, 100:130] = True
    keep = np.ones(depth.shape, bool)
    keep[:, :20] = False
    corrupted = depth.copy()
    corrupted[holes] = np.nan
    corrupted[~keep] = 1e6  # garbage where the mask is False must not matter
    normals, valid = normals_from_depth(corrupted, K, 5, mask=keep)
    usable = keep & ~holes
    assert not valid[~usable].any()
    inner = interior(usable, 5)
    err = angular_error_deg(normals, normals_gt)
    assert err[inner].mean() < 0.1
    # Other garbage values in the invalid pixels give bit-identical results.
    corrupted[~keep] = -3.0
    corrupted[holes] = np.inf
    normals2, valid2 = normals_from_depth(corrupted, K, 5, mask=keep)
    np.testing.assert_array_equal(valid, valid2)
    np.testing.assert_array_equal(normals, normals2)


def test_depth_step_with_gating():
    left = Plane((0.2, 0.1, -1.0), -2.0)
    right = Plane((-0.3, 0.0, -1.0), -3.2)
    d_left, n_left, _ = render(K, [left])
    d_right, n_right, _ = render(K, [right])
    on_left = np.arange(K.width)[None, :].repeat(K.height, 0) < 96
    depth = np.where(on_left, d_left, d_right)
    normals_gt = np.where(on_left[..., None], n_left, n_right)
    near_step = binary_dilation(on_left, np.ones((1, 5))) & binary_dilation(~on_left, np.ones((1, 5)))
    near_step &= interior(np.ones_like(on_left), 5)

    plain, _ = normals_from_depth(depth, K, 5)
    assert angular_error_deg(plain, normals_gt)[near_step].max() > 5  # the step smears without gating
    gated, valid = normals_from_depth(depth, K, 5, max_rel_depth_jump=0.05)
    assert valid[near_step].all()
    assert angular_error_deg(gated, normals_gt)[near_step].max() < 5
    far = interior(np.ones_like(on_left), 5) & ~binary_dilation(near_step, np.ones((1, 9)))
    assert angular_error_deg(gated, normals_gt)[far].mean() < 0.1


def test_gated_equals_plain_without_edges():
    depth, _, _ = render(K, SURFACES["sphere"])
    plain, valid_plain = normals_from_depth(depth, K, 5)
    gated, valid_gated = normals_from_depth(depth, K, 5, max_rel_depth_jump=10.0)
    np.testing.assert_array_equal(valid_plain, valid_gated)
    np.testing.assert_allclose(plain, gated, atol=1e-5)


def test_validity_needs_three_non_collinear_points():
    depth = np.full((20, 20), np.nan)
    depth[5, 5] = 2.0  # isolated pixel
    depth[10, 2:15] = 2.0  # a one-pixel line: collinear everywhere
    depth[15:17, 15:17] = 2.0  # a 2x2 block: every window sees 4 non-collinear points
    cam = Intrinsics.from_focal(20, 20, 50.0)
    normals, valid = normals_from_depth(depth, cam, 3)
    assert not valid[5, 5] and not valid[10].any()
    assert valid[15:17, 15:17].all()
    np.testing.assert_allclose(normals[15, 15], [0, 0, -1], atol=1e-6)
    assert (normals[~valid] == 0).all()


def test_orientation_faces_camera():
    # A plane whose analytic normal is given facing away must come out facing the camera.
    depth, _, _ = render(K, [Plane((-0.2, 0.3, 1.0), 2.0)])
    normals, valid = normals_from_depth(depth, K, 5)
    from recon.core.camera import pixel_rays

    assert (np.einsum("hwc,hwc->hw", normals, pixel_rays(K))[valid] < 0).all()
    flipped = orient_toward_camera(-normals, K)
    np.testing.assert_allclose(flipped[valid], normals[valid])


def test_bad_arguments():
    depth = np.ones((10, 12))
    cam = Intrinsics.from_focal(12, 10, 20.0)
    with pytest.raises(ValueError, match="odd"):
        normals_from_depth(depth, cam, 4)
    with pytest.raises(ShapeError, match="intrinsics"):
        normals_from_depth(np.ones((10, 11)), cam)
    with pytest.raises(ShapeError, match="mask"):
        normals_from_depth(depth, cam, mask=np.ones((10, 11), bool))
    with pytest.raises(ValueError, match="max_rel_depth_jump"):
        normals_from_depth(depth, cam, max_rel_depth_jump=0.0)


def test_torch_batched_matches_numpy_and_is_differentiable():
    depth_a, _, _ = render(K, SURFACES["sphere"])
    depth_b, _, _ = render(K, SURFACES["paraboloid"])
    K2 = Intrinsics(280.0, 280.0, 96.0, 72.0, 192, 144)
    batch = torch.tensor(np.stack([depth_a, depth_b]), dtype=torch.float32)
    Ks = torch.tensor(np.stack([K.matrix, K2.matrix]))
    normals, valid = normals_from_depth_torch(batch, Ks, window=5)
    assert normals.shape == (2, 144, 192, 3) and normals.dtype == torch.float32
    for i, (d, cam) in enumerate(((depth_a, K), (depth_b, K2))):
        ref, ref_valid = normals_from_depth(d.astype(np.float32), cam, 5)
        np.testing.assert_array_equal(valid[i].numpy(), ref_valid)
        np.testing.assert_allclose(normals[i].numpy(), ref, atol=1e-6)


@pytest.mark.parametrize("max_rel_depth_jump", [None, 0.05])
def test_compiled_fitter_equals_the_torch_twin_with_holes_masks_and_edges(max_rel_depth_jump):
    """Two implementations of one fit: numba loops over window sums against torch box sums (and the gated loop)."""
    rng = np.random.default_rng(1)
    rows, cols = np.mgrid[0:90, 0:120]
    depth = 2 + 0.3 * np.sin(cols / 9) + 0.2 * np.cos(rows / 7) + 0.5 * (cols > 60) + rng.normal(0, 1e-3, rows.shape)
    depth[rng.random(depth.shape) < 0.05] = np.nan
    depth[10:20, 10:20] = -1.0
    mask = rng.random(depth.shape) > 0.1
    cam = Intrinsics.from_fov(120, 90, 55.0)
    normals, valid = normals_from_depth(depth, cam, 5, mask=mask, max_rel_depth_jump=max_rel_depth_jump)
    twin, twin_valid = normals_from_depth_torch(
        torch.from_numpy(depth), torch.from_numpy(cam.matrix), 5, torch.from_numpy(mask), max_rel_depth_jump
    )
    np.testing.assert_array_equal(valid, twin_valid.numpy())
    assert 0.5 * depth.size < valid.sum() < mask.sum()
    np.testing.assert_allclose(normals, twin.numpy(), atol=1e-6)


def test_torch_gradcheck_depth_and_focal():
    rng = np.random.default_rng(0)
    depth = torch.tensor(2.0 + 0.1 * rng.random((7, 8)), dtype=torch.float64, requires_grad=True)
    focal = torch.tensor(20.0, dtype=torch.float64, requires_grad=True)

    def f(d, fl):
        Kt = torch.stack(
            [
                torch.stack([fl, torch.zeros_like(fl), torch.tensor(3.5, dtype=fl.dtype)]),
                torch.stack([torch.zeros_like(fl), fl, torch.tensor(3.0, dtype=fl.dtype)]),
                torch.tensor([0.0, 0.0, 1.0], dtype=fl.dtype),
            ]
        )
        n, _ = normals_from_depth_torch(d, Kt, window=3)
        return n

    assert torch.autograd.gradcheck(f, (depth, focal), eps=1e-6, atol=1e-5)


def test_geowizard_sample_convention_is_opencv_after_conversion():
    folder = shared_path("geowizard_samples", "crab")
    depth = np.load(folder / "depth_pred.npy")
    raw = np.load(folder / "normal_pred.npy")
    mask = np.asarray(Image.open(folder / "mask.png"))[..., 3] > 0
    cam = Intrinsics.from_focal(512, 512, 500.0)  # GeoWizard's reconstruction focal
    converted = convert_normals(raw, "geowizard", "opencv")
    for shift in (0.5, 1.5, 3.0):  # plausible t/s for affine depth in [0, 1]
        fitted, valid = normals_from_depth(depth + shift, cam, 5, mask=mask)
        errors = {
            signs: angular_error_deg(fitted[valid], converted[valid] * np.array(signs)).mean()
            for signs in itertools.product((1, -1), repeat=3)
        }
        best = min(errors, key=errors.get)
        assert best == (1, 1, 1), errors


def test_shifted_plane_fit_equals_a_fresh_fit_for_every_shift():
    import torch

    from recon.core.normals_torch import ShiftedPlaneFit, depth_planes_torch

    rng = np.random.default_rng(3)
    depth = torch.tensor(rng.random((30, 41)))
    mask = torch.tensor(rng.random((30, 41)) > 0.15)
    fit = ShiftedPlaneFit(depth, 5, mask)
    shifts = torch.tensor([0.2, 1.0, 4.0])
    planes, valid = fit.planes(shifts)
    for i, shift in enumerate(shifts):
        expected, expected_valid = depth_planes_torch((depth + shift)[None], 5, mask=mask[None])
        torch.testing.assert_close(valid[i], expected_valid[0])
        torch.testing.assert_close(planes[i][:, valid[i]], expected[0][:, valid[i]], rtol=1e-7, atol=1e-9)
