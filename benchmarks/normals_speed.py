"""Time the depth→normal fitter on a 1024×1024 map at windows 3, 5 and 9: compiled (numba) against its torch twin.

Prints the median of several runs per window and implementation, the time per
megapixel and the window-9 / window-5 ratio (the box-sum path should not grow
with the window). Run alone: concurrent jobs on a 2-core machine inflate times
many-fold.

    python benchmarks/normals_speed.py [--size 1024] [--repeats 7]
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch
from _timing import timed  # benchmarks/ is on sys.path when run as a script

from recon.core.camera import Intrinsics
from recon.core.normals import normals_from_depth
from recon.core.normals_torch import normals_from_depth_torch
from recon.testing.synthetic import Paraboloid, Plane, Sphere, render


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()

    K = Intrinsics.from_fov(args.size, args.size, 60.0)
    depth, _, _ = render(K, [Sphere((0.2, 0.0, 3.0), 1.2), Paraboloid((0.0, 0.5, 4.0), 0.2), Plane((0, 0, 1), 6.0)])
    depth_t, K_t = torch.from_numpy(depth), torch.from_numpy(K.matrix)
    megapixels = args.size * args.size / 1e6
    print(f"{args.size}x{args.size} float64 depth, torch threads {torch.get_num_threads()}, {os.cpu_count()} cores")
    header = ("window", "gating", "compiled s", "torch s", "compiled s/MP", "torch / compiled")
    print("{:>6} {:>7} {:>10} {:>8} {:>13} {:>16}".format(*header))
    medians = {}
    for gating in (None, 0.05):
        for window in (3, 5, 9):
            (normals, _), compiled = timed(lambda: normals_from_depth(depth, K, window, max_rel_depth_jump=gating), 1)
            _, compiled = timed(lambda: normals_from_depth(depth, K, window, max_rel_depth_jump=gating), args.repeats)
            (twin, _), in_torch = timed(
                lambda: normals_from_depth_torch(depth_t, K_t, window, max_rel_depth_jump=gating), args.repeats
            )
            assert np.abs(normals - twin.numpy()).max() < 1e-5  # the same fit
            medians[(window, gating)] = compiled
            label = "off" if gating is None else f"{gating:g}"
            print(
                f"{window:>6} {label:>7} {compiled:>10.3f} {in_torch:>8.3f} {compiled / megapixels:>13.3f} "
                f"{in_torch / compiled:>16.1f}"
            )
    print(f"ratio window 9 / window 5 (compiled, no gating): {medians[(9, None)] / medians[(5, None)]:.2f}")


if __name__ == "__main__":
    main()
