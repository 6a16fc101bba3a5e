"""The per-item function both engines call: the attempt ledger, the task's work, and its outcome as a row.

The local engine calls :meth:`ItemWorker.run` in the driver's process; Ray
Data constructs one :class:`ItemWorker` per actor (the model loads once
there) and calls it on batches of rows. Same code, same outputs.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from recon.batch.items import BatchItem
from recon.batch.state import AttemptLedger
from recon.errors import one_line

#: The fields of a finished item's row, as the driver logs them.
ROW_FIELDS = ("key", "input", "status", "kind", "error", "seconds", "attempt", "node", "pid", "finished")
#: Row kinds of a worker that could not open its task: the run stops.
SETUP_FAILURES = ("setup-input", "setup-error")
#: What torch (OpenMP, MKL) and numba read for their thread counts when they are imported.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
OUT_OF_MEMORY_HINT = "out of GPU memory: lower --processing-res or use --dtype float16"


@dataclass(frozen=True)
class RunInfo:
    """What a worker needs to know of the run: where its state is, its id, the attempt bound, its CPUs."""

    state: Path
    run_id: str
    max_attempts: int
    cpus: int | None = None


class ItemWorker:
    """Opens the task once (loads its model), then runs items and reports each as a row.

    Parameters
    ----------
    task : BatchTask
        Small and picklable (paths and options): Ray ships it to every actor.
    run : RunInfo
    """

    def __init__(self, task, run: RunInfo) -> None:
        limit_threads(run.cpus)
        self.ledger = AttemptLedger(run.state, run.run_id)
        self.max_attempts = run.max_attempts
        self.process = task.open()
        limit_threads(run.cpus)  # the libraries the task imported while opening

    def __call__(self, batch: dict) -> dict:
        """Ray Data's entry: a batch of rows as columns in, the rows' outcomes as columns out."""
        return _columns([self.run(item) for item in _items(batch)])

    def run(self, item: BatchItem) -> dict:
        deaths = self.ledger.deaths(item.key)
        if deaths >= self.max_attempts:
            return _row(item, "failed", "error", f"worker died {deaths} times on this item", 0.0, deaths + 1)
        attempt = self.ledger.start(item.key)
        start = time.perf_counter()
        status, kind, error = "failed", "error", ""
        try:
            self.process(item)
            status, kind = "done", ""
        except ValueError as error_:  # InputError, and the library's checks of this input
            kind, error = "input", one_line(error_)
        except OSError as error_:  # the machine refused: disk full, permissions
            error = one_line(error_)
        except Exception as error_:
            if type(error_).__name__ != "OutOfMemoryError":
                raise  # a bug: stop the run and show it
            _empty_cuda_cache()
            error = OUT_OF_MEMORY_HINT
        finally:
            self.ledger.finish(attempt, status)
        return _row(item, status, kind, error, time.perf_counter() - start, deaths + 1)


class RayItemWorker(ItemWorker):
    """:class:`ItemWorker` for Ray actors: a task that cannot open (a damaged checkpoint) is reported in a row.

    Ray Data would end the job with the actor's traceback; a row of kind
    'setup-input' or 'setup-error' lets the driver stop with the one-line
    message the local engine gives.
    """

    def __init__(self, task, run: RunInfo) -> None:
        self.setup_error = None
        try:
            super().__init__(task, run)
        except (ValueError, OSError) as error:
            self.setup_error = error

    def __call__(self, batch: dict) -> dict:
        if self.setup_error is None:
            return super().__call__(batch)
        kind = "setup-input" if isinstance(self.setup_error, ValueError) else "setup-error"
        return _columns([failed_row(item, kind, one_line(self.setup_error)) for item in _items(batch)])


def _items(batch: dict) -> list[BatchItem]:
    return [BatchItem(str(key), Path(str(path))) for key, path in zip(batch["key"], batch["path"])]


def _columns(rows: list[dict]) -> dict:
    return {field: [row[field] for row in rows] for field in ROW_FIELDS}


def failed_row(item: BatchItem, kind: str, error: str) -> dict:
    """The row of an item refused before any attempt (by the driver's check)."""
    return _row(item, "failed", kind, error, 0.0, 0)


def _row(item: BatchItem, status: str, kind: str, error: str, seconds: float, attempt: int) -> dict:
    return {
        "key": item.key,
        "input": str(item.path),
        "status": status,
        "kind": kind,
        "error": error,
        "seconds": round(seconds, 4),
        "attempt": attempt,
        "node": socket.gethostname(),
        "pid": os.getpid(),
        "finished": time.time(),
    }


def limit_threads(cpus: int | None) -> None:
    """Use ``cpus`` threads in torch and numba (None: their defaults).

    Equal thread counts are what make a worker's outputs bit-identical to the
    local loop's; and on a shared host the default of every core collapses
    throughput. Libraries not imported yet read the environment when they are.
    """
    if cpus is None:
        return
    for name in THREAD_VARIABLES:
        # numba refuses a NUMBA_NUM_THREADS other than its running pool's; once imported it is told directly.
        if name != "NUMBA_NUM_THREADS" or "numba" not in sys.modules:
            os.environ[name] = str(cpus)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(cpus)
    if "numba" in sys.modules:
        numba = sys.modules["numba"]
        numba.set_num_threads(min(cpus, numba.config.NUMBA_NUM_THREADS))


@contextlib.contextmanager
def limited_threads(cpus: int | None) -> Iterator[None]:
    """:func:`limit_threads` for a block, then the thread counts and environment of before (in-process runs).

    A numba first imported inside the block keeps the block's pool size for the process (numba cannot resize it).
    """
    if cpus is None:
        yield
        return
    environment = {name: os.environ.get(name) for name in THREAD_VARIABLES}
    counts = {name: sys.modules[name].get_num_threads() for name in ("torch", "numba") if name in sys.modules}
    try:
        limit_threads(cpus)
        yield
    finally:
        if "numba" in sys.modules and "numba" not in counts:
            del environment["NUMBA_NUM_THREADS"]  # numba started during the block: its pool keeps that size
        for name, value in environment.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        for name, count in counts.items():
            sys.modules[name].set_num_threads(count)


def _empty_cuda_cache() -> None:
    if "torch" in sys.modules and sys.modules["torch"].cuda.is_available():
        sys.modules["torch"].cuda.empty_cache()
