"""Depth–normal fusion in three regimes: which cue the fused surface keeps, and at what cost.

Every row runs ``recon.reconstruct`` with the known camera and prints the
MADE (mm, after median scaling, as the BiNI evaluation does) of

* ``normals``: BiNI of the normals alone (``fusion="none"``);
* ``cue``: the depth cue alone, aligned by ``recon.core.scale_shift``;
* ``old``: the former default, BiNI with the prior weight 1e-2 (``fusion="prior"``);
* ``new``: the default, ``fusion="auto"``, with the regime it chose;

and the integration time of ``old`` and ``new`` (median of ``--repeats``).

Regimes:

A. accurate normals, imperfect cue: DiLiGenT's photometric-stereo normals with
   the ground-truth depth made affine, warped smoothly by ``--warp`` of its
   range (three random cosines of 0.5-2 cycles across the image) plus
   ``--noise`` of its range of Gaussian noise;
B. accurate normals, exact cue: the same without warp or noise;
C. noisy normals, good cue: the toolkit's synthetic scenes (768×576, 60°)
   with the normals tilted by ``--normal-noise`` degrees and the exact affine depth.

``crab``: GeoWizard's own prediction (``../shared/data/geowizard_samples/crab``):
how much of the normals' detail the mesh keeps, as the mean and median angle
between the mesh's geometric vertex normals and the input normals.

Needs ``../shared/data`` for A, B and crab. Run alone:

    python benchmarks/fusion.py [--regimes A B C crab] [--warp 0.02 --noise 0.005] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from recon.io.maps import read_bini_folder  # noqa: E402
from recon.pipeline import ReconstructionConfig, reconstruct  # noqa: E402
from recon.testing.example import example_scene  # noqa: E402
from recon.testing.synthetic import SCENES, tilt_normals  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "diligent"
OBJECTS = ["bear", "buddha", "cat", "cow", "goblet", "harvest", "pot1", "pot2", "reading"]


def made_mm(depth: np.ndarray, truth: np.ndarray, unit_mm: float) -> float:
    both = np.isfinite(depth) & np.isfinite(truth) & (depth > 0)
    scale = np.median(truth[both] / depth[both])
    return float(np.mean(np.abs(scale * depth[both] - truth[both]))) * unit_mm


def smooth_warp(mask: np.ndarray, seed: int) -> np.ndarray:
    """A smooth field with zero mean and peak 1 over ``mask``: three cosines of 0.5-2 cycles per image."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0 : mask.shape[0], 0 : mask.shape[1]] / max(mask.shape)
    field = sum(
        np.cos(2 * np.pi * (rng.uniform(0.5, 2.0) * cols + rng.uniform(0.5, 2.0) * rows) + rng.uniform(0, 2 * np.pi))
        for _ in range(3)
    )
    field = field - field[mask].mean()
    return field / np.abs(field[mask]).max()


def diligent_case(name: str, warp: float, noise: float, seed: int):
    """(image, affine cue, normals, mask, K, true depth in mm) of one object."""
    data = read_bini_folder(DATA / name)
    truth = np.load(DATA / name / "depth_gt.npz")["depth_gt"].astype(np.float64)
    mask = data.mask & np.isfinite(truth)
    lo, hi = truth[mask].min(), truth[mask].max()
    rng = np.random.default_rng(seed + 1)
    affine = (truth - lo) / (hi - lo) + warp * smooth_warp(mask, seed) + noise * rng.normal(size=mask.shape)
    image = np.zeros(mask.shape + (3,), np.uint8)
    return (
        image,
        np.where(mask, affine, np.nan).astype(np.float32),
        data.normals.astype(np.float32),
        mask,
        data.intrinsics,
        truth,
    )


def synthetic_case(name: str, normal_noise: float):
    scene = example_scene(768, 576, scene=name)
    hit = np.isfinite(scene.depth_true)
    normals = tilt_normals(scene.normals_cv.astype(np.float64), normal_noise, seed=1).astype(np.float32)
    normals[~hit] = 0.0
    return scene.image, scene.depth_affine, normals, hit, scene.intrinsics, scene.depth_true, scene.domain


def row(name, image, cue, normals, mask, K, truth, domain, unit_mm, repeats) -> tuple[str, list]:
    def run(fusion, prior_weight=None):
        config = ReconstructionConfig(domain=domain, fusion=fusion, prior_weight=prior_weight)
        return reconstruct(image, depth=cue, normal=normals, intrinsics=K, mask=mask, config=config)

    def timed_run(fusion, prior_weight=None):
        runs = [run(fusion, prior_weight) for _ in range(repeats)]
        return runs[-1], float(np.median([r.timings["integrate"] for r in runs]))

    normals_only = run("none")
    (old, old_s), (new, new_s) = timed_run("prior", 1e-2), timed_run("auto")
    errors = [
        made_mm(normals_only.depth, truth, unit_mm),
        made_mm(np.where(new.mask, new.depth_aligned, np.nan), truth, unit_mm),
        made_mm(old.depth, truth, unit_mm),
        made_mm(new.depth, truth, unit_mm),
    ]
    seconds = [old_s, new_s]
    best = min(errors[:2])
    text = (
        f"{name:8s} | {errors[0]:8.3f} {errors[1]:8.3f} {errors[2]:8.3f} {errors[3]:8.3f} {new.fusion.fusion:>8s} "
        f"{new.fusion.cue_noise_ratio:7.1f} | {errors[3] / best:6.2f} | {seconds[0]:6.2f} {seconds[1]:6.2f}"
    )
    return text, errors + seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regimes", nargs="+", default=["A", "B", "C", "crab"], choices=["A", "B", "C", "crab"])
    parser.add_argument("--warp", type=float, default=0.02, help="regime A: warp amplitude, fraction of the range")
    parser.add_argument("--noise", type=float, default=0.005, help="regime A: noise, fraction of the range")
    parser.add_argument("--normal-noise", type=float, default=5.0, help="regime C: normal noise, degrees")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    header = (
        f"{'object':8s} | {'normals':>8s} {'cue':>8s} {'old':>8s} {'new':>8s} {'regime':>8s} {'ratio':>7s} | "
        f"{'new/best':>6s} | {'old s':>6s} {'new s':>6s}"
    )
    for regime in args.regimes:
        if regime == "crab":
            crab(args.repeats)
            continue
        if regime in "AB" and not DATA.is_dir():
            print(f"regime {regime}: skipped, needs {DATA}")
            continue
        title = {
            "A": f"A: DiLiGenT normals, cue warped {100 * args.warp:g} % + noise {100 * args.noise:g} % (MADE mm)",
            "B": "B: DiLiGenT normals, exact cue (MADE mm)",
            "C": f"C: synthetic scenes, normals + {args.normal_noise:g}° noise, exact cue (MADE mm)",
        }[regime]
        print(f"\n{title}\n{header}")
        rows = []
        if regime == "C":
            for name in SCENES:
                image, cue, normals, mask, K, truth, domain = synthetic_case(name, args.normal_noise)
                text, values = row(name, image, cue, normals, mask, K, truth, domain, 1000.0, args.repeats)
                print(text, flush=True)
                rows.append(values)
        else:
            warp, noise = (args.warp, args.noise) if regime == "A" else (0.0, 0.0)
            for name in OBJECTS:
                image, cue, normals, mask, K, truth = diligent_case(name, warp, noise, args.seed)
                text, values = row(name, image, cue, normals, mask, K, truth, "object", 1.0, args.repeats)
                print(text, flush=True)
                rows.append(values)
        rows = np.array(rows)
        print(
            f"{'total s':8s} | {'':44s} | {'':6s} | {rows[:, 4].sum():6.2f} {rows[:, 5].sum():6.2f} "
            f"({rows[:, 5].sum() / rows[:, 4].sum():.2f}x)"
        )


def crab(repeats: int) -> None:
    import trimesh

    from recon.core.conventions import convert_normals
    from recon.core.normals import angular_error_deg

    folder = ROOT.parent / "shared" / "data" / "geowizard_samples" / "crab"
    if not folder.is_dir():
        print(f"crab: skipped, needs {folder}")
        return
    normals = convert_normals(np.load(folder / "normal_pred.npy"), "geowizard", "opencv")
    depth = np.load(folder / "depth_pred.npy")
    print("\ncrab (GeoWizard's prediction): angle between the mesh's vertex normals and the input normals")
    print(f"{'fusion':>8s} {'regime':>8s} | {'mean':>6s} {'median':>6s} | {'integrate s':>11s}")
    for fusion, weight in (("prior", 1e-2), ("auto", None)):
        config = ReconstructionConfig(domain="object", fusion=fusion, prior_weight=weight, frame="opencv")
        runs = [reconstruct(folder / "mask.png", depth=depth, normal=normals, config=config) for _ in range(repeats)]
        result = runs[-1]
        geometric = trimesh.Trimesh(result.mesh.vertices, result.mesh.faces, process=False).vertex_normals
        rows, cols = result.mesh.pixels.T
        angle = angular_error_deg(geometric, result.normals[rows, cols])
        seconds = np.median([r.timings["integrate"] for r in runs])
        name = "old" if fusion == "prior" else "new"
        print(
            f"{name:>8s} {result.fusion.fusion:>8s} | {angle.mean():5.2f}° {np.median(angle):5.2f}° | {seconds:11.2f}"
        )


if __name__ == "__main__":
    main()
