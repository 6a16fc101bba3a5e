"""``recon-mesh`` end to end, per stage: the built-in example and GeoWizard's crab, each in a fresh process.

Prints the median wall time (process start to exit, what a user waits for) and the median of each stage
the command reports (its ``time:`` line), warm: the kernels compiled and the files cached by a first run
that is not counted. ``--baseline CHECKOUT`` runs another checkout of the toolkit (e.g. a worktree of
an earlier commit) in the same run, alternating with this one.

    python benchmarks/recon_mesh.py [--repeats 5] [--baseline /tmp/before]
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CRAB = ROOT.parent / "shared" / "data" / "geowizard_samples" / "crab"
CASES = {
    "example": lambda out: ["--example", str(out)],
    "crab": lambda out: [
        str(CRAB / "mask.png"),
        str(out),
        "--depth",
        str(CRAB / "depth_pred.npy"),
        "--normal",
        str(CRAB / "normal_pred.npy"),
        "--normal-convention",
        "geowizard",
        "--domain",
        "object",
    ],
}


def run_once(checkout: Path, case: str, out: Path) -> dict[str, float]:
    """Wall seconds and the reported stage seconds of one fresh ``recon-mesh`` process."""
    out.unlink(missing_ok=True)
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "recon", "mesh", *CASES[case](out)],
        cwd=checkout,
        capture_output=True,
        text=True,
        check=True,
    )
    seconds = {"wall": time.perf_counter() - start}
    line = next(line for line in done.stdout.splitlines() if line.startswith("time: "))
    seconds |= {name: float(value) for name, value in re.findall(r"([\w/]+) ([\d.]+) s", line)}
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--baseline", type=Path, help="another checkout to time in the same run")
    args = parser.parse_args()
    checkouts = {"this": ROOT} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    cases = [case for case in CASES if case != "crab" or CRAB.is_dir()]
    with tempfile.TemporaryDirectory() as tmp:
        runs: dict = {(name, case): [] for name in checkouts for case in cases}
        for case in cases:
            for name, checkout in checkouts.items():
                run_once(checkout, case, Path(tmp) / f"{name}-{case}.ply")  # warm: kernels and files
            for _ in range(args.repeats):
                for name, checkout in checkouts.items():
                    runs[name, case].append(run_once(checkout, case, Path(tmp) / f"{name}-{case}.ply"))
    print(f"recon-mesh to .ply, fresh processes, warm, medians of {args.repeats}\n")
    stages = ["wall", "load", "mask", "scale/shift", "integrate", "mesh", "total"]
    print("| case | code | " + " | ".join(stages) + " |")
    print("|---|---|" + "---:|" * len(stages))
    for (name, case), samples in runs.items():
        medians = [statistics.median(s.get(stage, 0.0) for s in samples) for stage in stages]
        print(f"| {case} | {name} | " + " | ".join(f"{m:.2f}" for m in medians) + " |")
    if not CRAB.is_dir():
        print(f"\ncrab: skipped, needs {CRAB}")


if __name__ == "__main__":
    main()
