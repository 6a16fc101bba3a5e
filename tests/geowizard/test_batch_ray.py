"""``geowizard predict --ray``: the same bytes as the local loop, killed workers retried, poison inputs bounded.

The plan is ``../shared/specs/scale-out.md`` §5 (Ray engine). Ray runs
locally on this machine's two CPUs; each Ray Data run takes 15-25 s.
Workers die for real (a SIGKILL of their own process on the inputs a test's
kill plan names, ``ray_kills.py``), with no hook in the production code.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from geowizard.cli import main, output_files
from tests.geowizard.batch_helpers import (
    N_FRAMES,
    hidden_temporaries,
    logged_rows,
    manifest,
    output_hashes,
    predict_args,
    write_frames,
)

ray = pytest.importorskip("ray", reason="the Ray engine tests need Ray (pip install 'geowizard-recon[ray]')")
pytestmark = pytest.mark.slow

RAY_OPTIONS = ("--ray", "--workers", "2", "--cpus-per-worker", "1")


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    return write_frames(tmp_path_factory.mktemp("batch") / "frames")


@pytest.fixture(scope="module")
def reference(frames, tiny_v1_path, tmp_path_factory):
    """The local engine with one torch thread, as each 1-CPU Ray worker has."""
    out = tmp_path_factory.mktemp("reference")
    assert main(predict_args(frames, out, tiny_v1_path, "--cpus-per-worker", "1")) == 0
    return output_hashes(out)


@pytest.fixture(scope="module")
def ray_run(local_ray, frames, tiny_v1_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("ray") / "out"
    assert main(predict_args(frames, out, tiny_v1_path, *RAY_OPTIONS)) == 0
    return out


def test_ray_matches_the_local_loop_bit_for_bit(ray_run, reference):
    assert output_hashes(ray_run) == reference
    keys = [row["key"] for row in logged_rows(ray_run)]
    assert sorted(keys) == sorted(set(keys)) and len(keys) == N_FRAMES
    record = manifest(ray_run)
    assert record["counts"]["done"] == N_FRAMES and record["engine"]["name"] == "ray"
    assert record["engine"]["ray"] == ray.__version__


def test_a_killed_worker_is_retried_with_nothing_lost_or_duplicated(
    kill_plan, frames, tiny_v1_path, reference, tmp_path
):
    out = tmp_path / "out"
    kill_plan.kill("frame_03.png", times=1)
    assert main(predict_args(frames, out, tiny_v1_path, *RAY_OPTIONS)) == 0
    assert kill_plan.killed() == ["frame_03"]
    folders = [f for f in (out / ".batch" / "attempts").glob("*/*") if (f / "key").read_text() == "frame_03"]
    assert len(folders) == 1 and len(list(folders[0].glob("*.attempt"))) == 2
    keys = [row["key"] for row in logged_rows(out)]
    assert sorted(keys) == sorted(set(keys)) and len(keys) == N_FRAMES
    assert output_hashes(out) == reference and not hidden_temporaries(out)


def test_a_poison_item_fails_after_max_attempts_and_the_others_are_done(
    kill_plan, frames, tiny_v1_path, tmp_path, capsys
):
    out = tmp_path / "out"
    kill_plan.kill("frame_07.png", times=100)  # every attempt
    assert main(predict_args(frames, out, tiny_v1_path, *RAY_OPTIONS, "--max-attempts", "2")) == 1
    assert kill_plan.killed() == ["frame_07", "frame_07"]
    record = manifest(out)
    assert record["counts"]["done"] == N_FRAMES - 1
    assert [f["error"] for f in record["failed"]] == ["worker died 2 times on this item"]
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-2].endswith("frame_07.png") and err[-1] == f"geowizard: 1 of {N_FRAMES} inputs failed"


def test_a_complete_ray_run_dispatches_nothing(ray_run, frames, tiny_v1_path, monkeypatch):
    mtimes = {p: p.stat().st_mtime_ns for p in ray_run.rglob("*.npy")}
    monkeypatch.setattr(ray.data, "from_items", lambda *a, **k: pytest.fail("items were dispatched"))
    assert main(predict_args(frames, ray_run, tiny_v1_path, *RAY_OPTIONS)) == 0
    assert manifest(ray_run)["counts"]["skipped_complete"] == N_FRAMES
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes


def test_a_killed_driver_then_rerun_does_exactly_the_missing_items(frames, tiny_v1_path, reference, tmp_path):
    out = tmp_path / "out"
    args = predict_args(frames, out, tiny_v1_path, *RAY_OPTIONS, "--address", "local")
    code = f"import sys; from geowizard.cli import main; sys.exit(main({args!r}))"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    driver = subprocess.Popen([sys.executable, "-c", code], start_new_session=True, env=env)
    processes: dict[int, psutil.Process] = {}  # the driver and everything it started (Ray's, some in new groups)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and driver.poll() is None:
            with contextlib.suppress(psutil.Error):
                root = psutil.Process(driver.pid)
                processes.update({p.pid: p for p in [root, *root.children(recursive=True)]})
            if len(list(out.glob("*_normal.png"))) >= 5:
                break
            time.sleep(0.05)
        assert driver.poll() is None, "the driver ended before it could be killed"
        os.killpg(driver.pid, signal.SIGKILL)
        driver.wait()
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    assert len(processes) > 3  # Ray's processes were seen
    _, alive = psutil.wait_procs(list(processes.values()), timeout=120)  # returns when they are gone
    alive = [p for p in alive if _status(p) != psutil.STATUS_ZOMBIE]  # dead, awaiting a parent that reaps
    assert alive == [], f"left running: {[p.name() for p in alive]}"
    keys = [f"frame_{i:02d}" for i in range(N_FRAMES)]
    complete = {key for key in keys if all(p.is_file() for p in output_files(out, key))}
    assert 5 <= len(complete) < N_FRAMES
    logged_before = len(logged_rows(out))
    assert main(predict_args(frames, out, tiny_v1_path, "--cpus-per-worker", "1")) == 0
    assert manifest(out)["counts"]["skipped_complete"] == len(complete)
    assert sorted(row["key"] for row in logged_rows(out)[logged_before:]) == sorted(set(keys) - complete)
    assert output_hashes(out) == reference


def _status(process: psutil.Process) -> str:
    try:
        return process.status()
    except psutil.NoSuchProcess:
        return psutil.STATUS_ZOMBIE


def test_a_checkpoint_the_workers_cannot_load_is_one_line(local_ray, frames, tiny_v1_path, tmp_path, capsys):
    import shutil

    broken = shutil.copytree(tiny_v1_path, tmp_path / "ckpt")
    weights = next((broken / "unet").glob("*.safetensors"))
    weights.write_bytes(weights.read_bytes()[:100])
    capsys.readouterr()
    assert main(predict_args(frames, tmp_path / "out", broken, *RAY_OPTIONS)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot load the checkpoint's unet" in err[0] and err[0].endswith("unet")


NODE_LOSS = """
import sys, threading, time
from pathlib import Path
import ray
from ray.cluster_utils import Cluster
from geowizard.cli import main

out, argv = Path(sys.argv[1]), sys.argv[2:]
cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})  # workers only on the two nodes
nodes = [cluster.add_node(num_cpus=1) for _ in range(2)]
cluster.wait_for_nodes()
ray.init(address=cluster.address, log_to_driver=False)
removed = []

def remove_a_node_after_four_items():  # the rest of the run goes on with one node's worker
    log = out / ".batch" / "items.jsonl"
    while not removed:
        time.sleep(0.05)
        if log.is_file() and len(log.read_text().splitlines()) >= 4:
            cluster.remove_node(nodes[1], allow_graceful=False)
            removed.append(len(log.read_text().splitlines()))

threading.Thread(target=remove_a_node_after_four_items, daemon=True).start()
code = main(argv)
print("RESULT", code, bool(removed) and removed[0] < 12)
ray.shutdown()
cluster.shutdown()
"""


def test_a_lost_node_loses_no_item(frames, tiny_v1_path, reference, tmp_path):
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    argv = predict_args(frames, out, tiny_v1_path, *RAY_OPTIONS)
    done = subprocess.run([sys.executable, "-c", NODE_LOSS, str(out), *argv], capture_output=True, text=True, env=env)
    assert "RESULT 0 True" in done.stdout, done.stderr[-3000:]
    keys = [row["key"] for row in logged_rows(out)]
    assert sorted(keys) == sorted(set(keys)) and len(keys) == N_FRAMES
    assert output_hashes(out) == reference and not hidden_temporaries(out)
