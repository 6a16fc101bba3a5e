"""``recon-mesh`` on a folder and ``recon-cues``' prediction stage through the batch runner, locally and on Ray."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from PIL import Image

from recon.cli.recon_mesh import main as recon_mesh
from recon.cues.cli import main as recon_cues
from tests.conftest import tiny_predictor_options
from tests.recon.test_cues import save_images_and_cues, scene, write_colmap_text  # noqa: F401


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from geowizard.testing import save_tiny_checkpoint

    return save_tiny_checkpoint(tmp_path_factory.mktemp("tiny"))


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("photos")
    rng = np.random.default_rng(1)
    for i in range(4):
        Image.fromarray((rng.random((30, 40, 3)) * 255).astype(np.uint8)).save(folder / f"photo_{i}.png")
    return folder


def mesh_args(photos, out, checkpoint, *extra):
    return [str(photos), str(out), *tiny_predictor_options(checkpoint), "--fov", "60", "--quiet", *extra]


def hashes(out):
    files = [p for p in out.rglob("*") if p.is_file() and not any(s.startswith(".") for s in p.relative_to(out).parts)]
    return {p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def batch_counts(out):
    return json.loads((out / ".batch" / "manifest.json").read_text())["counts"]


@pytest.fixture(scope="module")
def local_meshes(photos, checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "meshes"
    assert recon_mesh(mesh_args(photos, out, checkpoint, "--cpus-per-worker", "1")) == 0
    return out


def test_a_folder_of_photos_resumes_and_refuses_other_settings(local_meshes, photos, checkpoint, monkeypatch, capsys):
    from geowizard.pipeline import GeoWizardPipeline

    before = hashes(local_meshes)
    assert sorted(before) == [f"photo_{i}.ply" for i in range(4)]
    with monkeypatch.context() as patched:
        patched.setattr(GeoWizardPipeline, "from_pretrained", lambda *a, **k: pytest.fail("the model was loaded"))
        assert recon_mesh(mesh_args(photos, local_meshes, checkpoint, "--cpus-per-worker", "1")) == 0
    assert batch_counts(local_meshes) == {"inputs": 4, "skipped_complete": 4, "done": 0, "failed": 0}
    (local_meshes / "photo_2.ply").unlink()
    assert recon_mesh(mesh_args(photos, local_meshes, checkpoint, "--cpus-per-worker", "1")) == 0
    assert batch_counts(local_meshes)["done"] == 1 and hashes(local_meshes) == before
    capsys.readouterr()
    assert recon_mesh(mesh_args(photos, local_meshes, checkpoint, "-k", "3")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "k 2.0 -> 3.0" in err[0] and "--overwrite" in err[0]


def test_a_bad_photo_is_listed_and_the_others_are_meshed(photos, checkpoint, tmp_path, capsys):
    import shutil

    folder = shutil.copytree(photos, tmp_path / "photos")
    (folder / "broken.png").write_bytes(b"\x89PNG but no more")
    out = tmp_path / "meshes"
    assert recon_mesh(mesh_args(folder, out, checkpoint)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("recon-mesh: error: not a readable image") and err[0].endswith("broken.png")
    assert err[1] == "recon-mesh: 1 of 5 images failed" and len(err) == 2
    assert sorted(p.name for p in out.glob("*.ply")) == [f"photo_{i}.ply" for i in range(4)]


def test_batch_options_need_a_folder(photos, checkpoint, tmp_path, capsys):
    assert recon_mesh(mesh_args(photos / "photo_0.png", tmp_path / "x.ply", checkpoint, "--ray")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "take a folder of images" in err[0]


@pytest.mark.slow
def test_recon_mesh_on_ray_writes_the_same_meshes(local_ray, local_meshes, photos, checkpoint, tmp_path):
    out = tmp_path / "meshes"
    assert recon_mesh(mesh_args(photos, out, checkpoint, "--ray", "--workers", "2", "--cpus-per-worker", "1")) == 0
    assert hashes(out) == hashes(local_meshes) and batch_counts(out)["done"] == 4


@pytest.mark.slow
def test_recon_cues_predicts_on_ray_and_exports_the_same_files(local_ray, scene, checkpoint, tmp_path):  # noqa: F811
    cue_scene, truth = scene
    save_images_and_cues(cue_scene, truth, tmp_path)
    write_colmap_text(tmp_path / "sparse", cue_scene, truth)
    argv = [str(tmp_path / "images"), "--format", "monosdf", "--colmap", str(tmp_path / "sparse")]
    argv += [*tiny_predictor_options(checkpoint), "--quiet", "--cpus-per-worker", "1"]
    local, on_ray = tmp_path / "local" / "scene", tmp_path / "ray" / "scene"  # the folder name is in the config
    assert recon_cues([*argv, str(local)]) == 0
    assert recon_cues([*argv, str(on_ray), "--ray", "--workers", "2"]) == 0
    assert hashes(on_ray) == hashes(local)
    assert batch_counts(on_ray) == {"inputs": 3, "skipped_complete": 0, "done": 3, "failed": 0}


def test_recon_cues_lists_every_frame_it_cannot_predict_and_exports_nothing(scene, checkpoint, tmp_path, capsys):  # noqa: F811
    cue_scene, truth = scene
    save_images_and_cues(cue_scene, truth, tmp_path)
    (tmp_path / "images" / "view_b.png").write_bytes(b"\x89PNG damaged")
    out = tmp_path / "out"
    argv = [
        str(tmp_path / "images"),
        str(out),
        "--format",
        "nerfstudio",
        *tiny_predictor_options(checkpoint),
        "--quiet",
    ]
    assert recon_cues(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("recon-cues: error: not a readable image") and err[0].endswith("view_b.png")
    assert err[1] == "recon-cues: 1 of 3 frames failed; nothing was exported" and len(err) == 2
    assert not (out / "transforms.json").exists() and len(list((out / ".cue_cache").glob("*.npz"))) == 2
