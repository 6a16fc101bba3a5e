"""Atomic writers shared by the cue formats."""

from __future__ import annotations

import contextlib
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from recon.io.atomic import save_npy_atomic, write_bytes_atomic
from recon.io.outputs import atomic_output


def write_npy(path: Path, array: np.ndarray) -> Path:
    save_npy_atomic(path, array)
    return path


def write_text(path: Path, text: str) -> Path:
    write_bytes_atomic(path, text.encode())
    return path


@contextlib.contextmanager
def npz_writer(path: Path) -> Iterator[Callable[[str, np.ndarray], None]]:
    """Yield ``add(name, array)``: an ``.npz`` written atomically one array at a time.

    The archive is laid out as ``np.savez`` lays it out (stored ``<name>.npy`` members, ZIP64 when
    large), but each array goes to disk when added, so a scene's per-frame matrices are never held
    together; only :mod:`zipfile`'s directory (about 300 bytes a member) stays in memory.
    """
    with atomic_output(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as archive:

        def add(name: str, array: np.ndarray) -> None:
            with archive.open(f"{name}.npy", "w") as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)

        yield add
