"""Atomic writers shared by the cue formats."""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from recon.io import save_npy_atomic, write_bytes_atomic
from recon.outputs import atomic_output
from recon.spill import SpilledRecords
from recon.stored_zip import StoredZipWriter


def write_npy(path: Path, array: np.ndarray) -> Path:
    save_npy_atomic(path, array)
    return path


def write_text(path: Path, text: str) -> Path:
    write_bytes_atomic(path, text.encode())
    return path


@contextlib.contextmanager
def npz_writer(path: Path) -> Iterator[Callable[[str, np.ndarray], None]]:
    """Yield ``add(name, array)``: an ``.npz`` written atomically one array at a time.

    The archive is laid out as ``np.savez`` lays it out (stored ``<name>.npy`` members), but each array
    goes to disk when added, and the zip directory waits in a temporary file
    (:class:`~recon.stored_zip.StoredZipWriter`), so a scene's per-frame matrices are never held together.
    """
    with atomic_output(path) as tmp, open(tmp, "wb") as file, StoredZipWriter(file) as archive:

        def add(name: str, array: np.ndarray) -> None:
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
            archive.add(f"{name}.npy", member.getvalue())

        yield add


class FileList(Sequence):
    """The files an export wrote: a sequence of paths kept on disk (:class:`~recon.spill.SpilledRecords`).

    A 10,000-frame export writes 40,000 files; here each costs 8 bytes of memory.
    """

    def __init__(self) -> None:
        self._paths = SpilledRecords()

    def append(self, path: "str | os.PathLike[str]") -> None:
        self._paths.append(os.fsencode(path))

    def extend(self, paths: Iterable["str | os.PathLike[str]"]) -> None:
        for path in paths:
            self.append(path)

    def __iadd__(self, paths: Iterable["str | os.PathLike[str]"]) -> "FileList":
        self.extend(paths)
        return self

    def __getitem__(self, index: int) -> Path:
        return Path(os.fsdecode(self._paths[index]))

    def __len__(self) -> int:
        return len(self._paths)

    def __repr__(self) -> str:
        return f"FileList({len(self)} files)"
