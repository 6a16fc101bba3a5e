"""A batch's state in ``OUT/.batch/``: the lock, the options guard, the manifest, the item log, the attempt ledger.

Only the driver writes the lock, the manifest and the item log; workers
write only their own attempt files, so no two processes append to one file.

``OUT/.batch/``
    ``lock``           host, pid and start of the run that owns the folder;
    ``manifest.json``  tool, versions, engine, options and their digest, counts, timings, failed inputs;
    ``items.jsonl``    one line per finished item (key, input, status, error, seconds, attempt, node, pid);
    ``attempts/<run>/<digest of key>/<host>.<pid>.<ns>.attempt``  one file per attempt at an item, empty until
    it ends (and ``key``, the item's key).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import socket
import time
from pathlib import Path

from recon.errors import InputError, one_line
from recon.io.outputs import make_folder

STATE_FOLDER = ".batch"
log = logging.getLogger("recon")


def state_folder(out: "str | os.PathLike[str]") -> Path:
    return Path(out) / STATE_FOLDER


# --------------------------------------------------------------------------- one run per folder


#: An unreadable lock younger than this is being written by its owner; older, its writer died.
FRESH_LOCK_S = 10.0


class RunLock:
    """``OUT/.batch/lock``, created exclusively; a lock of a dead process on this host is taken over.

    Raises :class:`InputError` when another live run (or a run on another host) holds the folder.
    """

    def __init__(self, state: Path) -> None:
        self.path = state / "lock"
        self.nested = False

    def __enter__(self) -> "RunLock":
        for folder in (self.path.parent.parent, self.path.parent):
            if folder.exists() and not folder.is_dir():
                raise InputError("expected a folder (the run's output and state) but found a file", folder)
        make_folder(self.path.parent)
        record = json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "started": time.time()})
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                if holder is None and self._age() < FRESH_LOCK_S:
                    holder = {"host": "?", "pid": "?", "started": time.time()}  # being written by its owner now
                ours = (socket.gethostname(), os.getpid())
                if holder is not None and (holder.get("host"), holder.get("pid")) == ours:
                    self.nested = True  # this process already owns the folder (a command around its batch)
                    return self
                if holder is not None and not self._is_stale(holder):
                    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(holder.get("started", 0)))
                    raise InputError(
                        f"another run (pid {holder.get('pid')} on {holder.get('host')}, since {since}) owns this "
                        f"output folder; if it is gone, remove {self.path}",
                        self.path.parent.parent,
                    ) from None
                with contextlib.suppress(FileNotFoundError):
                    self.path.unlink()
                continue
            with os.fdopen(fd, "w") as f:
                f.write(record)
            return self
        raise InputError("could not take the lock of the output folder", self.path.parent.parent)

    def __exit__(self, *exc) -> None:
        if self.nested:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def _holder(self) -> dict | None:
        try:
            with open(self.path, "rb") as f:
                holder = json.loads(f.read(4096))
        except (OSError, ValueError, RecursionError):
            return None  # half-written or damaged: its writer died while creating it
        return holder if isinstance(holder, dict) else None

    def _age(self) -> float:
        try:
            return time.time() - self.path.stat().st_mtime
        except FileNotFoundError:
            return float("inf")

    @staticmethod
    def _is_stale(holder: dict) -> bool:
        if holder.get("host") != socket.gethostname() or not isinstance(holder.get("pid"), int):
            return False  # another host's process cannot be asked about: never taken over
        try:
            os.kill(holder["pid"], 0)
        except ProcessLookupError:
            return True
        except (PermissionError, OverflowError):
            return False
        return False


# --------------------------------------------------------------------------- options guard and manifest


def options_digest(options: dict) -> str:
    """SHA-256 of the canonical JSON of the options that change outputs."""
    return hashlib.sha256(json.dumps(options, sort_keys=True, default=str).encode()).hexdigest()


#: State files larger than this are not the toolkit's (a manifest of 100,000 failures is about 30 MB).
MAX_STATE_BYTES = 256 << 20
#: Longer lines of ``items.jsonl`` are not rows the driver wrote.
MAX_LINE_BYTES = 1 << 16


def read_manifest(state: Path) -> dict | None:
    """The folder's manifest, or None when there is none; a damaged one is reported and ignored."""
    path = state / "manifest.json"
    if not path.exists():
        return None
    try:
        if path.stat().st_size > MAX_STATE_BYTES:
            raise ValueError(f"{path.stat().st_size} bytes")
        manifest = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(manifest, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError, RecursionError) as error:
        log.warning("ignoring the unreadable %s (%s): every item is computed again", path, _short(error))
        return None
    return manifest


def _short(error: BaseException) -> str:
    return one_line(error)[:120]


def check_options(state: Path, tool: str, options: dict) -> bool:
    """Whether complete items may be skipped: only when the folder's last run had exactly these options.

    A folder made with other options is refused, naming them (the caller's ``--overwrite`` skips this
    check); a folder without a readable manifest has outputs of unknown settings, so nothing is skipped.
    """
    previous = read_manifest(state)
    if previous is None:
        return False
    if previous.get("digest") == options_digest(options) and previous.get("tool") == tool:
        return True
    before = previous.get("options") if isinstance(previous.get("options"), dict) else {}
    changed = sorted(k for k in set(before) | set(options) if before.get(k) != options.get(k))
    described = ", ".join(f"{k} {before.get(k)!r} -> {options.get(k)!r}" for k in changed[:6]) or "the tool"
    raise InputError(
        f"this folder holds outputs of {previous.get('tool', 'another tool')} made with other settings "
        f"({described}); pass --overwrite to recompute them, or choose another output folder",
        state.parent,
    )


class ItemLog:
    """``items.jsonl``: the driver appends and flushes one JSON line per finished item."""

    def __init__(self, state: Path) -> None:
        make_folder(state)
        self.file = open(state / "items.jsonl", "a", encoding="utf-8")  # noqa: SIM115 (open for the run)

    def append(self, row: dict) -> None:
        self.file.write(json.dumps(row, default=str) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()


# --------------------------------------------------------------------------- the attempt ledger (workers)


class AttemptLedger:
    """One file per attempt at an item, per run: an empty file left behind is a worker that died on the item.

    Ray restarts a dead worker and retries its item without bound, so an
    input that kills its worker every time would hang the job; counting the
    deaths here bounds it. The ledger is per run, so an item in flight when
    an earlier driver died does not count against it.
    """

    def __init__(self, state: Path, run_id: str) -> None:
        self.root = state / "attempts" / run_id

    def folder(self, key: str) -> Path:
        """The key's folder, named by a digest: any key (long, any characters) makes a valid file name."""
        return self.root / hashlib.sha256(key.encode("utf-8", "surrogateescape")).hexdigest()[:32]

    def deaths(self, key: str) -> int:
        """Earlier attempts at ``key`` that never finished."""
        folder = self.folder(key)
        if not folder.is_dir():
            return 0
        return sum(1 for e in os.scandir(folder) if e.name.endswith(".attempt") and e.stat().st_size == 0)

    def start(self, key: str) -> Path:
        """A new, empty attempt file ``<host>.<pid>.<ns>.attempt`` (the folder's ``key`` file names the item)."""
        folder = self.folder(key)
        folder.mkdir(parents=True, exist_ok=True)
        if not (folder / "key").is_file():
            (folder / "key").write_text(key, encoding="utf-8", errors="surrogateescape")
        path = folder / f"{socket.gethostname()}.{os.getpid()}.{time.time_ns()}.attempt"
        path.touch()
        return path

    @staticmethod
    def finish(attempt: Path, status: str) -> None:
        attempt.write_text(status)


def finished_keys(state: Path) -> set[str]:
    """The keys ``items.jsonl`` records as done (by any run): their outputs are the command's, never its inputs."""
    path = state / "items.jsonl"
    keys: set[str] = set()
    if not path.is_file():
        return keys
    with open(path, encoding="utf-8", errors="replace") as lines:
        while line := lines.readline(MAX_LINE_BYTES):
            if not line.endswith("\n") and len(line) == MAX_LINE_BYTES:
                while (rest := lines.readline(MAX_LINE_BYTES)) and not rest.endswith("\n"):
                    pass  # not a row the driver wrote: skipped, without holding it
                continue
            try:
                row = json.loads(line)
            except (ValueError, RecursionError):
                continue  # a line cut short by a killed driver
            if isinstance(row, dict) and row.get("status") == "done" and isinstance(row.get("key"), str):
                keys.add(row["key"])
    return keys
