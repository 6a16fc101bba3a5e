import numpy as np
import pytest

from recon.core.camera import Intrinsics
from recon.core.metrics import depth_metrics, geometric_consistency, normal_metrics
from recon.testing.synthetic import Paraboloid, render

K = Intrinsics.from_fov(96, 72, 60.0)


def _gt_depth():
    return np.random.default_rng(0).uniform(1.0, 4.0, (72, 96))


def test_depth_metrics_after_scale_shift_alignment_are_exact():
    gt = _gt_depth()
    pred = (gt - 0.7) / 3.0  # an affine-distorted prediction
    m = depth_metrics(pred, gt)
    assert m.scale == pytest.approx(3.0) and m.shift == pytest.approx(0.7)
    assert m.abs_rel == pytest.approx(0.0, abs=1e-12) and m.rmse == pytest.approx(0.0, abs=1e-12)
    assert (m.delta1, m.delta2, m.delta3) == (1.0, 1.0, 1.0)


def test_depth_metrics_without_alignment_match_hand_computation():
    gt = _gt_depth()
    pred = gt * 1.3
    pred[:, :48] = gt[:, :48] * 1.1
    m = depth_metrics(pred, gt, alignment="none")
    assert m.abs_rel == pytest.approx(0.2)
    assert m.delta1 == pytest.approx(0.5)  # 1.3 fails 1.25, 1.1 passes
    assert m.delta2 == 1.0
    assert m.rmse == pytest.approx(np.sqrt(np.mean((pred - gt) ** 2)))
    median = depth_metrics(pred[:, :48], gt[:, :48], alignment="median")
    assert median.scale == pytest.approx(1 / 1.1) and median.abs_rel == pytest.approx(0.0, abs=1e-12)


def test_depth_metrics_mask_and_invalid_gt():
    gt = _gt_depth()
    gt[0, :] = np.nan
    gt[1, :] = 0.0
    pred = gt * 2.0
    pred[5:, :] = 99.0
    mask = np.zeros(gt.shape, bool)
    mask[:5] = True
    m = depth_metrics(pred, gt, mask, alignment="median")
    assert m.count == 3 * 96 and m.abs_rel == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="alignment"):
        depth_metrics(pred, gt, alignment="mean")


def test_normal_metrics_for_known_rotation():
    n = np.zeros((10, 10, 3))
    n[..., 2] = -1.0
    angles = np.where(np.arange(100).reshape(10, 10) < 50, 10.0, 25.0)
    tilted = np.stack([np.sin(np.radians(angles)), np.zeros_like(angles), -np.cos(np.radians(angles))], -1)
    m = normal_metrics(tilted, n)
    assert m.mean == pytest.approx(17.5) and m.median == pytest.approx(17.5)
    assert (m.within_11_25, m.within_22_5, m.within_30) == (0.5, 0.5, 1.0)
    zero = tilted.copy()
    zero[0] = 0
    assert normal_metrics(zero, n).count == 90


def test_geometric_consistency_zero_for_consistent_and_angle_for_tilted():
    depth, normals, hit = render(K, [Paraboloid((0.0, 0.0, 2.0), 0.3)])
    affine = (depth - 1.0) / 2.5
    aligned = depth_metrics(affine, depth, hit).scale * affine + depth_metrics(affine, depth, hit).shift
    gc = geometric_consistency(aligned, normals, K, hit)
    assert gc < 0.2
    c, s = np.cos(np.radians(8.0)), np.sin(np.radians(8.0))
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    tilted = normals @ rot.T
    expected = np.degrees(np.arccos(np.clip(np.sum(normals * tilted, -1), -1, 1)))[hit].mean()
    assert 5.0 < expected < 8.0  # vectors off the rotation plane tilt less than 8°
    assert geometric_consistency(aligned, tilted, K, hit) == pytest.approx(expected, abs=0.2)
