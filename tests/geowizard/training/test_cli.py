"""The training commands end to end: make-dataset-manifest, train, export, then recon-mesh on the export."""

import json
import subprocess
import sys

import pytest
import trimesh
import yaml
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from tests.geowizard.training.test_folder import write_folder


def geowizard(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "geowizard", *map(str, argv)], capture_output=True, text=True, cwd=cwd)


#: Runs ``geowizard`` with the arguments given, then prints which of the model libraries it imported.
IMPORTS_PROBE = (
    "import sys\nfrom geowizard.cli import main\ncode = main(sys.argv[1:])\n"
    "print([m for m in ('torch', 'diffusers', 'transformers') if m in sys.modules])\nsys.exit(code)"
)


def refused_before_the_model_code(*argv) -> str:
    """The one-line error of ``geowizard *argv``, checked to come before torch, diffusers or transformers load."""
    done = subprocess.run([sys.executable, "-c", IMPORTS_PROBE, *map(str, argv)], capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert done.stdout.strip() == "[]"
    return done.stderr


def test_make_dataset_manifest_checks_the_folder_before_writing(tmp_path):
    write_folder(tmp_path / "data", normals=None)
    (tmp_path / "data" / "geowizard_dataset.json").unlink()
    (tmp_path / "data" / "depth" / "room.npy").unlink()
    done = geowizard("make-dataset-manifest", tmp_path / "data", "--domain", "indoor")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "have no depth/ file: room" in done.stderr
    assert not (tmp_path / "data" / "geowizard_dataset.json").exists()
    write_folder(tmp_path / "data", normals=None)
    (tmp_path / "data" / "geowizard_dataset.json").unlink()
    done = geowizard("make-dataset-manifest", tmp_path / "data", "--domain", "indoor", "--fov", "60", "--weight", "2")
    assert done.returncode == 0, done.stderr
    written = json.loads((tmp_path / "data" / "geowizard_dataset.json").read_text())
    assert (written["assume_fov_deg"], written["weight"]) == (60, 2) and "far_plane" not in written
    again = geowizard("make-dataset-manifest", tmp_path / "data", "--domain", "indoor")
    assert again.returncode == 2 and "has a manifest already" in again.stderr


def test_a_run_file_with_a_typo_is_one_line(tmp_path):
    (tmp_path / "run.yaml").write_text("learning_rat: 1\n")
    refused = refused_before_the_model_code("train", "--config", tmp_path / "run.yaml")
    assert "unknown settings 'learning_rat'" in refused


def test_a_missing_base_model_or_dataset_is_one_line_before_anything_loads(tmp_path):
    write_folder(tmp_path / "data")
    (tmp_path / "run.yaml").write_text(f"base: {tmp_path / 'sd2'}\ndatasets: [{tmp_path / 'data'}]\n")
    refused = refused_before_the_model_code("train", "--config", tmp_path / "run.yaml")
    assert f"{tmp_path / 'sd2'}: no such Stable Diffusion 2 base folder" in refused
    assert not (tmp_path / "geowizard-run").exists()
    (tmp_path / "run.yaml").write_text(f"base: {tmp_path / 'sd2'}\ndatasets: [{tmp_path / 'nothing'}]\n")
    assert "nothing" in refused_before_the_model_code("train", "--config", tmp_path / "run.yaml")


def test_an_export_of_what_is_not_a_run_is_one_line_before_anything_loads(tmp_path):
    refused = refused_before_the_model_code("export", tmp_path / "nowhere", tmp_path / "out")
    assert "not a training run folder nor one of its checkpoints" in refused
    (tmp_path / "out").mkdir()
    assert "the export folder exists already" in refused_before_the_model_code("export", tmp_path, tmp_path / "out")


def write_run_file(tiny_config, tmp_path, **settings) -> dict:
    """``tmp_path/run.yaml``: the tiny components, a two-scene folder dataset and ``settings``; returns its values."""
    write_folder(tmp_path / "data")
    run = {
        "preset": "reference",
        "base": tiny_config.base,
        "image_encoder": tiny_config.image_encoder,
        "image_embed_dim": 32,
        "datasets": [str(tmp_path / "data")],
        "output_dir": str(tmp_path / "run"),
        "resolution": [32, 48],
        "gradient_accumulation_steps": 1,
        **settings,
    }
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(run))
    return run


@pytest.mark.slow
def test_train_export_and_mesh_with_the_exported_model(tiny_config, tmp_path):
    settings = dict(train_batch_size=2, max_train_steps=6, checkpointing_steps=3, learning_rate=1e-4)
    settings |= dict(validation_datasets=[str(tmp_path / "data")], validation_steps=3, validation_num_inference_steps=2)
    write_run_file(tiny_config, tmp_path, **settings)
    trained = geowizard("train", "--config", tmp_path / "run.yaml")
    assert trained.returncode == 0, trained.stderr[-2000:]
    assert "trained steps 1-6: mean loss" in trained.stdout and "6/6" in trained.stderr  # the progress bar
    assert trained.stdout.count("validation at step") == 2 and "indoor AbsRel" in trained.stdout
    validations = [json.loads(line) for line in (tmp_path / "run" / "validation.jsonl").read_text().splitlines()]
    assert [v["step"] for v in validations] == [3, 6]
    assert all(0 < v["scores"][0]["abs_rel"] < 10 and v["scores"][0]["domain"] == "indoor" for v in validations)
    events = EventAccumulator(str(next((tmp_path / "run" / "logs").rglob("events.out.tfevents.*")).parent)).Reload()
    assert {"train/loss", "val/indoor/abs_rel", "val/indoor/gc"} <= set(events.Tags()["scalars"])
    assert len(events.Scalars("train/loss")) == 6 and "val/grid" in events.Tags()["images"]
    resumed = geowizard("train", "--config", tmp_path / "run.yaml", "--resume", "latest")
    assert resumed.returncode == 0 and "trained steps" not in resumed.stdout  # the run was complete
    exported = geowizard("export", tmp_path / "run", tmp_path / "exported")
    assert exported.returncode == 0, exported.stderr[-2000:]
    for source, out, message in (
        (tmp_path / "run", tmp_path / "data", "the export folder exists already"),  # never over an input
        (tmp_path / "nowhere", tmp_path / "other", "not a training run folder nor one of its checkpoints"),
    ):
        refused = geowizard("export", source, out)
        assert refused.returncode == 2 and refused.stderr.count("\n") == 1 and message in refused.stderr
    assert not (tmp_path / "other").exists()
    info = json.loads((tmp_path / "exported" / "training_info.json").read_text())
    assert info["global_step"] == 6 and info["weights"] == "ema"
    photo = tmp_path / "data" / "rgb" / "room.png"
    mesh = tmp_path / "room.ply"
    command = [sys.executable, "-m", "recon", "mesh", photo, mesh, "--checkpoint", tmp_path / "exported"]
    command += ["--steps", "2", "--ensemble", "1", "--processing-res", "32", "--device", "cpu", "--fov", "60"]
    meshed = subprocess.run(list(map(str, command)), capture_output=True, text=True)
    assert meshed.returncode == 0, meshed.stderr[-2000:]
    assert len(trimesh.load(mesh, process=False).faces) > 0


@pytest.mark.slow
def test_a_killed_run_leaves_its_last_checkpoint_loadable_and_resumes(tiny_config, tmp_path):
    import os
    import signal
    import time

    from geowizard.training.checkpoint import complete_checkpoints

    # A checkpoint after every step: the kill lands in or between saves.
    run = write_run_file(
        tiny_config, tmp_path, train_batch_size=1, max_train_steps=100000, checkpointing_steps=1, report_to="none"
    )
    command = [sys.executable, "-m", "geowizard", "train", "--config", str(tmp_path / "run.yaml"), "--quiet"]
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    checkpoints = tmp_path / "run" / "checkpoints"
    deadline = time.monotonic() + 120
    while len(complete_checkpoints(checkpoints)) < 3 and time.monotonic() < deadline and child.poll() is None:
        time.sleep(0.05)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    latest = complete_checkpoints(checkpoints)[-1]
    step = json.loads((latest / "trainer_state.json").read_text())["global_step"]
    assert step >= 3
    run["max_train_steps"] = step + 2
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(run))
    resumed = geowizard("train", "--config", tmp_path / "run.yaml", "--resume", "latest")
    assert resumed.returncode == 0, resumed.stderr[-2000:]  # the dead run's lock is taken over
    assert f"trained steps {step + 1}-{step + 2}" in resumed.stdout
    assert not list(checkpoints.glob(".*.tmp"))  # no half-written checkpoint is left
    exported = geowizard("export", tmp_path / "run", tmp_path / "exported")
    assert exported.returncode == 0, exported.stderr[-2000:]


@pytest.mark.parametrize(
    "damage, message, culprit",
    [
        ("nan depth", "the depth is not usable: only 0% of its pixels hold usable depth", "depth/room.npy"),
        ("negative depth", "the depth is not usable: only 0% of its pixels hold usable depth", "depth/room.npy"),
        ("damaged png", "not a readable image", "rgb/room.png"),
    ],
)
def test_make_dataset_manifest_reads_every_sample_and_refuses_what_would_train_on_nothing(
    tmp_path, damage, message, culprit
):
    import numpy as np

    write_folder(tmp_path / "data")
    (tmp_path / "data" / "geowizard_dataset.json").unlink()
    depth = tmp_path / "data" / "depth" / "room.npy"
    if damage == "nan depth":
        np.save(depth, np.full_like(np.load(depth), np.nan))
    elif damage == "negative depth":
        np.save(depth, -np.abs(np.load(depth)))
    else:
        png = tmp_path / "data" / "rgb" / "room.png"
        png.write_bytes(png.read_bytes()[:200])
    done = geowizard("make-dataset-manifest", tmp_path / "data", "--domain", "indoor", "--quiet")
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert message in done.stderr and str(tmp_path / "data" / culprit) in done.stderr
    assert not (tmp_path / "data" / "geowizard_dataset.json").exists()
