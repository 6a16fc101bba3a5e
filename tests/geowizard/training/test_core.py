"""The training core against the spec's own formulas (geowizard-training.md R8, T1-T4) on tiny random models."""

import re

import numpy as np
import pytest
import torch

from geowizard.attention import uses_joint_attention
from geowizard.conditioning import batch_class_labels, class_labels
from geowizard.testing import TINY_SD2_TEXT_DIM, save_tiny_checkpoint, save_tiny_sd2_base
from geowizard.training.config import PRESETS, TrainConfig, load_config, save_config
from geowizard.training.model import build_unet
from geowizard.training.noise import level_sizes, pyramid_noise
from geowizard.training.objective import micro_batch_loss, noise_scheduler, velocity_target
from recon.errors import InputError


@pytest.fixture(scope="module")
def sd2_base(tmp_path_factory):
    return save_tiny_sd2_base(tmp_path_factory.mktemp("sd2") / "base")


@pytest.fixture(scope="module")
def base_unet(sd2_base):
    from diffusers import UNet2DConditionModel

    return UNet2DConditionModel.from_pretrained(sd2_base, subfolder="unet")


# --------------------------------------------------------------------------- T1: initialisation from SD2


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_sd2_initialisation(sd2_base, base_unet, version):
    torch.manual_seed(0)
    unet = build_unet(sd2_base, version=version, image_embed_dim=32)
    base_weight = base_unet.conv_in.weight
    torch.testing.assert_close(unet.conv_in.weight, torch.cat([base_weight, base_weight], 1) / 2, rtol=0, atol=0)
    z = torch.randn(2, 4, 6, 8, dtype=torch.float64)  # float64: the two halves add up without rounding
    ours_conv = torch.nn.functional.conv2d(torch.cat([z, z], 1), unet.conv_in.weight.double(), padding=1)
    base_conv = torch.nn.functional.conv2d(z, base_weight.double(), padding=1)
    torch.testing.assert_close(ours_conv, base_conv, rtol=0, atol=1e-12)
    ours, theirs = unet.state_dict(), base_unet.state_dict()
    fresh = {name for name in theirs if ours[name].shape != theirs[name].shape}
    for name, tensor in theirs.items():
        if name not in fresh:
            assert torch.equal(ours[name], tensor), name  # conv_in.bias included
    cross_kv = {n for n in theirs if ".attn2.to_k." in n or ".attn2.to_v." in n}
    if version == "v1":
        assert fresh == {"conv_in.weight"} | cross_kv and cross_kv
        assert all(ours[n].shape == (theirs[n].shape[0], 32) for n in cross_kv)
        assert theirs[next(iter(cross_kv))].shape[1] == TINY_SD2_TEXT_DIM
    else:
        assert fresh == {"conv_in.weight"}  # every attention weight is SD2's
    assert unet.class_embedding.linear_1.in_features == {"v1": 10, "v2": 4}[version]
    assert not any(name.startswith("class_embedding") for name in theirs)
    assert uses_joint_attention(unet) and unet.config.in_channels == 8


def test_fine_tuning_starts_from_the_released_unet_unchanged(tmp_path):
    from diffusers import UNet2DConditionModel

    checkpoint = save_tiny_checkpoint(tmp_path / "tiny")
    unet = build_unet(checkpoint, init="geowizard")
    released = UNet2DConditionModel.from_pretrained(checkpoint, subfolder="unet").state_dict()
    assert all(torch.equal(unet.state_dict()[name], tensor) for name, tensor in released.items())
    assert uses_joint_attention(unet)


# --------------------------------------------------------------------------- T2: labels and batch layout


def test_labels_of_a_mixed_domain_batch_are_the_released_encodings():
    labels = batch_class_labels(["indoor", "object", "outdoor"])
    depth_indoor = [0, 0.841471, 1, 0.540302, 0.841471, 0, 0, 0.540302, 1, 1]  # spec §4.2
    np.testing.assert_allclose(labels[0], depth_indoor, atol=1e-6)
    for i, domain in enumerate(["indoor", "object", "outdoor"]):
        torch.testing.assert_close(labels[[i, 3 + i]], class_labels(domain, 1))  # the inference labels
    assert batch_class_labels(["indoor", "object"], version="v2").shape == (4, 4)


class RecordingUNet(torch.nn.Module):
    """Stands in for the UNet: records what it is given and predicts zeros (the loss is then mean(v²))."""

    def forward(self, sample, timestep, encoder_hidden_states, class_labels):
        self.seen = (sample, timestep, encoder_hidden_states, class_labels)
        return type("Output", (), {"sample": torch.zeros_like(sample[:, 4:])})()


def test_rows_i_and_b_plus_i_share_the_rgb_latent_the_context_and_the_timestep(sd2_base):
    scheduler = noise_scheduler(sd2_base)
    b = 3
    rgb, geometry, noise = torch.randn(b, 4, 6, 8), torch.randn(2 * b, 4, 6, 8), torch.randn(2 * b, 4, 6, 8)
    timesteps, context = torch.tensor([5, 500, 999]), torch.randn(b, 1, 32)
    labels = batch_class_labels(["indoor", "outdoor", "object"])
    unet = RecordingUNet()
    loss = micro_batch_loss(unet, scheduler, rgb, geometry, timesteps, noise, labels, context)
    sample, t, seen_context, seen_labels = unet.seen
    for i in range(b):
        assert torch.equal(sample[i, :4], rgb[i]) and torch.equal(sample[b + i, :4], rgb[i])
        assert t[i] == t[b + i] == timesteps[i] and torch.equal(seen_context[i], seen_context[b + i])
    assert torch.equal(seen_labels, labels)
    _, target = velocity_target(scheduler, geometry, noise, timesteps.repeat(2))
    torch.testing.assert_close(loss, (target**2).mean())
    mask = torch.zeros(b, 1, 6, 8, dtype=torch.bool)
    mask[0, :, :3] = True  # the masked mode: only these cells of sample 0 (both branches) count
    masked = micro_batch_loss(unet, scheduler, rgb, geometry, timesteps, noise, labels, context, latent_mask=mask)
    torch.testing.assert_close(masked, torch.cat([target[0, :, :3], target[b, :, :3]]).pow(2).mean())


# --------------------------------------------------------------------------- T3: pyramid noise


def test_pyramid_noise():
    shape, timesteps = (4, 4, 24, 32), torch.tensor([0, 0, 999, 500])
    noise = pyramid_noise(shape, timesteps, torch.Generator().manual_seed(0))
    assert noise.shape == shape and torch.equal(
        noise, pyramid_noise(shape, timesteps, torch.Generator().manual_seed(0))
    )
    # At t = 0 no level contributes: the base white noise over the batch's standard deviation.
    generator = torch.Generator().manual_seed(1)
    zero = pyramid_noise((2, 4, 24, 32), torch.tensor([0, 0]), generator)
    replay = torch.Generator().manual_seed(1)
    torch.rand(10, generator=replay)  # the ratios come first
    white = torch.randn((2, 4, 24, 32), generator=replay)
    torch.testing.assert_close(zero, white / white.std())
    # Level sizes follow the ratios: level 0 is full size, then ⌊h / rⁱ⌋, stopping once a side is 1.
    assert level_sizes(24, 32, [2.0] * 10) == [(24, 32), (12, 16), (6, 8), (3, 4), (1, 2)]
    assert level_sizes(576, 768, [1.5] * 10)[-1] == (int(576 / 1.5**9), int(768 / 1.5**9))
    # A large t carries more low-frequency energy than t = 0 (before the batch normalisation couples them).
    smooth = torch.nn.functional.avg_pool2d(noise, 8)
    assert smooth[2].std() > 2 * smooth[0].std()
    rows = pyramid_noise(shape, timesteps, torch.Generator().manual_seed(0), normalise="row")
    torch.testing.assert_close(rows.flatten(1).std(dim=1), torch.ones(4))


# --------------------------------------------------------------------------- T4: the v-prediction target


def test_the_velocity_target_inverts_to_the_clean_latent_and_the_noise(sd2_base):
    scheduler = noise_scheduler(sd2_base)
    assert scheduler.config.prediction_type == "v_prediction" and scheduler.config.num_train_timesteps == 1000
    x0, noise = torch.randn(6, 4, 6, 8), torch.randn(6, 4, 6, 8)
    t = torch.tensor([0, 1, 250, 500, 998, 999])
    x_t, v = velocity_target(scheduler, x0, noise, t)
    alpha_bar = scheduler.alphas_cumprod[t].view(-1, 1, 1, 1)
    torch.testing.assert_close(alpha_bar.sqrt() * x_t - (1 - alpha_bar).sqrt() * v, x0, atol=1e-5, rtol=0)
    torch.testing.assert_close((1 - alpha_bar).sqrt() * x_t + alpha_bar.sqrt() * v, noise, atol=1e-5, rtol=0)
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, 1000, dtype=torch.float32) ** 2  # SD2's scaled-linear betas
    torch.testing.assert_close(scheduler.alphas_cumprod, torch.cumprod(1 - betas, 0))


def test_one_step_trains_every_part_and_the_loss_is_finite(sd2_base):
    torch.manual_seed(0)
    unet = build_unet(sd2_base, version="v1", image_embed_dim=32)
    scheduler = noise_scheduler(sd2_base)
    b = 2
    loss = micro_batch_loss(
        unet,
        scheduler,
        torch.randn(b, 4, 6, 8),
        torch.randn(2 * b, 4, 6, 8),
        torch.tensor([10, 900]),
        pyramid_noise((2 * b, 4, 6, 8), torch.tensor([10, 900, 10, 900]), torch.Generator().manual_seed(0)),
        batch_class_labels(["indoor", "object"]),
        torch.randn(b, 1, 32),
    )
    loss.backward()
    assert torch.isfinite(loss)
    for part in ("conv_in", "class_embedding.linear_1", "down_blocks.0.attentions.0.transformer_blocks.0.attn2.to_k"):
        grad = unet.get_submodule(part).weight.grad
        assert grad is not None and grad.abs().sum() > 0, part


# --------------------------------------------------------------------------- the run file


def test_presets_and_yaml_round_trip(tmp_path):
    assert PRESETS["reference"].learning_rate == 3e-5 and PRESETS["reference"].weight_decay == 0.01
    paper = PRESETS["paper"]
    assert (paper.optimizer, paper.learning_rate, paper.weight_decay, paper.max_train_steps) == (
        "adam",
        1e-5,
        0,
        20_000,
    )
    run = tmp_path / "run.yaml"
    run.write_text("preset: paper\ntrain_batch_size: 2\nresolution: [48, 64]\ndatasets: [my_data]\n")
    config = load_config(run)
    assert (config.optimizer, config.train_batch_size, config.resolution, config.datasets) == (
        "adam",
        2,
        (48, 64),
        (str(tmp_path / "my_data"),),  # read from the run file's folder, not the working directory
    )
    (tmp_path / "elsewhere").mkdir()
    assert load_config(save_config(config, tmp_path / "elsewhere" / "resolved.yaml")) == config
    for text, message in (
        ("learning_rat: 1e-4\n", "unknown settings 'learning_rat'"),
        ("preset: fast\n", "unknown preset 'fast'"),
        ("init: geowizard\n", "give checkpoint"),
        ("- 1\n", "a mapping of settings"),
    ):
        run.write_text(text)
        with pytest.raises(InputError, match=message) as raised:
            load_config(run)
        assert str(run) in str(raised.value)
    assert TrainConfig(init="geowizard", checkpoint="ckpt").checkpoint == "ckpt"


def test_a_run_files_relative_paths_are_read_from_its_folder(tmp_path, monkeypatch):
    (tmp_path / "runs" / "sd2").mkdir(parents=True)
    run = tmp_path / "runs" / "run.yaml"
    run.write_text("base: sd2\nimage_encoder: lambdalabs/sd-image-variations-diffusers\noutput_dir: out\n")
    monkeypatch.chdir(tmp_path)
    config = load_config(run)
    assert config.base == str(tmp_path / "runs" / "sd2")  # a folder beside the run file
    assert config.image_encoder == "lambdalabs/sd-image-variations-diffusers"  # no such folder: a Hub id
    assert config.output_dir == str(tmp_path / "runs" / "out")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("datasets: 5\n", "datasets must be a list (each a string or a mapping), got 5"),
        ("train_batch_size: true\n", "train_batch_size must be an integer, got True"),
        ("learning_rate: .inf\n", "learning_rate must be a finite number, got inf"),
        ("resolution: [33, 48]\n", "resolution must be (height, width) in multiples of 8"),
        ("resolution: 7\n", "resolution must be a list of 2"),
        ("max_train_steps: 0\n", "max_train_steps must be positive, got 0"),
        ("noise_ratio_range: [3, 1]\n", "1 < low < high"),
        ("optimizer: rmsprop\n", "optimizer must be one of adamw, adam, sgd, got 'rmsprop'"),
        ("train_batch_size: 100000000000000000000\n", "train_batch_size must be at most 4,096, got 1000000"),
        ("max_train_steps: 10000000000\n", "max_train_steps must be at most 1,000,000,000"),
        ("resolution: [576, 100000]\n", "multiples of 8 (the latent grid) up to 8192"),
        (
            "a: &a [x, x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
            "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c, *c]\n"
            "e: &e [*d, *d, *d, *d, *d, *d, *d, *d, *d, *d]\nf: &f [*e, *e, *e, *e, *e, *e, *e, *e, *e, *e]\n"
            "datasets: *f\n",
            "expands to more than",
        ),
        ("datasets: " + "[" * 5000 + "]" * 5000 + "\n", "nested deeper"),
        ("preset: [1]\n", "unknown preset [1]"),
        ("seed: [1]\n", "seed must be an integer, got [1]"),
    ],
)
def test_every_setting_is_checked_against_its_type_and_range(tmp_path, text, message):
    run = tmp_path / "run.yaml"
    run.write_text(text)
    with pytest.raises(InputError, match=re.escape(message)) as raised:
        load_config(run)
    assert str(raised.value).endswith(str(run))
