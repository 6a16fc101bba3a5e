"""Two processes (gloo, launched by torchrun) train exactly as one process that accumulates (spec R4, R5: T10)."""

import dataclasses
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from geowizard.training.config import save_config
from tests.geowizard.training.test_folder import write_folder

ROOT = Path(__file__).resolve().parents[3]

# Trains the run file argv[1] up to step argv[3] (resuming its latest checkpoint when argv[4] is "resume");
# the main process saves the weights and the losses to argv[2].
SCRIPT = textwrap.dedent(
    """
    import sys, torch
    from geowizard.training.config import load_config
    from geowizard.training.data.folder import FolderDataset
    from geowizard.training.trainer import Trainer
    config = load_config(sys.argv[1])
    trainer = Trainer(config, FolderDataset(config.datasets[0]))
    if sys.argv[4] == "resume":
        trainer.resume("latest")
    trainer.train(int(sys.argv[3]))
    if trainer.accelerator.is_main_process:
        torch.save({"unet": trainer.unet.state_dict(), "losses": trainer.losses,
                    "processes": trainer.accelerator.num_processes,
                    "backend": str(trainer.accelerator.state.backend)}, sys.argv[2])
    """
)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _train(tmp_path: Path, config, name: str, launcher: list[str], *, steps=3, resume=False, run=None) -> dict:
    config = dataclasses.replace(config, output_dir=str(tmp_path / (run or name)))
    run_file = save_config(config, tmp_path / f"{name}.yaml")
    script = tmp_path / "train.py"
    script.write_text(SCRIPT)
    out = tmp_path / f"{name}.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [*launcher, str(script), str(run_file), str(out), str(steps), "resume" if resume else "new"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return torch.load(out, weights_only=True)


def _torchrun() -> list[str]:
    """Two processes on this machine (gloo on the CPU)."""
    port = ["--master-addr", "127.0.0.1", "--master-port", str(_free_port())]
    return [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", *port]


def _one_sample_config(tiny_config, tmp_path: Path, **settings):
    """One sample per micro-batch from a two-scene folder, plain SGD at lr 1e-3, no logging.

    Two processes reduce the gradients in another order than one process accumulating, and that order
    changes their last bits on some CPUs. SGD's step is linear in the gradient, so the weights then differ
    by about lr * steps * eps * |g|, far below the bound of the tests; Adam would scale the last bits of a
    tiny gradient up to a step of the full learning rate, a difference that is no property of the code.
    """
    write_folder(tmp_path / "data")
    return dataclasses.replace(
        tiny_config,
        datasets=(str(tmp_path / "data"),),
        resolution=(32, 48),
        train_batch_size=1,
        optimizer="sgd",
        learning_rate=1e-3,
        gradient_checkpointing=False,
        report_to="none",
        **settings,
    )


@pytest.mark.slow
def test_two_processes_train_as_one_process_accumulating_two_micro_batches(tiny_config, tmp_path):
    config = _one_sample_config(tiny_config, tmp_path)
    one = _train(tmp_path, dataclasses.replace(config, gradient_accumulation_steps=2), "one", [sys.executable])
    two = _train(tmp_path, dataclasses.replace(config, gradient_accumulation_steps=1), "two", _torchrun())
    assert (one["processes"], two["processes"]) == (1, 2)
    assert two["backend"] == "gloo"
    assert one["losses"] == pytest.approx(two["losses"], rel=1e-6)
    start = _untrained(tmp_path, config)
    _assert_same_steps(two["unet"], one["unet"], start)
    moved = sum(float((one["unet"][n] - start[n]).norm()) for n in one["unet"])
    assert moved > 1e-3  # three steps at lr 1e-3 changed the weights, so the agreement above is not vacuous


def _untrained(tmp_path: Path, config) -> dict:
    """The weights a run starts from (the same seed, a learning rate too small to move them)."""
    return _train(tmp_path, dataclasses.replace(config, learning_rate=1e-12), "untrained", [sys.executable])["unet"]


def _assert_same_steps(weights: dict, expected: dict, start: dict) -> None:
    """``weights`` took the steps of ``expected``: equal up to float32 rounding of the weights (1e-6 of their
    size) and of the steps' gradients, which sum many terms that may cancel (1e-4 of how far they moved; a
    zero-initialised bias moves by 1e-5 and differs by 1e-11 between reduction orders)."""
    for name, weight in expected.items():
        difference = (weights[name] - weight).norm()
        assert difference <= 1e-6 * weight.norm() + 1e-4 * (weight - start[name]).norm() + 1e-12, name


@pytest.mark.slow
def test_a_run_resumes_on_two_processes_where_one_left_off(tiny_config, tmp_path):
    """Spec R6: the world size may change when the global batch stays (here 1 x 2 accumulation, then 2 x 1)."""
    config = _one_sample_config(tiny_config, tmp_path, checkpointing_steps=1)
    one_process = dataclasses.replace(config, gradient_accumulation_steps=2)
    straight = _train(tmp_path, one_process, "straight", [sys.executable])
    _train(tmp_path, one_process, "first", [sys.executable], steps=2, run="switched")
    two_processes = dataclasses.replace(config, gradient_accumulation_steps=1)
    switched = _train(tmp_path, two_processes, "second", _torchrun(), resume=True, run="switched")
    assert switched["processes"] == 2 and switched["losses"] == pytest.approx(straight["losses"], rel=1e-6)
    _assert_same_steps(switched["unet"], straight["unet"], _untrained(tmp_path, one_process))
