"""Export after a few steps: the released layout, EMA weights, and a pipeline that loads and predicts (T7, T8)."""

import json

import numpy as np
import pytest
import torch

from geowizard.pipeline import GeoWizardPipeline
from geowizard.training.export import export_release, make_ema
from geowizard.training.objective import noise_scheduler
from geowizard.training.step import (
    encode_batch,
    make_optimizer,
    micro_batch_generator,
    train_micro_batch,
    training_pipeline,
)
from recon.errors import InputError
from tests.geowizard.training.conftest import scene_samples


def train(pipe, config, steps: int, ema=None) -> None:
    scheduler = noise_scheduler(config.base)
    batch = encode_batch(pipe, scene_samples(), far_plane=10.0)
    optimizer = make_optimizer(pipe.unet, config)
    for step in range(steps):
        optimizer.zero_grad()
        train_micro_batch(pipe.unet, scheduler, batch, micro_batch_generator(config.seed, step), config)
        optimizer.step()
        if ema is not None:
            ema.step(pipe.unet.parameters())


def test_the_export_has_the_released_layout_and_loads_as_a_pipeline(tiny_config, tmp_path):
    torch.manual_seed(0)
    pipe = training_pipeline(tiny_config)
    ema = make_ema(pipe.unet)
    assert ema.get_decay(1) == 0 and ema.get_decay(2) == pytest.approx(2 / 11)  # min(0.9999, n / (n + 9))
    train(pipe, tiny_config, steps=3, ema=ema)
    raw = {k: v.clone() for k, v in pipe.unet.state_dict().items()}
    out = export_release(pipe, tmp_path / "export", ema=ema, info={"steps": 3})
    assert {p.name for p in out.iterdir()} == {
        "model_index.json",
        "unet",
        "vae",
        "scheduler",
        "image_encoder",
        "feature_extractor",
        "training_info.json",
        "README.md",
    }
    card = (out / "README.md").read_text()
    assert (
        card.startswith("---\nlibrary_name: diffusers\n") and "| steps | 3 |" in card and '| weights | "ema" |' in card
    )
    config = json.loads((out / "unet" / "config.json").read_text())
    assert config["in_channels"] == 8 and config["projection_class_embeddings_input_dim"] == 10
    assert "optimization_step" not in config and "decay" not in config
    assert json.loads((out / "training_info.json").read_text())["ema_optimization_step"] == 3
    assert all(torch.equal(pipe.unet.state_dict()[k], v) for k, v in raw.items())  # the UNet itself is unchanged
    loaded = GeoWizardPipeline.from_pretrained(out, device="cpu")
    exported = loaded.unet.state_dict()
    assert any(not torch.equal(exported[k], raw[k]) for k in raw)  # the EMA weights, not the raw ones
    raw_export = export_release(pipe, tmp_path / "raw")
    from diffusers import UNet2DConditionModel

    raw_unet = UNet2DConditionModel.from_pretrained(raw_export, subfolder="unet").state_dict()
    assert all(torch.equal(raw_unet[k], v) for k, v in raw.items())
    image = scene_samples()[0].rgb
    prediction = loaded(image, domain="indoor", num_inference_steps=2, ensemble_size=1, processing_resolution=0)
    assert prediction.depth.shape == (48, 64) and np.isfinite(prediction.depth).all()
    assert np.isfinite(prediction.normal).all()
    with pytest.raises(InputError, match="exists already"):
        export_release(pipe, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export", "raw"]  # no temporary folder left


@pytest.mark.slow
def test_an_exported_model_trained_on_a_scene_predicts_it_better_than_the_untrained_one(tiny_config, tmp_path):
    """T7: train on one scene, export, load with from_pretrained, and score it on that scene (fixed seed)."""
    import dataclasses

    from geowizard.training.trainer import Trainer
    from geowizard.training.validate import validate

    floor = [s for s in scene_samples() if s.name == "floor"]
    config = dataclasses.replace(
        tiny_config,
        output_dir=str(tmp_path / "run"),
        train_batch_size=1,
        gradient_accumulation_steps=1,
        learning_rate=1e-3,
        gradient_checkpointing=False,
        report_to="none",
        checkpointing_steps=1000,
    )
    trainer = Trainer(config, floor)
    export_release(trainer.pipe, tmp_path / "untrained")
    trainer.train(150)
    export_release(trainer.pipe, tmp_path / "trained", ema=trainer.ema)
    scores = {}
    for name in ("untrained", "trained"):
        pipe = GeoWizardPipeline.from_pretrained(tmp_path / name)
        prediction = pipe(floor[0].rgb, num_inference_steps=2, ensemble_size=1, processing_resolution=64)
        assert prediction.depth.shape == (48, 64) and np.isfinite(prediction.depth).all()
        assert prediction.normal.shape == (48, 64, 3) and np.isfinite(prediction.normal).all()
        (scores[name],), _ = validate(pipe, floor, num_inference_steps=10, processing_resolution=64)
    # Measured: AbsRel 0.596 -> 0.567, delta1 0.03 -> 0.15, normal angle 87 -> 77 degrees.
    assert scores["trained"].abs_rel < scores["untrained"].abs_rel
    assert scores["trained"].delta1 > scores["untrained"].delta1
    assert scores["trained"].normal_mean < scores["untrained"].normal_mean
