"""What the command-line tools share: one-line errors, option types checked at parse time, the error path.

Every tool runs its work through :func:`run_cli`, which turns every
failure into one line on stderr and an exit status:

=====  ==========================================================================
0      done
1      the work failed: an unexpected error (``--debug`` shows the traceback) or
       the machine refused (disk full, permissions)
2      bad input or options: ``<cli>: error: <what>, <which file>`` (a missing input
       file or checkpoint included)
130    interrupted (Ctrl-C): nothing half-written, no traceback
143    terminated (SIGTERM): handled as Ctrl-C is, so temporary files are removed
=====  ==========================================================================
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import re
import signal
import sys
import threading
import traceback
import warnings
from collections.abc import Callable

from recon.argtypes import positive_int


class ArgumentParser(argparse.ArgumentParser):
    """argparse, with its errors in the toolkit's one-line form and exit status 2.

    The description and epilog are the tools' module docstrings: their reStructuredText markup
    (````literal````, ``:func:`name```, a closing ``::``) is taken out for the terminal.
    """

    def __init__(self, *args, description: str | None = None, epilog: str | None = None, **kwargs) -> None:
        super().__init__(*args, description=plain_text(description), epilog=plain_text(epilog), **kwargs)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def plain_text(text: str | None) -> str | None:
    """``text`` without reStructuredText markup: ``x``, :role:`x` and a closing ``::`` become x and ``:``."""
    if text is None:
        return None
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", text)
    text = text.replace("``", "")
    return re.sub(r"::$", ":", text, flags=re.M)


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """``--max-pixels``, ``--quiet`` and ``--debug``, shared by every tool."""
    from recon.core.config import DEFAULT_MAX_PIXELS

    parser.add_argument(
        "--max-pixels",
        type=positive_int,
        default=DEFAULT_MAX_PIXELS,
        metavar="N",
        help="largest image or cue map accepted, in pixels (default: %(default)d)",
    )
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an unexpected error")


def add_normal_convention_argument(parser, files: str) -> None:
    """``--normal-convention`` (default opencv): the named convention of the normal maps in ``files``."""
    from recon.core.conventions import CONVENTIONS

    parser.add_argument(
        "--normal-convention",
        choices=sorted(CONVENTIONS),
        default="opencv",
        help=f"convention of {files} (default: %(default)s)",
    )


# --------------------------------------------------------------------------- running


class Progress:
    """Progress through named steps on stderr: a bar on a terminal, one line per step elsewhere, nothing when quiet.

    Logs and CI output get no carriage-return frames; a terminal gets one
    bar that names the current step.
    """

    def __init__(self, prog: str, steps, *, quiet: bool = False, stream=None) -> None:
        self.prog, self.quiet = prog, quiet
        self.stream = sys.stderr if stream is None else stream
        self.total = len(steps)
        self.done = 0
        self.bar = None
        self.inner = None  # the current step's own bar (BiNI's iterations), on a terminal
        if not quiet and self.stream.isatty():
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.total, file=self.stream, leave=False, bar_format="{desc} {bar} {n_fmt}/{total_fmt} {elapsed}"
            )

    def stage(self, name: str) -> None:
        """Step ``name`` starts."""
        if self.quiet:
            return
        self._close_inner()
        if self.bar is not None:
            self.bar.set_description_str(f"{self.prog}: {name}")
            self.bar.update(self.done - self.bar.n)
        else:
            print(f"{self.prog}: {name} ({self.done + 1}/{self.total})", file=self.stream, flush=True)
        self.done = min(self.done + 1, self.total)
        if name in ("scale/shift", "integrate"):
            _note_first_compile(self.prog, self.stream)

    def step(self, done: int, total: int) -> None:
        """``done`` of at most ``total`` iterations of the current step: a second bar on a terminal, else nothing."""
        if self.bar is None:
            return
        if self.inner is None:
            from tqdm import tqdm

            self.inner = tqdm(total=total, file=self.stream, leave=False, position=1, unit="it", dynamic_ncols=True)
        self.inner.update(done - self.inner.n)

    def _close_inner(self) -> None:
        if self.inner is not None:
            self.inner.close()
            self.inner = None

    def close(self) -> None:
        self._close_inner()
        if self.bar is not None:
            self.bar.close()


_compile_noted = False


def _note_first_compile(prog: str, stream) -> None:
    """Say once per process when the CPU kernels are about to be compiled (the first run only, about 20 s)."""
    global _compile_noted
    if _compile_noted:
        return
    _compile_noted = True
    if kernels_need_compiling():
        print(
            f"{prog}: compiling the CPU kernels (the first run only, about 20 s; cached afterwards)",
            file=stream,
            flush=True,
        )


def start_kernel_warm_up() -> None:
    """Start numba in a background thread, so that its start-up overlaps the reading of the inputs.

    numba's first kernel of a process costs about 0.6 s whatever its size (its import, its CPU target,
    and BLAS through scipy.linalg); a command waits for it once the work begins otherwise. One serial
    kernel is loaded: the threading layers of the parallel ones are not all safe to enter from two threads.
    """

    def load() -> None:
        try:
            from recon.core import _plane_kernels

            _plane_kernels.warm_up()
        except Exception:  # a broken numba is reported by the work itself, in one line, not by this thread
            return

    threading.Thread(target=load, name="numba start-up", daemon=True).start()


def kernels_need_compiling() -> bool:
    """Whether numba has no up-to-date cache of the toolkit's compiled kernels yet."""
    import os

    from recon.core import _bini_kernels, _plane_kernels

    for module in (_bini_kernels, _plane_kernels):
        source = os.path.getmtime(module.__file__)
        for dispatcher in vars(module).values():
            cache = getattr(dispatcher, "_cache", None)
            index = getattr(getattr(cache, "_cache_file", None), "_index_path", None)
            if index is not None and not (os.path.exists(index) and os.path.getmtime(index) >= source):
                return True
    return False


def configure_logging(prog: str, quiet: bool) -> None:
    """Warnings of the toolkit's loggers and Python warnings, each as one line ``<prog>: warning: ...``."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"{prog}: %(levelname_lower)s: %(message)s"))
    handler.addFilter(_lowercase_level)
    for name in ("recon", "geowizard"):
        logger = logging.getLogger(name)
        logger.handlers[:] = [handler]
        logger.setLevel(logging.ERROR if quiet else logging.WARNING)
        logger.propagate = False

    def one_line(message, category, filename, lineno, file=None, line=None):
        if not quiet:
            print(f"{prog}: warning: {_one_line(str(message))}", file=sys.stderr)

    warnings.showwarning = one_line
    # numpy's reductions over empty or all-NaN slices are handled by the callers; their warnings are noise here.
    warnings.filterwarnings("ignore", category=RuntimeWarning)
    warnings.filterwarnings("ignore", message=".*TBB.*")


def _lowercase_level(record: logging.LogRecord) -> bool:
    record.levelname_lower = record.levelname.lower()
    return True


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the main thread is, so that it unwinds (``finally``, context managers) as Ctrl-C does."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated


@contextlib.contextmanager
def sigterm_as_interrupt():
    """While inside, SIGTERM raises :class:`Terminated` in the main thread (elsewhere: nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_cli(prog: str, work: Callable[[], int], *, debug: bool = False) -> int:
    """Run ``work`` and map its outcome to an exit status, with at most one line of error on stderr."""
    try:
        with sigterm_as_interrupt():
            return work()
    except KeyboardInterrupt as interrupt:
        return _interrupted(interrupt)
    except Exception as error:
        # An error raised because of an interrupt is the interrupt: Ctrl-C inside a compiled (numba) kernel
        # surfaces as a SystemError wrapping it, perhaps several exceptions down (a cleanup failing on the way out).
        interrupt = _interrupt_behind(error)
        if interrupt is not None:
            return _interrupted(interrupt)
        return _fail(prog, *_status_of(error), debug)


def _status_of(error: Exception) -> tuple[str, int]:
    """The message and the exit status of an error that reached the top of a tool."""
    if isinstance(
        error, (ValueError, FileNotFoundError)
    ):  # bad input: InputError, the library's checks, a missing file
        return str(error), 2
    if isinstance(error, OSError):  # the machine refused: disk full, permissions
        return str(error), 1
    return f"unexpected {type(error).__name__}: {error} (--debug shows the traceback)", 1


def _interrupt_behind(error: BaseException) -> KeyboardInterrupt | None:
    """The interrupt among the causes and contexts of ``error``, if any."""
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, KeyboardInterrupt):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


def _interrupted(interrupt: KeyboardInterrupt) -> int:
    return 143 if isinstance(interrupt, Terminated) else 130


def _fail(prog: str, message: str, status: int, debug: bool) -> int:
    if debug:
        traceback.print_exc()
    print(f"{prog}: error: {_one_line(message)}", file=sys.stderr)
    return status


def _one_line(text: str) -> str:
    return " ".join(text.split())
