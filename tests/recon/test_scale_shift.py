import numpy as np
import pytest

from recon.core._plane_kernels import _squared_error, block_means, fit_errors, kernel_target, smooth_windows
from recon.core._scale_shift_search import _Camera, _Problem
from recon.core.camera import Intrinsics
from recon.core.normals import angular_error_deg, normals_from_depth
from recon.core.scale_shift import DOMAIN_MEDIAN_DEPTH_M, ScaleShiftConfig, fit_depth_geometry
from recon.testing.synthetic import SCENES, Sphere, render, tilt_normals
from tests.recon.scale_shift_oracle import mean_loss_deg2


def geowizard_like(scene, fov=60.0, size=(288, 216), seed=0):
    """Render a scene, distort its depth by a random affine map and normalise it to [0, 1] over the hits."""
    K = Intrinsics.from_fov(*size, fov)
    depth, normals, hit = render(K, SCENES[scene])
    rng = np.random.default_rng(seed)
    distorted = rng.uniform(0.3, 3.0) * depth + rng.uniform(-2.0, 2.0)
    lo, hi = distorted[hit].min(), distorted[hit].max()
    depth_affine = (distorted - lo) / (hi - lo)
    true_ratio = depth[hit].min() / (depth[hit].max() - depth[hit].min())  # depth = s·d̂ + t with t/s = this
    return depth_affine, normals, hit, K, depth, true_ratio


@pytest.mark.parametrize("scene", SCENES)
def test_known_focal_exact_normals_ratio_within_half_percent(scene):
    depth_affine, normals, hit, K, depth, true_ratio = geowizard_like(scene)
    fit = fit_depth_geometry(depth_affine, normals, K, mask=hit)
    assert abs(fit.shift_over_scale / true_ratio - 1) < 0.005
    assert fit.intrinsics == K and not fit.focal_estimated
    # The aligned depth is the true depth up to the gauge (a single global scale).
    ratio = fit.depth[hit] / depth[hit]
    assert ratio.std() / ratio.mean() < 0.005
    assert fit.error_deg < 3.0
    assert np.isnan(fit.error_map_deg[~hit]).all()


@pytest.mark.parametrize("scene", SCENES)
def test_known_focal_noisy_normals_ratio_within_3_percent(scene):
    depth_affine, normals, hit, K, _, true_ratio = geowizard_like(scene)
    noisy = tilt_normals(normals, 5.0, seed=5)
    fit = fit_depth_geometry(depth_affine, noisy, K, mask=hit)
    assert abs(fit.shift_over_scale / true_ratio - 1) < 0.03
    assert 4.0 < fit.error_deg < 7.0  # the fitted normals sit about 5 degrees from the noisy ones


@pytest.mark.parametrize("metric", ["spherical", "angle"])
@pytest.mark.parametrize("scene", SCENES)
def test_unknown_focal_exact_normals(scene, metric):
    depth_affine, normals, hit, _K, _, true_ratio = geowizard_like(scene, fov=60.0)
    fit = fit_depth_geometry(depth_affine, normals, None, mask=hit, config=ScaleShiftConfig(metric=metric))
    assert fit.focal_estimated
    assert abs(fit.intrinsics.fov_x_deg - 60.0) < 1.5
    assert abs(fit.shift_over_scale / true_ratio - 1) < 0.02


@pytest.mark.parametrize("scene", SCENES)
def test_unknown_focal_noisy_normals(scene):
    depth_affine, normals, hit, _K, _, true_ratio = geowizard_like(scene, fov=75.0, seed=3)
    noisy = tilt_normals(normals, 5.0, seed=7)
    fit = fit_depth_geometry(depth_affine, noisy, None, mask=hit)
    assert abs(fit.intrinsics.fov_x_deg - 75.0) < 4.0
    assert abs(fit.shift_over_scale / true_ratio - 1) < 0.05


def test_wide_angle_object_unknown_focal():
    # A close object seen at 100°: the subsampled search alone was 6-10 % off here,
    # the full-resolution refinement removes that bias.
    depth_affine, normals, hit, _K, _, true_ratio = geowizard_like("object", fov=100.0, size=(384, 288))
    fit = fit_depth_geometry(depth_affine, normals, None, mask=hit)
    assert abs(fit.intrinsics.fov_x_deg - 100.0) < 1.0
    assert abs(fit.shift_over_scale / true_ratio - 1) < 0.01


def _problem(metric="spherical", noise=5.0, size=(192, 144), stride=1):
    depth_affine, normals, hit, K, _, true_ratio = geowizard_like("object", fov=70.0, size=size)
    noisy = np.where(hit[..., None], tilt_normals(normals, noise, seed=2), [0.0, 0.0, -1.0])
    config = ScaleShiftConfig(metric=metric)
    lo, hi = depth_affine[hit].min(), depth_affine[hit].max()
    unit = (depth_affine - lo) / (hi - lo)
    camera = _Camera((size[0] - 1) / 2, (size[1] - 1) / 2, 1.0, None, size[0])  # centred, focal unknown
    problem = _Problem.subsampled(unit, noisy, hit, camera, config, stride).restricted_to_smooth(true_ratio)
    return problem, true_ratio, K


@pytest.mark.parametrize("metric", ["spherical", "angle"])
@pytest.mark.parametrize("stride", [1, 3])
def test_kernel_losses_and_gradient_match_the_torch_oracle(metric, stride):
    problem, true_ratio, K = _problem(metric, stride=stride)
    ratio, focal = 1.1 * true_ratio, 0.95 * K.fx
    oracle = lambda r, f: mean_loss_deg2(problem, r, f)
    loss, hessian, gradient = problem.gauss_newton_terms(ratio, focal)
    assert loss == pytest.approx(oracle(ratio, focal), rel=1e-6)  # sums in another order
    ratios, focals = np.array([0.5, 1.0, 2.0]) * true_ratio, np.array([0.8, 1.0]) * K.fx
    grid = problem.losses(ratios, focals)
    expected = [[oracle(r, f) for f in focals] for r in ratios]
    np.testing.assert_allclose(grid, expected, rtol=1e-6)
    # Half the gradient of the mean loss in (log ρ, log f), by central differences of the oracle.
    h = 1e-6
    numeric = [
        (oracle(ratio * np.exp(h), focal) - oracle(ratio * np.exp(-h), focal)) / (4 * h),
        (oracle(ratio, focal * np.exp(h)) - oracle(ratio, focal * np.exp(-h))) / (4 * h),
    ]
    np.testing.assert_allclose(gradient, numeric, rtol=2e-3)
    assert np.all(np.linalg.eigvalsh(hessian) > 0)


def test_newton_step_reaches_the_minimum():
    # On exact normals a Gauss-Newton step from 5 % off lands near the truth.
    problem, true_ratio, K = _problem(noise=0.0, size=(384, 288))
    ratio, focal = 1.05 * true_ratio, 1.03 * K.fx
    _, hessian, gradient = problem.gauss_newton_terms(ratio, focal)
    step = -np.linalg.solve(hessian, gradient)
    assert abs(ratio * np.exp(step[0]) / true_ratio - 1) < 0.01
    assert abs(focal * np.exp(step[1]) / K.fx - 1) < 0.01


def _errors_deg(fitted, target, spherical=True):
    constants = kernel_target(np.ascontiguousarray(target[None]))[0]
    return np.degrees(np.sqrt([_squared_error(*a, t, spherical) for a, t in zip(fitted, constants)]))


def test_spherical_error_has_no_pole_artefact():
    # A fitted normal that points at the camera has no azimuth; its rounding must not matter.
    target = np.array([[np.sin(np.radians(5.0)), 0.0, -np.cos(np.radians(5.0))]] * 9)
    fitted = [(1e-15 * np.cos(a), 1e-15 * np.sin(a), -1.0) for a in np.linspace(0, 2 * np.pi, 9)]
    np.testing.assert_allclose(_errors_deg(fitted, target), 5.0, rtol=1e-9)


def test_spherical_error_matches_the_angle_for_small_differences():
    rng = np.random.default_rng(0)
    b = rng.normal(size=(50, 3))
    b[:, 2] = -np.abs(b[:, 2])
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    a = b + 0.01 * rng.normal(size=b.shape)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip((a * b).sum(1), -1, 1)))
    np.testing.assert_allclose(_errors_deg(a, b, spherical=True), angle, rtol=0.02)
    np.testing.assert_allclose(_errors_deg(a, b, spherical=False), angle, rtol=1e-6)


def test_smooth_windows_against_a_direct_check():
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.0, 1.0, (9, 11)).cumsum(axis=1) / 11
    depth[:, 7:] += 0.5  # a depth edge between columns 6 and 7
    normals = np.broadcast_to([0.0, 0.0, -1.0], (9, 11, 3)).copy()
    normals[2, 3] = [np.sin(0.5), 0.0, -np.cos(0.5)]  # a crease at (2, 3)
    mask = np.ones((9, 11), bool)
    mask[6, 1] = False
    smooth = smooth_windows(depth, mask, normals, 1, 0.3, 0.2, np.cos(np.radians(20.0)))
    expected = np.zeros_like(mask)
    for i in range(9):
        for j in range(11):
            rows, cols = slice(max(i - 1, 0), i + 2), slice(max(j - 1, 0), j + 2)
            window = depth[rows, cols] + 0.3
            cos = normals[rows, cols] @ normals[i, j]
            expected[i, j] = (
                mask[rows, cols].all()
                and np.ptp(window) <= 0.2 * (depth[i, j] + 0.3)
                and cos.min() >= np.cos(np.radians(20.0))
            )
    np.testing.assert_array_equal(smooth, expected)
    assert not smooth[:, 6:8].any() and not smooth[1:4, 2:5].any() and not smooth[5:8, 0:3].any()


def test_block_means_and_fit_errors_against_numpy():
    rng = np.random.default_rng(2)
    values = rng.normal(size=(13, 17, 4))
    valid = rng.uniform(size=(13, 17)) > 0.2
    means, full = block_means(values, valid, 3)
    for i in range(4):
        for j in range(5):
            block = valid[3 * i : 3 * i + 3, 3 * j : 3 * j + 3]
            expected = values[3 * i : 3 * i + 3, 3 * j : 3 * j + 3][block].mean(0) if block.any() else 0.0
            np.testing.assert_allclose(means[i, j], expected, atol=1e-12)
            assert full[i, j] == block.all()
    depth_affine, normals, hit, K, _, true_ratio = geowizard_like("floor", size=(96, 72))
    errors = fit_errors(depth_affine, hit, normals, 1, true_ratio, K.fx, K.fy, K.cx, K.cy)
    fitted, ok = normals_from_depth(depth_affine + true_ratio, K, 3, mask=hit)
    np.testing.assert_array_equal(np.isfinite(errors), ok)
    np.testing.assert_allclose(errors[ok], angular_error_deg(fitted, normals)[ok], atol=1e-4)


def test_gauges():
    depth_affine, normals, hit, K, depth, _ = geowizard_like("floor")
    default = fit_depth_geometry(depth_affine, normals, K, mask=hit, domain="outdoor")
    assert np.median(default.depth[hit]) == pytest.approx(DOMAIN_MEDIAN_DEPTH_M["outdoor"], rel=1e-6)
    assert "outdoor default" in default.gauge
    given = fit_depth_geometry(depth_affine, normals, K, mask=hit, median_depth=2.0)
    assert np.median(given.depth[hit]) == pytest.approx(2.0, rel=1e-6)
    assert given.shift_over_scale == pytest.approx(default.shift_over_scale)
    row, col = np.argwhere(hit)[1000]
    anchored = fit_depth_geometry(depth_affine, normals, K, mask=hit, anchor=((row, col), float(depth[row, col])))
    np.testing.assert_allclose(anchored.depth[hit], depth[hit], rtol=0.01)
    sparse = np.full(depth.shape, np.nan)
    sparse[::17, ::13] = depth[::17, ::13]
    referenced = fit_depth_geometry(depth_affine, normals, K, mask=hit, reference_depth=sparse)
    np.testing.assert_allclose(referenced.depth[hit], depth[hit], rtol=0.01)
    np.testing.assert_allclose(referenced.scale * depth_affine + referenced.shift, referenced.depth, rtol=1e-5)


def test_bad_input():
    depth_affine, normals, hit, K, _, _ = geowizard_like("room", size=(96, 72))
    with pytest.raises(ValueError, match="at most one"):
        fit_depth_geometry(depth_affine, normals, K, median_depth=1.0, anchor=((0, 0), 1.0))
    with pytest.raises(ValueError, match="domain"):
        fit_depth_geometry(depth_affine, normals, K, domain="space")
    with pytest.raises(ValueError, match="constant"):
        fit_depth_geometry(np.ones_like(depth_affine), normals, K)
    with pytest.raises(ValueError, match="height and width"):
        fit_depth_geometry(depth_affine[:-1], normals, K)
    with pytest.raises(ValueError, match="usable"):
        fit_depth_geometry(depth_affine, normals, K, mask=np.zeros_like(hit))


# --------------------------------------------------------------------------- real captures and awkward masks

DILIGENT = ["bear", "buddha", "cat", "cow", "goblet", "harvest", "pot1", "pot2", "reading"]


def diligent_affine(name):
    """Real photometric-stereo normals with the object's ground-truth depth made affine, and the true t/s."""
    from recon.io.maps import read_bini_folder
    from tests.conftest import shared_path

    folder = shared_path("diligent", name)
    data = read_bini_folder(folder)
    depth = np.load(folder / "depth_gt.npz")["depth_gt"].astype(np.float64)
    mask = data.mask & np.isfinite(depth)
    lo, hi = depth[mask].min(), depth[mask].max()
    return np.where(mask, (depth - lo) / (hi - lo), np.nan), data.normals, mask, data.intrinsics, lo / (hi - lo)


@pytest.mark.parametrize("name", DILIGENT)
def test_diligent_known_camera_ratio_within_one_percent(name):
    depth, normals, mask, K, true_ratio = diligent_affine(name)
    fit = fit_depth_geometry(depth, normals, K, mask, domain="object")
    assert abs(fit.shift_over_scale / true_ratio - 1) < 0.01
    lo, hi = fit.shift_over_scale_interval
    assert lo <= fit.shift_over_scale <= hi and fit.focal_determined and fit.fov_interval_deg is None


@pytest.mark.parametrize("name", DILIGENT)
def test_diligent_unknown_focal_within_two_degrees_or_honestly_undetermined(name):
    # A 9.3° lab lens: outside the old 20-120° search, where the fit sat on the bound, 55 % off in t/s.
    depth, normals, mask, K, _true_ratio = diligent_affine(name)
    fit = fit_depth_geometry(depth, normals, None, mask, domain="object")
    lo, hi = fit.fov_interval_deg
    assert lo <= fit.intrinsics.fov_x_deg <= hi and not fit.at_bound
    within = abs(fit.intrinsics.fov_x_deg - K.fov_x_deg) < 2.0
    assert within or (not fit.focal_determined and lo <= K.fov_x_deg <= hi)


def blob_scene():
    """A sphere about 30 pixels across in a 640x480 frame (60° FOV)."""
    K = Intrinsics.from_fov(640, 480, 60.0)
    depth, normals, hit = render(K, (Sphere((0.1, -0.05, 3.0), 0.08),))
    true_ratio = depth[hit].min() / (depth[hit].max() - depth[hit].min())
    affine = np.where(hit, (depth - depth[hit].min()) / (depth[hit].max() - depth[hit].min()), np.nan)
    return affine, normals, hit, K, true_ratio


def test_small_object_in_a_large_frame_is_fitted_at_full_resolution():
    affine, normals, hit, K, true_ratio = blob_scene()
    assert 500 < hit.sum() < 900  # about 30 pixels across
    fit = fit_depth_geometry(affine, normals, K, hit, domain="object")
    assert abs(fit.shift_over_scale / true_ratio - 1) < 0.02
    free = fit_depth_geometry(affine, normals, None, hit, domain="object")
    # One small sphere barely constrains the focal length (the 3x3 window fit's own error on a
    # 30-pixel sphere moves the estimate): the fit must say so.
    assert not free.focal_determined


@pytest.mark.parametrize("size", [(2000, 50), (50, 2000), (10000, 50)])
def test_thin_strips_fit_without_exceptions(size):
    K = Intrinsics.from_focal(*size, 0.5 * max(size) / np.tan(np.radians(50.0)))  # 100° along the long side
    depth, normals, hit = render(K, SCENES["room"])
    affine = (depth - depth.min()) / (depth.max() - depth.min())
    fit = fit_depth_geometry(affine, normals, K, hit)
    assert np.isfinite(fit.shift_over_scale) and fit.error_deg < 10
    free = fit_depth_geometry(affine, normals, None, hit)
    lo, hi = free.fov_interval_deg
    assert lo <= free.intrinsics.fov_x_deg <= hi
    assert free.focal_determined or (not free.focal_determined and (free.at_bound or hi / lo > 1.2))


def test_identifiability_is_reported():
    depth_affine, normals, hit, K, _, _true_ratio = geowizard_like("room", fov=60.0)
    fit = fit_depth_geometry(depth_affine, normals, None, mask=hit)
    lo, hi = fit.fov_interval_deg
    assert fit.focal_determined and not fit.at_bound and lo <= 60.0 <= hi and hi - lo < 1.0
    t_lo, t_hi = fit.shift_over_scale_interval
    assert t_lo <= fit.shift_over_scale <= t_hi and fit.loss_deg2 >= 0 and fit.evaluations > 100
    assert "fov=" in repr(fit) and "array" not in repr(fit)
    known = fit_depth_geometry(depth_affine, normals, K, mask=hit)
    assert known.fov_interval_deg is None and known.focal_determined and known.evaluations < fit.evaluations


def test_too_few_usable_windows_is_a_clear_error():
    K = Intrinsics.from_fov(64, 48, 60.0)
    depth, normals, hit = render(K, SCENES["room"])
    checker = (np.indices(hit.shape).sum(0) % 2 == 0) & hit  # no pixel has a full window
    with pytest.raises(ValueError, match="no pixel has a usable depth window"):
        fit_depth_geometry(depth, normals, None, checker)
