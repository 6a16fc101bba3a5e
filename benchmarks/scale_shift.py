"""Shift/scale (and focal) recovery: recon.core.scale_shift against GeoWizard's released grid.

For each synthetic scene (rendered with exact depth and normals, depth
affinely distorted and normalised to [0, 1] like GeoWizard's output) prints
the relative error of t/s, the FOV error and the wall time of

* ``grid``: a re-implementation of GeoWizard's ``bini/util.py`` search:
  scale ∈ {0.1, 0.3, …, 4.9} × shift ∈ {1.1, 1.3, 1.5, 1.7}, normals of
  scale·d + shift from a 3×3 zero-padded average pool and a 5×5 least-squares
  fit at f = 500 px with the principal point at (W/2, H/2), scored by the
  mean angle over all pixels (mask ignored; background given depth 1). Its
  FOV error is that of the fixed 500 px focal;
* ``ours`` with the focal known, and with the focal estimated.

With ``--noise-seeds K`` the noisy rows are repeated for K noise draws and
show the median errors and times over the draws (``max`` columns: the
worst draw), since one draw of 5° noise moves an unknown-focal t/s by a few
tenths of a percent.

Run alone (concurrent jobs inflate times many-fold):

    python benchmarks/scale_shift.py [--size 768 576] [--repeats 3] [--noise-seeds 1]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from _geowizard_grid import grid_baseline  # benchmarks/ is on sys.path when run as a script
from _timing import timed

from recon.core.camera import Intrinsics
from recon.core.scale_shift import fit_depth_geometry
from recon.testing.synthetic import SCENES, render, tilt_normals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, nargs=2, default=(768, 576), metavar=("W", "H"))
    parser.add_argument("--fovs", type=float, nargs="+", default=(45.0, 75.0))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--noise-seeds", type=int, default=1, help="noise draws per noisy row (medians shown)")
    args = parser.parse_args()
    width, height = args.size
    print(
        f"{width}x{height}, torch threads {torch.get_num_threads()}, median of {args.repeats} runs for ours"
        + (f", medians over {args.noise_seeds} noise draws" if args.noise_seeds > 1 else "")
    )
    worst = " | max: grid  known unknown" if args.noise_seeds > 1 else ""
    print(
        f"{'scene':<7}{'fov':>4}{'noise':>6} | {'grid t/s err':>12}{'fov err':>8}{'s':>6}"
        f" | {'known f: t/s err':>16}{'s':>6} | {'unknown f: t/s err':>18}{'fov err':>8}{'s':>6}{worst}"
    )
    rng = np.random.default_rng(0)
    grid_fov = Intrinsics(500.0, 500.0, width / 2, height / 2, width, height).fov_x_deg
    for fov in args.fovs:
        K = Intrinsics.from_fov(width, height, fov)
        for name, surfaces in SCENES.items():
            depth, normals, hit = render(K, surfaces)
            distorted = rng.uniform(0.3, 3.0) * depth + rng.uniform(-2.0, 2.0)
            lo, hi = distorted[hit].min(), distorted[hit].max()
            depth_affine = (distorted - lo) / (hi - lo)
            true_ratio = depth[hit].min() / (depth[hit].max() - depth[hit].min())
            for noise in (0.0, 5.0):
                seeds = range(1, 1 + (args.noise_seeds if noise > 0 else 1))
                rows = np.array(
                    [one_row(depth_affine, normals, hit, K, noise, seed, true_ratio, args.repeats) for seed in seeds]
                )
                grid_err, grid_s, known_err, known_s, free_err, fov_err, free_s = np.median(rows, axis=0)
                line = (
                    f"{name:<7}{fov:>4.0f}{noise:>5.0f}° | {grid_err:>11.2f}%{abs(grid_fov - fov):>7.2f}°"
                    f"{grid_s:>6.2f} | {known_err:>15.2f}%{known_s:>6.2f} |"
                    f" {free_err:>17.2f}%{fov_err:>7.2f}°{free_s:>6.2f}"
                )
                if args.noise_seeds > 1:
                    line += f" | {rows[:, 0].max():9.2f}% {rows[:, 2].max():5.2f}% {rows[:, 4].max():6.2f}%"
                print(line, flush=True)


def one_row(depth_affine, normals, hit, K, noise, seed, true_ratio, repeats):
    """Errors (%, degrees) and times (s) of the grid and of ours (known and unknown focal) for one noise draw."""
    noisy = normals if noise == 0 else tilt_normals(normals, noise, seed=seed)
    full_depth = np.where(hit, depth_affine, 1.0)
    full_normals = np.where(hit[..., None], noisy, [0.0, 0.0, -1.0])
    grid_ratio, grid_s = timed(lambda: grid_baseline(full_depth, full_normals), 1)
    known, known_s = timed(lambda: fit_depth_geometry(depth_affine, noisy, K, mask=hit), repeats)
    free, free_s = timed(lambda: fit_depth_geometry(depth_affine, noisy, None, mask=hit), repeats)
    err = lambda r: 100 * abs(r / true_ratio - 1)
    return (
        err(grid_ratio),
        grid_s,
        err(known.shift_over_scale),
        known_s,
        err(free.shift_over_scale),
        abs(free.intrinsics.fov_x_deg - K.fov_x_deg),
        free_s,
    )


if __name__ == "__main__":
    main()
