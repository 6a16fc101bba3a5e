"""Atomic writes of bytes, JSON, PNGs and ``.npy`` arrays.

Each goes through :func:`recon.io.outputs.atomic_output` (a temporary file in
the destination's folder, then a rename), so a failure never leaves a
half-written file and an input is never overwritten.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from recon.io.outputs import atomic_output


def write_bytes_atomic(path: "str | os.PathLike[str]", data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file, then rename)."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: "str | os.PathLike[str]", data, *, default=None) -> Path:
    """``data`` as JSON (indent 2, a final newline) at ``path``, atomically; returns the path.

    Encoded piece by piece into the file, so a scene's list of every frame is never held as one string.
    ``default`` converts what ``json`` cannot (as :func:`json.dump`'s).
    """
    import json

    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, default=default)
        f.write("\n")
    return Path(path)


def write_json_list_atomic(path: "str | os.PathLike[str]", head: dict, key: str, items: Iterable) -> Path:
    """``{**head, key: list(items)}`` as :func:`write_json_atomic` writes it, each item encoded as it comes.

    For the per-frame lists of a cue export (``transforms.json``, ``frames.json``): the list of a long
    video's frames is never held, as objects or as text.
    """
    import json
    import textwrap

    if key in head:
        raise ValueError(f"the list {key!r} goes last, after the members of head")
    opening = json.dumps({**head, key: []}, indent=2)  # ends with the empty list: '"<key>": []\n}'
    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(opening[: -len("[]\n}")] + "[")
        separator = "\n"
        for item in items:
            f.write(separator + textwrap.indent(json.dumps(item, indent=2), "    "))
            separator = ",\n"
        f.write("]\n}\n" if separator == "\n" else "\n  ]\n}\n")
    return Path(path)


def png_bytes(pixels: np.ndarray) -> bytes:
    """PNG encoding (Pillow) of (H, W) uint8/uint16 or (H, W, 3) uint8 pixels."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.asarray(pixels)).save(buffer, format="PNG")
    return buffer.getvalue()


def write_png_atomic(path: "str | os.PathLike[str]", pixels: np.ndarray) -> Path:
    """Write (H, W) uint8/uint16 or (H, W, 3) uint8 pixels as a PNG, atomically; returns the path."""
    write_bytes_atomic(path, png_bytes(pixels))
    return Path(path)


def save_npy_atomic(path: "str | os.PathLike[str]", array: np.ndarray) -> None:
    """``np.save`` through a temporary file; ``path`` must end in ``.npy``."""
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.save(f, array)
