"""BiNI on the 9 DiLiGenT objects: accuracy and time of both modes against a scipy baseline.

Settings of the BiNI evaluation: perspective, repository K.txt, k = 2,
max_iter 100, tol 1e-4; MADE in mm after median-ratio scale alignment.
The baseline is ``tests/recon/bini_oracle.py``: the reference algorithm
with scipy.sparse products and scipy's CG (the structure of the reference
numpy code), timed in the same run with one BLAS thread as in the spec.
Our modes use both cores (numba threads). Times are medians of
``--repeats`` runs of the integration call alone; the numba kernels are
compiled before timing. Needs ../shared/data/diligent.

    python benchmarks/bini_diligent.py [--repeats 3] [--baseline-repeats 1]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads BLAS

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _timing import timed  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from recon.core.bini import integrate  # noqa: E402
from recon.evaluation.diligent import OBJECTS, REFERENCE_ITERATIONS, REFERENCE_MADE, made, read_object  # noqa: E402
from tests.recon.bini_oracle import integrate_oracle  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "diligent"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline-repeats", type=int, default=1)
    args = parser.parse_args()
    if not DATA.is_dir():
        sys.exit(f"{DATA} is absent: this benchmark needs the shared DiLiGenT data")

    warm = read_object(DATA, "cow")
    for mode in ("reference", "fast"):
        integrate(warm.normals, warm.mask, warm.intrinsics, max_iter=2, mode=mode)  # compile

    header = (
        f"{'object':8s} {'pixels':>7s} | {'baseline it':>11s} {'MADE':>7s} {'s':>6s} | "
        f"{'reference it':>12s} {'MADE':>7s} {'s':>6s} | {'fast it':>7s} {'MADE':>7s} {'s':>6s} | "
        f"{'ref. MADE':>9s} {'ref. it':>7s}"
    )
    print(header)
    print("-" * len(header))
    totals = {"baseline": [], "reference": [], "fast": []}
    errors = {"baseline": [], "reference": [], "fast": []}
    for name in OBJECTS:
        data = read_object(DATA, name)
        gt, ref_made, ref_it = data.depth_gt, REFERENCE_MADE[name], REFERENCE_ITERATIONS[name]
        row = f"{name:8s} {int(data.mask.sum()):7d} |"
        oracle, seconds = timed(
            lambda: integrate_oracle(data.normals, data.mask, data.intrinsics.matrix, max_iter=100),
            args.baseline_repeats,
        )
        totals["baseline"].append(seconds)
        errors["baseline"].append(made(oracle.depth, gt, data.mask))
        row += f" {len(oracle.energies):11d} {errors['baseline'][-1]:7.4f} {seconds:6.2f} |"
        for mode, width in (("reference", 12), ("fast", 7)):
            result, seconds = timed(
                lambda: integrate(data.normals, data.mask, data.intrinsics, max_iter=100, mode=mode), args.repeats
            )
            totals[mode].append(seconds)
            errors[mode].append(made(result.depth, gt, data.mask))
            row += f" {result.iterations:{width}d} {errors[mode][-1]:7.4f} {seconds:6.2f} |"
        print(row + f" {ref_made:9.5f} {ref_it:7d}", flush=True)
    print("-" * len(header))
    print(
        f"{'total s':16s} | {sum(totals['baseline']):27.2f} | {sum(totals['reference']):28.2f} | "
        f"{sum(totals['fast']):23.2f} |"
    )
    print(
        f"{'mean MADE':16s} | {np.mean(errors['baseline']):20.4f} {'':6s} | "
        f"{np.mean(errors['reference']):21.4f} {'':6s} | {np.mean(errors['fast']):16.4f} {'':6s} | "
        f"{np.mean(list(REFERENCE_MADE.values())):9.4f}"
    )
    base = sum(totals["baseline"])
    print(
        f"speed-up over the baseline: reference mode {base / sum(totals['reference']):.1f}x, "
        f"fast mode {base / sum(totals['fast']):.1f}x"
    )
    worst = max(e / r for e, r in zip(errors["fast"], REFERENCE_MADE.values()))
    print(f"fast mode worst MADE / reference MADE: {worst:.3f}")


if __name__ == "__main__":
    main()
