"""GeoWizard run live inside an evaluation: the one place :mod:`recon.evaluation` reaches the predictor.

Each sample is predicted from its decoded frame (the KITTI crop included)
with the sample's domain and the run's seed, so results do not depend on the
order of the samples or on how a split is sharded; the reference CLI seeds
once per run instead, so the two cannot agree bit for bit. The pipeline is
loaded on the first sample that needs a prediction and shared by all seeds:
a resumed or re-scored run whose predictions are saved loads no model.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import replace

from recon.evaluation.predictions import Maps, PredictionInfo
from recon.evaluation.runs import Source
from recon.evaluation.samples import Sample

#: The paper's settings (authors, GeoWizard issues #14, #17, #36): 50 steps, ensemble 10, 768 px, seeds 0–4.
PAPER_PRESET = {"num_inference_steps": 50, "ensemble_size": 10, "processing_resolution": 768}
PAPER_SEEDS = (0, 1, 2, 3, 4)


def paper_config(config):
    """``config`` with the ``geowizard-paper`` preset's steps, ensemble and resolution."""
    return replace(config, **PAPER_PRESET)


def geowizard_sources(config, seeds: tuple[int, ...]) -> list[Source]:
    """One :class:`~recon.evaluation.runs.Source` per seed, predicting with GeoWizard as ``config`` describes.

    Parameters
    ----------
    config : geowizard.config.PredictorConfig
    seeds : tuple of int
    """
    sources = []
    for seed in seeds:
        seeded = replace(config, seed=seed)
        sources.append(Source(predict=geowizard_predictor(seeded), info=prediction_info(seeded)))
    return sources


def geowizard_predictor(config) -> Callable[[Sample], Maps]:
    """``predict(sample) -> Maps``: GeoWizard on a decoded sample with its domain and ``config``'s seed."""

    def predict(sample: Sample) -> Maps:
        prediction = _pipeline(replace(config, seed=0))(sample.rgb, **config.call_options(sample.domain))
        return Maps(prediction.depth, prediction.normal)

    return predict


def prediction_info(config) -> PredictionInfo:
    """What GeoWizard's maps are (metric-free depth, OpenCV normals) and the settings that made them."""
    return PredictionInfo(
        depth_kind="depth",
        normal_convention="opencv",
        predictor=f"GeoWizard {config.model_version}",
        settings={**config.settings(), "per_image_seeding": True},
    )


@functools.cache
def _pipeline(config):
    """One pipeline per process and checkpoint, shared by every seed (the seed is not part of the key)."""
    return config.load_pipeline(progress=False)
