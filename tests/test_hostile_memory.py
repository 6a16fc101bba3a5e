"""Hostile files under 10 MB cost no more memory than a valid small input of the same command (+200 MiB).

Each command runs in a fresh process that reports its own peak resident memory
(``VmHWM``), once on a valid small input (or, for training, a run file that
parses and then names a missing dataset) and once on each hostile file: a
decompression-bomb PNG, a ``.tar.gz`` member that expands to 300 MB, a YAML
alias bomb and an absurd batch size, a JSON nested 500,000 deep. The hostile
runs must end with exit 2 and one line naming the file, within the bound, and
write no result.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
import tarfile

import numpy as np
import pytest
from PIL import Image

from recon.testing import miniatures
from recon.testing.example import example_scene
from tests.recon.test_io import png_header_only
from tests.recon.test_structured import BOMB

pytestmark = pytest.mark.slow

#: The most a hostile file may add to the peak of a valid small input, as the issue bounds it.
MARGIN_KIB = 200 * 1024

CHILD = """
import importlib, sys
main = importlib.import_module(sys.argv[1]).main
code = main(sys.argv[2:])
peak = next(line.split()[1] for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print("PEAK", code, peak)
"""


def run(module: str, *argv: object) -> tuple[int, int, list[str]]:
    """(exit status, peak resident KiB, stderr lines) of ``module.main(argv)`` in a fresh process."""
    done = subprocess.run(
        [sys.executable, "-c", CHILD, module, *map(str, argv)], capture_output=True, text=True, timeout=600
    )
    line = next(line for line in done.stdout.splitlines() if line.startswith("PEAK"))
    _, code, peak = line.split()
    return int(code), int(peak), done.stderr.strip().splitlines()


def assert_refused_within_bound(result, valid_peak: int, *fragments: str) -> None:
    code, peak, err = result
    assert code == 2 and len(err) == 1, err
    for fragment in fragments:
        assert fragment in err[0], err[0]
    assert peak <= valid_peak + MARGIN_KIB, (peak, valid_peak)


def test_recon_mesh_on_a_decompression_bomb_photo(tmp_path):
    scene = example_scene(96, 72, scene="object")
    Image.fromarray(scene.image).save(tmp_path / "photo.png")
    np.save(tmp_path / "depth.npy", scene.depth_affine)
    np.save(tmp_path / "normal.npy", scene.normals_cv)
    cues = ["--depth", tmp_path / "depth.npy", "--normal", tmp_path / "normal.npy", "--fov", "60", "--quiet"]
    code, valid_peak, _ = run("recon.cli.recon_mesh", tmp_path / "photo.png", tmp_path / "ok.ply", *cues)
    assert code == 0
    bomb = png_header_only(tmp_path / "bomb.png", 50_000, 50_000)
    assert bomb.stat().st_size < 10_000_000
    hostile = run("recon.cli.recon_mesh", bomb, tmp_path / "bomb.ply", *cues)
    assert_refused_within_bound(hostile, valid_peak, "over the limit", str(bomb))
    assert not (tmp_path / "bomb.ply").exists()


class Zeros(io.RawIOBase):
    """``size`` zero bytes, read in pieces: a tar member written without holding it."""

    def __init__(self, size: int) -> None:
        self.left = size

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        n = min(len(buffer), self.left)
        buffer[:n] = bytes(n)
        self.left -= n
        return n


def test_recon_eval_on_a_tar_gz_member_that_expands_to_300_mb(tmp_path):
    fixture = miniatures.write_nyu_folder(tmp_path / "data", frames=1)
    *_, samples = miniatures.open_fixture("nyuv2-depth", fixture)
    predictions = miniatures.write_planted_predictions(samples, tmp_path / "pred")
    common = ["run", "--benchmark", "nyuv2-depth", "--split-file", fixture.split, "--custom-split"]
    common += ["--predictions", predictions, "--quiet"]
    archive = tmp_path / "valid.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(fixture.root, arcname=".")
    code, valid_peak, _ = run("recon.evaluation.cli", *common, "--data", archive, "--out", tmp_path / "ok")
    assert code == 0
    bomb = tmp_path / "bomb.tar.gz"
    with tarfile.open(archive) as source, tarfile.open(bomb, "w:gz", compresslevel=1) as tar:
        for member in source.getmembers():
            if member.isfile() and member.name.endswith(".png") and "depth" in member.name:
                member.size = 300_000_000
                tar.addfile(member, io.BufferedReader(Zeros(member.size)))
            else:
                tar.addfile(member, source.extractfile(member) if member.isfile() else None)
    assert bomb.stat().st_size < 10_000_000
    hostile = run("recon.evaluation.cli", *common, "--data", bomb, "--out", tmp_path / "bomb")
    assert_refused_within_bound(hostile, valid_peak, "no image format recognised in its header", "depth_0001.png")
    assert not (tmp_path / "bomb" / "summary.json").exists()  # the run's record stays, for a rerun; no summary


def test_geowizard_train_on_an_alias_bomb_and_an_absurd_batch(tmp_path):
    pytest.importorskip("yaml", reason="geowizard train needs pyyaml (pip install 'geowizard-recon[train]')")
    (tmp_path / "valid.yaml").write_text(f"output_dir: {tmp_path / 'run'}\ndatasets: [{tmp_path / 'absent'}]\n")
    code, valid_peak, err = run("geowizard.cli", "train", "--config", tmp_path / "valid.yaml")
    assert code == 2 and "absent" in err[-1]  # parsed, then refused for its missing dataset
    for name, text, fragment in (
        ("bomb.yaml", BOMB, "expands to more than"),
        ("batch.yaml", f"output_dir: {tmp_path / 'run'}\ntrain_batch_size: {10**20}\n", "train_batch_size"),
    ):
        (tmp_path / name).write_text(text)
        hostile = run("geowizard.cli", "train", "--config", tmp_path / name)
        assert_refused_within_bound(hostile, valid_peak, fragment, name)
    assert not (tmp_path / "run").exists()


def test_recon_eval_summarize_on_json_nested_500000_deep(tmp_path):
    valid = tmp_path / "valid"
    valid.mkdir()
    (valid / "summary.json").write_text(json.dumps({"benchmark": "nyuv2-depth", "metrics": {"abs_rel": 0.1}}))
    code, valid_peak, _ = run("recon.evaluation.cli", "summarize", valid)
    hostile_folder = tmp_path / "deep"
    hostile_folder.mkdir()
    (hostile_folder / "summary.json").write_text("[" * 500_000 + "]" * 500_000)
    hostile = run("recon.evaluation.cli", "summarize", hostile_folder)
    assert_refused_within_bound(hostile, valid_peak, "nested deeper", "summary.json")
    assert sorted(p.name for p in hostile_folder.iterdir()) == ["summary.json"]
    assert code in (0, 2)  # the reference only sets the bound; a hand-made summary may lack fields
