"""Depth-normal fusion: the noise test that picks the regime, the warm start, and the regimes on real data."""

import numpy as np
import pytest

from recon.core.bini import integrate
from recon.core.camera import Intrinsics
from recon.core.fusion import NOISY_CUE_RATIO, cue_noise_ratio, fuse
from recon.core.normals import angular_error_deg, normals_from_depth
from recon.testing.synthetic import SCENES, render, tilt_normals


@pytest.fixture(scope="module")
def room():
    K = Intrinsics.from_fov(192, 144, 60.0)
    depth, normals, hit = render(K, SCENES["room"])
    return K, depth, normals, hit


def test_white_normal_noise_has_as_much_curl_as_divergence(room):
    K, depth, normals, hit = room
    noisy = tilt_normals(normals, 5.0, seed=3)
    # The exact depth has no noise of its own: the ratio is that of white noise on the normals alone.
    assert 0.5 < cue_noise_ratio(noisy, depth, hit, K) < 1.0


def test_a_noisy_cue_beside_accurate_normals_is_recognised(room):
    K, depth, normals, hit = room
    rng = np.random.default_rng(0)
    noisy_depth = depth * (1 + 0.002 * rng.normal(size=depth.shape))
    slightly_tilted = tilt_normals(normals, 0.5, seed=1)
    assert cue_noise_ratio(slightly_tilted, noisy_depth, hit, K) > 5 * NOISY_CUE_RATIO
    # Exact cue and exact normals compare as equals (both noise measures at their floor), not as a
    # ratio of rounding errors.
    assert cue_noise_ratio(normals, depth, hit, K) == pytest.approx(1.0)
    assert np.isnan(cue_noise_ratio(normals, depth, np.zeros_like(hit), K))


def test_orthographic_ratio_uses_depth_gradients():
    rows, cols = np.mgrid[0:64, 0:80].astype(float)
    depth = 0.02 * cols + 0.01 * rows + 0.001 * np.sin(cols / 5)
    gradient = np.stack([np.gradient(depth, axis=1), np.gradient(depth, axis=0)], -1)
    normals = np.concatenate([gradient, -np.ones(depth.shape + (1,))], -1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    noisy = tilt_normals(normals, 3.0, seed=2)
    assert cue_noise_ratio(noisy, depth, None, None) < 1.0


def test_a_warm_start_at_the_solution_keeps_its_discontinuities(room):
    K, depth, normals, hit = room
    cold = integrate(normals, hit, K, depth_prior=depth, prior_weight=1e-6)
    warm = integrate(normals, hit, K, depth_prior=depth, prior_weight=1e-6, initial_depth=depth)
    error = lambda d: np.nanmean(np.abs(d[hit] / depth[hit] - 1))
    # BiNI's discretisation moves even exact normals off the truth; started there, it moves less and stops sooner.
    assert error(warm.depth) < error(cold.depth) and warm.iterations < cold.iterations
    with pytest.raises(ValueError, match="initial_depth must be finite"):
        integrate(normals, hit, K, initial_depth=np.where(hit, -depth, 1.0))
    with pytest.raises(ValueError, match="initial_depth is 10x10"):
        integrate(normals, hit, K, initial_depth=np.ones((10, 10)))


def test_auto_follows_the_cleaner_cue(room):
    K, depth, normals, hit = room
    noisy_normals = tilt_normals(normals, 5.0, seed=4)
    result, report = fuse(noisy_normals, hit, K, depth)
    assert report.fusion == "cue" and report.warm_start
    assert np.nanmedian(np.abs(result.depth[hit] / depth[hit] - 1)) < 2e-3
    rng = np.random.default_rng(1)
    noisy_depth = depth * (1 + 0.002 * rng.normal(size=depth.shape))
    result, report = fuse(tilt_normals(normals, 0.5, seed=5), hit, K, noisy_depth)
    assert report.fusion == "normals" and report.prior_weight < 1e-5
    # The surface has the accurate normals' shape, not the noisy cue's.
    angle = lambda d: np.nanmedian(angular_error_deg(normals_from_depth(d, K, 3)[0], normals)[hit])
    assert angle(result.depth) < 0.5 * angle(noisy_depth)
    none, report = fuse(normals, hit, K, depth, fusion="none")
    assert report.fusion == "none" and np.nanmedian(none.depth[hit] / depth[hit]) == pytest.approx(1.0, abs=1e-3)
    with pytest.raises(ValueError, match="fusion must be one of"):
        fuse(normals, hit, K, depth, fusion="magic")


# --------------------------------------------------------------------------- the regimes on real data


def diligent(name, warp, noise):
    from recon.io.maps import read_bini_folder
    from tests.conftest import shared_path

    folder = shared_path("diligent", name)
    data = read_bini_folder(folder)
    truth = np.load(folder / "depth_gt.npz")["depth_gt"].astype(np.float64)
    mask = data.mask & np.isfinite(truth)
    lo, hi = truth[mask].min(), truth[mask].max()
    rows, cols = np.mgrid[0 : mask.shape[0], 0 : mask.shape[1]] / max(mask.shape)
    smooth = np.cos(2 * np.pi * (0.8 * cols + 1.3 * rows) + 0.4)  # a smooth warp
    smooth = (smooth - smooth[mask].mean()) / np.abs(smooth - smooth[mask].mean())[mask].max()
    affine = (truth - lo) / (hi - lo) + warp * smooth + noise * np.random.default_rng(0).normal(size=mask.shape)
    return (
        np.where(mask, affine, np.nan).astype(np.float32),
        data.normals.astype(np.float32),
        mask,
        data.intrinsics,
        truth,
    )


def made(depth, truth):
    both = np.isfinite(depth) & np.isfinite(truth)
    scale = np.median(truth[both] / depth[both])
    return float(np.mean(np.abs(scale * depth[both] - truth[both])))


def reconstruct_diligent(cue, normals, mask, K, **config):
    from recon.pipeline import ReconstructionConfig, reconstruct

    return reconstruct(
        np.zeros(mask.shape + (3,), np.uint8),
        depth=cue,
        normal=normals,
        intrinsics=K,
        mask=mask,
        config=ReconstructionConfig(domain="object", **config),
    )


@pytest.mark.slow
@pytest.mark.parametrize("name", ["bear", "goblet"])
def test_accurate_normals_and_a_warped_noisy_cue_keep_the_normals_shape(name):
    cue, normals, mask, K, truth = diligent(name, 0.02, 0.005)
    fused = reconstruct_diligent(cue, normals, mask, K)
    normals_only = reconstruct_diligent(cue, normals, mask, K, fusion="none")
    old = reconstruct_diligent(cue, normals, mask, K, fusion="prior", prior_weight=1e-2)
    cue_alone = made(np.where(fused.mask, fused.depth_aligned, np.nan), truth)
    best = min(made(normals_only.depth, truth), cue_alone)
    assert fused.fusion.fusion == "normals"
    assert made(fused.depth, truth) <= 1.25 * best and made(fused.depth, truth) < made(old.depth, truth)
    if name == "goblet":  # discontinuities: the cue's piece offsets beat the normals alone
        assert made(fused.depth, truth) < made(normals_only.depth, truth)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["bear", "harvest"])
def test_accurate_normals_and_an_exact_cue_keep_the_cue(name):
    cue, normals, mask, K, truth = diligent(name, 0.0, 0.0)
    fused = reconstruct_diligent(cue, normals, mask, K)
    cue_alone = made(np.where(fused.mask, fused.depth_aligned, np.nan), truth)
    assert fused.fusion.fusion == "cue"
    assert made(fused.depth, truth) <= max(2 * cue_alone, 0.1)


def test_noisy_normals_and_a_good_cue_beat_the_old_default():
    from recon.pipeline import ReconstructionConfig, reconstruct
    from recon.testing.example import example_scene

    scene = example_scene(192, 144, scene="floor")
    hit = np.isfinite(scene.depth_true)
    normals = tilt_normals(scene.normals_cv.astype(np.float64), 5.0, seed=1).astype(np.float32)
    normals[~hit] = 0

    def run(**config):
        return reconstruct(
            scene.image,
            depth=scene.depth_affine,
            normal=normals,
            intrinsics=scene.intrinsics,
            config=ReconstructionConfig(domain=scene.domain, **config),
        )

    fused, old = run(), run(fusion="prior", prior_weight=1e-2)
    cue_alone = made(np.where(fused.mask, fused.depth_aligned, np.nan), scene.depth_true)
    assert fused.fusion.fusion == "cue"
    assert made(fused.depth, scene.depth_true) < min(made(old.depth, scene.depth_true), 1.5 * cue_alone)
