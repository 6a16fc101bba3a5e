"""Shift/scale and focal recovery on real captures: the 9 DiLiGenT objects, known and unknown focal length.

Each object's real photometric-stereo normals (``normal_map.png``) are paired
with its ground-truth depth made affine, (d - min) / (max - min) over the
mask, so the true t/s is min / (max - min) and the true horizontal field of
view that of the repository's ``K.txt`` (9.3°). For each object it prints:

* ``known K``: ``fit_depth_geometry`` with the true intrinsics: t/s and its
  error, the 95 % interval of t/s, seconds;
* ``unknown f``: the same without intrinsics: t/s error, the estimated FOV and
  its error, the 95 % FOV interval, whether the focal is determined, seconds;
* ``grid``: GeoWizard's released search (fixed f = 500 px, see
  ``_geowizard_grid.py``): its t/s error and the error of its fixed FOV.

Times are medians of ``--repeats`` runs (numba kernels compiled first). Needs
``../shared/data/diligent``. Run alone:

    python benchmarks/scale_shift_real.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _geowizard_grid import GRID_FOCAL_PX, grid_baseline  # noqa: E402  (benchmarks/ is on sys.path)
from _timing import timed  # noqa: E402

from recon.core.camera import Intrinsics  # noqa: E402
from recon.core.scale_shift import fit_depth_geometry  # noqa: E402
from recon.evaluation.diligent import OBJECTS, read_object  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "diligent"


def load(name: str):
    """(normals_cv, mask, K, affine depth, true t/s) of one DiLiGenT object."""
    data = read_object(DATA, name)
    affine, true_ratio = data.affine_depth()
    return data.normals, data.mask & np.isfinite(data.depth_gt), data.intrinsics, affine, true_ratio


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if not DATA.is_dir():
        sys.exit(f"needs {DATA} (the DiLiGenT objects with ground-truth depth)")
    normals, mask, K, affine, _ = load(OBJECTS[0])
    fit_depth_geometry(affine, normals, None, mask, domain="object")  # compile the kernels
    print(f"DiLiGenT, median of {args.repeats} runs; true FOV {K.fov_x_deg:.2f}°")
    print(
        f"{'object':<8} {'true t/s':>8} | {'known K: t/s':>12} {'err':>6} {'95% interval':>15} {'s':>5} | "
        f"{'unknown f: t/s err':>18} {'FOV':>6} {'err':>6} {'95% FOV interval':>16} {'determined':>10} {'s':>5} | "
        f"{'grid t/s err':>12} {'FOV err':>7}"
    )
    rows = []
    for name in OBJECTS:
        normals, mask, K, affine, true_ratio = load(name)
        known, known_s = timed(lambda: fit_depth_geometry(affine, normals, K, mask, domain="object"), args.repeats)
        free, free_s = timed(lambda: fit_depth_geometry(affine, normals, None, mask, domain="object"), args.repeats)
        grid_ratio = grid_baseline(np.where(mask, affine, 1.0), np.where(mask[..., None], normals, [0.0, 0.0, -1.0]))
        grid_fov = Intrinsics(GRID_FOCAL_PX, GRID_FOCAL_PX, 0, 0, K.width, K.height).fov_x_deg
        err = lambda r: 100 * (r / true_ratio - 1)
        lo, hi = free.fov_interval_deg
        print(
            f"{name:<8} {true_ratio:>8.2f} | {known.shift_over_scale:>12.2f} {err(known.shift_over_scale):>+5.1f}% "
            f"[{known.shift_over_scale_interval[0]:>6.2f}, {known.shift_over_scale_interval[1]:>6.2f}] "
            f"{known_s:>5.2f} | {err(free.shift_over_scale):>+17.1f}% {free.intrinsics.fov_x_deg:>5.2f}° "
            f"{free.intrinsics.fov_x_deg - K.fov_x_deg:>+5.2f}° [{lo:>6.2f}, {hi:>6.2f}]° "
            f"{'yes' if free.focal_determined else 'no':>10} {free_s:>5.2f} | {err(grid_ratio):>+11.1f}% "
            f"{grid_fov - K.fov_x_deg:>+6.1f}°",
            flush=True,
        )
        rows.append(
            (
                abs(err(known.shift_over_scale)),
                abs(free.intrinsics.fov_x_deg - K.fov_x_deg),
                known_s,
                free_s,
                lo <= K.fov_x_deg <= hi,
            )
        )
    rows = np.array(rows, dtype=float)
    print(
        f"worst known-K t/s error {rows[:, 0].max():.2f}%; worst unknown-f FOV error {rows[:, 1].max():.2f}°; "
        f"intervals containing the true FOV: {int(rows[:, 4].sum())}/9; "
        f"slowest {rows[:, 2].max():.2f} s known, {rows[:, 3].max():.2f} s unknown"
    )


if __name__ == "__main__":
    main()
