"""Atomic writers shared by the cue formats."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from recon.io import save_npy_atomic, write_bytes_atomic


def write_npy(path: Path, array: np.ndarray) -> Path:
    save_npy_atomic(path, array)
    return path


def write_text(path: Path, text: str) -> Path:
    write_bytes_atomic(path, text.encode())
    return path


def write_npz(path: Path, arrays: dict) -> Path:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    write_bytes_atomic(path, buffer.getvalue())
    return path
