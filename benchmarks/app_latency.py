"""recon-app against recon-mesh on the built-in example: start-up, and a run clicked in a real browser.

Measured in one run, one after the other (medians over ``--repeats``):

* ``recon-mesh --example out.glb`` in a fresh process, wall time (what a user waits for the GLB);
* ``recon-app``: process start to "serving", and to the page loaded in headless Chromium;
* a click on "Run the built-in example" to the mesh drawn in the 3-D view (the GLB rendered by the
  browser), and to the downloads listed (GLB, PLY, OBJ zip and the two cue zips, which the command
  above does not write). The first click after the start is reported apart: the worker may still be
  warming up.

Needs Gradio, Playwright and Debian's Chromium (``make install``).

    python benchmarks/app_latency.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import io
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]


def cli_seconds(out: Path) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "recon", "mesh", "--example", str(out), "--quiet"], check=True, cwd=ROOT)
    return time.perf_counter() - start


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def mesh_drawn(page) -> bool:
    shot = np.asarray(Image.open(io.BytesIO(page.locator("#mesh canvas").screenshot())).convert("RGB"))
    return (np.abs(shot.astype(int) - 255).max(axis=2) > 8).mean() > 0.01


def click_example(page) -> tuple[float, float]:
    """Seconds from the click to the mesh drawn, and to the downloads listed."""
    page.reload()
    page.wait_for_selector("#example")
    start = time.perf_counter()
    page.click("#example")
    page.wait_for_selector("#mesh canvas", timeout=300_000)
    while not mesh_drawn(page):
        time.sleep(0.1)
    drawn = time.perf_counter() - start
    page.wait_for_function("document.querySelectorAll('#downloads a').length >= 5", timeout=300_000)
    return drawn, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium")
    tmp = Path(tempfile.mkdtemp(prefix="app-latency-"))
    try:
        cli = [cli_seconds(tmp / f"cli_{i}.glb") for i in range(args.repeats)]
        port = free_port()
        start = time.perf_counter()
        server = subprocess.Popen(
            [sys.executable, "-m", "recon", "app", "--port", str(port)], stdout=subprocess.PIPE, text=True, cwd=ROOT
        )
        assert server.stdout.readline().startswith("recon-app: serving")
        serving = time.perf_counter() - start
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(
                executable_path=chromium, headless=True, args=["--enable-unsafe-swiftshader", "--use-angle=swiftshader"]
            )
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_selector("#example")
            loaded = time.perf_counter() - start
            first = click_example(page)
            runs = [click_example(page) for _ in range(args.repeats)]
            browser.close()
        server.terminate()
        server.wait(timeout=60)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    median = statistics.median
    drawn, listed = median(r[0] for r in runs), median(r[1] for r in runs)
    print(f"built-in example, 768x576, {args.repeats} repeats (medians); CPU: 2 cores, WebGL by SwiftShader\n")
    print("| what | seconds | vs recon-mesh |")
    print("|---|---:|---:|")
    print(f"| recon-mesh --example out.glb (fresh process) | {median(cli):.2f} | 1.00 |")
    print(f"| recon-app start to 'serving' | {serving:.2f} | |")
    print(f"| recon-app start to the page loaded in Chromium | {loaded:.2f} | |")
    print(f"| click to the mesh drawn in the browser | {drawn:.2f} | {drawn / median(cli):.2f} |")
    print(f"| click to every download listed | {listed:.2f} | {listed / median(cli):.2f} |")
    print(f"| first click after the start: drawn, listed | {first[0]:.2f}, {first[1]:.2f} | |")
    print(f"\nrecon-mesh runs: {', '.join(f'{t:.2f}' for t in cli)}")
    print(f"app runs (drawn / listed): {', '.join(f'{a:.2f}/{b:.2f}' for a, b in runs)}")


if __name__ == "__main__":
    main()
