"""Writing outputs safely: atomic files, sets of files that appear together, outputs checked against inputs.

Every file the toolkit writes goes through :func:`atomic_output`: the data
goes to a temporary file beside the target, named
``.<target name>.<pid>-<random>.tmp<suffix>``, which is renamed onto the
target only once complete. A failure, an exception or Ctrl-C removes it and
leaves the target as it was. A process killed outright cannot clean up; a later
process's first write into the folder removes the temporaries that dead
processes left for its targets, and a batch run, which owns its output
folder, sweeps its outputs' temporaries (:func:`sweep_temporaries`).

Inside :func:`output_set`, completed temporaries are kept until the block
ends and then renamed together, so a command's files (a mesh with its
material and texture, a folder of cues) appear as a set or not at all.

:func:`check_outputs` is the rule every command applies before computing
anything: no output may be one of its inputs, two outputs may not be the
same file, and every output must be writable.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import re
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from recon.errors import InputError
from recon.io.structured import read_json

# The temporaries waiting in the current output_set, or None outside one: each names its target
# (:func:`_target_of`), and a string costs a fifth of a Path (a long video's export stages 40,000 files).
_STAGED: contextvars.ContextVar["list[str] | None"] = contextvars.ContextVar("recon_staged", default=None)
# Folders created inside the current output_set (removed again, when empty, if it fails).
_CREATED_DIRS: contextvars.ContextVar[list | None] = contextvars.ContextVar("recon_created_dirs", default=None)


@contextlib.contextmanager
def atomic_output(path: "str | os.PathLike[str]") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary file keeps the target's suffix so format-sniffing writers
    work, and gets the permissions a new file would get (umask). On any
    exception it is removed and ``path`` is left untouched. Inside
    :func:`output_set` the rename waits for the end of the set.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"output folder {str(path.parent)!r} does not exist")
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a file to write")
    _remove_stale_temporaries_once(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}-", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600 files
    staged = _STAGED.get()
    done = False
    try:
        yield tmp_path
        if staged is None:
            os.replace(tmp_path, path)
        else:
            staged.append(tmp)
        done = True
    finally:
        if not done:
            tmp_path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_folder(path: "str | os.PathLike[str]", *, replace: bool = False) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``path``; rename it to ``path`` once the block completes.

    A folder that is written whole or not at all (a checkpoint, an exported model): on any exception
    the temporary folder is removed and ``path`` is left as it was. An existing ``path`` is an error
    unless ``replace``, which removes it just before the rename.
    """
    import shutil

    path = Path(path)
    if path.exists() and not replace:
        raise FileExistsError(f"{path} exists already")
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}-", suffix=".tmp", dir=path.parent))
    try:
        yield staging
        if path.exists():
            shutil.rmtree(path)
        staging.rename(path)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


@contextlib.contextmanager
def output_set() -> Iterator[None]:
    """Files written inside the block appear together when it succeeds, and none of them when it fails.

    All temporaries are complete before the first rename. Nested sets join
    the outermost one. Folders made with :func:`make_folder` inside the
    block are removed again, when empty, if it fails.
    """
    if _STAGED.get() is not None:
        yield
        return
    created: list = []
    staged: list[str] = []
    tokens = _STAGED.set(staged), _CREATED_DIRS.set(created)
    try:
        yield
        for tmp in staged:  # a target written twice: the last version wins
            os.replace(tmp, _target_of(tmp))
        staged.clear()
        created.clear()
    finally:
        _STAGED.reset(tokens[0])
        _CREATED_DIRS.reset(tokens[1])
        for tmp in staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        for folder in reversed(created):
            with contextlib.suppress(OSError):
                folder.rmdir()  # only when empty


def make_folder(path: "str | os.PathLike[str]") -> Path:
    """``mkdir -p``; inside :func:`output_set` the folders it creates go again if the set fails."""
    path = Path(path)
    missing = []
    for folder in (path, *path.parents):
        if folder.exists():
            break
        missing.append(folder)
    path.mkdir(parents=True, exist_ok=True)
    created = _CREATED_DIRS.get()
    if created is not None:
        created.extend(reversed(missing))
    return path


def remove_stale_temporaries(path: "str | os.PathLike[str]") -> list[Path]:
    """Remove the temporaries of ``path`` left by processes that no longer run; returns them."""
    path = Path(path)
    return _remove_dead([Path(e.path) for e in os.scandir(path.parent) if _temporary_target(e.name) == path.name])


def _remove_dead(candidates: list[Path]) -> list[Path]:
    removed = []
    for candidate in candidates:
        if not _process_alive(int(_TEMPORARY.match(candidate.name)["pid"])):
            with contextlib.suppress(OSError):
                candidate.unlink()
                removed.append(candidate)
    return removed


# Per folder, the temporaries found by this process's first write there, by target name. Globbing
# at every write costs a listing of the folder each time (25 ms at 50,000 files, quadratic over a
# batch); one listing per folder finds what dead processes left before this one started.
_TEMPORARIES_SEEN: dict[str, dict[str, list[Path]]] = {}


def _remove_stale_temporaries_once(path: Path) -> None:
    folder = os.path.abspath(path.parent)
    seen = _TEMPORARIES_SEEN.get(folder)
    if seen is None:
        seen = _TEMPORARIES_SEEN[folder] = {}
        for entry in os.scandir(folder):
            target = _temporary_target(entry.name)
            if target is not None:
                seen.setdefault(target, []).append(Path(entry.path))
    candidates = seen.pop(path.name, None)
    if candidates:
        _remove_dead(candidates)


def _temporary_target(name: str) -> str | None:
    """The target name of a temporary ``.<target>.<pid>-<random>.tmp<target suffix>``, else None."""
    match = _TEMPORARY.match(name)
    if match is None or Path(match["target"]).suffix != match["suffix"]:
        return None
    return match["target"]


def _target_of(tmp: str) -> str:
    """The file the temporary ``tmp`` (a path :func:`atomic_output` made) is renamed onto."""
    folder, name = os.path.split(tmp)
    return os.path.join(folder, _temporary_target(name))


#: The names :func:`atomic_output` gives its temporaries (``mkstemp``'s random part is [a-z0-9_]).
_TEMPORARY = re.compile(r"^\.(?P<target>.+)\.(?P<pid>\d+)-[A-Za-z0-9_]+\.tmp(?P<suffix>.*)$")


def sweep_temporaries(outputs: Iterable["str | os.PathLike[str]"]) -> list[Path]:
    """Remove every temporary of ``outputs``, whoever left it: for a process that owns the folder (a batch's lock).

    One listing per folder, so it is cheap for many outputs; returns what it removed.
    """
    by_folder: dict[Path, set[str]] = {}
    for output in outputs:
        output = Path(output)
        by_folder.setdefault(output.parent, set()).add(output.name)
    removed = []
    for folder, names in by_folder.items():
        if not folder.is_dir():
            continue
        for entry in os.scandir(folder):
            if _temporary_target(entry.name) in names:
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)
                    removed.append(Path(entry.path))
    return removed


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True  # another user's process (or a PID we cannot ask about): leave its files alone
    return True


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# --------------------------------------------------------------------------- what a command wrote


def read_manifest(folder: "str | os.PathLike[str]", name: str) -> set[Path]:
    """The files (resolved) a command listed in ``folder/name`` with :func:`write_manifest`; empty when unreadable.

    A folder command skips them when it looks for inputs, so its own
    outputs never become inputs of a rerun.
    """

    record = Path(folder) / name
    if not record.is_file():
        return set()
    try:
        names = read_json(record)["files"]
        return {(Path(folder) / entry).resolve() for entry in names if isinstance(entry, str)}
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return set()


def write_manifest(folder: "str | os.PathLike[str]", name: str, files: Iterable["str | os.PathLike[str]"]) -> Path:
    """Record ``files`` (inside ``folder``) in ``folder/name``, atomically."""
    import json

    folder = Path(folder)
    names = sorted(Path(p).resolve().relative_to(folder.resolve()).as_posix() for p in files)
    path = folder / name
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps({"files": names}, indent=1) + "\n")
    return path


# --------------------------------------------------------------------------- outputs against inputs


def check_outputs(outputs: Iterable["str | os.PathLike[str]"], inputs: Iterable["str | os.PathLike[str]"]) -> None:
    """Refuse a plan of outputs that would destroy an input, collide, or cannot be written.

    Parameters
    ----------
    outputs : iterable of paths
        Every file the command will write (not folders).
    inputs : iterable of paths
        Every file the command reads.

    Raises
    ------
    InputError
        Naming the first output that is (or, through a link, would
        overwrite) an input, is an existing folder, lies in a folder that
        cannot be created or written, or is planned twice.
    """
    input_of: dict = {}  # what identifies a file -> the first input it identifies
    for item in inputs:
        for key in _file_keys(Path(item)):
            input_of.setdefault(key, os.fspath(item))
    output_of: dict = {}  # the same for the outputs (strings: a long video's plan holds 40,000 of them)
    for item in outputs:
        path = Path(item)
        for key in _file_keys(path):
            if key in input_of:
                raise InputError(f"refusing to overwrite the input {input_of[key]}", path)
            if key in output_of:
                raise InputError(f"two outputs would be the same file ({output_of[key]} and {path})", path)
            output_of[key] = os.fspath(path)
        if path.is_dir():
            raise InputError("the output is an existing folder, not a file", path)
        _check_writable_folder(path.parent, path)


def _file_keys(path: Path) -> list:
    """What identifies the file ``path`` would open: its resolved path (a string), and (device, inode) when
    it exists. The path is reused as its own key when it is resolved already: a long plan holds one string."""
    try:
        resolved = path.resolve()
    except (OSError, RuntimeError):  # a symlink loop: compare the path as written
        resolved = path.absolute()
    key, given = os.path.normcase(str(resolved)), os.fspath(path)
    keys: list = [given if key == given else key]
    with contextlib.suppress(OSError):
        stat = path.stat()
        keys.append((stat.st_dev, stat.st_ino))
    return keys


def _check_writable_folder(folder: Path, target: Path) -> None:
    existing = folder if str(folder) else Path(".")
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(f"cannot create the folder {folder}: {existing} is a file", target)
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"cannot write into {existing}", target)
