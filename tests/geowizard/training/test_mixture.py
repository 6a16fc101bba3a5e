"""Run-file dataset entries, the adapters behind them, and the concatenated and weighted mixtures."""

import dataclasses
from collections import Counter

import numpy as np
import pytest
import yaml

from geowizard.training.config import load_config
from geowizard.training.data.mixture import MixtureDataset, dataset_weight, open_dataset
from geowizard.training.trainer import Trainer
from recon.errors import InputError
from tests.geowizard.training.test_folder import write_folder
from tests.geowizard.training.test_gobjaverse import write_view
from tests.geowizard.training.test_hypersim import write_hypersim


class Named(list):
    """A stand-in dataset whose items are their own names."""


def test_concatenation_visits_every_sample_once_per_epoch():
    mixture = MixtureDataset([Named("abc"), Named("de")])
    assert len(mixture) == 5 and [mixture[i] for i in range(5)] == list("abcde")
    assert mixture.shares() == pytest.approx([0.6, 0.4])
    with pytest.raises(IndexError):
        mixture[5]


def test_weights_set_the_shares_and_every_sample_still_appears_each_epoch():
    small, large = Named(f"s{i}" for i in range(3)), Named(f"l{i}" for i in range(10))
    mixture = MixtureDataset([small, large], weights=[3, 1], seed=7)  # small gets 3/4 of each epoch
    drawn = Counter(mixture[i] for i in range(len(mixture)))
    assert mixture.shares() == pytest.approx([0.75, 0.25], abs=0.01)
    assert set(drawn) == set(small) | set(large)  # no sample of the large dataset is left out
    repeats = [drawn[name] for name in small]
    assert max(repeats) - min(repeats) <= 1  # repeated passes, each a permutation
    assert [mixture[i] for i in range(len(mixture))] == [mixture[i] for i in range(len(mixture))]  # keyed, not streamed


def test_run_file_entries_open_the_adapters_with_paths_from_the_run_files_folder(tmp_path, monkeypatch):
    write_folder(tmp_path / "runs" / "mine", manifest={"weight": 2.5})
    write_hypersim(tmp_path / "runs" / "hypersim")
    write_view(tmp_path / "runs" / "objects" / "obj1")
    run = tmp_path / "runs" / "run.yaml"
    run.write_text(
        yaml.safe_dump(
            {
                "datasets": [
                    "mine",
                    {
                        "type": "hypersim",
                        "path": "hypersim",
                        "camera_parameters": "hypersim/metadata_camera_parameters.csv",
                    },
                    {"type": "gobjaverse", "path": "objects", "fit": [48, 64], "weight": 0.5},
                ],
                "dataset_mixture": "weighted",
            }
        )
    )
    monkeypatch.chdir(tmp_path)
    config = load_config(run)
    opened = [open_dataset(spec) for spec in config.datasets]
    assert [type(d).__name__ for d in opened] == ["FolderDataset", "HypersimDataset", "GObjaverseDataset"]
    assert [len(d) for d in opened] == [2, 2, 1]
    assert [dataset_weight(s, d) for s, d in zip(config.datasets, opened)] == [2.5, 1.0, 0.5]
    assert opened[2][0].size == (48, 64) and opened[2][0].domain == "object"


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"type": "kitti", "path": "x"}, "unknown dataset type 'kitti'"),
        ({"type": "hypersim", "path": "x", "camera": "y"}, "a hypersim dataset entry has unknown keys camera"),
        ({"type": "gobjaverse"}, "a gobjaverse dataset entry has no path"),
        ({"type": "hypersim", "path": "x"}, "needs camera_parameters"),
    ],
)
def test_bad_entries_are_one_line_errors_naming_the_run_file(tmp_path, entry, message):
    with pytest.raises(InputError, match=message) as raised:
        open_dataset(entry, source=tmp_path / "run.yaml")
    assert str(raised.value).endswith("run.yaml")


def test_a_mixture_of_adapters_trains(tiny_config, tmp_path):
    write_hypersim(tmp_path / "hypersim")
    write_view(tmp_path / "objects" / "obj1")
    hypersim = open_dataset(
        {
            "type": "hypersim",
            "path": tmp_path / "hypersim",
            "camera_parameters": tmp_path / "hypersim" / "metadata_camera_parameters.csv",
        }
    )
    objects = open_dataset({"type": "gobjaverse", "path": tmp_path / "objects", "fit": [48, 64]})
    config = dataclasses.replace(
        tiny_config,
        output_dir=str(tmp_path / "run"),
        resolution=(32, 48),
        train_batch_size=3,
        gradient_accumulation_steps=1,
        gradient_checkpointing=False,
        report_to="none",
        checkpointing_steps=100,
    )
    trainer = Trainer(config, MixtureDataset([hypersim, objects], weights=[1, 1]))
    assert {s.domain for s in trainer.samples(0)} <= {"indoor", "object"}
    losses = trainer.train(2)
    assert len(losses) == 2 and np.isfinite(losses).all()
