"""Validation during training (spec R7): the held-out samples predicted by the code path that predicts
after export (:class:`geowizard.GeoWizardPipeline`), scored per domain, with an image grid.

Depth is scored after least-squares scale and shift (``recon.core.metrics.depth_metrics``: AbsRel, δ1),
normals by their mean angle to the ground truth, and, where the sample has a camera, the geometric
consistency of the two predictions (the paper's GC). The prediction settings are fixed (ensemble 1, one
seed), so that successive validations differ only by the weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from geowizard.output import colorize_depth
from geowizard.training.data.sample import Sample
from geowizard.training.data.transforms import nearest_resize

__all__ = ["DomainScores", "image_grid", "validate"]


@dataclass(frozen=True)
class DomainScores:
    """Means over one domain's validation samples (angles in degrees; ``gc`` NaN without cameras)."""

    domain: str
    count: int
    abs_rel: float
    delta1: float
    normal_mean: float
    gc: float

    def as_log(self) -> dict[str, float]:
        """``{"val/<domain>/<metric>": value}`` for the trackers."""
        names = ("abs_rel", "delta1", "normal_mean", "gc")
        return {f"val/{self.domain}/{name}": getattr(self, name) for name in names}


def validate(
    pipe,
    samples: Sequence[Sample],
    *,
    num_inference_steps: int = 10,
    processing_resolution: int = 768,
    seed: int = 0,
) -> tuple[list[DomainScores], list]:
    """Predict and score ``samples``; returns the scores per domain (sorted by name) and the predictions."""
    from recon.core.metrics import depth_metrics, geometric_consistency, normal_metrics

    rows: dict[str, list[tuple[float, float, float, float]]] = {}
    predictions = []
    for sample in samples:
        prediction = pipe(
            sample.rgb,
            domain=sample.domain,
            num_inference_steps=num_inference_steps,
            ensemble_size=1,
            processing_resolution=processing_resolution,
            generator=torch.Generator().manual_seed(seed),
            show_progress=False,
        )
        predictions.append(prediction)
        depth_gt = np.where(sample.valid, sample.depth, 0.0)
        depth = depth_metrics(prediction.depth, depth_gt, sample.valid)
        normal = np.nan
        if sample.normal is not None:
            normal = normal_metrics(prediction.normal, sample.normal, sample.valid).mean
        gc = np.nan
        if sample.intrinsics is not None:
            aligned = depth.scale * np.asarray(prediction.depth, np.float64) + depth.shift
            scored = sample.valid & (depth_gt > 0) & np.isfinite(aligned)
            gc = geometric_consistency(aligned, prediction.normal, sample.intrinsics, scored)
        rows.setdefault(sample.domain, []).append((depth.abs_rel, depth.delta1, normal, gc))
    scores = [
        DomainScores(domain, len(values), *(float(np.mean(column)) for column in zip(*values)))
        for domain, values in sorted(rows.items())
    ]
    return scores, predictions


def image_grid(samples: Sequence[Sample], predictions: Sequence) -> np.ndarray:
    """(rows·H, 4·W, 3) uint8: per sample, the image, the predicted depth, the predicted normals and the
    ground-truth depth (both depths in GeoWizard's colours, the truth min–max normalised over its valid pixels).

    Samples of other sizes are shown at the first sample's size (nearest neighbour).
    """
    height, width = samples[0].size
    rows = []
    for sample, prediction in zip(samples, predictions):
        truth = np.zeros(sample.size, np.float32)
        if sample.valid.any():
            low, high = sample.depth[sample.valid].min(), sample.depth[sample.valid].max()
            truth = np.where(sample.valid, (sample.depth - low) / max(high - low, 1e-12), 1.0)
        normals = (np.nan_to_num(prediction.normal_raw + 1) * 127.5).clip(0, 255).astype(np.uint8)  # GeoWizard's
        tiles = [sample.rgb, colorize_depth(prediction.depth), normals, colorize_depth(truth)]
        rows.append(np.concatenate([nearest_resize(tile, height, width) for tile in tiles], axis=1))
    return np.concatenate(rows, axis=0)
