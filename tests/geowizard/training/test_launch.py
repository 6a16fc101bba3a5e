"""The shipped accelerate configs and example run files load, and give the paper's global batch."""

from importlib.resources import files

import pytest
from accelerate.commands.config.config_args import ClusterConfig

from geowizard.training.config import PRESETS, load_config

LAUNCH = files("geowizard.training") / "launch"


@pytest.mark.parametrize(
    ("name", "processes", "machines", "distributed"),
    [("1gpu.yaml", 1, 1, "NO"), ("8gpu.yaml", 8, 1, "MULTI_GPU"), ("2nodes.yaml", 16, 2, "MULTI_GPU")],
)
def test_accelerate_reads_the_shipped_configs(name, processes, machines, distributed):
    config = ClusterConfig.from_yaml_file(str(LAUNCH / name))
    assert (config.num_processes, config.num_machines, _name(config.distributed_type)) == (
        processes,
        machines,
        distributed,
    )
    assert _name(config.mixed_precision) == "no"  # the run file decides the precision
    if machines > 1:
        assert config.main_process_ip and config.main_process_port


def test_the_example_run_files_load_and_the_8_gpu_recipe_is_the_papers_batch():
    reference = PRESETS["reference"]
    assert reference.train_batch_size * reference.gradient_accumulation_steps * 8 == 256
    paper = load_config(LAUNCH / "paper.yaml")
    assert (paper.optimizer, paper.learning_rate, paper.max_train_steps) == ("adam", 1e-5, 20_000)
    assert paper.train_batch_size * paper.gradient_accumulation_steps * 8 == 256
    lora = load_config(LAUNCH / "finetune_lora.yaml")
    assert (lora.init, lora.lora_rank, lora.invalid_policy) == ("geowizard", 16, "mask")


def _name(setting) -> str:
    """accelerate gives some settings as enums and others as strings."""
    return getattr(setting, "value", setting)
