"""The one-process loop: data order, accumulation, checkpoints, exact resume in a fresh process (spec T9)."""

import dataclasses
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from PIL import Image

from geowizard.training.checkpoint import complete_checkpoints
from geowizard.training.config import PRESETS, load_config
from geowizard.training.data.folder import FolderDataset
from geowizard.training.trainer import Trainer
from recon.errors import InputError
from tests.geowizard.training.test_folder import write_folder

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture
def run_config(tiny_config, tmp_path):
    write_folder(tmp_path / "data")
    return dataclasses.replace(
        tiny_config,
        output_dir=str(tmp_path / "run"),
        datasets=(str(tmp_path / "data"),),
        resolution=(32, 48),
        train_batch_size=2,
        gradient_accumulation_steps=2,
        checkpointing_steps=2,
        learning_rate=1e-3,
        gradient_checkpointing=False,
    )


def test_the_data_order_is_a_permutation_per_epoch_with_its_own_crops(run_config):
    trainer = Trainer(run_config, FolderDataset(run_config.datasets[0]))
    names = [s.name for k in range(2) for s in trainer.samples(k)]  # 4 samples: epochs 0 and 1 of 2 scenes
    assert sorted(names[:2]) == sorted(names[2:]) == ["floor", "room"]
    again = trainer.samples(1)
    assert all((a.rgb == b.rgb).all() for a, b in zip(trainer.samples(1), again))  # counters, not a stream
    assert all(s.size == (32, 48) for s in again)


def test_checkpoints_are_complete_pruned_and_refuse_another_config(run_config):
    trainer = Trainer(run_config, FolderDataset(run_config.datasets[0]), keep=2)
    losses = trainer.train(6)
    assert len(losses) == 6 and all(torch.isfinite(torch.tensor(losses)))
    kept = complete_checkpoints(trainer.checkpoints)
    assert [p.name for p in kept] == ["step-00000004", "step-00000006"]
    assert {p.name for p in kept[-1].iterdir()} == {
        "unet",
        "unet_ema",
        "optimizer.pt",
        "lr_scheduler.pt",
        "trainer_state.json",
    }
    other = Trainer(dataclasses.replace(run_config, learning_rate=2e-3), FolderDataset(run_config.datasets[0]))
    with pytest.raises(InputError, match=r"made with other settings \(learning_rate: 0\.001 there, 0\.002 here\)"):
        other.resume("latest")


@pytest.mark.slow
def test_a_resumed_run_in_a_fresh_process_is_bit_identical(run_config, tmp_path):
    straight = Trainer(run_config, FolderDataset(run_config.datasets[0]))
    straight.train(4)
    halves = dataclasses.replace(run_config, output_dir=str(tmp_path / "halves"))
    Trainer(halves, FolderDataset(halves.datasets[0])).train(2)
    script = textwrap.dedent(
        """
        import sys, torch
        from geowizard.training.config import load_config
        from geowizard.training.data.folder import FolderDataset
        from geowizard.training.trainer import Trainer
        config = load_config(sys.argv[1])
        trainer = Trainer(config, FolderDataset(config.datasets[0]))
        trainer.resume("latest")
        trainer.train(4)
        torch.save({"unet": trainer.unet.state_dict(), "ema": trainer.ema.shadow_params, "losses": trainer.losses},
                   sys.argv[2])
        """
    )
    out = tmp_path / "resumed.pt"
    done = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "halves" / "config.yaml"), str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    resumed = torch.load(out, weights_only=True)
    assert resumed["losses"] == straight.losses
    for name, tensor in straight.unet.state_dict().items():
        assert torch.equal(resumed["unet"][name], tensor), name
    assert all(torch.equal(a, b) for a, b in zip(resumed["ema"], straight.ema.shadow_params))


def test_the_run_file_may_live_in_the_run_folder_and_is_never_rewritten(run_config, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    own = run / "config.yaml"  # the user's run file, in preset form: not what the trainer would write
    reference = PRESETS["reference"]
    changes = {
        k: list(v) if isinstance(v, tuple) else v
        for k, v in dataclasses.asdict(run_config).items()
        if v != getattr(reference, k)
    }
    own.write_text(yaml.safe_dump({"preset": "reference", **changes}))
    written = own.read_bytes()
    assert load_config(own) == run_config
    Trainer(load_config(own), FolderDataset(run_config.datasets[0])).train(2)
    assert own.read_bytes() == written  # the user's file, as it was
    other = dataclasses.replace(run_config, learning_rate=2e-3)
    with pytest.raises(InputError, match=r"holds the config\.yaml of other settings \(learning_rate: 0\.001 there"):
        Trainer(other, FolderDataset(run_config.datasets[0])).train(2)
    assert own.read_bytes() == written


def test_data_loading_workers_draw_the_same_micro_batches(run_config):
    config = dataclasses.replace(run_config, report_to="none", checkpointing_steps=1000)
    dataset = FolderDataset(config.datasets[0])
    inline = Trainer(config, dataset).train(2)
    workers = dataclasses.replace(config, dataloader_num_workers=2, output_dir=config.output_dir + "-workers")
    assert Trainer(workers, dataset).train(2) == inline


def test_the_masked_mode_scores_only_the_valid_latent_cells(run_config, monkeypatch):
    import geowizard.training.trainer as trainer_module

    seen = []
    encode = trainer_module.encode_batch
    monkeypatch.setattr(trainer_module, "encode_batch", lambda *a, **k: seen.append(encode(*a, **k)) or seen[-1])
    config = dataclasses.replace(run_config, report_to="none", checkpointing_steps=1000, gradient_accumulation_steps=1)
    (Path(config.datasets[0]) / "mask").mkdir()
    hole = np.ones((48, 64), np.uint8) * 255
    hole[:, :20] = 0  # the left 20 columns are not measured
    for stem in ("floor", "room"):
        Image.fromarray(hole).save(Path(config.datasets[0]) / "mask" / f"{stem}.png")
    dataset = FolderDataset(config.datasets[0])
    filled = Trainer(config, dataset).train(1)
    assert seen[-1].latent_mask is None
    masked = Trainer(dataclasses.replace(config, invalid_policy="mask", output_dir=config.output_dir + "-m"), dataset)
    assert masked.train(1) != filled
    samples = masked.samples(0)
    cells = np.stack([s.valid for s in samples]).reshape(len(samples), 4, 8, 6, 8).all(axis=(2, 4))
    assert torch.equal(seen[-1].latent_mask[:, 0].cpu(), torch.from_numpy(cells)) and not cells.all()


def test_a_run_folder_owned_by_a_live_run_is_refused(run_config):
    import json
    import os

    lock = Path(run_config.output_dir) / ".train" / "lock"
    lock.parent.mkdir(parents=True)
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock.write_text(json.dumps({"host": os.uname().nodename, "pid": holder.pid, "started": 0}))
        with pytest.raises(InputError, match=r"another run .* owns this output folder"):
            Trainer(run_config, FolderDataset(run_config.datasets[0])).train(1)
        assert not (Path(run_config.output_dir) / "checkpoints").exists()
    finally:
        holder.kill()
        holder.wait()
    Trainer(run_config, FolderDataset(run_config.datasets[0])).train(1)  # its holder is gone: the lock is taken over
    assert not lock.exists()


def test_a_tracker_that_is_not_installed_is_refused_before_training(run_config, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(ValueError, match=r"report_to: wandb needs the wandb package"):
        Trainer(dataclasses.replace(run_config, report_to="wandb"), FolderDataset(run_config.datasets[0]))


def test_a_damaged_checkpoint_is_one_line_naming_it(run_config):
    from geowizard.training.checkpoint import weights_to_export

    config = dataclasses.replace(run_config, report_to="none")
    trainer = Trainer(config, FolderDataset(config.datasets[0]))
    trainer.train(2)
    latest = complete_checkpoints(trainer.checkpoints)[-1]
    (latest / "optimizer.pt").write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="cannot load the checkpoint") as raised:
        Trainer(config, FolderDataset(config.datasets[0])).resume("latest")
    assert str(raised.value).endswith(latest.name)
    (latest / "unet_ema" / "diffusion_pytorch_model.safetensors").write_bytes(b"garbage")
    with pytest.raises(InputError, match="cannot load the checkpoint's weights"):
        weights_to_export(trainer.unet, latest)


def test_keep_best_keeps_the_checkpoint_of_the_lowest_validation_abs_rel(run_config):
    import json

    from geowizard.training.checkpoint import weights_to_export

    config = dataclasses.replace(
        run_config, report_to="none", keep_best=True, validation_steps=1, validation_num_inference_steps=2
    )
    dataset = FolderDataset(config.datasets[0])
    trainer = Trainer(config, dataset, validation=list(dataset))
    trainer.train(4)
    records = [json.loads(line) for line in (trainer.run / "validation.jsonl").read_text().splitlines()]
    means = [np.mean([s["abs_rel"] for s in r["scores"]]) for r in records]
    best = trainer.checkpoints / "best"
    state = json.loads((best / "trainer_state.json").read_text())
    assert state["global_step"] == records[int(np.argmin(means))]["step"] and state["best_score"] == min(means)
    assert best not in complete_checkpoints(trainer.checkpoints)  # never pruned, never "latest"
    assert weights_to_export(trainer.unet, best) == "ema"


def test_a_checkpoint_from_before_a_setting_existed_resumes_while_the_setting_holds_its_default(run_config):
    import json

    config = dataclasses.replace(run_config, report_to="none")
    trainer = Trainer(config, FolderDataset(config.datasets[0]))
    trainer.train(2)
    state_path = complete_checkpoints(trainer.checkpoints)[-1] / "trainer_state.json"
    state = json.loads(state_path.read_text())
    del state["settings"]["lora_rank"], state["settings"]["invalid_policy"]  # as an older version wrote it
    state_path.write_text(json.dumps(state))
    Trainer(config, FolderDataset(config.datasets[0])).resume("latest")
    masked = dataclasses.replace(config, invalid_policy="mask")
    with pytest.raises(InputError, match=r"invalid_policy: 'fill' there, 'mask' here"):
        Trainer(masked, FolderDataset(config.datasets[0])).resume("latest")


def test_a_run_that_fails_its_checks_leaves_nothing_and_the_corrected_run_starts(run_config):
    """A sample refused on the first micro-batch: no run folder (so no config.yaml of other settings) remains."""
    dataset = FolderDataset(run_config.datasets[0])

    class Refused(list):
        def __getitem__(self, index):
            raise InputError("depth is not finite in any pixel", "data/depth/a.npy")

    broken = dataclasses.replace(run_config, learning_rate=5e-4)
    with pytest.raises(InputError, match="not finite"):
        Trainer(broken, Refused(dataset[i] for i in range(len(dataset)))).train(1)
    assert not Path(run_config.output_dir).exists()
    assert len(Trainer(run_config, dataset).train(1)) == 1  # other settings, the same folder: it starts
    # In a folder that existed before, only what the failed run wrote goes.
    other = Path(run_config.output_dir).parent / "existing"
    (other / "notes.txt").parent.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not finite"):
        Trainer(dataclasses.replace(broken, output_dir=str(other)), Refused(list(dataset))).train(1)
    assert sorted(p.name for p in other.iterdir() if not p.name.startswith(".")) == ["notes.txt"]
