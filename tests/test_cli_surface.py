"""The command-line tools as a user meets them: versions, python -m, option order, aliases, help, progress."""

import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from geowizard.config import PredictorConfig
from tests.conftest import tiny_predictor_options

TOOLS = ["recon-mesh", "recon-cues", "geowizard"]


def parsers():
    from geowizard.cli import build_parser as geowizard_parser
    from recon.app.cli import build_parser as app_parser
    from recon.cli.recon_mesh import build_parser as mesh_parser
    from recon.cues.cli import build_parser as cues_parser

    predict = geowizard_parser().commands["predict"]
    return {
        "recon-mesh": mesh_parser(),
        "recon-cues": cues_parser(),
        "geowizard predict": predict,
        "recon-app": app_parser(),
    }


@pytest.mark.parametrize(
    "command",
    [
        ["recon-mesh", "--version"],
        ["recon-cues", "--version"],
        ["geowizard", "--version"],
        ["recon-eval", "--version"],
        ["recon-app", "--version"],
        [sys.executable, "-m", "recon", "--version"],
        [sys.executable, "-m", "recon", "eval", "--version"],
        [sys.executable, "-m", "recon", "mesh", "--version"],
        [sys.executable, "-m", "recon", "cues", "--version"],
        [sys.executable, "-m", "recon", "app", "--version"],
        [sys.executable, "-m", "geowizard", "--version"],
    ],
)
def test_every_tool_has_a_version_and_runs_as_a_module(command):
    from recon import __version__

    done = subprocess.run(command, capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip().endswith(__version__)


def test_python_m_recon_lists_its_tools():
    done = subprocess.run([sys.executable, "-m", "recon"], capture_output=True, text=True)
    assert done.returncode == 2 and all(tool in done.stdout for tool in ("mesh", "cues", "eval", "app"))
    done = subprocess.run([sys.executable, "-m", "recon", "paint"], capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "unknown tool" in done.stderr


@pytest.mark.parametrize("tool", ["recon-mesh", "recon-cues", "geowizard predict", "recon-app"])
def test_every_option_has_help_and_its_default_comes_from_the_config(tool):
    import argparse

    parser = parsers()[tool]
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction)) or not action.option_strings:
            continue
        assert action.help, f"{tool} {action.option_strings[0]} has no help"
    minimal = {
        "recon-mesh": ["a", "b"],
        "recon-cues": ["a", "b", "--format", "monosdf"],
        "geowizard predict": ["a", "-o", "b"],
        "recon-app": [],
    }[tool]
    args = parser.parse_args(minimal)
    assert PredictorConfig.from_args(args) == PredictorConfig()  # one source of the predictor's defaults


def test_a_predictor_config_survives_its_own_command_line():
    changed = PredictorConfig(
        checkpoint="some/folder",
        model_version="v2",
        base_checkpoint="sd2/folder",
        num_inference_steps=7,
        ensemble_size=2,
        seed=11,
        processing_resolution=0,
        timestep_spacing="trailing",
        dtype="bfloat16",
        device="cpu",
    )
    for config in (PredictorConfig(), changed):
        args = parsers()["recon-mesh"].parse_args(["a", "b", *config.to_arguments()])
        assert PredictorConfig.from_args(args) == config


def test_the_reference_scripts_spellings_are_aliases():
    parser = parsers()["geowizard predict"]
    ours = parser.parse_args(
        ["x", "-o", "y", "--steps", "4", "--ensemble", "5", "--processing-res", "512", "--dtype", "float16"]
    )
    theirs = parser.parse_args(
        ["x", "-o", "y", "--denoise_steps", "4", "--ensemble_size", "5", "--processing_res", "512", "--half_precision"]
    )
    assert PredictorConfig.from_args(ours) == PredictorConfig.from_args(theirs)
    assert PredictorConfig.from_args(ours).ensemble_size == 5


@pytest.fixture
def photo(tmp_path):
    from recon.testing.example import example_scene

    scene = example_scene(64, 48, scene="object")
    Image.fromarray(scene.image).save(tmp_path / "photo.png")
    np.save(tmp_path / "depth.npy", scene.depth_affine)
    np.save(tmp_path / "normal.npy", scene.normals_cv)
    return tmp_path


def mesh_command(folder, *extra):
    return [
        "recon-mesh",
        str(folder / "photo.png"),
        str(folder / "photo.ply"),
        "--depth",
        str(folder / "depth.npy"),
        "--normal",
        str(folder / "normal.npy"),
        "--fov",
        "60",
        "--domain",
        "object",
        *extra,
    ]


def test_progress_off_a_terminal_is_one_line_per_stage(photo):
    done = subprocess.run(mesh_command(photo), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "\r" not in done.stderr
    stages = [line for line in done.stderr.splitlines() if line.startswith("recon-mesh: ") and "/" in line]
    assert [line.split(": ")[1].split(" (")[0] for line in stages] == [
        "load",
        "mask",
        "scale/shift",
        "integrate",
        "mesh",
        "write",
    ]


def test_quiet_prints_nothing_on_success(photo):
    done = subprocess.run(mesh_command(photo, "--quiet"), capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout == "" and done.stderr == ""


def test_options_anywhere_in_every_tool(photo):
    reordered = [
        "recon-mesh",
        "--fov",
        "60",
        str(photo / "photo.png"),
        "--domain",
        "object",
        str(photo / "m.ply"),
        "--depth",
        str(photo / "depth.npy"),
        "--normal",
        str(photo / "normal.npy"),
        "--quiet",
    ]
    assert subprocess.run(reordered, capture_output=True, text=True).returncode == 0
    predict = parsers()["geowizard predict"]
    from geowizard.cli import main as geowizard_main

    with pytest.raises(SystemExit):  # --help after the paths parses, and exits 0
        geowizard_main(["predict", "a.png", "-o", "out", "b.png", "--help"])
    args = predict.parse_intermixed_args(["a.png", "-o", "out", "b.png", "--steps", "2"])
    assert [str(p) for p in args.inputs] == ["a.png", "b.png"] and args.num_inference_steps == 2
    from recon.cues.cli import build_parser as cues_parser

    args = cues_parser().parse_intermixed_args(["--format", "nerfstudio", "imgs", "--quiet", "out"])
    assert (str(args.images), str(args.out)) == ("imgs", "out")


def test_a_folder_of_photos_with_one_model_load(tmp_path, monkeypatch):
    from geowizard.testing import save_tiny_checkpoint
    from recon.cli.recon_mesh import main

    checkpoint = save_tiny_checkpoint(tmp_path / "tiny")
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.jpg", "c.png"):
        Image.fromarray((rng.random((40, 48, 3)) * 255).astype(np.uint8)).save(photos / name)
    loads = []
    real = PredictorConfig.load_pipeline
    monkeypatch.setattr(PredictorConfig, "load_pipeline", lambda self, **kw: loads.append(1) or real(self, **kw))
    argv = [
        str(photos),
        str(tmp_path / "meshes"),
        "--format",
        "glb",
        *tiny_predictor_options(checkpoint),
        "--fov",
        "60",
        "--quiet",
        "--preview",
        str(tmp_path / "previews"),
    ]
    assert main(argv) == 0
    assert len(loads) == 1
    assert sorted(p.name for p in (tmp_path / "meshes").iterdir() if not p.name.startswith(".")) == [
        "a.glb",
        "b.glb",
        "c.glb",
    ]
    assert sorted(p.name for p in (tmp_path / "previews").iterdir() if not p.name.startswith(".")) == [
        "a.png",
        "b.png",
        "c.png",
    ]
    # Previews written into the photo folder itself are not photos on the next run (the batch log says whose
    # they are); without it, p1.png would be a second photo with p1.jpg's stem.
    for name in ("a.png", "c.png"):
        (photos / name).unlink()
    (photos / "b.jpg").rename(photos / "p1.jpg")
    argv[0] = str(photos)
    argv[argv.index("--preview") + 1] = str(photos)
    assert main(argv) == 0 and (photos / "p1.png").is_file()
    assert len(loads) == 2
    assert main(argv) == 0
    assert len(loads) == 2  # complete: resumed with nothing to do, and p1.png is not a photo


@pytest.mark.parametrize("name", ["recon-mesh", "recon-cues", "geowizard predict", "recon-app"])
def test_help_is_plain_text_without_restructuredtext_markup(name):
    import re

    text = parsers()[name].format_help()
    assert "``" not in text and not re.search(r":[a-z]+:`", text) and not re.search(r"::$", text, re.M), text
