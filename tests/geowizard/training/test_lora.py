"""LoRA fine-tuning of a released checkpoint: adapters that start at zero, train, resume and merge into an export."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from geowizard.attention import uses_joint_attention
from geowizard.pipeline import GeoWizardPipeline
from geowizard.testing import save_tiny_checkpoint
from geowizard.training.checkpoint import weights_to_export
from geowizard.training.config import TrainConfig
from geowizard.training.export import export_release
from geowizard.training.model import add_lora, build_unet
from geowizard.training.step import training_pipeline
from geowizard.training.trainer import Trainer
from tests.geowizard.training.conftest import scene_samples


@pytest.fixture(scope="module")
def released(tmp_path_factory):
    return save_tiny_checkpoint(tmp_path_factory.mktemp("released") / "geowizard")


@pytest.fixture
def lora_config(released, tmp_path):
    return TrainConfig(
        init="geowizard",
        checkpoint=str(released),
        base=str(released),
        image_encoder=str(released),
        image_embed_dim=32,
        resolution=(48, 64),
        lora_rank=4,
        train_batch_size=1,
        gradient_accumulation_steps=1,
        learning_rate=1e-3,
        gradient_checkpointing=False,
        report_to="none",
        checkpointing_steps=2,
        output_dir=str(tmp_path / "run"),
    )


def unet_output(unet, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 8, 6, 8, generator=g)
    context = torch.randn(2, 1, 32, generator=g)
    labels = torch.randn(2, 10, generator=g)
    with torch.no_grad():
        return unet(x, torch.tensor([10, 10]), encoder_hidden_states=context, class_labels=labels).sample


def test_adapters_start_at_zero_and_train_a_small_share_of_the_weights(released):
    plain = build_unet(released, init="geowizard")
    adapted = add_lora(build_unet(released, init="geowizard"), rank=4)
    torch.testing.assert_close(unet_output(adapted), unet_output(plain), rtol=0, atol=1e-6)
    trained = [name for name, p in adapted.named_parameters() if p.requires_grad]
    assert all("lora_" in name or name.startswith(("conv_in.", "class_embedding.")) for name in trained)
    assert any(".attn2.to_k.lora_A" in name for name in trained) and uses_joint_attention(adapted)
    count = lambda params: sum(p.numel() for p in params)
    assert count(p for p in adapted.parameters() if p.requires_grad) < 0.5 * count(plain.parameters())
    with pytest.raises(ValueError, match="fine-tunes a released checkpoint"):
        TrainConfig(lora_rank=4)


def test_a_lora_run_resumes_exactly_and_exports_merged_weights(lora_config, released, tmp_path):
    samples = scene_samples()[:2]
    straight = Trainer(lora_config, samples)
    straight.train(4)
    checkpoint = straight.checkpoints / "step-00000004"
    assert {p.name for p in checkpoint.iterdir()} >= {"trainable.safetensors", "ema_trainable.pt"}
    assert not (checkpoint / "unet").exists()  # the frozen weights are the released checkpoint's
    halves = dataclasses.replace(lora_config, output_dir=str(tmp_path / "halves"))
    Trainer(halves, samples).train(2)
    resumed = Trainer(halves, samples)
    resumed.resume("latest")
    resumed.train(4)
    assert resumed.losses == straight.losses
    straight_weights = straight.unet.state_dict()
    assert all(torch.equal(tensor, straight_weights[name]) for name, tensor in resumed.unet.state_dict().items())

    # The EMA export: the adapters' EMA merged, computing what the adapted UNet computes with its EMA weights.
    with resumed._ema_weights():
        expected_ema = unet_output(resumed.unet)
    fresh = training_pipeline(lora_config)
    assert weights_to_export(fresh.unet, checkpoint) == "ema"
    torch.testing.assert_close(unet_output(fresh.unet), expected_ema, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(expected_ema, unet_output(straight.unet))
    direct = export_release(resumed.pipe, tmp_path / "direct", ema=resumed.ema)  # from the training pipeline itself
    torch.testing.assert_close(
        unet_output(GeoWizardPipeline.from_pretrained(direct).unet), expected_ema, rtol=1e-4, atol=1e-5
    )
    assert resumed.unet.peft_config  # the training model keeps its adapters

    # Export the raw weights: the merged plain UNet computes what the adapted one does.
    expected = unet_output(straight.unet)
    straight.pipe.unet = straight.unet
    assert weights_to_export(straight.unet, checkpoint, use_ema=False) == "raw"
    out = export_release(straight.pipe, tmp_path / "export", info={"lora_rank": 4})
    exported = GeoWizardPipeline.from_pretrained(out)
    torch.testing.assert_close(unet_output(exported.unet), expected, rtol=1e-4, atol=1e-5)
    assert not any("lora" in name for name in exported.unet.state_dict())
    base = build_unet(released, init="geowizard").state_dict()
    changed = {name for name, t in exported.unet.state_dict().items() if not torch.equal(t, base[name])}
    assert any(".attn1.to_q.weight" in name for name in changed)
    assert not any(".ff." in name or "resnets" in name for name in changed)  # only what LoRA and the switchers touch
    assert json.loads((out / "training_info.json").read_text())["lora_rank"] == 4
    depth = exported(samples[0].rgb, num_inference_steps=2, ensemble_size=1, processing_resolution=64).depth
    assert depth.shape == (48, 64) and np.isfinite(depth).all()
