"""Training steps on tiny random models and synthetic scenes (spec R8: T6 loss falls; the draws of R5)."""

import pytest
import torch

from geowizard.training.config import TrainConfig
from geowizard.training.objective import micro_batch_loss, noise_scheduler
from geowizard.training.step import (
    draw_timesteps_and_noise,
    encode_batch,
    make_optimizer,
    micro_batch_generator,
    train_micro_batch,
    training_pipeline,
)
from tests.geowizard.training.conftest import scene_samples


def test_micro_batch_draws_depend_on_the_seed_and_the_index_only():
    draws = lambda seed, index: torch.rand(4, generator=micro_batch_generator(seed, index))
    assert torch.equal(draws(1234, 7), draws(1234, 7))
    assert not torch.equal(draws(1234, 7), draws(1234, 8)) and not torch.equal(draws(1234, 7), draws(1235, 7))


def test_the_optimizer_gives_the_class_embedding_ten_times_the_rate(tiny_config):
    torch.manual_seed(0)
    unet = training_pipeline(tiny_config).unet
    optimizer = make_optimizer(unet, tiny_config)
    rest, embedding = optimizer.param_groups
    assert embedding["lr"] == pytest.approx(10 * rest["lr"]) == pytest.approx(3e-4) and rest["weight_decay"] == 0.01
    names = {id(p): n for n, p in unet.named_parameters()}
    assert all("class_embedding" in names[id(p)] for p in embedding["params"]) and len(embedding["params"]) == 4
    assert len(rest["params"]) + 4 == len(list(unet.parameters()))


def test_encoding_a_batch_lays_out_depth_then_normal_rows(tiny_config):
    pipe = training_pipeline(tiny_config)
    samples = scene_samples()
    batch = encode_batch(pipe, samples, far_plane=10.0)
    assert batch.rgb_latent.shape == (3, 4, 6, 8) and batch.geometry_latent.shape == (6, 4, 6, 8)
    assert batch.context.shape == (3, 1, 32) and batch.class_labels.shape == (6, 10) and batch.latent_mask is None
    alone = encode_batch(pipe, samples[2:], far_plane=10.0)  # a sample's latents do not depend on its batch
    torch.testing.assert_close(alone.geometry_latent[0], batch.geometry_latent[2])  # its depth row
    torch.testing.assert_close(alone.geometry_latent[1], batch.geometry_latent[5])  # its normal row
    masked = encode_batch(pipe, samples, far_plane=10.0, invalid_policy="mask")
    assert masked.latent_mask.shape == (3, 1, 6, 8) and not masked.latent_mask[2].all() and masked.latent_mask[0].any()


@pytest.mark.slow
def test_the_loss_falls_on_a_fixed_evaluation_set(tiny_config):
    config = TrainConfig(**{**tiny_config.__dict__, "learning_rate": 1e-3, "optimizer": "adam", "weight_decay": 0.0})
    torch.manual_seed(0)
    pipe = training_pipeline(config)
    unet, scheduler = pipe.unet, noise_scheduler(config.base)
    batch = encode_batch(pipe, scene_samples(), far_plane=10.0)
    evaluation = [draw_timesteps_and_noise(batch, micro_batch_generator(99, k), config, scheduler) for k in range(4)]

    def evaluation_loss() -> float:
        with torch.no_grad():
            losses = [
                micro_batch_loss(
                    unet, scheduler, batch.rgb_latent, batch.geometry_latent, t, n, batch.class_labels, batch.context
                )
                for t, n in evaluation
            ]
        return float(torch.stack(losses).mean())

    before = evaluation_loss()
    optimizer = make_optimizer(unet, config)
    for step in range(60):
        optimizer.zero_grad()
        train_micro_batch(unet, scheduler, batch, micro_batch_generator(config.seed, step), config)
        torch.nn.utils.clip_grad_norm_(unet.parameters(), config.max_grad_norm)
        optimizer.step()
    after = evaluation_loss()
    assert after * 3 <= before, (before, after)
