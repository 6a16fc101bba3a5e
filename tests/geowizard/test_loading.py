import shutil

import pytest

from geowizard.loading import DEFAULT_REPO_ID, DEFAULT_REVISION, CheckpointNotFoundError, resolve_checkpoint
from geowizard.pipeline import GeoWizardPipeline
from geowizard.attention import uses_joint_attention


def fake_cache(cache, checkpoint, repo_id=DEFAULT_REPO_ID, revision=DEFAULT_REVISION):
    """Lay out ``checkpoint`` as the Hugging Face cache stores a snapshot of ``repo_id`` at ``revision``."""
    repo = cache / ("models--" + repo_id.replace("/", "--"))
    shutil.copytree(checkpoint, repo / "snapshots" / revision)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(revision)
    return cache


def test_local_folder_loads_with_joint_attention(tiny_v1_path):
    pipe = GeoWizardPipeline.from_pretrained(tiny_v1_path, device="cpu")
    assert uses_joint_attention(pipe.unet) and pipe.config.version == "v1"
    assert pipe.unet.config.in_channels == 8 and pipe.unet.config.class_embed_type == "projection"


def test_hub_id_resolves_from_the_cache_offline_at_the_pinned_revision(tiny_v1_path, tmp_path, monkeypatch):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    cache = fake_cache(tmp_path / "hub", tiny_v1_path)
    pipe = GeoWizardPipeline.from_pretrained(DEFAULT_REPO_ID, device="cpu", cache_dir=cache)
    assert uses_joint_attention(pipe.unet)
    root = resolve_checkpoint(DEFAULT_REPO_ID, ["unet"], revision=DEFAULT_REVISION, cache_dir=cache)
    assert root.name == DEFAULT_REVISION


def test_missing_checkpoint_explains_how_to_download(tmp_path, monkeypatch):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(CheckpointNotFoundError, match="hf download lemonaddie/geowizard --revision 85be565"):
        GeoWizardPipeline.from_pretrained(cache_dir=tmp_path / "empty")


def test_folder_in_the_wrong_layout_is_rejected(tmp_path, tiny_v1_path):
    partial = tmp_path / "partial"
    shutil.copytree(tiny_v1_path, partial)
    shutil.rmtree(partial / "image_encoder")
    with pytest.raises(CheckpointNotFoundError, match="lacks image_encoder"):
        GeoWizardPipeline.from_pretrained(partial)
    with pytest.raises(CheckpointNotFoundError, match="no such checkpoint folder"):
        GeoWizardPipeline.from_pretrained(tmp_path / "nowhere")
    with pytest.raises(CheckpointNotFoundError, match="lacks unet_v2"):
        GeoWizardPipeline.from_pretrained(tiny_v1_path, version="v2")


def test_released_model_index_and_scheduler_config(tiny_v1_path):
    import json

    index = json.loads((tiny_v1_path / "model_index.json").read_text())
    assert index["_class_name"] == "DepthNormalEstimationPipeline"
    assert index["unet"] == ["diffusers", "UNet2DConditionModel"]
    scheduler = json.loads((tiny_v1_path / "scheduler" / "scheduler_config.json").read_text())
    assert scheduler["prediction_type"] == "v_prediction" and scheduler["steps_offset"] == 1
    assert "timestep_spacing" not in scheduler  # the release relies on diffusers' default, "leading"


def test_cache_is_used_first_and_an_unreachable_hub_fails_fast(tiny_v1_path, tmp_path, monkeypatch):
    import time

    import huggingface_hub.constants

    import geowizard.loading as loading

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(loading, "_reachable", lambda endpoint: False)
    cache = fake_cache(tmp_path / "hub", tiny_v1_path)
    assert resolve_checkpoint(DEFAULT_REPO_ID, ["unet"], revision=DEFAULT_REVISION, cache_dir=cache).is_dir()
    start = time.perf_counter()
    with pytest.raises(CheckpointNotFoundError, match="could not be downloaded"):
        resolve_checkpoint(DEFAULT_REPO_ID, ["unet"], revision=DEFAULT_REVISION, cache_dir=tmp_path / "empty")
    assert time.perf_counter() - start < 5
