import numpy as np
import pytest
from PIL import Image

from geowizard.cli import main
from recon.io.maps import read_normals
from tests.conftest import tiny_predictor_options


def test_predict_writes_both_layouts_and_reports_bad_files(tiny_v1_path, tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    Image.fromarray((rng.random((30, 40, 3)) * 255).astype(np.uint8)).save(images / "b_photo.png")
    Image.fromarray((rng.random((25, 20)) * 255).astype(np.uint8)).save(images / "a_grey.jpg")
    (images / "broken.png").write_bytes(b"not a png")
    (images / ".DS_Store").write_bytes(b"\0")  # not an image suffix: skipped, as the reference does not
    (images / "notes.txt").write_text("skip me")
    out = tmp_path / "out"
    code = main(
        [
            "predict",
            str(images),
            "-o",
            str(out),
            *tiny_predictor_options(tiny_v1_path, steps=2, ensemble=2),
            "--quiet",
        ]
    )
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("geowizard: error: not a readable image") and err[0].endswith("broken.png")
    assert err[1] == "geowizard: 1 of 3 inputs failed" and len(err) == 2  # --quiet: no loading bars
    depth = np.load(out / "b_photo_depth.npy")
    assert depth.shape == (30, 40) and depth.dtype == np.float32
    raw = np.load(out / "normal_npy" / "b_photo_pred.npy")
    opencv = np.load(out / "b_photo_normal.npy")
    np.testing.assert_array_equal(opencv, -raw)  # geowizard -> opencv negates all three axes
    np.testing.assert_array_equal(np.load(out / "depth_npy" / "b_photo_pred.npy"), depth)
    png16 = np.asarray(Image.open(out / "b_photo_depth.png"))
    np.testing.assert_allclose(png16 / 65535.0, depth, atol=1 / 65535)
    np.testing.assert_allclose(read_normals(out / "b_photo_normal.png", "opencv"), opencv, atol=2e-5)
    for name in (
        "depth_colored/b_photo_pred_colored.png",
        "normal_colored/a_grey_pred_colored.png",
        "a_grey_depth_colored.png",
    ):
        assert (out / name).is_file()
    assert not list(out.glob("broken*")) and not list(out.glob("*.tmp*"))


def test_predict_missing_checkpoint_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    Image.new("RGB", (8, 8)).save(tmp_path / "x.png")
    code = main(["predict", str(tmp_path / "x.png"), "-o", str(tmp_path / "o"), "--checkpoint", str(tmp_path / "none")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such GeoWizard checkpoint folder" in err[0]


def _args(inputs, out, checkpoint, *extra):
    return [
        "predict",
        *map(str, inputs),
        "-o",
        str(out),
        *tiny_predictor_options(checkpoint),
        "--quiet",
        *extra,
    ]


def _image(path, size=(20, 16)):
    Image.fromarray((np.random.default_rng(len(str(path))).random(size[::-1] + (3,)) * 255).astype(np.uint8)).save(path)
    return path


def test_same_stem_inputs_are_refused_before_any_prediction(tiny_v1_path, tmp_path, capsys):
    _image(tmp_path / "a.png")
    _image(tmp_path / "a.jpg")
    assert main(_args([tmp_path], tmp_path / "out", tiny_v1_path)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "have the same stem" in err[0] and "a.jpg" in err[0] and "a.png" in err[0]
    assert not (tmp_path / "out").exists()


def test_predicting_a_folder_into_itself_ignores_its_own_outputs(tiny_v1_path, tmp_path, monkeypatch):
    from geowizard.config import PredictorConfig

    _image(tmp_path / "a.png")
    _image(tmp_path / "b.jpg")
    seen = []
    real = PredictorConfig.load_pipeline

    def recording(self, **kwargs):
        pipe = real(self, **kwargs)
        return lambda image, **options: seen.append(image.size) or pipe(image, **options)

    monkeypatch.setattr(PredictorConfig, "load_pipeline", recording)
    assert main(_args([tmp_path], tmp_path, tiny_v1_path)) == 0
    outputs = sorted(p.name for p in tmp_path.iterdir() if p.is_file())
    assert len(seen) == 2 and "a_depth.png" in outputs and "b_normal.png" in outputs
    assert main(_args([tmp_path], tmp_path, tiny_v1_path)) == 0
    assert len(seen) == 2  # complete: nothing predicted again, and none of the PNGs the first run wrote
    assert main([*_args([tmp_path], tmp_path, tiny_v1_path), "--overwrite"]) == 0
    assert len(seen) == 4  # the two photos again, none of the PNGs the first run wrote


def test_an_output_that_would_overwrite_an_input_is_refused(tiny_v1_path, tmp_path, capsys):
    _image(tmp_path / "x.png")
    _image(tmp_path / "x_depth.png")  # the user's own image, which x's depth PNG would replace
    before = (tmp_path / "x_depth.png").read_bytes()
    assert main(_args([tmp_path], tmp_path, tiny_v1_path)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refusing to overwrite the input" in err[0] and err[0].endswith("x_depth.png")
    assert (tmp_path / "x_depth.png").read_bytes() == before


def test_bad_images_are_found_before_the_model_loads_and_the_rest_is_done(tiny_v1_path, tmp_path, capsys):
    from tests.recon.test_io import png_header_only

    _image(tmp_path / "good.png")
    png_header_only(tmp_path / "bomb.png", 30000, 30000)
    (tmp_path / "empty.jpg").write_bytes(b"")
    assert main(_args([tmp_path, tmp_path / "missing.png"], tmp_path / "out", tiny_v1_path)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert any("over the limit" in line and line.endswith("bomb.png") for line in err)
    assert any("not a readable image" in line and line.endswith("empty.jpg") for line in err)
    assert any("no such file or folder" in line for line in err)
    assert err[-1] == "geowizard: 3 of 4 inputs failed" and all(line.startswith("geowizard: ") for line in err)
    assert (tmp_path / "out" / "good_depth.npy").is_file()


@pytest.mark.parametrize("damage", ["truncated weights", "broken config"])
def test_a_damaged_checkpoint_piece_is_named(tiny_v1_path, tmp_path, capsys, damage):
    import shutil

    broken = shutil.copytree(tiny_v1_path, tmp_path / "ckpt")
    if damage == "truncated weights":
        weights = next((broken / "unet").glob("*.safetensors"))
        weights.write_bytes(weights.read_bytes()[:100])
    else:
        (broken / "vae" / "config.json").write_text("{ not json")
    _image(tmp_path / "a.png")
    assert main(_args([tmp_path / "a.png"], tmp_path / "out", broken)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    part = "unet" if damage == "truncated weights" else "vae"
    assert len(err) == 1 and f"cannot load the checkpoint's {part}" in err[0] and err[0].endswith(part)


@pytest.mark.parametrize(
    "option", [["--steps", "0"], ["--ensemble", "-1"], ["--processing-res", "-5"], ["--domain", "space"]]
)
def test_bad_options_are_refused_before_loading(tmp_path, capsys, option):
    with pytest.raises(SystemExit) as stop:
        main(["predict", str(tmp_path), "-o", str(tmp_path / "o"), "--checkpoint", str(tmp_path / "none"), *option])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("geowizard predict: error: argument")


def test_version(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0 and capsys.readouterr().out.startswith("geowizard (geowizard-recon) ")


def test_pickled_weights_are_never_loaded(tiny_v1_path, tmp_path, capsys):
    import shutil

    from diffusers import UNet2DConditionModel

    pickled = shutil.copytree(tiny_v1_path, tmp_path / "ckpt")
    unet = UNet2DConditionModel.from_pretrained(pickled / "unet")
    shutil.rmtree(pickled / "unet")
    unet.save_pretrained(pickled / "unet", safe_serialization=False)  # diffusion_pytorch_model.bin only
    assert list((pickled / "unet").glob("*.bin")) and not list((pickled / "unet").glob("*.safetensors"))
    _image(tmp_path / "a.png")
    assert main(_args([tmp_path / "a.png"], tmp_path / "out", pickled)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot load the checkpoint's unet" in err[0]
