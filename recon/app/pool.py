"""recon-app's reconstructions run in worker processes: a time limit can stop one, and a crash cannot stop the server.

Each :class:`Worker` is a child process (started with ``spawn``, so it
shares no threads or locks with the web server) that loads the libraries,
and the GeoWizard model when one is configured, once, then runs requests
one at a time. The server talks to it over a pipe: a request goes in; its
start, the stage names, the first result (mesh and pictures) and the final
result or a one-line error come back. A request past the time limit
(counted from its start) kills the process; the next request starts a
fresh one.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from recon.app.job import PREDICTOR_HINT, AppRequest, AppResult, in_page_words
from recon.core.config import DEFAULT_MAX_PIXELS
from recon.errors import one_line

if TYPE_CHECKING:  # pragma: no cover
    from geowizard.config import PredictorConfig

__all__ = ["RunFailed", "Worker", "WorkerPool"]

log = logging.getLogger(__name__)

#: Niceness of the writing of the downloads (0 normal, 19 lowest): after the mesh is shown.
DOWNLOADS_NICENESS = 10


class RunFailed(Exception):
    """A request that did not complete: bad input, the time limit, or a failure; the message is for the page."""


class Worker:
    """One child process running :func:`recon.app.job.run_request`, one request at a time.

    Parameters
    ----------
    predictor : PredictorConfig, optional
        What predicts missing cues (None: the released checkpoint at the default settings); loaded once,
        when the process starts, if its checkpoint is found.
    max_pixels : int
        Largest image or cue map accepted (height x width).
    time_limit_s : float
        Longest a request may take, in seconds, before the process is killed.
    """

    def __init__(
        self,
        predictor: "PredictorConfig | None" = None,
        *,
        max_pixels: int = DEFAULT_MAX_PIXELS,
        time_limit_s: float = 300.0,
    ) -> None:
        self.predictor, self.max_pixels = predictor, max_pixels
        self.time_limit_s = time_limit_s
        self._process = None
        self._pipe = None

    def start(self) -> None:
        """Start the child process now (it warms up while the server starts), unless it runs already."""
        if self._process is not None and self._process.is_alive():
            return
        context = multiprocessing.get_context("spawn")
        self._pipe, child_end = context.Pipe()
        self._process = context.Process(target=_serve, args=(child_end, self.predictor, self.max_pixels), daemon=True)
        self._process.start()
        child_end.close()

    def stop(self) -> None:
        """Kill the child process (a running request is abandoned)."""
        if self._process is not None:
            self._process.kill()
            self._process.join(timeout=10)
            self._pipe.close()
        self._process = self._pipe = None

    def run(
        self,
        request: AppRequest,
        folder: "str | Path",
        *,
        stage: Callable[[str], None] | None = None,
        shown: Callable[[AppResult], None] | None = None,
    ) -> AppResult:
        """Run one request in the child; raises :class:`RunFailed` with a one-line message when it does not complete.

        The time limit starts when the child takes the request up, so a worker still starting (loading
        the model) does not count against it.
        """
        self.start()
        self._pipe.send((request, str(folder)))
        deadline = None
        while True:
            if deadline is not None and time.monotonic() >= deadline:
                self.stop()
                raise RunFailed(
                    f"the reconstruction took longer than the {self.time_limit_s:g} s time limit and was stopped"
                )
            wait = 1.0 if deadline is None else min(deadline - time.monotonic(), 1.0)
            if not self._pipe.poll(max(wait, 0.0)):
                if not self._process.is_alive():
                    return self._died()
                continue
            try:
                kind, value = self._pipe.recv()
            except (EOFError, OSError):
                return self._died()
            if kind == "started":
                deadline = time.monotonic() + self.time_limit_s
            elif kind == "stage" and stage is not None:
                stage(value)
            elif kind == "shown" and shown is not None:
                shown(value)
            elif kind == "done":
                return value
            elif kind == "error":
                raise RunFailed(value)

    def _died(self):
        code = self._process.exitcode
        self.stop()
        raise RunFailed(
            f"the reconstruction process stopped unexpectedly (exit code {code}; out of memory?); try a smaller image"
        )


class WorkerPool:
    """``size`` workers (each made with ``Worker(**settings)``); :meth:`run` takes a free one (waiting when all
    are busy) and gives it back after."""

    def __init__(self, size: int, **settings) -> None:
        self.workers = [Worker(**settings) for _ in range(size)]
        self._free: queue.Queue[Worker] = queue.Queue()
        for worker in self.workers:
            self._free.put(worker)

    def start(self) -> None:
        for worker in self.workers:
            worker.start()

    def stop(self) -> None:
        for worker in self.workers:
            worker.stop()

    def run(self, request: AppRequest, folder: "str | Path", **callbacks) -> AppResult:
        worker = self._free.get()
        try:
            return worker.run(request, folder, **callbacks)
        finally:
            self._free.put(worker)


# --------------------------------------------------------------------------- the child process


def _serve(pipe, predictor: "PredictorConfig | None", max_pixels: int) -> None:
    """The child's loop: warm up, then answer requests until the server closes the pipe."""
    from recon.pipeline import find_predictor

    def find(required: bool):
        return find_predictor(predictor, required=required, reuse=True, hint=PREDICTOR_HINT)

    _warm_up(find)

    def send(kind: str, value) -> None:  # one thread at a time: this loop waits for each request's thread
        pipe.send((kind, value))

    while True:
        try:
            request, folder = pipe.recv()
        except (EOFError, OSError):
            return
        send("started", None)
        # A thread per request: the downloads lower its priority (below), and the change ends with it.
        thread = threading.Thread(target=_answer, args=(send, request, folder, max_pixels, find))
        thread.start()
        thread.join()


def _answer(send, request: AppRequest, folder: str, max_pixels: int, find) -> None:
    """Run one request and send its stages, its first result, and its result or error."""
    from recon.app.job import run_request

    def shown(partial: AppResult) -> None:
        send("shown", partial)
        # The page now draws the mesh (on a machine without a GPU, with the CPU): the other formats
        # are written at a lower priority so that the drawing goes first.
        with contextlib.suppress(OSError, AttributeError):  # setpriority: POSIX only
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), DOWNLOADS_NICENESS)

    try:
        result = run_request(
            request,
            folder,
            max_pixels=max_pixels,
            find_predictor=find,
            stage=lambda name: send("stage", name),
            shown=shown,
        )
    except Exception as error:
        send("error", page_message(error, request, folder))
    else:
        send("done", result)


def _warm_up(find) -> None:
    """Import the reconstruction chain and load the predictor (when its checkpoint is found) before any request."""
    import recon.pipeline  # noqa: F401  (numpy, scipy, numba kernels)

    try:
        find(False)
    except Exception as error:  # the first request reports it properly
        log.warning("could not load the predictor ahead of the first request: %s", one_line(error))


def page_message(error: BaseException, request: AppRequest, folder: "str | Path") -> str:
    """One line for the page: bad input as the tools word it, anything else as an unexpected failure.

    Server paths never reach the page: an upload is named by its file name
    (what the user chose), the run's folder as "the output".
    """
    if isinstance(error, (ValueError, FileNotFoundError)):  # InputError, the library's checks, a missing file
        message = one_line(error)
    else:
        log.error("reconstruction failed", exc_info=error)
        message = f"the reconstruction failed: unexpected {type(error).__name__}: {one_line(error)}"
    message = in_page_words(message)
    for path in request.uploads().values():
        message = message.replace(str(path), Path(path).name)
    return message.replace(str(Path(folder)), "the output")
