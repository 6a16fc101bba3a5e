"""What the batch tests share: twelve small photos, the tiny predictor's options, and hashes of a run's outputs."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from PIL import Image

from tests.conftest import tiny_predictor_options

N_FRAMES = 12


def write_frames(folder: Path, n: int = N_FRAMES) -> Path:
    """``frame_00.png`` ... random 40x30 RGB photos."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        Image.fromarray((rng.random((30, 40, 3)) * 255).astype(np.uint8)).save(folder / f"frame_{i:02d}.png")
    return folder


def predict_args(images: Path, out: Path, checkpoint: Path, *extra: str) -> list[str]:
    return [
        "predict",
        str(images),
        "-o",
        str(out),
        *tiny_predictor_options(checkpoint, steps=2, ensemble=2),
        "--seed",
        "0",
        "--quiet",
        *extra,
    ]


def output_hashes(out: Path) -> dict[str, str]:
    """sha256 of every file under ``out`` that is not hidden (the run's state is)."""
    return {
        p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.rglob("*"))
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(out).parts)
    }


def logged_rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / ".batch" / "items.jsonl").read_text().splitlines()]


def manifest(out: Path) -> dict:
    return json.loads((out / ".batch" / "manifest.json").read_text())


def hidden_temporaries(out: Path) -> list[Path]:
    return [p for p in out.rglob(".*.tmp*") if p.is_file()]
