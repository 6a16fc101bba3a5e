"""Validation scores against predictors whose errors are known (spec R7)."""

import numpy as np
import pytest

from geowizard.output import Prediction
from geowizard.training.validate import image_grid, validate
from recon.core.conventions import convert_normals
from tests.geowizard.training.conftest import scene_samples


class Oracle:
    """A stand-in pipeline that answers with the ground truth: affine-transformed depth, optionally tilted normals."""

    def __init__(self, samples, tilt_deg=0.0):
        self.truth = {s.rgb.tobytes(): s for s in samples}
        self.tilt = np.radians(tilt_deg)

    def __call__(self, rgb, *, domain, **settings):
        sample = self.truth[rgb.tobytes()]
        depth = np.where(sample.valid, 0.2 * sample.depth + 0.1, 0.5).astype(np.float32)
        # Each normal turned by the tilt towards a direction perpendicular to it.
        away = np.where(np.abs(sample.normal[..., :1]) < 0.9, [[[1.0, 0, 0]]], [[[0, 1.0, 0]]])
        side = np.cross(sample.normal, away)
        side /= np.maximum(np.linalg.norm(side, axis=2, keepdims=True), 1e-12)  # misses have no normal
        normal = (np.cos(self.tilt) * sample.normal + np.sin(self.tilt) * side).astype(np.float32)
        raw = convert_normals(normal, "opencv", "geowizard")
        return Prediction(depth, normal, raw)


def test_a_perfect_prediction_scores_zero_and_a_tilted_one_its_tilt():
    samples = scene_samples()
    scores, predictions = validate(Oracle(samples), samples)
    assert [s.domain for s in scores] == ["indoor", "object"] and [s.count for s in scores] == [2, 1]
    for domain in scores:
        assert domain.abs_rel == pytest.approx(0, abs=1e-6) and domain.delta1 == 1.0
        assert domain.normal_mean == pytest.approx(0, abs=0.05)
        assert domain.gc < 10  # fitted normals of exact depth; the fit errs only at creases and silhouettes
    (indoor, _), _ = validate(Oracle(samples, tilt_deg=7.0), samples)
    assert indoor.normal_mean == pytest.approx(7.0, abs=0.05) and indoor.abs_rel == pytest.approx(0, abs=1e-6)
    assert indoor.as_log()["val/indoor/normal_mean"] == indoor.normal_mean
    grid = image_grid(samples, predictions)
    assert grid.shape == (3 * 48, 4 * 64, 3) and grid.dtype == np.uint8
    np.testing.assert_array_equal(grid[48:96, :64], samples[1].rgb)
