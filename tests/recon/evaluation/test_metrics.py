"""The protocol metrics and alignments against Marigold's own outputs, an independent implementation and hand values."""

from __future__ import annotations

import numpy as np
import pytest

from recon.core.camera import Intrinsics
from recon.core.metrics import (
    DEPTH_METRICS,
    NORMAL_METRICS,
    PooledNormalErrors,
    depth_errors,
    depth_metrics,
    geometric_consistency,
    normal_error_map,
    normal_stats,
)
from recon.evaluation.alignment import align_depth, subsample_columns
from tests.conftest import shared_path
from tests.recon.evaluation import oracle

MARIGOLD_DEPTH = ("abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "delta1", "delta2", "delta3", "silog")


def _cases(npz):
    return sorted({key.split("/")[0] for key in npz.files})


def random_depth_case(rng, shape=(48, 64), cap=10.0):
    gt = rng.uniform(0.5, cap, shape)
    valid = rng.random(shape) > 0.2
    pred = (gt - rng.uniform(-1, 1)) / rng.uniform(0.3, 3) + rng.normal(0, 0.3, shape)
    pred[~valid] = rng.uniform(-50, 50, int((~valid).sum()))
    gt[~valid] = 0
    return pred, gt, valid


def test_depth_matches_marigolds_own_outputs():
    data = np.load(shared_path("eval_parity", "depth_marigold.npz"))
    for case in _cases(data):
        get = lambda name: data[f"{case}/{name}"]
        aligned = align_depth(
            get("pred"), get("gt"), get("valid"), min_depth=float(get("min_depth")), max_depth=float(get("max_depth"))
        )
        assert aligned.scale == pytest.approx(float(get("scale")), rel=1e-9), case
        assert aligned.shift == pytest.approx(float(get("shift")), rel=1e-9, abs=1e-12), case
        ours = depth_errors(aligned.depth, get("gt"), get("valid"))
        for name in MARIGOLD_DEPTH:
            assert abs(ours[name] - float(get(f"marigold_{name}"))) <= 1e-6, (case, name)


def test_normals_match_marigolds_own_rounded_outputs():
    data = np.load(shared_path("eval_parity", "normal_marigold.npz"))
    for case in _cases(data):
        gt, pred = data[f"{case}/gt_hwc"], data[f"{case}/pred_hwc"]
        valid = np.linalg.norm(gt, axis=-1) > 0
        ours = normal_stats(normal_error_map(pred[valid], gt[valid]))
        for name in NORMAL_METRICS:
            assert abs(ours[name] - float(data[f"{case}/marigold_{name}"])) <= 5.1e-5, (case, name)
        rounded = normal_stats(normal_error_map(pred[valid], gt[valid]), decimals=4)
        for name in NORMAL_METRICS:
            assert rounded[name] == pytest.approx(float(data[f"{case}/marigold_{name}"]), abs=1e-9), (case, name)


@pytest.mark.parametrize("seed", range(20))
def test_depth_equals_the_independent_implementation(seed):
    rng = np.random.default_rng(seed)
    pred, gt, valid = random_depth_case(rng)
    max_resolution = 32 if seed % 2 else None
    aligned = align_depth(pred, gt, valid, min_depth=1e-3, max_depth=10.0, max_resolution=max_resolution)
    expected_depth, s, t = oracle.align(pred, gt, valid, 1e-3, 10.0, max_resolution)
    assert aligned.scale == pytest.approx(s, rel=1e-9)
    assert aligned.shift == pytest.approx(t, rel=1e-9, abs=1e-12)
    ours, expected = depth_errors(aligned.depth, gt, valid), oracle.depth(expected_depth, gt, valid)
    assert set(ours) == set(DEPTH_METRICS)
    for name in DEPTH_METRICS:
        assert abs(ours[name] - expected[name]) <= 1e-6, name


@pytest.mark.parametrize("seed", range(10))
def test_normals_equal_the_independent_implementation(seed):
    rng = np.random.default_rng(100 + seed)
    gt = rng.normal(size=(40, 50, 3))
    gt /= np.linalg.norm(gt, axis=-1, keepdims=True)
    gt[rng.random((40, 50)) < 0.1] = 0
    pred = gt + rng.normal(0, rng.uniform(0.001, 0.5), gt.shape)
    pred[rng.random((40, 50)) < 0.05] = 0  # zero-length predictions score 90°
    valid = np.linalg.norm(gt, axis=-1) > 0
    errors = normal_error_map(pred[valid], gt[valid])
    expected_errors = oracle.normal_errors(pred, gt)
    np.testing.assert_allclose(errors, expected_errors, atol=1e-9)
    ours, expected = normal_stats(errors), oracle.normal(expected_errors)
    for name in NORMAL_METRICS:
        assert abs(ours[name] - expected[name]) <= 1e-6, name


def test_subsampling_is_marigolds_columns_only_nearest():
    import torch

    rng = np.random.default_rng(3)
    for height, width, resolution in [(40, 60, 32), (7, 13, 5), (4032, 60, 1024), (100, 333, 99)]:
        x = rng.random((height, width))
        expected = torch.nn.Upsample(scale_factor=float(min(resolution / height, resolution / width)), mode="nearest")(
            torch.as_tensor(x)[None]
        )[0].numpy()
        np.testing.assert_array_equal(subsample_columns(x, resolution), expected)


def test_clipping_after_alignment_and_the_known_non_parity_of_recon_metrics():
    """recon.core.metrics does not clip to the benchmark range; the protocol does, so above-cap pixels change AbsRel."""
    rng = np.random.default_rng(7)
    gt = rng.uniform(0.5, 10, (48, 64))
    valid = np.ones_like(gt, dtype=bool)
    pred = gt.copy()
    pred[:2] = 14.0  # 4 % of the pixels are predicted beyond the 10 m cap
    protocol = align_depth(pred, gt, valid, min_depth=1e-3, max_depth=10.0)
    assert protocol.depth.max() == 10.0
    clipped = depth_errors(protocol.depth, gt, valid)["abs_rel"]
    unclipped = depth_metrics(pred, gt, valid).abs_rel
    assert abs(clipped - unclipped) > 1e-4
    by_hand = np.abs(np.clip(protocol.scale * pred + protocol.shift, 1e-3, 10) - gt) / gt
    assert clipped == pytest.approx(by_hand.mean(), abs=1e-12)


def test_disparity_alignment_recovers_depth_from_an_affine_disparity():
    rng = np.random.default_rng(2)
    gt = rng.uniform(1, 5, (20, 30))
    disparity = 3.0 / gt + 0.2
    aligned = align_depth(disparity, gt, gt > 0, method="least_square_disparity", min_depth=1e-3, max_depth=10)
    np.testing.assert_allclose(aligned.depth, gt, rtol=1e-9)
    assert depth_errors(aligned.depth, gt, gt > 0)["abs_rel"] < 1e-9
    # read as depth instead, the same file gives a negative scale: the tell of a disparity declared as depth
    assert align_depth(disparity, gt, gt > 0, min_depth=1e-3, max_depth=10).scale < 0


def test_polyfit_median_and_none():
    gt = np.linspace(1, 9, 200).reshape(10, 20)
    valid = np.ones_like(gt, dtype=bool)
    polyfit = align_depth(0.5 * gt - 1, gt, valid, method="polyfit", min_depth=1e-3, max_depth=10)
    assert (polyfit.scale, polyfit.shift) == pytest.approx((2.0, 2.0))
    few = np.zeros_like(valid)
    few.flat[:10] = True  # 10 pixels are not enough for polyfit: identity
    assert align_depth(gt, gt, few, method="polyfit", min_depth=1e-3, max_depth=10).scale == 1.0
    median = align_depth(gt / 4, gt, valid, method="median", min_depth=1e-3, max_depth=10)
    assert (median.scale, median.shift) == (4.0, 0.0)
    raw = align_depth(gt * 2, gt, valid, method="none", min_depth=1e-3, max_depth=10)
    assert raw.scale == 1.0 and raw.depth.max() == 10.0


def test_normal_errors_by_hand():
    """Half the pixels rotated by exactly 10°: mean 5°; zero and NaN predictions: 90°."""
    gt = np.tile([0.0, 0.0, -1.0], (100, 1))
    angle = np.radians(10)
    rotated = np.array([np.sin(angle), 0.0, -np.cos(angle)])
    pred = gt.copy()
    pred[:50] = rotated
    errors = normal_error_map(pred, gt)
    assert normal_stats(errors)["mean"] == pytest.approx(5.0, abs=1e-9)
    assert normal_stats(errors)["a11_25"] == 100.0 and normal_stats(errors)["a5"] == 50.0
    pred[:2] = 0.0
    pred[2] = np.nan
    assert normal_error_map(pred[:3], gt[:3]).tolist() == [90.0, 90.0, 90.0]


def test_pooled_differs_from_per_image_when_counts_differ():
    """Image A: 1 pixel at 10°; image B: 3 pixels at 0°. Per image: (10 + 0) / 2 = 5°; pooled: 10 / 4 = 2.5°."""
    a, b = np.array([10.0]), np.zeros(3)
    per_image = np.mean([normal_stats(a)["mean"], normal_stats(b)["mean"]])
    pooled = PooledNormalErrors()
    pooled.add(a)
    pooled.add(b)
    assert per_image == 5.0
    assert pooled.stats()["mean"] == 2.5
    assert pooled.stats()["a5"] == 75.0


def test_pooled_statistics_equal_the_concatenated_errors_and_merge_across_shards():
    rng = np.random.default_rng(5)
    images = [np.abs(rng.normal(0, 15, rng.integers(50, 4000))) for _ in range(12)]
    first, second = PooledNormalErrors(), PooledNormalErrors()
    for i, errors in enumerate(images):
        (first if i % 2 else second).add(errors)
    merged = PooledNormalErrors.from_arrays((first + second).to_arrays())
    exact = normal_stats(np.concatenate(images))
    pooled = merged.stats()
    for name in NORMAL_METRICS:
        tolerance = PooledNormalErrors.BIN_DEG / 2 if name == "median" else 1e-9
        assert pooled[name] == pytest.approx(exact[name], abs=tolerance), name


def test_geometric_consistency_of_a_consistent_plane_is_zero():
    K = Intrinsics(fx=100, fy=100, cx=31.5, cy=23.5, width=64, height=48)
    cols = np.mgrid[0:48, 0:64][1].astype(float)
    # the plane z = 2 + 0.01·x_cam, expressed per pixel: z = 2 / (1 - 0.01 (u - cx) / fx)
    depth = 2.0 / (1 - 0.01 * (cols - K.cx) / K.fx)
    normal = np.array([0.01, 0.0, -1.0]) / np.hypot(0.01, 1.0)
    normals = np.broadcast_to(normal, (48, 64, 3))
    valid = np.ones((48, 64), dtype=bool)
    assert geometric_consistency(depth, normals, K, valid) < 1e-5
    tilted = np.broadcast_to(np.array([0.0, np.sin(0.2), -np.cos(0.2)]), (48, 64, 3))
    assert geometric_consistency(depth, tilted, K, valid) == pytest.approx(
        np.degrees(np.arccos(np.dot(normal, tilted[0, 0]))), abs=1e-4
    )


def test_underdetermined_fits_take_lstsqs_minimum_norm_solution_as_marigold_does():
    gt = np.full((4, 5), 3.0)
    pred = np.arange(20.0).reshape(4, 5)
    one = np.zeros((4, 5), dtype=bool)
    one[2, 3] = True
    aligned = align_depth(pred, gt, one, min_depth=1e-3, max_depth=10.0)
    p = pred[2, 3]
    expected = np.array([p, 1.0]) * 3.0 / (p * p + 1)  # the minimum-norm (s, t) with s·p + t = 3
    assert (aligned.scale, aligned.shift) == pytest.approx(tuple(expected), rel=1e-12)
    assert depth_errors(aligned.depth, gt, one)["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    constant = align_depth(
        np.full((4, 5), 2.0),
        gt + np.arange(20.0).reshape(4, 5) / 10,
        np.ones((4, 5), bool),
        min_depth=1e-3,
        max_depth=10.0,
    )
    assert constant.scale * 2.0 + constant.shift == pytest.approx(np.mean(gt + np.arange(20.0).reshape(4, 5) / 10))
    with pytest.raises(ValueError, match="at least 1 valid pixel"):
        align_depth(pred, gt, np.zeros((4, 5), dtype=bool), min_depth=1e-3, max_depth=10.0)


def test_a_negative_scale_is_kept_not_replaced_by_median_scaling():
    rng = np.random.default_rng(11)
    gt = rng.uniform(1, 9, (30, 40))
    aligned = align_depth(10.0 - gt, gt, np.ones_like(gt, dtype=bool), min_depth=1e-3, max_depth=10.0)
    assert aligned.scale == pytest.approx(-1.0) and aligned.shift == pytest.approx(10.0)
    polyfit = align_depth(10.0 - gt, gt, np.ones_like(gt, dtype=bool), method="polyfit", min_depth=1e-3, max_depth=10)
    assert polyfit.scale == pytest.approx(-1.0)  # Metric3D would fall back to the median; the protocol does not
