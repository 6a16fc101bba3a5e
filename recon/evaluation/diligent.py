"""The DiLiGenT normal-integration protocol: BiNI on the ground-truth normals, MADE after median scaling.

The toolkit's own §3.3 integration scored like any benchmark: each object's
``normal_map.png``, ``mask.png`` and ``K.txt`` (BiNI's data layout) are
integrated perspectively with k = 2, at most 100 iterations, tolerance 1e-4,
and the depth is compared with ``depth_gt.npz`` after the scale
s = median(g / d): MADE = mean |s·d − g| in millimetres. The published
numbers are those of the BiNI reference code on the same data.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from recon.errors import InputError

OBJECTS = ("bear", "buddha", "cat", "cow", "goblet", "harvest", "pot1", "pot2", "reading")
#: MADE (mm, measured to 5 decimals; the author's log rounds to 3) and iterations of the BiNI reference code.
REFERENCE_MADE = dict(zip(OBJECTS, (0.33398, 1.09785, 0.07420, 0.05777, 9.01759, 1.83781, 0.63548, 0.21982, 0.25665)))
REFERENCE_ITERATIONS = dict(zip(OBJECTS, (13, 55, 11, 16, 16, 55, 28, 31, 19)))


def made(depth: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float:
    """Mean absolute depth error after median-ratio scaling, over ``mask`` where both are finite."""
    valid = mask & np.isfinite(depth) & np.isfinite(gt) & (depth != 0)
    scale = np.median(gt[valid] / depth[valid])
    return float(np.mean(np.abs(scale * depth[valid] - gt[valid])))


def score_diligent(root: "str | os.PathLike[str]", *, mode: str = "fast") -> list[dict]:
    """One row per object: pixels, iterations, MADE, the reference's MADE and their ratio, seconds."""
    from recon.bini import integrate
    from recon.io import read_bini_folder

    root = Path(root)
    rows = []
    for name in OBJECTS:
        folder = root / name
        gt_path = folder / "depth_gt.npz"
        if not gt_path.is_file():
            raise InputError("not a DiLiGenT object folder with depth_gt.npz", folder)
        data = read_bini_folder(folder)
        with np.load(gt_path, allow_pickle=False) as stored:
            gt = stored["depth_gt"]
        if gt.shape != data.mask.shape:
            raise InputError(f"depth_gt is {gt.shape}, the normal map {data.mask.shape}", gt_path)
        begin = time.perf_counter()
        result = integrate(data.normals, data.mask, data.intrinsics, max_iter=100, tol=1e-4, mode=mode)
        seconds = time.perf_counter() - begin
        error = made(result.depth, gt, data.mask)
        rows.append(
            {
                "object": name,
                "pixels": int(data.mask.sum()),
                "iterations": result.iterations,
                "made_mm": error,
                "reference_made_mm": REFERENCE_MADE[name],
                "ratio": error / REFERENCE_MADE[name],
                "reference_iterations": REFERENCE_ITERATIONS[name],
                "seconds": round(seconds, 3),
            }
        )
    return rows


def diligent_table(rows: list[dict]) -> str:
    """The per-object MADE table, Markdown."""
    lines = [
        "| object | pixels | iterations | MADE (mm) | reference MADE | ratio | reference iterations |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['object']} | {r['pixels']} | {r['iterations']} | {r['made_mm']:.4f} | "
            f"{r['reference_made_mm']:.5f} | {r['ratio']:.4f} | {r['reference_iterations']} |"
        )
    mean = np.mean([r["made_mm"] for r in rows])
    lines.append(f"| mean | | | {mean:.4f} | {np.mean(list(REFERENCE_MADE.values())):.4f} | | |")
    return "\n".join(lines) + "\n"
