"""Mesh quality (F-score at 1% of the scene diagonal) of recon.reconstruct on synthetic scenes.

For each scene of ``recon.testing.synthetic.SCENES`` (rendered with exact depth and
normals, 60° FOV):

* exact cues: metric depth, exact normals, known intrinsics;
* degraded cues: the depth through a random affine map and normalised to
  [0, 1] (as GeoWizard outputs it), normals tilted by 3° in random
  directions, focal length unknown (estimated);
* naive baseline: what a GeoWizard user gets today, the normalised depth
  back-projected with a 500 px focal length and triangulated.

Every mesh is scaled by the median true/reconstructed depth ratio before
the F-score (monocular reconstructions have no absolute scale).

    python benchmarks/mesh_quality.py [--width 768 --height 576]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recon.core.camera import Intrinsics
from recon.core.mesh import depth_to_mesh
from recon.pipeline import ReconstructionConfig, reconstruct
from recon.testing.example import example_scene
from recon.testing.quality import mesh_fscore
from recon.testing.synthetic import SCENES, tilt_normals


def degraded_normals(scene, degrees: float = 3.0) -> np.ndarray:
    noisy = tilt_normals(scene.normals_cv.astype(np.float64), degrees, seed=1).astype(np.float32)
    noisy[~np.isfinite(scene.depth_true)] = 0.0
    return noisy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=768)
    parser.add_argument("--height", type=int, default=576)
    args = parser.parse_args()
    print(f"{args.width}x{args.height}, F-score at 1% of the scene diagonal (precision / recall)")
    print(
        f"{'scene':8s} | {'exact cues':>20s} {'s':>5s} | {'degraded cues':>20s} {'s':>5s} {'FOV est.':>8s} | "
        f"{'naive f=500':>20s}"
    )
    for name in SCENES:
        scene = example_scene(args.width, args.height, scene=name)
        row = f"{name:8s} |"
        start = time.perf_counter()
        exact = reconstruct(
            scene.image,
            depth=scene.depth_true,
            normal=scene.normals_cv,
            intrinsics=scene.intrinsics,
            config=ReconstructionConfig(domain=scene.domain, depth_kind="metric"),
        )
        seconds = time.perf_counter() - start
        f = mesh_fscore(exact.mesh, exact.depth, scene.depth_true, scene.intrinsics)
        row += f" {f.fscore:6.3f} ({f.precision:.3f}/{f.recall:.3f}) {seconds:5.1f} |"
        start = time.perf_counter()
        degraded = reconstruct(
            scene.image,
            depth=scene.depth_affine,
            normal=degraded_normals(scene),
            config=ReconstructionConfig(domain=scene.domain),
        )
        seconds = time.perf_counter() - start
        f = mesh_fscore(degraded.mesh, degraded.depth, scene.depth_true, scene.intrinsics)
        fov = degraded.intrinsics.fov_x_deg
        row += f" {f.fscore:6.3f} ({f.precision:.3f}/{f.recall:.3f}) {seconds:5.1f} {fov:7.1f}° |"
        naive_depth = scene.depth_affine.astype(np.float64)
        naive = depth_to_mesh(naive_depth, Intrinsics.from_focal(args.width, args.height, 500.0))
        f = mesh_fscore(naive, naive_depth, scene.depth_true, scene.intrinsics)
        row += f" {f.fscore:6.3f} ({f.precision:.3f}/{f.recall:.3f})"
        print(row, flush=True)


if __name__ == "__main__":
    main()
