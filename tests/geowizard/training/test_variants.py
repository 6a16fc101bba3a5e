"""Gradient checkpointing, bf16 and GeoWizard v2 (spec R8: T11, T12)."""

import dataclasses

import numpy as np
import torch

from geowizard.pipeline import GeoWizardPipeline
from geowizard.training.export import export_release
from geowizard.training.objective import noise_scheduler
from geowizard.training.step import encode_batch, micro_batch_generator, train_micro_batch, training_pipeline
from tests.geowizard.training.conftest import scene_samples


def gradients(pipe, config, batch) -> dict:
    pipe.unet.zero_grad()
    train_micro_batch(pipe.unet, noise_scheduler(config.base), batch, micro_batch_generator(0, 0), config)
    return {n: p.grad.clone() for n, p in pipe.unet.named_parameters() if p.grad is not None}


def test_gradient_checkpointing_gives_the_same_gradients(tiny_config):
    torch.manual_seed(0)
    pipe = training_pipeline(tiny_config)
    batch = encode_batch(pipe, scene_samples(), far_plane=10.0)
    plain = gradients(pipe, tiny_config, batch)
    pipe.unet.enable_gradient_checkpointing()
    pipe.unet.train()
    checkpointed = gradients(pipe, tiny_config, batch)
    assert plain.keys() == checkpointed.keys() and len(plain) > 100
    for name, grad in plain.items():
        torch.testing.assert_close(checkpointed[name], grad, rtol=1e-5, atol=1e-5, msg=name)


def test_a_bf16_autocast_step_runs(tiny_config):
    torch.manual_seed(0)
    pipe = training_pipeline(tiny_config)
    batch = encode_batch(pipe, scene_samples(), far_plane=10.0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = train_micro_batch(
            pipe.unet, noise_scheduler(tiny_config.base), batch, micro_batch_generator(0, 0), tiny_config
        )
    assert torch.isfinite(loss) and all(p.dtype == torch.float32 for p in pipe.unet.parameters())  # fp32 master weights
    assert all(torch.isfinite(p.grad).all() for p in pipe.unet.parameters() if p.grad is not None)


def test_a_v2_step_is_text_conditioned_and_exports_as_v2(tiny_config, tmp_path):
    config = dataclasses.replace(tiny_config, version="v2")
    torch.manual_seed(0)
    pipe = training_pipeline(config)
    assert pipe.unet.config.cross_attention_dim == pipe.text_encoder.config.hidden_size  # all SD2 attention kept
    samples = [s for s in scene_samples() if s.domain == "indoor"]
    batch = encode_batch(pipe, samples, far_plane=10.0)
    expected = torch.cat([pipe.context(torch.zeros(1, 3, 8, 8), "indoor")] * len(samples))
    torch.testing.assert_close(batch.context, expected)  # the prompt "indoor geometry", whatever the image
    assert batch.class_labels.shape == (2 * len(samples), 4)
    loss = train_micro_batch(pipe.unet, noise_scheduler(config.base), batch, micro_batch_generator(0, 0), config)
    assert torch.isfinite(loss)
    out = export_release(pipe, tmp_path / "v2")
    assert {p.name for p in out.iterdir()} == {"unet_v2", "training_info.json", "README.md"}
    loaded = GeoWizardPipeline.from_pretrained(out, version="v2", base_path_or_repo_id=config.base, device="cpu")
    prediction = loaded(
        samples[0].rgb, domain="indoor", num_inference_steps=2, ensemble_size=1, processing_resolution=0
    )
    assert prediction.depth.shape == (48, 64) and np.isfinite(prediction.normal).all()


def test_a_run_in_bf16_trains_through_accelerate(tiny_config, tmp_path):
    """mixed_precision: bf16 in a run: accelerate's autocast around the UNet, fp32 master weights (own process:
    accelerate keeps one precision per process)."""
    import dataclasses
    import subprocess
    import sys
    from pathlib import Path

    from geowizard.training.config import save_config

    config = dataclasses.replace(
        tiny_config, mixed_precision="bf16", train_batch_size=1, gradient_accumulation_steps=1,
        gradient_checkpointing=False, report_to="none", output_dir=str(tmp_path / "run"), resolution=(32, 48),
    )  # fmt: skip
    run_file = save_config(config, tmp_path / "run.yaml")
    script = (
        "import sys, math, torch\n"
        "from geowizard.training.config import load_config\n"
        "from geowizard.training.trainer import Trainer\n"
        "from tests.geowizard.training.conftest import scene_samples\n"
        "trainer = Trainer(load_config(sys.argv[1]), scene_samples())\n"
        "losses = trainer.train(2)\n"
        "assert trainer.accelerator.mixed_precision == 'bf16' and all(map(math.isfinite, losses)), losses\n"
        "assert next(trainer.unet.parameters()).dtype == torch.float32\n"
    )
    root = Path(__file__).resolve().parents[3]
    done = subprocess.run([sys.executable, "-c", script, str(run_file)], capture_output=True, text=True, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
