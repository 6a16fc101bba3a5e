"""``run_batch``: list what is left, run it on an engine, keep the manifest, the item log and the failed list."""

from __future__ import annotations

import itertools
import os
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from recon.batch.items import BatchItem, check_unique_keys, is_complete
from recon.batch.options import BatchOptions
from recon.batch.state import ItemLog, RunLock, check_options, options_digest
from recon.batch.worker import ItemWorker, RunInfo, failed_row, limited_threads
from recon.errors import one_line

#: Seconds between two rewrites of the manifest during a run.
MANIFEST_EVERY_S = 30.0


class BatchTask(Protocol):
    """What the runner needs of a tool: its outputs per key, the options they depend on, the work.

    A task is small and picklable (paths and options, never a model): Ray
    sends it to every worker, which calls :meth:`open` once.
    """

    tool: str
    """The command, for the manifest and messages (``geowizard predict``)."""
    guarded: bool
    """Whether outputs are named by key alone, so a folder made with other options must be refused.
    A content-addressed cache (named by a digest of input and settings) cannot mix settings."""

    def options(self) -> dict:
        """The settings that change outputs, as plain JSON values (their digest guards the folder)."""

    def outputs(self, key: str) -> list[Path]:
        """Every file the item ``key`` writes; it is complete when they all exist."""

    def check(self, item: BatchItem) -> None:
        """Cheap checks on the driver before anything loads (an image's header); raises ValueError."""

    def open(self) -> Callable[[BatchItem], object]:
        """Load what the work needs (the model) and return the per-item function, which writes atomically."""


@dataclass
class BatchSummary:
    """What a batch did. ``failed`` holds ``(input, error, kind)``, kind 'input' (bad input) or 'error'."""

    tool: str
    inputs: int
    skipped_complete: int = 0
    done: int = 0
    failed: list[tuple[str, str, str]] = field(default_factory=list)
    seconds: float = 0.0
    first_result_s: float | None = None  # the fixed cost: imports, engine start, model loads, the first item

    @property
    def exit_status(self) -> int:
        """0 all done; 2 an input was bad (the toolkit's bad-input status); 1 other failures."""
        if any(kind == "input" for *_, kind in self.failed):
            return 2
        return 1 if self.failed else 0

    def failure_messages(self) -> list[str]:
        """Each failure as ``<what>, <which file>`` (the input appended where the error does not name it)."""
        return [error if path in error else f"{error}, {path}" for path, error, _ in self.failed]

    def __repr__(self) -> str:
        return (
            f"BatchSummary({self.tool!r}, {self.inputs} inputs: {self.done} done, "
            f"{self.skipped_complete} already complete, {len(self.failed)} failed)"
        )


def run_batch(
    task: BatchTask,
    items: Sequence[BatchItem],
    out: "str | os.PathLike[str]",
    *,
    options: BatchOptions | None = None,
    quiet: bool = False,
) -> BatchSummary:
    """Run ``task`` over ``items`` into ``out``, resuming what an earlier run with the same options left.

    Parameters
    ----------
    task : BatchTask
    items : sequence of BatchItem
        Keys must be unique (two inputs with one key are refused).
    out : path-like
        The output folder; the run's state is ``out/.batch/`` and one run owns it at a time.
    options : BatchOptions, optional
        The engine ('local' never imports Ray), workers, attempt bound, ``overwrite`` (default: local).
    quiet : bool
        No progress on stderr.

    Returns
    -------
    BatchSummary

    Raises
    ------
    InputError
        Duplicate keys; a folder made with other options (without ``overwrite``); a folder owned by a live run.
    """
    from recon.batch.state import state_folder
    from recon.io.outputs import sweep_temporaries

    options = options or BatchOptions()
    check_unique_keys(items)
    if options.engine == "ray":
        from recon.batch.ray_engine import import_ray

        import_ray(options.verbose)  # without Ray: the install hint, before the folder is touched
    state = state_folder(out)
    started = time.time()
    with RunLock(state):
        skip = not options.overwrite and (check_options(state, task.tool, task.options()) if task.guarded else True)
        todo, planned = [], []  # the items left, and every file they write
        for item in items:
            outputs = task.outputs(item.key)
            if not (skip and is_complete(outputs)):
                todo.append(item)
                planned += outputs
        summary = BatchSummary(task.tool, len(items), skipped_complete=len(items) - len(todo))
        manifest = _Manifest(state, task, options, summary, started)
        manifest.write()
        if not todo:  # nothing to do: no model, no Ray
            return summary
        rejected, todo = _check_items(task, todo)
        sweep_temporaries(planned)  # left by killed workers; this run owns the folder
        run = RunInfo(state, uuid.uuid4().hex[:12], options.max_attempts, options.cpus_per_worker)
        try:
            rows = _progress(_rows(task, todo, run, options), len(todo), task.tool, quiet) if todo else ()
            _record(itertools.chain(rejected, rows), ItemLog(state), summary, manifest)
        finally:
            sweep_temporaries(planned)
            summary.seconds = time.time() - started
            manifest.write()
    return summary


def _record(rows: Iterable[dict], log: ItemLog, summary: BatchSummary, manifest: "_Manifest") -> None:
    """Log each finished item and count it; the manifest is rewritten as it goes."""
    try:
        for row in rows:
            log.append(row)
            if summary.first_result_s is None and row["attempt"] > 0:  # not a driver-side refusal
                summary.first_result_s = time.time() - manifest.started
            if row["status"] == "done":
                summary.done += 1
            else:
                summary.failed.append((row["input"], row["error"], row["kind"]))
            manifest.maybe_write()
    finally:
        log.close()


def _check_items(task: BatchTask, items: list[BatchItem]) -> tuple[list[dict], list[BatchItem]]:
    """(rows of the items the task's driver-side check refuses, the items that pass)."""
    rejected, passed = [], []
    for item in items:
        try:
            task.check(item)
        except ValueError as error:
            rejected.append(failed_row(item, "input", one_line(error)))
        else:
            passed.append(item)
    return rejected, passed


def _rows(task: BatchTask, todo: list[BatchItem], run: RunInfo, options: BatchOptions) -> Iterator[dict]:
    if options.engine == "ray":
        from recon.batch.ray_engine import ray_rows

        yield from ray_rows(task, todo, run, options)
        return
    with limited_threads(options.cpus_per_worker):
        worker = ItemWorker(task, run)
        for item in todo:
            yield worker.run(item)


class _Manifest:
    """``OUT/.batch/manifest.json``, rewritten atomically at the start, every 30 s and at the end."""

    def __init__(self, state: Path, task: BatchTask, options: BatchOptions, summary: BatchSummary, started: float):
        self.path = state / "manifest.json"
        self.task, self.options, self.summary, self.started = task, options, summary, started
        self.written = 0.0

    def maybe_write(self) -> None:
        if time.monotonic() - self.written >= MANIFEST_EVERY_S:
            self.write()

    def write(self) -> None:
        from recon import __version__
        from recon.io.atomic import write_json_atomic

        options = self.task.options()
        summary = self.summary
        engine = {"name": self.options.engine, **_engine_versions(self.options.engine)}
        for name in ("address", "workers", "gpus_per_worker", "cpus_per_worker", "max_attempts"):
            engine[name] = getattr(self.options, name)
        write_json_atomic(
            self.path,
            {
                "tool": self.task.tool,
                "toolkit": __version__,
                "python": sys.version.split()[0],
                "engine": engine,
                "options": options,
                "digest": options_digest(options),
                "started": self.started,
                "seconds": round(time.time() - self.started, 3),
                "first_result_s": summary.first_result_s,
                "counts": {
                    "inputs": summary.inputs,
                    "skipped_complete": summary.skipped_complete,
                    "done": summary.done,
                    "failed": len(summary.failed),
                },
                "failed": [{"input": i, "error": e, "kind": k} for i, e, k in summary.failed],
            },
            default=str,
        )
        self.written = time.monotonic()


def _engine_versions(engine: str) -> dict:
    version = getattr(sys.modules.get("ray"), "__version__", None)
    return {"ray": version} if engine == "ray" and version else {}


def _progress(rows: Iterable[dict], total: int, tool: str, quiet: bool) -> Iterator[dict]:
    """Items done/total, rate and ETA on stderr: a bar on a terminal, a line every 30 s elsewhere."""
    if quiet:
        yield from rows
        return
    if sys.stderr.isatty():
        from tqdm import tqdm

        yield from tqdm(rows, total=total, desc=tool, unit="item", file=sys.stderr)
        return
    start = last = time.monotonic()
    for count, row in enumerate(rows, 1):
        yield row
        now = time.monotonic()
        if now - last >= MANIFEST_EVERY_S or count == total:
            rate = count / max(now - start, 1e-9)
            eta = (total - count) / rate if rate > 0 else float("inf")
            print(f"{tool}: {count}/{total} items, {rate:.2f}/s, ETA {eta:.0f} s", file=sys.stderr, flush=True)
            last = now
