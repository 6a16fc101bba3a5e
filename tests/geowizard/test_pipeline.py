import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler
from PIL import Image

from geowizard.conditioning import class_labels, domain_embedding, geometry_embedding
from geowizard.pipeline import LATENT_SCALE, GeoWizardPipeline
from recon.core.conventions import convert_normals


def random_image(width, height, mode="RGB", seed=0):
    rng = np.random.default_rng(seed)
    channels = {"RGB": 3, "RGBA": 4}.get(mode)
    shape = (height, width) if channels is None else (height, width, channels)
    return Image.fromarray((rng.random(shape) * 255).astype(np.uint8))


def run(pipe, image, **options):
    options = {"steps": 2, "ensemble": 1, "processing_res": 48, "show_progress": False, **options}
    return pipe(image, **options)


# --------------------------------------------------------------------------- conditioning and schedule


def test_class_labels_are_the_released_encodings():
    s, c = np.sin(1.0), np.cos(1.0)
    np.testing.assert_allclose(geometry_embedding("depth"), [0, s, 1, c])
    np.testing.assert_allclose(geometry_embedding("normal"), [s, 0, c, 1])
    np.testing.assert_allclose(domain_embedding("indoor"), [s, 0, 0, c, 1, 1])
    np.testing.assert_allclose(domain_embedding("outdoor"), [0, s, 0, 1, c, 1])
    np.testing.assert_allclose(domain_embedding("object"), [0, 0, s, 1, 1, c])
    labels = class_labels("outdoor", 2)
    assert labels.shape == (4, 10) and labels.dtype == torch.float32
    np.testing.assert_allclose(labels[0], [0, 0.841471, 1, 0.540302, 0, 0.841471, 0, 1, 0.540302, 1], atol=1e-6)
    np.testing.assert_allclose(
        labels[3, :4], [0.841471, 0, 0.540302, 1], atol=1e-6
    )  # rows [depth, depth, normal, normal]
    assert class_labels("object", 1, version="v2").shape == (2, 4)
    with pytest.raises(ValueError, match="domain must be one of"):
        class_labels("kitchen", 1)


def test_reference_and_trailing_timesteps(pipe):
    scheduler = pipe._scheduler("leading")
    scheduler.set_timesteps(10)
    assert scheduler.timesteps.tolist() == [901, 801, 701, 601, 501, 401, 301, 201, 101, 1]
    assert scheduler.config.prediction_type == "v_prediction"
    trailing = pipe._scheduler("trailing")
    trailing.set_timesteps(4)
    assert trailing.timesteps.tolist() == [999, 749, 499, 249]
    assert pipe.scheduler.config.timestep_spacing == "leading"  # the fast mode leaves the reference untouched


def test_ddim_step_matches_the_v_prediction_formula(pipe):
    scheduler = DDIMScheduler.from_config(pipe.scheduler.config)
    scheduler.set_timesteps(10)
    g = torch.Generator().manual_seed(0)
    x, v = torch.randn(1, 4, 3, 3, generator=g), torch.randn(1, 4, 3, 3, generator=g)
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, 1000, dtype=torch.float32) ** 2
    alpha_bar = torch.cumprod(1 - betas, dim=0)
    a_t, a_prev = alpha_bar[801], alpha_bar[701]
    x0 = a_t.sqrt() * x - (1 - a_t).sqrt() * v
    eps = a_t.sqrt() * v + (1 - a_t).sqrt() * x
    expected = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
    torch.testing.assert_close(scheduler.step(v, 801, x).prev_sample, expected, atol=1e-5, rtol=1e-5)
    # Last step (t = 1) goes to alpha_bar_0, not 1 (set_alpha_to_one is false).
    x0_last = alpha_bar[1].sqrt() * x - (1 - alpha_bar[1]).sqrt() * v
    eps_last = alpha_bar[1].sqrt() * v + (1 - alpha_bar[1]).sqrt() * x
    last = alpha_bar[0].sqrt() * x0_last + (1 - alpha_bar[0]).sqrt() * eps_last
    torch.testing.assert_close(scheduler.step(v, 1, x).prev_sample, last, atol=1e-5, rtol=1e-5)


def test_unet_sees_rgb_then_geometry_and_shared_noise(pipe, monkeypatch):
    seen = []
    real = pipe._denoiser

    def spy(sample, t, **kwargs):
        seen.append((sample.clone(), t.clone(), kwargs["class_labels"].clone(), kwargs["encoder_hidden_states"]))
        return real(sample, t, **kwargs)

    monkeypatch.setattr(pipe, "_denoiser", spy)
    image = random_image(40, 32)
    run(pipe, image, ensemble=2, steps=3, processing_res=0)  # native size: the latent below is comparable
    first, t, labels, context = seen[0]
    assert first.shape[:2] == (4, 8) and len(seen) == 3  # one batched call per step
    pixels = torch.from_numpy(np.asarray(image, np.float64) / 255 * 2 - 1).float().permute(2, 0, 1)[None]
    rgb_latent = pipe.encode(pixels)
    for row in range(4):
        torch.testing.assert_close(first[row, :4], rgb_latent[0])  # RGB latent first, in every row
    torch.testing.assert_close(first[0, 4:], first[2, 4:])  # member 0: depth and normal share their noise
    torch.testing.assert_close(first[1, 4:], first[3, 4:])
    assert not torch.equal(first[0, 4:], first[1, 4:])  # members get different noise
    assert t.tolist() == [667] * 4  # 3 leading steps: 667, 334, 1
    torch.testing.assert_close(labels, class_labels("indoor", 2))
    assert context.shape == (4, 1, 32)


# --------------------------------------------------------------------------- outputs


@pytest.mark.parametrize("size", [(767, 511), (300, 1000), (45, 61)])
def test_odd_sizes_come_back_at_the_input_size(pipe, size):
    prediction = run(pipe, random_image(*size), processing_res=64, return_processing_res=True)
    width, height = size
    assert prediction.depth.shape == (height, width) and prediction.normal.shape == (height, width, 3)
    assert prediction.depth.min() >= 0 and prediction.depth.max() <= 1
    ph, pw = prediction.depth_processing.shape
    scale = min(64 / width, 64 / height)
    assert (ph, pw) == (8 * (int(height * scale) // 8), 8 * (int(width * scale) // 8))
    np.testing.assert_array_equal(prediction.normal, convert_normals(prediction.normal_raw, "geowizard", "opencv"))


@pytest.mark.parametrize("kind", ["RGBA", "L", "I;16", "float", "path"])
def test_input_kinds(pipe, kind, tmp_path):
    rgb = random_image(40, 30)
    if kind == "RGBA":
        image = random_image(40, 30, "RGBA")
    elif kind == "L":
        image = rgb.convert("L")
    elif kind == "I;16":
        image = Image.fromarray(np.asarray(rgb.convert("L"), np.uint16) * 257)
        assert image.mode.startswith("I;16")
    elif kind == "float":
        image = np.asarray(rgb, np.float32) / 255
    else:
        rgb.save(tmp_path / "photo.png")
        image = tmp_path / "photo.png"
    prediction = run(pipe, image)
    assert prediction.depth.shape == (30, 40) and np.isfinite(prediction.normal).all()
    if kind in ("float", "path"):
        np.testing.assert_allclose(prediction.depth, run(pipe, rgb).depth, atol=1e-6)
    if kind == "I;16":  # 16-bit greyscale is scaled to 8 bits, not saturated
        np.testing.assert_allclose(prediction.depth, run(pipe, rgb.convert("L")).depth, atol=1e-6)


def test_alpha_is_dropped_not_composited(pipe):
    rgba = random_image(40, 30, "RGBA")
    # At native size (no resize in RGBA mode) the result is that of the RGB channels alone.
    np.testing.assert_allclose(
        run(pipe, rgba, processing_res=0).depth, run(pipe, rgba.convert("RGB"), processing_res=0).depth, atol=1e-6
    )


def test_same_seed_same_output_and_different_seed_differs(pipe):
    image = random_image(40, 32)
    a, b = run(pipe, image, seed=3, ensemble=2), run(pipe, image, seed=3, ensemble=2)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.normal, b.normal)
    assert np.abs(run(pipe, image, seed=4, ensemble=2).depth - a.depth).max() > 1e-4


@pytest.mark.parametrize("ensemble", [1, 3, 4])
def test_batched_ensemble_equals_sequential_reference_path(pipe, ensemble):
    """The members agree within float32 rounding; each path's result is the ensemble of its own members.

    The two paths' ensembles are not compared with each other: the depth ensemble's BFGS alignment
    (finite differences in float32) can amplify the members' 1e-6 differences, by how much depends on
    the input and on the libraries' builds (0.08 for ensemble 3 on one install, nothing on another).
    """
    from geowizard.ensemble import ensemble_depth, ensemble_normals
    from geowizard.pipeline import _min_max

    image = random_image(56, 40)
    options = dict(ensemble=ensemble, steps=3, return_members=True, return_processing_res=True)
    batched = run(pipe, image, **options)
    sequential = run(pipe, image, batch_ensemble=False, **options)
    np.testing.assert_allclose(batched.depth_members, sequential.depth_members, atol=1e-5)
    np.testing.assert_allclose(batched.normal_raw_members, sequential.normal_raw_members, atol=1e-4)
    assert batched.unet_evaluations == 3 and sequential.unet_evaluations == 3 * ensemble
    for result in (batched, sequential):
        depth = ensemble_depth(result.depth_members)[0] if ensemble > 1 else result.depth_members[0]
        normal = ensemble_normals(result.normal_raw_members) if ensemble > 1 else result.normal_raw_members[0]
        np.testing.assert_array_equal(result.depth_processing, _min_max(depth))
        np.testing.assert_array_equal(result.normal_raw_processing, normal.transpose(1, 2, 0))


def test_decoding_conventions(pipe):
    g = torch.Generator().manual_seed(1)
    latent = torch.randn(2, 4, 3, 4, generator=g)
    with torch.no_grad():
        depth, normal = pipe._decode(latent)
        images = pipe.vae.decoder(pipe.vae.post_quant_conv(latent / LATENT_SCALE))
    expected_depth = (images[0].mean(0).clamp(-1, 1) + 1) / 2
    np.testing.assert_allclose(depth[0], expected_depth.numpy(), atol=1e-5)
    raw = images[1]
    np.testing.assert_allclose(normal[0], (-raw / (raw.norm(dim=0) + 1e-5)).numpy(), atol=1e-5)


def test_half_precision_runs(tiny_v1_path):
    pipe = GeoWizardPipeline.from_pretrained(tiny_v1_path, device="cpu", dtype=torch.bfloat16)
    assert pipe.unet.dtype == torch.bfloat16
    prediction = run(pipe, random_image(40, 32))
    assert prediction.depth.dtype == np.float32 and np.isfinite(prediction.depth).all()


def test_v2_text_conditioning(pipe_v2):
    assert pipe_v2.config.version == "v2" and pipe_v2.text_encoder is not None
    context = pipe_v2.context(torch.zeros(1, 3, 8, 8), "object")
    ids = pipe_v2.tokenizer("object geometry", padding="do_not_pad").input_ids
    assert context.shape == (1, len(ids), 32)  # BOS, word tokens, EOS: no padding
    a = run(pipe_v2, random_image(40, 32), domain="object")
    b = run(pipe_v2, random_image(40, 32), domain="indoor")
    assert np.abs(a.depth - b.depth).max() > 1e-5


def test_components_and_bad_arguments(pipe):
    assert {"unet", "vae", "scheduler", "image_encoder", "feature_extractor"} <= set(pipe.components)
    with pytest.raises(ValueError, match="domain"):
        run(pipe, random_image(16, 16), domain="indoors")
    with pytest.raises(ValueError, match="positive integers"):
        run(pipe, random_image(16, 16), steps=0)
    with pytest.raises(ValueError, match="timestep_spacing"):
        run(pipe, random_image(16, 16), timestep_spacing="linspace")
    with pytest.raises(ValueError, match="no such image"):
        run(pipe, "does/not/exist.png")


@pytest.mark.slow
def test_torch_compile_path_gives_the_same_output(tiny_v1_path):
    pipe = GeoWizardPipeline.from_pretrained(tiny_v1_path, device="cpu")
    image = random_image(40, 32)
    plain = run(pipe, image)
    pipe.enable_torch_compile(backend="eager")  # the wiring, without a slow CPU compile
    np.testing.assert_allclose(run(pipe, image).depth, plain.depth, atol=1e-6)


# --------------------------------------------------------------------------- diffusers idioms


def _image(seed=0):
    return (np.random.default_rng(seed).random((24, 32, 3)) * 255).astype(np.uint8)


def test_diffusers_names_give_the_same_output_as_the_short_ones(pipe):
    short = pipe(_image(), steps=2, ensemble=2, processing_res=32, match_input_res=True, seed=3, show_progress=False)
    named = pipe(
        _image(),
        num_inference_steps=2,
        ensemble_size=2,
        processing_resolution=32,
        match_input_resolution=True,
        seed=3,
        show_progress=False,
    )
    np.testing.assert_array_equal(short.depth, named.depth)
    np.testing.assert_array_equal(short.normal, named.normal)
    with pytest.raises(ValueError, match="num_inference_steps=2 and its alias steps=3 disagree"):
        pipe(_image(), num_inference_steps=2, steps=3)


def test_seeding_draws_on_the_cpu_whatever_the_device(pipe):
    from geowizard.pipeline import initial_noise

    drawn = initial_noise((1, 4, 3, 4), 2, None, 11)
    reference = torch.Generator("cpu").manual_seed(11)
    for noise in drawn:  # the default generator is a CPU one: "cuda" runs draw these same numbers
        assert noise.device.type == "cpu"
        torch.testing.assert_close(noise, torch.randn((1, 4, 3, 4), generator=reference), rtol=0, atol=0)
    by_seed = pipe(_image(), steps=2, ensemble=2, processing_res=32, seed=11, show_progress=False)
    by_generator = pipe(
        _image(),
        steps=2,
        ensemble=2,
        processing_res=32,
        generator=torch.Generator("cpu").manual_seed(11),
        show_progress=False,
    )
    np.testing.assert_array_equal(by_seed.depth, by_generator.depth)


def test_progress_bar_configuration_is_left_to_the_user(pipe, capsys):
    pipe.set_progress_bar_config(disable=True)
    try:
        pipe(_image(), steps=2, ensemble=1, processing_res=32)
        assert capsys.readouterr().err == ""  # the call did not switch the bar back on
    finally:
        pipe.set_progress_bar_config(disable=False)


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_save_pretrained_then_from_pretrained_is_bit_identical(pipe, pipe_v2, tmp_path, version):
    original = pipe if version == "v1" else pipe_v2
    original.save_pretrained(tmp_path / "saved")
    loaded = GeoWizardPipeline.from_pretrained(tmp_path / "saved", device="cpu")  # the saved version is honoured
    assert loaded.config.version == version
    options = dict(steps=2, ensemble=2, processing_res=32, seed=5, show_progress=False, domain="object")
    a, b = original(_image(1), **options), loaded(_image(1), **options)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.normal, b.normal)


def test_torch_dtype_is_accepted_by_from_pretrained(tiny_v1_path):
    half = GeoWizardPipeline.from_pretrained(tiny_v1_path, device="cpu", torch_dtype=torch.bfloat16)
    assert half.unet.dtype == torch.bfloat16
    with pytest.raises(ValueError, match="disagree"):
        GeoWizardPipeline.from_pretrained(tiny_v1_path, device="cpu", torch_dtype=torch.float16, dtype=torch.float32)
