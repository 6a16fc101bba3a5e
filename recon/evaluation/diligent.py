"""DiLiGenT protocols for the toolkit's own §3.3 stages: normal integration, and shift/scale + focal recovery.

``diligent-bini``: the integration scored like any benchmark. Each object's
``normal_map.png``, ``mask.png`` and ``K.txt`` (BiNI's data layout) are
integrated perspectively with k = 2, at most 100 iterations, tolerance 1e-4,
and the depth is compared with ``depth_gt.npz`` after the scale
s = median(g / d): MADE = mean |s·d − g| in millimetres. The published
numbers are those of the BiNI reference code on the same data.

``diligent-scale-shift``: each object's real normals are paired with its
ground-truth depth made affine, (d − min)/(max − min) over the mask, so the
true t/s is min/(max − min) and the true field of view that of ``K.txt``;
:func:`recon.core.scale_shift.fit_depth_geometry` recovers t/s with the known
camera, and t/s and the field of view without it.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.errors import InputError

OBJECTS = ("bear", "buddha", "cat", "cow", "goblet", "harvest", "pot1", "pot2", "reading")
#: MADE (mm, measured to 5 decimals; the author's log rounds to 3) and iterations of the BiNI reference code.
REFERENCE_MADE = dict(zip(OBJECTS, (0.33398, 1.09785, 0.07420, 0.05777, 9.01759, 1.83781, 0.63548, 0.21982, 0.25665)))
REFERENCE_ITERATIONS = dict(zip(OBJECTS, (13, 55, 11, 16, 16, 55, 28, 31, 19)))


def made(depth: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float:
    """Mean absolute depth error after median-ratio scaling, over ``mask`` where both are finite."""
    from recon.core.metrics import align_median_ratio

    valid = mask & np.isfinite(depth) & np.isfinite(gt) & (depth != 0)
    scale = align_median_ratio(depth, gt, valid)
    return float(np.mean(np.abs(scale * depth[valid] - gt[valid])))


@dataclass(frozen=True, repr=False)
class DiligentObject:
    """One object: OpenCV normals (H, W, 3), mask, intrinsics from ``K.txt`` and ground-truth depth (mm)."""

    name: str
    normals: np.ndarray
    mask: np.ndarray
    intrinsics: object
    depth_gt: np.ndarray

    def __repr__(self) -> str:
        return f"DiligentObject({self.name!r}, {int(self.mask.sum())} pixels)"

    def affine_depth(self) -> tuple[np.ndarray, float]:
        """The ground truth made affine over the mask, (d − min)/(max − min) (NaN outside), and the true t/s."""
        mask = self.mask & np.isfinite(self.depth_gt)
        low, high = self.depth_gt[mask].min(), self.depth_gt[mask].max()
        return np.where(mask, (self.depth_gt - low) / (high - low), np.nan), float(low / (high - low))


def read_object(root: "str | os.PathLike[str]", name: str) -> DiligentObject:
    """``<root>/<name>/``: BiNI's files (:func:`recon.io.read_bini_folder`) and ``depth_gt.npz``."""
    from recon.io.maps import read_bini_folder

    folder = Path(root) / name
    gt_path = folder / "depth_gt.npz"
    if not gt_path.is_file():
        raise InputError("not a DiLiGenT object folder with depth_gt.npz", folder)
    data = read_bini_folder(folder)
    with np.load(gt_path, allow_pickle=False) as stored:
        gt = np.asarray(stored["depth_gt"], dtype=np.float64)
    if gt.shape != data.mask.shape:
        raise InputError(f"depth_gt is {gt.shape}, the normal map {data.mask.shape}", gt_path)
    return DiligentObject(name, data.normals, data.mask, data.intrinsics, gt)


def score_diligent(root: "str | os.PathLike[str]", *, mode: str = "fast") -> list[dict]:
    """One row per object: pixels, iterations, MADE, the reference's MADE and their ratio, seconds."""
    from recon.core.bini import integrate

    rows = []
    for name in OBJECTS:
        data = read_object(root, name)
        begin = time.perf_counter()
        result = integrate(data.normals, data.mask, data.intrinsics, max_iter=100, tol=1e-4, mode=mode)
        seconds = time.perf_counter() - begin
        error = made(result.depth, data.depth_gt, data.mask)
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


def score_scale_shift(root: "str | os.PathLike[str]") -> list[dict]:
    """One row per object: true t/s; known-camera and unknown-camera t/s errors (%); FOV estimate, error, interval."""
    from recon.core.scale_shift import fit_depth_geometry

    rows = []
    for name in OBJECTS:
        data = read_object(root, name)
        affine, true_ratio = data.affine_depth()
        known = fit_depth_geometry(affine, data.normals, data.intrinsics, data.mask, domain="object")
        free = fit_depth_geometry(affine, data.normals, None, data.mask, domain="object")
        true_fov = data.intrinsics.fov_x_deg
        low, high = free.fov_interval_deg
        rows.append({
            "object": name, "true_t_over_s": true_ratio,
            "known_k_error_pct": 100 * (known.shift_over_scale / true_ratio - 1),
            "unknown_f_error_pct": 100 * (free.shift_over_scale / true_ratio - 1),
            "true_fov_deg": true_fov, "fov_deg": free.intrinsics.fov_x_deg,
            "fov_error_deg": free.intrinsics.fov_x_deg - true_fov, "fov_interval_deg": [low, high],
            "interval_contains_truth": bool(low <= true_fov <= high), "focal_determined": bool(free.focal_determined),
        })  # fmt: skip
    return rows


def scale_shift_table(rows: list[dict]) -> str:
    """The per-object shift/scale and focal recovery table, Markdown."""
    lines = [
        "| object | true t/s | known K: t/s error | unknown f: t/s error | FOV (true) | FOV error | 95 % FOV interval |"
        " determined |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        low, high = r["fov_interval_deg"]
        lines.append(
            f"| {r['object']} | {r['true_t_over_s']:.2f} | {r['known_k_error_pct']:+.2f} % | "
            f"{r['unknown_f_error_pct']:+.2f} % | {r['fov_deg']:.2f}° ({r['true_fov_deg']:.2f}°) | "
            f"{r['fov_error_deg']:+.2f}° | [{low:.2f}, {high:.2f}]° | {'yes' if r['focal_determined'] else 'no'} |"
        )
    worst_known = max(abs(r["known_k_error_pct"]) for r in rows)
    worst_fov = max(abs(r["fov_error_deg"]) for r in rows)
    inside = sum(r["interval_contains_truth"] for r in rows)
    lines.append(f"\nWorst known-K t/s error {worst_known:.2f} %; worst FOV error {worst_fov:.2f}°; "
                 f"intervals containing the truth {inside}/{len(rows)}.")  # fmt: skip
    return "\n".join(lines) + "\n"
