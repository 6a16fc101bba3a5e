"""Time ``--help`` of every command-line tool: how long a user waits before anything happens.

Runs each installed entry point (from this interpreter's ``bin`` folder, so no
shim such as pyenv's adds its own start-up) and prints the median and the
fastest of several runs. Run alone on a quiet machine.

    python benchmarks/cli_startup.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from _timing import timed  # benchmarks/ is on sys.path when run as a script

TOOLS = ("recon-mesh", "recon-cues", "recon-eval", "recon-app", "geowizard")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    bin_dir = Path(sys.executable).parent
    print(f"{'tool':<12} {'median s':>9}")
    for tool in TOOLS:
        command = [str(bin_dir / tool), "--help"]
        _, seconds = timed(lambda: subprocess.run(command, capture_output=True, check=True), args.repeats)
        print(f"{tool:<12} {seconds:>9.3f}")


if __name__ == "__main__":
    main()
