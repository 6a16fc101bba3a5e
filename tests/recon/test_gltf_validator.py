"""The GLBs recon-mesh writes pass the Khronos glTF-Validator with no error and no warning.

The validator is the npm package ``gltf-validator``; ``make install`` puts it in ``.node/`` when npm is
present. Without Node (or the package) the tests skip, saying so.
"""

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from recon.cli.recon_mesh import main
from tests.recon.test_cli import crab, crab_args  # noqa: F401  (the crab fixture)

ROOT = Path(__file__).resolve().parents[2]
MODULES = ROOT / ".node" / "node_modules"


def validation_report(glb: Path) -> dict:
    if shutil.which("node") is None:
        pytest.skip("glTF-Validator needs Node.js (apt-get install nodejs)")
    if not (MODULES / "gltf-validator").is_dir():
        pytest.skip(f"glTF-Validator is not installed in {MODULES} (make install does it when npm is present)")
    script = ROOT / "tests" / "tools" / "gltf_validate.js"
    done = subprocess.run(
        ["node", str(script), str(glb)], capture_output=True, text=True, env={"NODE_PATH": str(MODULES)}, check=True
    )
    return json.loads(done.stdout)


def assert_valid(report: dict) -> None:
    problems = [message for message in report["messages"] if message["severity"] <= 1]  # 0 error, 1 warning
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, problems


def test_the_example_glb_is_valid_gltf(tmp_path):
    assert main(["--example", str(tmp_path / "example.glb"), "--quiet"]) == 0
    assert_valid(validation_report(tmp_path / "example.glb"))


@pytest.mark.slow
def test_a_real_predictions_glb_is_valid_gltf(crab, tmp_path):  # noqa: F811
    assert main(crab_args(crab, tmp_path / "crab.glb")) == 0
    assert_valid(validation_report(tmp_path / "crab.glb"))
