"""Time recon.core.normals.normals_from_depth on a 1024×1024 map at windows 3, 5 and 9.

Prints the median of several runs per window, the time per megapixel and the
window-9 / window-5 ratio (cost should not grow with the window). Run alone:
concurrent jobs on a 2-core machine inflate times many-fold.

    python benchmarks/normals_speed.py [--size 1024] [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from recon.core.camera import Intrinsics
from recon.core.normals import normals_from_depth
from recon.testing.synthetic import Paraboloid, Plane, Sphere, render


def time_call(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()

    K = Intrinsics.from_fov(args.size, args.size, 60.0)
    depth, _, _ = render(K, [Sphere((0.2, 0.0, 3.0), 1.2), Paraboloid((0.0, 0.5, 4.0), 0.2), Plane((0, 0, 1), 6.0)])
    megapixels = args.size * args.size / 1e6
    print(f"normals_from_depth, {args.size}x{args.size} float64 depth, torch threads {torch.get_num_threads()}")
    print(f"{'window':>6} {'gating':>7} {'median s':>9} {'s / MP':>7}")
    medians = {}
    for gating in (None, 0.05):
        for window in (3, 5, 9):
            seconds = time_call(lambda: normals_from_depth(depth, K, window, max_rel_depth_jump=gating), args.repeats)
            medians[(window, gating)] = seconds
            label = "off" if gating is None else f"{gating:g}"
            print(f"{window:>6} {label:>7} {seconds:>9.3f} {seconds / megapixels:>7.3f}")
    print(f"ratio window 9 / window 5 (no gating): {medians[(9, None)] / medians[(5, None)]:.2f}")


if __name__ == "__main__":
    main()
