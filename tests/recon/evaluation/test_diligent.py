"""The DiLiGenT protocols of recon-eval on the real data: BiNI's MADE and the shift/scale + focal recovery."""

from __future__ import annotations

import json

import pytest

from recon.evaluation.cli import main
from recon.evaluation.diligent import OBJECTS
from tests.conftest import shared_path

pytestmark = pytest.mark.slow


def test_diligent_bini_is_within_0_3_percent_of_the_reference_per_object(tmp_path, capsys):
    data = shared_path("diligent")
    assert main(["run", "--benchmark", "diligent-bini", "--data", str(data), "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "summary.json").read_text())["rows"]
    assert [r["object"] for r in rows] == list(OBJECTS)
    for row in rows:
        assert abs(row["ratio"] - 1) <= 0.003, row
    assert "| goblet |" in capsys.readouterr().out


def test_diligent_scale_shift_recovers_t_over_s_and_the_field_of_view(tmp_path):
    data = shared_path("diligent")
    assert (
        main(["run", "--benchmark", "diligent-scale-shift", "--data", str(data), "--out", str(tmp_path), "--quiet"])
        == 0
    )
    rows = json.loads((tmp_path / "summary.json").read_text())["rows"]
    assert max(abs(r["known_k_error_pct"]) for r in rows) < 1.0  # known camera: t/s within 1 %
    assert max(abs(r["fov_error_deg"]) for r in rows) < 1.5  # unknown camera: 9.3° recovered within 1.5°
    assert all(r["focal_determined"] for r in rows)


def test_a_folder_that_is_not_diligent_is_one_line(tmp_path, capsys):
    assert main(["run", "--benchmark", "diligent-bini", "--data", str(tmp_path)]) == 2
    assert "not a DiLiGenT object folder" in capsys.readouterr().err
