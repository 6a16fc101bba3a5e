import shutil

import pytest

from geowizard.attention import uses_joint_attention
from geowizard.loading import DEFAULT_REPO_ID, DEFAULT_REVISION, CheckpointNotFoundError, resolve_checkpoint
from geowizard.pipeline import GeoWizardPipeline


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
    with pytest.raises(CheckpointNotFoundError, match="no such GeoWizard checkpoint folder"):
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


def test_cache_is_used_first_and_an_unreachable_hub_is_not_tried(tiny_v1_path, tmp_path, monkeypatch):
    import huggingface_hub

    import geowizard.loading as loading

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(loading, "_may_reach", lambda endpoint: False)
    calls = []
    real = huggingface_hub.snapshot_download

    def recording(*args, **kwargs):
        calls.append(kwargs["local_files_only"])
        return real(*args, **kwargs)

    monkeypatch.setattr(huggingface_hub, "snapshot_download", recording)
    cache = fake_cache(tmp_path / "hub", tiny_v1_path)
    assert resolve_checkpoint(DEFAULT_REPO_ID, ["unet"], revision=DEFAULT_REVISION, cache_dir=cache).is_dir()
    with pytest.raises(CheckpointNotFoundError, match="could not be downloaded"):
        resolve_checkpoint(DEFAULT_REPO_ID, ["unet"], revision=DEFAULT_REVISION, cache_dir=tmp_path / "empty")
    # The cache only: no download attempt (and its ~25 s of retries); a cache without the repository's folder
    # is not even asked (the Hub client's import alone is about 0.4 s).
    assert calls == [True]


def test_behind_a_proxy_the_hub_client_is_tried_and_its_error_kept(tiny_v1_path, tmp_path, monkeypatch):
    import huggingface_hub

    import geowizard.loading as loading

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setenv("HTTPS_PROXY", "http://proxy.invalid:3128")
    assert loading._may_reach("https://huggingface.co")  # no raw-socket probe behind a proxy

    def refuse(*args, local_files_only, **kwargs):
        raise ConnectionError("proxy said 407" if not local_files_only else "not cached")

    monkeypatch.setattr(huggingface_hub, "snapshot_download", refuse)
    with pytest.raises(CheckpointNotFoundError, match="proxy said 407") as raised:
        resolve_checkpoint(DEFAULT_REPO_ID, ["unet"], revision=DEFAULT_REVISION, cache_dir=tmp_path / "empty")
    assert isinstance(raised.value.__cause__, ConnectionError)


@pytest.mark.parametrize("terminal", [True, False])
def test_a_loaded_predictor_shows_its_denoising_steps_on_a_terminal_only(tiny_v1_path, monkeypatch, terminal):
    import io

    import numpy as np

    from geowizard.config import PredictorConfig

    class Stderr(io.StringIO):
        def isatty(self) -> bool:
            return terminal

    stderr = Stderr()
    monkeypatch.setattr("sys.stderr", stderr)
    config = PredictorConfig(
        checkpoint=str(tiny_v1_path), num_inference_steps=3, ensemble_size=1, processing_resolution=32
    )
    predict = config.load_predictor(progress=True)
    stderr.seek(0)
    stderr.truncate()  # the loading bars are not the point here
    prediction = predict(np.zeros((24, 32, 3), np.uint8), domain="indoor")
    assert prediction.depth.shape == (24, 32)
    assert ("3/3" in stderr.getvalue()) is terminal
