"""The Ray engine: the items as a Ray Data dataset, mapped by a pool of :class:`RayItemWorker` actors.

Imported only under ``--ray``. Rows carry keys and paths, never pixels:
workers read and write the shared filesystem themselves, with the same
atomic writers as the local engine. Ray Data restarts a dead actor and
retries its item without bound; the worker's attempt ledger bounds it.
"""

from __future__ import annotations

import logging
import math
import os
import socket
from collections.abc import Iterator

from recon.batch.options import BatchOptions
from recon.batch.worker import SETUP_FAILURES, RayItemWorker, RunInfo
from recon.errors import InputError, one_line

#: One block per item up to this many: a crash re-runs only the items of its block.
MAX_BLOCKS = 20_000


def import_ray(verbose: bool = False):
    """``ray``, with Ray Data; without ``verbose``, Ray's INFO lines and C++ notices stay off stderr."""
    if not verbose:  # read when ray.data and the driver's core worker start
        os.environ.setdefault("RAY_DATA_LOG_LEVEL", "ERROR")
        os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "fatal")
    from recon.extras import require

    require("ray", "--ray")
    import ray
    import ray.data

    return ray


def ray_rows(task, todo: list, run: RunInfo, options: BatchOptions) -> Iterator[dict]:
    """Run ``todo`` on Ray (joining ``options.address``, or starting a local instance) and yield each row."""
    ray = import_ray(options.verbose)
    started_here = not ray.is_initialized()
    if started_here:
        check_reachable(options.address)
        try:
            ray.init(
                address=options.address,
                include_dashboard=False,
                log_to_driver=options.verbose,
                logging_level=logging.INFO if options.verbose else logging.WARNING,
                runtime_env={"env_vars": {"HF_HUB_OFFLINE": "1"}},  # the driver resolved the checkpoint already
            )
        except ConnectionError as error:  # --address auto on a node without a running cluster
            raise InputError(f"cannot join the Ray cluster ({one_line(error)})") from None
    try:
        gpus, cpus, workers = _resources(ray.cluster_resources(), options)
        context = ray.data.DataContext.get_current()
        context.enable_progress_bars = options.verbose
        context.max_errored_blocks = 0  # an exception a worker did not catch is a bug: stop the run
        run = RunInfo(run.state, run.run_id, run.max_attempts, cpus)
        dataset = ray.data.from_items([item.row() for item in todo], override_num_blocks=min(len(todo), MAX_BLOCKS))
        dataset = dataset.map_batches(
            RayItemWorker,
            fn_constructor_args=(task, run),
            batch_size=1,
            num_cpus=cpus,
            num_gpus=gpus or None,
            compute=ray.data.ActorPoolStrategy(min_size=1, max_size=workers, initial_size=workers),
        )
        for row in dataset.iter_rows():
            row = {key: value.item() if hasattr(value, "item") else value for key, value in row.items()}
            if row["kind"] in SETUP_FAILURES:  # e.g. a damaged checkpoint: one line, as the local engine says it
                raise (InputError if row["kind"] == "setup-input" else OSError)(row["error"])
            yield row
    finally:
        if started_here:
            ray.shutdown()


def check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """Refuse a ``HOST:PORT`` address nothing answers at: ``ray.init`` would wait for it for minutes."""
    if address is None or address in ("auto", "local"):
        return  # found from this node's running cluster, or started here; ray.init fails fast without one
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return
    except ValueError:
        raise InputError(f"--address takes HOST:PORT (or auto), got {address!r}") from None
    except OSError as error:
        raise InputError(
            f"no Ray cluster answers at {address} ({error}); start one with `ray start --head` there"
        ) from None


def _resources(cluster: dict, options: BatchOptions) -> tuple[float, int, int]:
    """(GPUs, CPUs, most workers) per replica from the options and what the cluster has."""
    cluster_gpus = float(cluster.get("GPU", 0))
    gpus = options.gpus_per_worker if options.gpus_per_worker is not None else (1.0 if cluster_gpus else 0.0)
    if gpus > cluster_gpus:
        raise InputError(f"--gpus-per-worker {gpus:g} but the Ray cluster has {cluster_gpus:g} GPUs")
    cpus = options.cpus_per_worker or (2 if gpus else 1)
    cluster_cpus = float(cluster.get("CPU", os.cpu_count() or 1))
    if options.workers is not None:
        return gpus, cpus, options.workers
    by_gpu = math.floor(cluster_gpus / gpus) if gpus else math.inf
    return gpus, cpus, max(1, int(min(by_gpu, cluster_cpus // cpus)))
