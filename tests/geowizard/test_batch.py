"""``geowizard predict`` on many images through the local batch engine: resume, guard, lock, failed list.

The plan is ``../shared/specs/scale-out.md`` §5 (local engine). Every run
is compared with what a run must have written, or with an earlier run's
bytes; nothing here imports Ray.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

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


@pytest.fixture
def frames(tmp_path):
    return write_frames(tmp_path / "frames")


@pytest.fixture
def reference(frames, tiny_v1_path, tmp_path):
    """A complete local run with one thread (the reference of the Ray tests too), and its output hashes."""
    out = tmp_path / "reference"
    assert main(predict_args(frames, out, tiny_v1_path, "--cpus-per-worker", "1")) == 0
    return out, output_hashes(out)


def test_local_run_writes_manifest_and_item_log(reference):
    out, hashes = reference
    assert len(hashes) == 9 * N_FRAMES
    rows = logged_rows(out)
    assert sorted(r["key"] for r in rows) == [f"frame_{i:02d}" for i in range(N_FRAMES)]
    assert all(r["status"] == "done" and r["attempt"] == 1 for r in rows)
    record = manifest(out)
    assert record["counts"] == {"inputs": N_FRAMES, "skipped_complete": 0, "done": N_FRAMES, "failed": 0}
    assert record["tool"] == "geowizard predict" and record["engine"]["name"] == "local"
    assert record["options"]["num_inference_steps"] == 2 and len(record["digest"]) == 64
    assert not (out / ".batch" / "lock").exists() and not hidden_temporaries(out)


def test_resume_skips_complete_items_and_redoes_exactly_the_missing_one(reference, frames, tiny_v1_path, monkeypatch):
    from geowizard.pipeline import GeoWizardPipeline

    out, hashes = reference
    with monkeypatch.context() as patched:  # a complete folder must not even load the model
        patched.setattr(GeoWizardPipeline, "from_pretrained", lambda *a, **k: pytest.fail("the model was loaded"))
        assert main(predict_args(frames, out, tiny_v1_path, "--cpus-per-worker", "1")) == 0
    assert manifest(out)["counts"] == {"inputs": N_FRAMES, "skipped_complete": N_FRAMES, "done": 0, "failed": 0}
    (out / "frame_03_normal.png").unlink()
    mtimes = {p: p.stat().st_mtime_ns for p in output_files(out, "frame_05")}
    assert main(predict_args(frames, out, tiny_v1_path, "--cpus-per-worker", "1")) == 0
    assert manifest(out)["counts"]["done"] == 1 and logged_rows(out)[-1]["key"] == "frame_03"
    assert output_hashes(out) == hashes  # frame_03 again, byte for byte
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes  # and nothing else rewritten


def test_other_settings_are_refused_unless_overwrite(reference, frames, tiny_v1_path, capsys):
    out, _ = reference
    capsys.readouterr()
    assert main(predict_args(frames, out, tiny_v1_path, "--steps", "3")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "num_inference_steps 2 -> 3" in err[0] and "--overwrite" in err[0]
    assert main(predict_args(frames, out, tiny_v1_path, "--steps", "3", "--overwrite")) == 0
    assert manifest(out)["counts"]["done"] == N_FRAMES and manifest(out)["options"]["num_inference_steps"] == 3


def test_duplicate_keys_are_refused_before_any_work(tmp_path, tiny_v1_path, capsys):
    from PIL import Image

    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        Image.new("RGB", (20, 16)).save(tmp_path / folder / "x.png")
    args = predict_args(tmp_path / "a", tmp_path / "out", tiny_v1_path)
    assert main([*args[:2], str(tmp_path / "b"), *args[2:]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "same stem" in err[0] and "x.png" in err[0]
    assert not (tmp_path / "out").exists()


def test_a_bad_input_is_in_the_failed_list_and_the_rest_is_done(frames, tiny_v1_path, tmp_path, capsys):
    (frames / "broken.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    assert main(predict_args(frames, out, tiny_v1_path)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("geowizard: error: not a readable image") and err[0].endswith("broken.png")
    assert err[1] == f"geowizard: 1 of {N_FRAMES + 1} inputs failed"
    record = manifest(out)
    assert record["counts"]["done"] == N_FRAMES and record["counts"]["failed"] == 1
    assert record["failed"][0]["input"].endswith("broken.png") and record["failed"][0]["kind"] == "input"
    assert all(p.is_file() for i in range(N_FRAMES) for p in output_files(out, f"frame_{i:02d}"))


def test_the_local_engine_never_imports_ray_and_a_complete_run_no_model_code(frames, tiny_v1_path, tmp_path):
    code = (
        "import sys; from geowizard.cli import main; "
        f"code = main({predict_args(frames, tmp_path / 'out', tiny_v1_path)!r}); "
        "print(code, 'ray' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["0", "False"]
    rerun = code.replace("'ray' in sys.modules", "[m for m in ('ray', 'torch', 'diffusers') if m in sys.modules]")
    done = subprocess.run([sys.executable, "-c", rerun], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["0", "[]"]  # a complete folder: no model code, no Ray


def test_ray_without_ray_installed_is_a_one_line_install_hint(frames, tiny_v1_path, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    assert main(predict_args(frames, tmp_path / "out", tiny_v1_path, "--ray")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["geowizard: error: --ray needs ray: pip install 'geowizard-recon[ray]'"]


def test_a_live_lock_is_refused_and_a_stale_one_taken_over(frames, tiny_v1_path, tmp_path, capsys):
    out = tmp_path / "out"
    lock = out / ".batch" / "lock"
    lock.parent.mkdir(parents=True)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock.write_text(json.dumps({"host": socket.gethostname(), "pid": sleeper.pid, "started": 0}))
        assert main(predict_args(frames, out, tiny_v1_path)) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"pid {sleeper.pid}" in err[0] and "owns this output folder" in err[0]
    finally:
        sleeper.kill()
        sleeper.wait()
    assert main(predict_args(frames, out, tiny_v1_path)) == 0  # its pid is gone now: taken over
    assert manifest(out)["counts"]["done"] == N_FRAMES and not lock.exists()
    lock.write_text(json.dumps({"host": "another-host", "pid": os.getpid(), "started": 0}))
    assert main(predict_args(frames, out, tiny_v1_path)) == 2  # another host's process cannot be asked


def test_damaged_state_files_are_never_trusted(reference, frames, tiny_v1_path, capsys):
    out, hashes = reference
    state = out / ".batch"
    with open(state / "items.jsonl", "a") as log:  # garbage, a line far too long, a row cut short
        log.write('not json\n{"key": "frame_00.png", "status": "done"' + "x" * 200_000 + '\n{"key": "cut", "sta')
    (state / "lock").write_bytes(b"\xff\x00 not a lock")
    os.utime(state / "lock", (0, 0))  # written long ago by a process that died while writing it
    (state / "manifest.json").write_text("{ damaged")
    capsys.readouterr()
    argv = predict_args(frames, out, tiny_v1_path, "--cpus-per-worker", "1")
    argv.remove("--quiet")
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "ignoring the unreadable" in err and "every item is computed again" in err
    assert manifest(out)["counts"] == {"inputs": N_FRAMES, "skipped_complete": 0, "done": N_FRAMES, "failed": 0}
    assert output_hashes(out) == hashes  # the same bytes again, and no state file taken for an input


def test_thread_limits_are_restored_and_numba_never_sees_its_pool_resized():
    code = """
import os, numba, torch
from recon.batch.worker import limited_threads
numba.njit(parallel=True)(lambda x: x.sum())(__import__("numpy").ones(10))  # numba's pool is running
before = (torch.get_num_threads(), numba.get_num_threads(), os.environ.get("NUMBA_NUM_THREADS"))
with limited_threads(1):
    inside = (torch.get_num_threads(), numba.get_num_threads())
    numba.core.config.reload_config()  # what a compilation does: it must not find a resized pool
after = (torch.get_num_threads(), numba.get_num_threads(), os.environ.get("NUMBA_NUM_THREADS"))
print(inside == (1, 1), before == after)
"""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["True", "True"]


def test_an_output_folder_whose_state_is_a_file_is_refused(frames, tiny_v1_path, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / ".batch").write_text("mine")
    assert main(predict_args(frames, out, tiny_v1_path)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "found a file" in err[0] and err[0].endswith(".batch")
    assert (out / ".batch").read_text() == "mine"


@pytest.mark.parametrize(
    "address, message",
    [("127.0.0.1:9", "no Ray cluster answers at 127.0.0.1:9"), ("nonsense", "--address takes HOST:PORT")],
)
def test_a_cluster_address_nothing_answers_at_is_one_line_at_once(frames, tiny_v1_path, tmp_path, address, message):
    pytest.importorskip("ray")
    args = predict_args(frames, tmp_path / "out", tiny_v1_path, "--address", address)
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    done = subprocess.run(
        [sys.executable, "-m", "geowizard", *args], capture_output=True, text=True, env=env, timeout=300
    )  # ray.init alone waits minutes for an address that does not answer
    err = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(err) == 1 and message in err[0]


def test_any_file_name_is_a_key(tiny_v1_path, tmp_path):
    from PIL import Image

    folder = tmp_path / "photos"
    folder.mkdir()
    stems = ["é" * 70, "a%2Fb c", "x.y.z"]  # 210 bytes of UTF-8 (630 characters once %-quoted); '%', '/'-looking
    for stem in stems:
        Image.new("RGB", (20, 16), (90, 120, 30)).save(folder / f"{stem}.png")
    out = tmp_path / "out"
    assert main(predict_args(folder, out, tiny_v1_path)) == 0
    assert sorted(row["key"] for row in logged_rows(out)) == sorted(stems)
    assert all(p.is_file() for stem in stems for p in output_files(out, stem))
