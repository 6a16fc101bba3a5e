import itertools

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from recon import integrate, read_bini_folder
from recon.core.camera import Intrinsics
from recon.io.maps import write_normals
from recon.testing.synthetic import Plane, Sphere, render
from tests.conftest import shared_path
from tests.recon.bini_oracle import integrate_oracle

# DiLiGenT reference values (bini-reference.md §5.2): MADE mm, IRLS iterations, final energy.
DILIGENT = {
    "bear": (0.3340, 13, 658.2954),
    "buddha": (1.0978, 55, 2346.6888),
    "cat": (0.0742, 11, 717.1973),
    "cow": (0.0578, 16, 477.9635),
    "goblet": (9.0176, 16, 709.3842),
    "harvest": (1.8378, 55, 2667.1861),
    "pot1": (0.6355, 28, 1633.4276),
    "pot2": (0.2198, 31, 1076.0727),
    "reading": (0.2567, 19, 718.5311),
}


def orthographic_surface(height=48, width=56):
    """Depth z(u, v) in pixel units of a smooth bump, and its exact OpenCV normals."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    cu, cv, s = (width - 1) / 2, (height - 1) / 2, 12.0
    bump = 15.0 * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * s**2))
    depth = 100.0 + 0.2 * u - 0.1 * v - bump
    z_u = 0.2 + bump * (u - cu) / s**2
    z_v = -0.1 + bump * (v - cv) / s**2
    # Surface (u, v, z(u, v)): normal ∝ (z_u, z_v, -1) faces the camera (z < 0).
    normals = np.stack([z_u, z_v, -np.ones_like(z_u)], axis=-1)
    return depth, normals / np.linalg.norm(normals, axis=-1, keepdims=True)


def step_scene():
    """Two planes meeting at a depth jump that varies along the boundary, orthographic.

    Left half: depth = v; right half: depth = 200 - v (pixel units). The
    jump is not visible in the normals, but the inconsistency it leaves
    along the boundary column is what the bilateral weights detect.
    Returns (depth, normals, left).
    """
    v, u = np.mgrid[0:40, 0:60].astype(np.float64)
    left = u < 30
    depth = np.where(left, v, 200.0 - v)
    normals = np.stack([np.zeros_like(u), np.where(left, 1.0, -1.0), -np.ones_like(u)], axis=-1)
    return depth, normals / np.linalg.norm(normals, axis=-1, keepdims=True), left


def made_after_median_ratio(depth, gt):
    scale = np.nanmedian(gt / depth)
    return float(np.nanmean(np.abs(scale * depth - gt)))


# --------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("mode", ["reference", "fast"])
def test_orthographic_bump_recovers_depth_up_to_offset(mode):
    depth, normals = orthographic_surface()
    result = integrate(normals, k=2.0, mode=mode)
    error = result.depth - depth
    error -= np.median(error)
    # One-sided differences of a smooth surface: O(h²) error after the pairs balance.
    assert np.abs(error).max() < 0.05 * (depth.max() - depth.min()) / 10
    assert result.converged


@pytest.mark.parametrize("mode", ["reference", "fast"])
def test_perspective_sphere_and_plane_recover_depth_up_to_scale(mode):
    K = Intrinsics.from_fov(80, 64, 50.0)
    depth, normals, hit = render(K, (Sphere((0.1, -0.05, 2.0), 0.5), Plane((0, 0, 1), 3.0)))
    sphere = hit & (depth < 2.5)
    result = integrate(normals, sphere, K, mode=mode)
    ratio = result.depth / depth
    # Away from the silhouette (grazing normals) the relative error is ~1e-4.
    inner = binary_erosion(sphere, iterations=3)
    assert np.std(ratio[inner]) / np.mean(ratio[inner]) < 5e-4
    assert np.std(ratio[sphere]) / np.mean(ratio[sphere]) < 1e-2
    assert np.isnan(result.depth[~sphere]).all()


def test_step_keeps_its_discontinuity():
    depth, normals, left = step_scene()
    bilateral = integrate(normals, k=2.0)
    smooth = integrate(normals, k=0.0)

    def worst_error_per_side(result):
        errors = []
        for side in (left, ~left):
            e = result.depth[side] - depth[side]
            errors.append(np.abs(e - np.median(e)).max())
        return max(errors)

    assert worst_error_per_side(bilateral) < 0.3
    assert worst_error_per_side(smooth) > 10.0  # least squares bends both planes toward each other
    assert smooth.iterations == 2  # k = 0: all weights stay ½
    edge = bilateral.discontinuity()
    assert edge[:, 29:31].mean() > 0.9 and not edge[:, :27].any() and not edge[:, 33:].any()


# --------------------------------------------------------------------------- against the plain scipy implementation


@pytest.mark.parametrize("perspective", [False, True])
def test_matches_scipy_oracle_iteration_for_iteration(perspective):
    K = Intrinsics.from_fov(48, 40, 60.0)
    _depth, normals, hit = render(K, (Sphere((0.2, 0.0, 1.6), 0.35), Plane((0.3, -0.2, 1.0), 2.2)))
    if not perspective:
        normals = orthographic_surface(40, 48)[1]
        hit = np.ones((40, 48), bool)
        hit[5:9, 10:30] = False  # a hole
    result = integrate(normals, hit, K if perspective else None, mode="reference", max_iter=60)
    oracle = integrate_oracle(normals, hit, K.matrix if perspective else None, max_iter=60)
    assert result.iterations == len(oracle.energies)
    np.testing.assert_allclose(result.energies, oracle.energies, rtol=1e-9)
    np.testing.assert_array_equal(result.cg_iterations, oracle.cg_iterations)
    np.testing.assert_allclose(result.depth[hit], oracle.depth[hit], rtol=1e-9)


def test_prior_weight_matches_oracle_raw_lambda():
    K = Intrinsics.from_fov(40, 32, 60.0)
    depth, normals, hit = render(K, (Sphere((0.0, 0.0, 1.5), 0.4), Plane((0, 0, 1), 2.5)))
    prior = depth * (1 + 0.02 * np.sin(np.arange(depth.size).reshape(depth.shape)))
    result = integrate(normals, hit, K, depth_prior=prior, prior_weight=1e-3, mode="reference")
    # The scale-free weight is λ = prior_weight * mean(ñz_v² + ñz_h²) (documented in integrate).
    v, u = np.nonzero(hit)
    n = normals[hit]
    cross = (K.cy - v) * -n[:, 1] + (u - K.cx) * n[:, 0]
    lam = 1e-3 * np.mean((cross + K.fy * n[:, 2]) ** 2 + (cross + K.fx * n[:, 2]) ** 2)
    # integrate solves for log-depth minus the median log prior (documented): give the oracle that unit.
    unit = np.exp(np.median(np.log(prior[hit])))
    oracle = integrate_oracle(normals, hit, K.matrix, depth_prior=prior / unit, prior_lambda=lam)
    assert result.iterations == len(oracle.energies)
    np.testing.assert_allclose(result.depth[hit], unit * oracle.depth[hit], rtol=1e-8)


def test_prior_result_does_not_depend_on_the_depth_unit():
    K = Intrinsics.from_fov(40, 32, 60.0)
    depth, normals, hit = render(K, (Sphere((0.0, 0.0, 1.5), 0.4), Plane((0, 0, 1), 2.5)))
    prior = depth * (1 + 0.01 * np.cos(np.arange(40) / 4.0))[None, :]
    metres = integrate(normals, hit, K, depth_prior=prior, prior_weight=1e-2)
    millimetres = integrate(normals, hit, K, depth_prior=prior * 1000, prior_weight=1e-2)
    np.testing.assert_allclose(millimetres.depth[hit], 1000 * metres.depth[hit], rtol=1e-6)


def test_torch_backend_matches_numba():
    _depth, normals, left = step_scene()
    mask = np.ones(left.shape, bool)
    mask[10:14, 40:50] = False
    cpu = integrate(normals, mask, mode="reference")
    torch_cpu = integrate(normals, mask, mode="reference", device="cpu")
    assert cpu.iterations == torch_cpu.iterations
    np.testing.assert_array_equal(cpu.cg_iterations, torch_cpu.cg_iterations)
    np.testing.assert_allclose(cpu.depth[mask], torch_cpu.depth[mask], rtol=1e-9)
    np.testing.assert_allclose(cpu.weight_up[mask], torch_cpu.weight_up[mask], atol=1e-9)


# --------------------------------------------------------------------------- depth prior


@pytest.mark.parametrize("perspective", [False, True])
def test_prior_pulls_toward_the_prior_as_its_weight_grows(perspective):
    K = Intrinsics.from_fov(48, 40, 55.0)
    if perspective:
        depth, normals, hit = render(K, (Sphere((0.0, 0.0, 1.5), 0.45), Plane((0, 0, 1), 2.5)))
    else:
        depth, normals = orthographic_surface(40, 48)
        hit = np.ones(depth.shape, bool)
    prior = depth + (0.05 if perspective else 3.0) * np.cos(np.arange(depth.shape[1]) / 3.0)[None, :]
    distances = []
    for weight in (1e-4, 1e-2, 1.0, 100.0):
        result = integrate(normals, hit, K if perspective else None, depth_prior=prior, prior_weight=weight)
        distances.append(np.abs(result.depth[hit] - prior[hit]).mean())
    assert all(a > b for a, b in itertools.pairwise(distances))
    assert distances[-1] < 0.02 * np.abs(prior - depth)[hit].mean()


def test_prior_fixes_the_perspective_scale():
    K = Intrinsics.from_fov(48, 40, 55.0)
    depth, normals, hit = render(K, (Sphere((0.0, 0.0, 1.5), 0.45),))
    result = integrate(normals, hit, K, depth_prior=depth * 1.01, prior_weight=1e-3)
    inner = binary_erosion(hit, iterations=3)
    np.testing.assert_allclose(result.depth[inner] / depth[inner], 1.01, rtol=3e-3)
    assert np.median(result.depth[hit] / depth[hit]) == pytest.approx(1.01, rel=1e-3)


# --------------------------------------------------------------------------- DiLiGenT (reference data)


@pytest.mark.parametrize("name", DILIGENT)
def test_diligent_reference_mode_reproduces_reference(name):
    data = read_bini_folder(shared_path("diligent", name))
    gt = np.load(shared_path("diligent", name, "depth_gt.npz"))["depth_gt"]
    made, iterations, energy = DILIGENT[name]
    result = integrate(data.normals, data.mask, data.intrinsics, max_iter=100, mode="reference")
    assert result.iterations == iterations
    assert result.energies[-1] == pytest.approx(energy, rel=1e-6)
    assert made_after_median_ratio(result.depth, gt) == pytest.approx(made, rel=2e-3)


@pytest.mark.parametrize("name", DILIGENT)
def test_diligent_fast_mode_within_five_percent(name):
    data = read_bini_folder(shared_path("diligent", name))
    gt = np.load(shared_path("diligent", name, "depth_gt.npz"))["depth_gt"]
    result = integrate(data.normals, data.mask, data.intrinsics, max_iter=100)
    assert made_after_median_ratio(result.depth, gt) <= 1.05 * DILIGENT[name][0]
    assert abs(result.iterations - DILIGENT[name][1]) <= 2


# --------------------------------------------------------------------------- input handling


def test_bad_inputs_fail_with_clear_errors():
    _, normals = orthographic_surface(10, 12)
    with pytest.raises(ValueError, match="mask is empty"):
        integrate(normals, np.zeros((10, 12), bool))
    with pytest.raises(ValueError, match="expected shape"):
        integrate(normals, np.ones((10, 11), bool))
    with pytest.raises(ValueError, match="expected shape"):
        integrate(normals[..., :2])
    bad = normals.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        integrate(bad)
    bad[3, 4] = 0.0
    with pytest.raises(ValueError, match="zero-length"):
        integrate(bad)
    with pytest.raises(ValueError, match="intrinsics are for"):
        integrate(normals, intrinsics=Intrinsics.from_fov(20, 10, 60))
    with pytest.raises(ValueError, match="without depth_prior"):
        integrate(normals, prior_weight=1.0)
    with pytest.raises(ValueError, match="mode"):
        integrate(normals, mode="exact")
    # NaN outside the mask is ignored, exactly.
    mask = np.ones((10, 12), bool)
    mask[3, 4] = False
    bad[3, 4] = np.nan
    clean = normals.copy()
    clean[3, 4] = (0, 0, -1)
    np.testing.assert_array_equal(integrate(bad, mask).depth, integrate(clean, mask).depth)


def test_fronto_parallel_normals_give_a_flat_depth():
    normals = np.zeros((12, 10, 3))
    normals[..., 2] = -1.0  # b = 0: zero energy from the start
    for intrinsics in (None, Intrinsics.from_fov(10, 12, 60.0)):
        result = integrate(normals, intrinsics=intrinsics)
        assert result.converged and np.ptp(result.depth) < 1e-12


def test_isolated_pixels_get_nan_and_do_not_disturb_the_rest():
    _, normals = orthographic_surface(20, 20)
    mask = np.zeros((20, 20), bool)
    mask[2:15, 2:15] = True
    with_island = mask.copy()
    with_island[18, 18] = True
    a = integrate(normals, mask)
    b = integrate(normals, with_island)
    assert np.isnan(b.depth[18, 18])
    np.testing.assert_allclose(
        a.depth[mask] - np.median(a.depth[mask]), b.depth[mask] - np.median(b.depth[mask]), atol=1e-3
    )


def test_non_unit_normals_are_used_as_given():
    _, normals = orthographic_surface(16, 16)
    longer = normals * np.linspace(0.9, 1.1, 16)[None, :, None]
    ours = integrate(longer, mode="reference")
    oracle = integrate_oracle(longer, np.ones((16, 16), bool))
    np.testing.assert_allclose(ours.depth, oracle.depth, rtol=1e-9)
    renormalised = integrate(normals, mode="reference")
    assert np.abs(renormalised.depth - ours.depth).max() > 1e-3


# --------------------------------------------------------------------------- folders


@pytest.mark.parametrize("bits", [8, 16])
def test_read_bini_folder_round_trip(tmp_path, bits):
    _, normals = orthographic_surface(12, 14)
    write_normals(tmp_path / "normal_map.png", normals, "opengl", bits=bits)
    data = read_bini_folder(tmp_path)
    assert data.intrinsics is None and data.mask.all()
    np.testing.assert_allclose(data.normals, normals, atol=1.0 / (2**bits - 1) + 1e-9)
    K = np.array([[30.0, 0, 6.5], [0, 31.0, 5.5], [0, 0, 1]])
    np.savetxt(tmp_path / "K.txt", K)
    assert read_bini_folder(tmp_path).intrinsics == Intrinsics(30.0, 31.0, 6.5, 5.5, 14, 12)


def test_read_diligent_folder():
    data = read_bini_folder(shared_path("diligent", "cow"))
    assert data.normals.shape == (512, 612, 3) and data.mask.sum() == 25776
    assert data.intrinsics.cy == 255.125 and data.intrinsics.fx == pytest.approx(3772.0775)
    # OpenGL -> OpenCV: visible surfaces face the camera (z < 0) in the toolkit's frame.
    assert np.mean(data.normals[data.mask][:, 2] < 0) > 0.99


def test_missing_normal_map_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match=r"normal_map\.png"):
        read_bini_folder(tmp_path)
