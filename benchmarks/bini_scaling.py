"""BiNI time versus map size: Fig5_plant resampled to 256², 512² and 1024² (orthographic).

The plant normal map (CNN-PS estimate, 1188×1188, 36% of the pixels in the
mask) is resampled with bilinear interpolation and renormalised; the mask
with nearest neighbour. k = 2, max_iter 150, tol 1e-4. The scipy baseline
(``tests/recon/bini_oracle.py``, one BLAS thread) runs up to ``--baseline-max``.
Our modes use both cores. Needs ../shared/data/bini_examples/Fig5_plant.

The last row is a fully masked 1024×1024 map (every pixel an unknown): the
normals of the toolkit's synthetic "floor" scene, integrated orthographically.

    python benchmarks/bini_scaling.py [--sizes 256 512 1024] [--baseline-max 512] [--full-size 1024]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads BLAS

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from skimage.transform import resize

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from recon import integrate, read_bini_folder  # noqa: E402
from tests.recon.bini_oracle import integrate_oracle  # noqa: E402

PLANT = ROOT.parent / "shared" / "data" / "bini_examples" / "Fig5_plant"


def resampled(size: int):
    data = read_bini_folder(PLANT)
    normals = resize(data.normals, (size, size, 3), order=1, anti_aliasing=False)
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
    mask = resize(data.mask.astype(float), (size, size), order=0, anti_aliasing=False) > 0.5
    return normals, mask


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024])
    parser.add_argument("--baseline-max", type=int, default=512)
    parser.add_argument("--full-size", type=int, default=1024, help="fully masked synthetic map (0: skip)")
    args = parser.parse_args()
    if not PLANT.is_dir():
        sys.exit(f"{PLANT} is absent: this benchmark needs the shared BiNI examples")
    normals, mask = resampled(64)
    for mode in ("reference", "fast"):
        integrate(normals, mask, max_iter=2, mode=mode)  # compile before timing

    print(f"{'size':>6s} {'pixels':>8s} | {'method':9s} {'IRLS it':>7s} {'CG it':>7s} {'energy':>12s} {'seconds':>8s}")
    print("-" * 64)
    for size in args.sizes:
        normals, mask = resampled(size)
        rows = []
        if size <= args.baseline_max:
            start = time.perf_counter()
            oracle = integrate_oracle(normals, mask)
            rows.append(
                (
                    "baseline",
                    len(oracle.energies),
                    sum(oracle.cg_iterations),
                    oracle.energies[-1],
                    time.perf_counter() - start,
                )
            )
        for mode in ("reference", "fast"):
            result = integrate(normals, mask, mode=mode)
            rows.append((mode, result.iterations, int(result.cg_iterations.sum()), result.energies[-1], result.seconds))
        for method, it, cg, energy, seconds in rows:
            print(
                f"{size:>5d}² {int(mask.sum()):8d} | {method:9s} {it:7d} {cg:7d} {energy:12.4f} {seconds:8.2f}",
                flush=True,
            )
    if args.full_size:
        from recon.core.camera import Intrinsics
        from recon.testing.synthetic import SCENES, render

        size = args.full_size
        _, normals, hit = render(Intrinsics.from_fov(size, size, 60.0), SCENES["floor"])
        for mode in ("reference", "fast"):
            result = integrate(normals, hit, mode=mode)
            print(
                f"{size:>5d}² {int(hit.sum()):8d} | {mode:9s} {result.iterations:7d} "
                f"{int(result.cg_iterations.sum()):7d} {result.energies[-1]:12.4f} {result.seconds:8.2f}"
                f"  (synthetic, full mask, converged: {result.converged})",
                flush=True,
            )


if __name__ == "__main__":
    main()
