import json

import numpy as np
import open3d as o3d
import pytest
import trimesh
from PIL import Image

from recon.cli.recon_mesh import main
from tests.conftest import shared_path, tiny_predictor_options


@pytest.fixture(scope="module")
def crab():
    return shared_path("geowizard_samples", "crab")


def crab_args(crab, out, *extra):
    return [
        str(crab / "mask.png"),
        str(out),
        "--depth",
        str(crab / "depth_pred.npy"),
        "--normal",
        str(crab / "normal_pred.npy"),
        "--normal-convention",
        "geowizard",
        "--domain",
        "object",
        "--quiet",
        *extra,
    ]


@pytest.mark.slow
def test_crab_to_ply_and_glb_loadable_with_colours(crab, tmp_path):
    assert (
        main(
            crab_args(
                crab,
                tmp_path / "crab.ply",
                "--save-cues",
                str(tmp_path / "cues"),
                "--preview",
                str(tmp_path / "crab.png"),
            )
        )
        == 0
    )
    assert main(crab_args(crab, tmp_path / "crab.glb")) == 0
    ply = trimesh.load(tmp_path / "crab.ply", process=False)
    assert len(ply.faces) > 100_000 and np.isfinite(ply.vertices).all()
    assert ply.visual.vertex_colors[:, :3].std() > 10
    glb = trimesh.load(tmp_path / "crab.glb", force="mesh", process=False)
    assert len(glb.faces) == len(ply.faces) and glb.visual.kind == "texture"
    o3d_mesh = o3d.io.read_triangle_mesh(str(tmp_path / "crab.ply"))
    assert len(o3d_mesh.triangles) == len(ply.faces) and o3d_mesh.has_vertex_colors() and o3d_mesh.has_vertex_normals()
    intrinsics = json.loads((tmp_path / "cues" / "intrinsics.json").read_text())
    # GeoWizard's crab does not determine the focal length: the documented default is used, and said.
    assert intrinsics["source"].startswith("default 60°") and intrinsics["width"] == 512
    assert intrinsics["focal_estimate"]["determined"] is False
    lo, hi = intrinsics["focal_estimate"]["fov_x_interval_deg"]
    assert lo < 60 < hi and hi - lo > 30
    depth = np.load(tmp_path / "cues" / "depth.npy")
    assert np.isfinite(depth).sum() > 80_000
    preview = np.asarray(Image.open(tmp_path / "crab.png"))
    assert preview.shape[2] == 3 and preview.std() > 10


@pytest.mark.slow
def test_points_output(crab, tmp_path):
    assert main(crab_args(crab, tmp_path / "crab_points.ply", "--points", "--fov", "60")) == 0
    cloud = trimesh.load(tmp_path / "crab_points.ply", process=False)
    assert len(cloud.vertices) > 80_000


@pytest.mark.slow
def test_example_runs_without_a_checkpoint(tmp_path, capsys, monkeypatch):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    assert main(["--example", str(tmp_path / "example.obj")]) == 0
    err = capsys.readouterr().err
    assert "predictor skipped" in err and "hf download" in err
    assert main(["--example", str(tmp_path / "quiet.obj"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""  # --quiet: nothing but errors
    assert (tmp_path / "example.obj").is_file() and (tmp_path / "example.mtl").is_file()
    assert main(["--example", str(tmp_path / "light.ply"), "--quiet", "--decimate", "0.25"]) == 0
    full = trimesh.load(tmp_path / "example.obj", process=False)
    light = trimesh.load(tmp_path / "light.ply", process=False)
    assert 0.24 * len(full.faces) <= len(light.faces) <= 0.3 * len(full.faces)


def test_decimate_takes_a_fraction(tmp_path, capsys):
    with pytest.raises(SystemExit) as raised:
        main(["--example", str(tmp_path / "out.ply"), "--decimate", "0"])
    assert raised.value.code == 2
    assert "argument --decimate: must lie in (0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "out.ply").exists()


def test_full_command_with_the_tiny_checkpoint(tmp_path):
    from geowizard.testing import save_tiny_checkpoint

    checkpoint = save_tiny_checkpoint(tmp_path / "tiny")
    image = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    Image.fromarray(image).save(tmp_path / "photo.png")
    code = main(
        [
            str(tmp_path / "photo.png"),
            str(tmp_path / "photo.ply"),
            *tiny_predictor_options(checkpoint, steps=2, resolution=64),
            "--quiet",
            "--fov",
            "60",
        ]
    )
    assert code == 0
    mesh = trimesh.load(tmp_path / "photo.ply", process=False)
    assert len(mesh.faces) > 0 and np.isfinite(mesh.vertices).all()


@pytest.mark.parametrize(
    "case, message",
    [
        ("unknown extension", "unknown output format .fbx"),
        ("unwritable output", "cannot create the folder"),
        ("conflicting options", "not allowed with argument"),
        ("mismatched cue sizes", "but the image is 512x512"),
        ("unreadable image", "not a readable image"),
        ("missing checkpoint", "hf download"),
    ],
)
def test_bad_input_one_line_error_nonzero_exit_nothing_written(crab, tmp_path, capsys, monkeypatch, case, message):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    out = tmp_path / "out.ply"
    args = {
        "unknown extension": crab_args(crab, tmp_path / "out.fbx"),
        "unwritable output": crab_args(crab, tmp_path / "broken.png" / "out.ply"),
        "conflicting options": crab_args(crab, out, "--fov", "50", "--focal", "400"),
        "mismatched cue sizes": crab_args(crab, out)[:2] + ["--depth", str(tmp_path / "small.npy"), "--quiet"],
        "unreadable image": [str(tmp_path / "broken.png"), str(out), "--quiet"],
        "missing checkpoint": [str(crab / "mask.png"), str(out), "--quiet"],
    }[case]
    np.save(tmp_path / "small.npy", np.zeros((10, 10), np.float32))
    (tmp_path / "broken.png").write_bytes(b"not a png")
    if case == "conflicting options":
        with pytest.raises(SystemExit) as raised:
            main(args)
        code = raised.value.code
    else:
        code = main(args)
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("recon-mesh: error: ") and message in err[0]
    assert not out.exists() and not list(tmp_path.glob("*.fbx")) and not list(tmp_path.glob(".out*"))


def test_every_declared_option_is_a_flag_whose_value_reaches_the_configuration():
    """An option is declared once, as a field of ReconstructionConfig (recon.core.config.option)."""
    from recon.cli.recon_mesh import build_parser, reconstruction_config
    from recon.core.config import ReconstructionConfig, declared_options

    parser = build_parser()
    for declared in declared_options(ReconstructionConfig):
        spec = declared.metadata["option"]
        flag = spec["flag"] or "--" + declared.name.replace("_", "-")
        if spec.get("action") == "store_true":
            words, expected = [flag], True
        elif "choices" in spec:
            expected = next(choice for choice in spec["choices"] if choice != declared.default)
            words = [flag, str(expected)]
        else:
            expected = spec["type"](str(declared.default * 2))
            words = [flag, str(expected)]
        config = reconstruction_config(parser.parse_args(["photo.jpg", "out.ply", *words]))
        assert getattr(config, declared.name) == expected != declared.default, declared.name
    assert reconstruction_config(parser.parse_args(["photo.jpg", "out.ply"])) == ReconstructionConfig()
