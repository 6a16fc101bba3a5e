"""Shared by the training tests: a tiny SD2 base with a tiny CLIP image encoder, and three synthetic scenes."""

import numpy as np
import pytest

from geowizard.testing import save_tiny_checkpoint, save_tiny_sd2_base
from geowizard.training.config import TrainConfig
from geowizard.training.data.sample import Sample
from recon.testing.example import example_scene


@pytest.fixture(scope="session")
def tiny_config(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    base = save_tiny_sd2_base(root / "sd2")
    conditioning = save_tiny_checkpoint(root / "geowizard")  # its image_encoder/ and feature_extractor/
    return TrainConfig(base=str(base), image_encoder=str(conditioning), image_embed_dim=32, resolution=(48, 64))


def scene_samples() -> list[Sample]:
    """Three synthetic scenes at 64x48 with exact depth and normals (invalid where nothing is hit)."""
    samples = []
    for scene, domain in (("floor", "indoor"), ("room", "indoor"), ("object", "object")):
        rendered = example_scene(64, 48, scene=scene)
        valid = np.isfinite(rendered.depth_true)
        depth = np.nan_to_num(rendered.depth_true).astype(np.float32)
        samples.append(Sample(rendered.image, depth, rendered.normals_cv, valid, domain, scene, rendered.intrinsics))
    return samples
