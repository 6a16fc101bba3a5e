"""Each optional feature without its extra: one line naming the extra, exit 2, before any work.

The packages are hidden (``sys.modules[name] = None`` makes them unimportable
and invisible to ``importlib.util.find_spec``); nothing is uninstalled.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest
import tomllib
from PIL import Image

from recon.extras import _PACKAGE_NAMES, EXTRAS, MissingExtraError

ROOT = Path(__file__).resolve().parents[1]


def hide(monkeypatch, *modules: str) -> None:
    for name in modules:
        monkeypatch.setitem(sys.modules, name, None)


@pytest.fixture
def photo(tmp_path):
    """A 32x24 photo with its depth and normal cues, and an empty output folder."""
    Image.fromarray(np.full((24, 32, 3), 128, np.uint8)).save(tmp_path / "photo.png")
    np.save(tmp_path / "depth.npy", np.ones((24, 32)))
    np.save(tmp_path / "normal.npy", np.broadcast_to(np.array([0.0, 0.0, -1.0]), (24, 32, 3)))
    (tmp_path / "out").mkdir()
    return tmp_path


def recon_mesh(*argv: str) -> int:
    from recon.cli.recon_mesh import main

    return main(list(argv))


def cues(folder: Path) -> list[str]:
    return ["--depth", str(folder / "depth.npy"), "--normal", str(folder / "normal.npy")]


def the_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_preview_without_pyvista(monkeypatch, capsys, photo):
    hide(monkeypatch, "pyvista")
    out = photo / "out"
    assert recon_mesh(str(photo / "photo.png"), str(out / "m.ply"), *cues(photo), "--preview", str(out / "p.png")) == 2
    assert the_error(capsys) == "recon-mesh: error: --preview needs pyvista: pip install 'geowizard-recon[preview]'"
    assert list(out.iterdir()) == []


def test_watertight_without_open3d(monkeypatch, capsys, photo):
    hide(monkeypatch, "open3d")
    assert recon_mesh(str(photo / "photo.png"), str(photo / "out" / "m.ply"), *cues(photo), "--watertight") == 2
    assert the_error(capsys) == "recon-mesh: error: --watertight needs open3d: pip install 'geowizard-recon[open3d]'"


def test_a_photo_without_cues_needs_the_predictor(monkeypatch, capsys, photo):
    hide(monkeypatch, "diffusers")
    assert recon_mesh(str(photo / "photo.png"), str(photo / "out" / "m.ply")) == 2
    assert the_error(capsys) == (
        "recon-mesh: error: predicting cues with GeoWizard needs diffusers: pip install 'geowizard-recon[predict]' "
        "(or give --depth and --normal)"
    )


def test_a_folder_without_cue_folders_needs_the_predictor(monkeypatch, capsys, photo):
    hide(monkeypatch, "torch", "safetensors")
    photos = photo / "photos"
    photos.mkdir()
    (photo / "photo.png").rename(photos / "a.png")
    assert recon_mesh(str(photos), str(photo / "out")) == 2
    assert the_error(capsys) == (
        "recon-mesh: error: predicting the folder's cues with GeoWizard (or give --depth-dir and --normal-dir) "
        "needs torch, safetensors: pip install 'geowizard-recon[predict]'"
    )


def test_the_example_without_the_predictor_uses_its_rendered_cues(monkeypatch):
    """The demo's path: no model, no error; the note says what to install."""
    from recon.cli.recon_mesh import build_parser, make_predictor

    args = build_parser().parse_args(["--example", "x.glb"])
    hide(monkeypatch, "huggingface_hub")
    predictor, note = make_predictor(args, required=False)
    assert predictor is None
    assert note == "predicting cues with GeoWizard needs huggingface_hub: pip install 'geowizard-recon[predict]'"


def test_exr_depth_without_openexr(monkeypatch, capsys, photo):
    hide(monkeypatch, "OpenEXR")
    (photo / "depth.exr").write_bytes(b"")
    argv = [str(photo / "photo.png"), str(photo / "out" / "m.ply"), "--depth", str(photo / "depth.exr")]
    assert recon_mesh(*argv, "--normal", str(photo / "normal.npy")) == 2
    assert the_error(capsys) == (
        "recon-mesh: error: reading and writing EXR files needs openexr: pip install 'geowizard-recon[exr]'"
    )


def test_geowizard_predict_and_train_without_their_extras(monkeypatch, capsys, photo):
    from geowizard.cli import main

    with pytest.MonkeyPatch.context() as hidden:
        hide(hidden, "transformers")
        assert main(["predict", str(photo / "photo.png"), "-o", str(photo / "out")]) == 2
        assert the_error(capsys) == (
            "geowizard: error: geowizard predict needs transformers: pip install 'geowizard-recon[predict]'"
        )
    hide(monkeypatch, "peft")
    (photo / "run.yaml").write_text(f"output_dir: {photo / 'run'}\ndatasets: []\n")
    assert main(["train", "--config", str(photo / "run.yaml")]) == 2
    assert the_error(capsys) == "geowizard: error: geowizard train needs peft: pip install 'geowizard-recon[train]'"
    assert not (photo / "run").exists()


def test_ray_without_ray(monkeypatch, capsys, photo):
    from geowizard.cli import main

    hide(monkeypatch, "ray")
    assert main(["predict", str(photo / "photo.png"), "-o", str(photo / "out"), "--ray"]) == 2
    assert the_error(capsys) == "geowizard: error: --ray needs ray: pip install 'geowizard-recon[ray]'"


def test_app_and_mesh_protocol_without_their_extras(monkeypatch, capsys, photo):
    from recon.app.cli import main as app
    from recon.evaluation.cli import main as evaluate

    hide(monkeypatch, "gradio", "open3d")
    assert app([]) == 2
    assert the_error(capsys) == "recon-app: error: recon-app needs gradio: pip install 'geowizard-recon[app]'"
    argv = ["mesh", "--pred-mesh", "a.ply", "--gt-mesh", "b.ply", "--scene", "s"]
    assert evaluate(argv) == 2
    assert the_error(capsys) == (
        "recon-eval: error: recon-eval mesh (TSDF fusion and sampling) needs open3d: "
        "pip install 'geowizard-recon[open3d]'"
    )


def test_the_library_raises_an_import_error_that_names_the_extra(monkeypatch):
    import recon

    hide(monkeypatch, "accelerate")
    with pytest.raises(MissingExtraError, match=r"needs accelerate: pip install 'geowizard-recon\[predict\]'") as e:
        recon.reconstruct(np.full((24, 32, 3), 128, np.uint8))
    assert isinstance(e.value, ImportError)


def _requirement_names(extra: str, extras: dict[str, list[str]], seen: frozenset = frozenset()) -> set[str]:
    """The distribution names an extra installs, following ``geowizard-recon[...]`` references."""
    names = set()
    for requirement in extras[extra]:
        name = re.match(r"[A-Za-z0-9_.-]+", requirement).group(0).lower()
        if name == "geowizard-recon":
            for inner in re.search(r"\[(.*)\]", requirement).group(1).split(","):
                if inner not in seen:
                    names |= _requirement_names(inner.strip(), extras, seen | {extra})
        else:
            names.add(name)
    return names


def test_every_extra_the_tools_name_installs_the_packages_they_check():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for extra, modules in EXTRAS.items():
        installed = _requirement_names(extra, extras)
        for module in modules:
            assert _PACKAGE_NAMES.get(module, module).lower().replace("_", "-") in {
                n.replace("_", "-") for n in installed
            }, (extra, module)
    (everything,) = extras["all"]
    assert set(EXTRAS) <= set(re.search(r"\[(.*)\]", everything).group(1).split(","))


def test_the_readers_of_hdf5_files_without_h5py(monkeypatch, tmp_path):
    from geowizard.training.data.hypersim import read_hdf5
    from recon.evaluation.datasets.nyuv2 import NyuMat

    hide(monkeypatch, "h5py")
    with pytest.raises(
        MissingExtraError, match=r"^the NYUv2 \.mat reader needs h5py: pip install 'geowizard-recon\[eval\]'$"
    ):
        NyuMat(tmp_path / "nyu_depth_v2_labeled.mat")
    with pytest.raises(
        MissingExtraError, match=r"^reading Hypersim needs h5py: pip install 'geowizard-recon\[train\]'$"
    ):
        read_hdf5(tmp_path / "frame.hdf5", (768, 1024))


def test_recon_cues_predicting_without_the_predictor(monkeypatch, capsys, photo):
    from recon.cues.cli import main

    hide(monkeypatch, "torch")
    images = photo / "images"
    images.mkdir()
    (photo / "photo.png").rename(images / "a.png")
    (photo / "transforms.json").write_text(
        '{"frames": [{"file_path": "images/a.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],'
        ' "fl_x": 30, "fl_y": 30, "cx": 16, "cy": 12, "w": 32, "h": 24}]}'
    )
    argv = [str(images), str(photo / "cues"), "--format", "nerfstudio", "--transforms", str(photo / "transforms.json")]
    assert main(argv) == 2
    assert the_error(capsys) == (
        "recon-cues: error: GeoWizard's prediction needs torch: pip install 'geowizard-recon[predict]'"
    )
    assert not (photo / "cues").exists()
