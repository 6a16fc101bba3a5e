"""Shared fixtures: the location of ../shared and a skip for when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Ray starts its workers at niceness 15, below the raylet. Beside other work at niceness 0 (a loaded CI machine,
# `make test` next to a build) they got about 3 % of a core and a 35 s fault test took 17 min: the test clusters,
# this process's and the drivers it starts, run their workers at the tests' own priority.
os.environ.setdefault("RAY_worker_niceness", "0")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SHARED_DATA = SHARED / "data"


def shared_path(*parts: str) -> Path:
    """Path under ../shared/data, or skip the test with a clear reason when absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"reference data {path} is absent (../shared sits beside the checkout for developers and CI only)")
    return path


def tiny_predictor_options(checkpoint, *, steps: int = 1, ensemble: int = 1, resolution: int = 32) -> list[str]:
    """Command-line options that run GeoWizard from a tiny random checkpoint on the CPU, in seconds."""
    return [
        *("--checkpoint", str(checkpoint), "--steps", str(steps), "--ensemble", str(ensemble)),
        *("--processing-res", str(resolution), "--device", "cpu"),
    ]


@pytest.fixture(scope="session")
def local_ray(tmp_path_factory):
    """Ray on this machine's two CPUs, started once for every Ray test; traffic stays on the machine.

    Its workers die on the inputs a test's :func:`kill_plan` names (``tests/geowizard/ray_kills.py``).
    """
    import os

    ray = pytest.importorskip("ray", reason="the Ray engine tests need Ray (pip install 'geowizard-recon[ray]')")
    from tests.geowizard import ray_kills

    os.environ.pop("RAY_ADDRESS", None)  # RAY_ADDRESS would send the tests to someone's cluster
    ray.cloudpickle.register_pickle_by_value(ray_kills)  # the workers cannot import the tests
    plan = tmp_path_factory.mktemp("kill-plan")
    hooks = {"worker_process_setup_hook": ray_kills.install, "env_vars": {ray_kills.PLAN_FOLDER: str(plan)}}
    # address="local": a cluster of its own, never one another test (or another xdist worker) has started
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env=hooks)
    ray.kill_plan_folder = plan
    yield ray
    ray.shutdown()


@pytest.fixture
def kill_plan(local_ray):
    """The inputs on which the test cluster's workers die (:class:`tests.geowizard.ray_kills.KillPlan`)."""
    from tests.geowizard.ray_kills import KillPlan

    plan = KillPlan(local_ray.kill_plan_folder)
    yield plan
    plan.clear()


#: Tests that start a Ray cluster, a process group or a browser run one after another on one pytest-xdist worker
#: (``make test`` runs ``--dist loadgroup``): two of them at once on a 2-core machine slow both down several-fold.
GROUPS = {"test_batch_ray.py": "cluster", "test_distributed.py": "cluster", "test_browser.py": "browser"}


def pytest_collection_modifyitems(items):
    for item in items:
        group = GROUPS.get(item.path.name) or ("cluster" if "local_ray" in item.fixturenames else None)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
