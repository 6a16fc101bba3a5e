"""Atomic writers shared by the cue formats."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from recon.io import save_npy_atomic, write_bytes_atomic


def write_npy(path: Path, array: np.ndarray) -> Path:
    save_npy_atomic(path, array)
    return path


def write_json(path: Path, data: dict) -> Path:
    """``data`` as indented JSON, encoded piece by piece into the file (a scene's frame list is never one string)."""
    from recon.outputs import atomic_output

    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
    return path


def write_text(path: Path, text: str) -> Path:
    write_bytes_atomic(path, text.encode())
    return path


def write_npz(path: Path, arrays: dict) -> Path:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    write_bytes_atomic(path, buffer.getvalue())
    return path
