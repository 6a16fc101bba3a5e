"""Peak memory of ``recon-cues`` against the number of frames: it must not grow with them.

Writes ``--counts`` scenes of 64×48 frames (random images, depth and normal
cue folders rendered from a sphere before a wall, a nerfstudio
``transforms.json`` for the cameras) and runs ``recon-cues`` on each in a
fresh process, once per format in ``--formats``; the child reports its peak
resident memory (``VmHWM``). ``--source PATH ...`` runs other checkouts
of the toolkit (e.g. the commit before streaming) as baselines, in the same
run. Each run is repeated ``--repeats`` times (outputs removed between runs); the table gives the medians.

    python benchmarks/cues_memory.py [--counts 500 2000] [--formats monosdf nerfstudio] [--source PATH ...]
        [--frame-size 64 48] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from recon.core.camera import Intrinsics  # noqa: E402
from recon.testing.synthetic import Plane, Sphere, render  # noqa: E402

WIDTH, HEIGHT = 64, 48  # the default frame size (--frame-size)
# The child reports VmHWM, its own address space's peak. ru_maxrss would not do: Linux carries the RSS of the
# forked parent (this script, which has just written the scene) into it across exec.
CHILD = """
import sys
from recon.cues.cli import main
code = main(sys.argv[1:])
peak = next(line.split()[1] for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(code, peak)
"""


def write_scene(folder: Path, n_frames: int, width: int = WIDTH, height: int = HEIGHT) -> None:
    """``images/``, ``depth/``, ``normal/`` and ``transforms.json`` of ``n_frames`` frames along a line."""
    K = Intrinsics.from_fov(width, height, 60.0)
    depth, normals, _ = render(K, (Sphere((0.0, 0.0, 3.0), 0.8), Plane((0.0, 0.0, 1.0), 5.0)))
    rng = np.random.default_rng(0)
    frames = []
    for sub in ("images", "depth", "normal"):
        (folder / sub).mkdir(parents=True)
    for i in range(n_frames):
        name = f"frame_{i:05d}"
        Image.fromarray((rng.random((height, width, 3)) * 255).astype(np.uint8)).save(folder / "images" / f"{name}.png")
        np.save(folder / "depth" / f"{name}.npy", depth.astype(np.float32))
        np.save(folder / "normal" / f"{name}.npy", normals.astype(np.float32))
        c2w = np.eye(4)
        c2w[0, 3] = 0.001 * i
        K_ns = K.to_half_pixel()
        frames.append(
            {
                "file_path": f"images/{name}.png",
                "transform_matrix": (c2w * [1, -1, -1, 1]).tolist(),  # OpenGL axes
                "fl_x": K_ns.fx,
                "fl_y": K_ns.fy,
                "cx": K_ns.cx,
                "cy": K_ns.cy,
                "w": width,
                "h": height,
            }
        )
    (folder / "transforms.json").write_text(json.dumps({"camera_model": "OPENCV", "frames": frames}))


def peak_memory_mib(scene: Path, fmt: str, source: Path, size: tuple[int, int]) -> tuple[float, float]:
    """(peak RSS in MiB, seconds) of one recon-cues run on ``scene`` in a fresh process."""
    out = scene / f"out_{fmt}"
    shutil.rmtree(out, ignore_errors=True)  # here, not in the measured process
    argv = [str(scene / "images"), str(out), "--format", fmt, "--transforms", str(scene / "transforms.json")]
    argv += ["--depth-dir", str(scene / "depth"), "--normal-dir", str(scene / "normal"), "--quiet"]
    argv += ["--size", *map(str, size)] if fmt in ("monosdf", "sdfstudio") else []
    start = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(source)}
    done = subprocess.run([sys.executable, "-c", CHILD, *argv], capture_output=True, text=True, env=env, cwd=source)
    seconds = time.perf_counter() - start
    code, kib = done.stdout.split()[-2:]
    if code != "0":
        raise SystemExit(f"recon-cues failed on {scene}: {done.stderr.strip()}")
    return int(kib) / 1024, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", type=int, nargs="+", default=[500, 2000])
    parser.add_argument("--formats", nargs="+", default=["monosdf", "nerfstudio"])
    parser.add_argument("--source", type=Path, nargs="+", default=[], help="other checkouts to measure as baselines")
    parser.add_argument("--frame-size", type=int, nargs=2, default=[WIDTH, HEIGHT], metavar=("W", "H"))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    size = tuple(args.frame_size)
    sources = [("this checkout", ROOT)] + [(f"baseline {path.name}", path.resolve()) for path in args.source]
    print(f"recon-cues peak memory, {size[0]}x{size[1]} frames with cue folders and transforms.json cameras")
    print(f"medians of {args.repeats} runs")
    print("| code | format | frames | peak RSS (MiB) | time (s) |")
    print("|---|---|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for count in args.counts:
            scene = Path(tmp) / f"scene_{count}"
            write_scene(scene, count, *size)
            for label, source in sources:
                for fmt in args.formats:
                    runs = [peak_memory_mib(scene, fmt, source, size) for _ in range(args.repeats)]
                    mib, seconds = (statistics.median(values) for values in zip(*runs))
                    print(f"| {label} | {fmt} | {count} | {mib:.1f} | {seconds:.1f} |", flush=True)


if __name__ == "__main__":
    main()
