"""Atomic writers shared by the cue formats."""

from __future__ import annotations

import contextlib
import os
import zipfile
from array import array
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from recon.io import save_npy_atomic, write_bytes_atomic
from recon.outputs import atomic_output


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
    goes to disk when added, so a scene's per-frame matrices are never held together.
    """
    with atomic_output(path) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as archive:

        def add(name: str, array: np.ndarray) -> None:
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)

        yield add


class FileList(Sequence):
    """The files an export wrote: a sequence of paths kept as one byte string and the offsets of its ends.

    A path object costs some 400 bytes and its string 100; here a path costs its length. A 10,000-frame
    export writes 30,000 files.
    """

    def __init__(self) -> None:
        self._blob = bytearray()
        self._ends = array("Q")

    def append(self, path: "str | os.PathLike[str]") -> None:
        self._blob += os.fsencode(path)
        self._ends.append(len(self._blob))

    def extend(self, paths: Iterable["str | os.PathLike[str]"]) -> None:
        for path in paths:
            self.append(path)

    def __iadd__(self, paths: Iterable["str | os.PathLike[str]"]) -> "FileList":
        self.extend(paths)
        return self

    def __getitem__(self, index: int) -> Path:
        index = index + len(self) if index < 0 else index
        if not 0 <= index < len(self):
            raise IndexError(index)
        start = self._ends[index - 1] if index else 0
        return Path(os.fsdecode(bytes(self._blob[start : self._ends[index]])))

    def __len__(self) -> int:
        return len(self._ends)

    def __repr__(self) -> str:
        return f"FileList({len(self)} files)"
