"""recon-app under load: many clients submit at once to one server on this machine (loopback only).

Each client is a Gradio API client of its own (a session of its own) that uploads a photo with its depth
and normal cues and asks for a reconstruction, all at the same moment. The script reports:

* per request: accepted (and its place in the queue: the order results came back against the order the
  server took the requests) or refused at once because the queue was full (``--max-queue``);
* the server's peak memory (its process and its worker processes, sampled every 0.2 s), against one client
  alone measured first in the same run;
* the files (uploads and results) left in the server's temporary folder once every client has closed, and
  whether the server then serves one more request.

    python benchmarks/app_load.py [--clients 16] [--max-queue 8] [--size 128 96]

Needs Gradio (``make install``); the server runs in a child process on a free port of 127.0.0.1.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def write_inputs(folder: Path, size: tuple[int, int]) -> tuple[Path, Path, Path]:
    """A photo of the example scene and its cues (depth .npy affine, normals .npy OpenCV)."""
    sys.path.insert(0, str(ROOT))
    from recon.testing.example import example_scene

    scene = example_scene(*size)
    Image.fromarray(scene.image).save(folder / "photo.png")
    np.save(folder / "depth.npy", scene.depth_affine)
    np.save(folder / "normal.npy", scene.normals_cv)
    return folder / "photo.png", folder / "depth.npy", folder / "normal.npy"


class MemorySampler:
    """Peak resident memory of a process and its children, sampled in a thread."""

    def __init__(self, pid: int) -> None:
        import psutil

        self.process = psutil.Process(pid)
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import psutil

        while not self._stop.wait(0.2):
            try:
                family = [self.process, *self.process.children(recursive=True)]
                self.peak = max(self.peak, sum(p.memory_info().rss for p in family if p.is_running()))
            except psutil.Error:
                continue

    def __enter__(self) -> "MemorySampler":
        self.peak = 0
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def submit(url: str, files: tuple[Path, Path, Path], results: list, index: int, barrier: threading.Barrier) -> None:
    """One client: wait for the others, submit, and record when the answer came (or the refusal)."""
    from gradio_client import Client, handle_file

    client = Client(url, verbose=False)
    photo, depth, normal = (handle_file(str(p)) for p in files)
    # The page's fields by label; every other one keeps its default.
    given = {"Photo": photo, "Depth cue": depth, "Normal cue": normal, "Normal convention": "opencv"}
    given["Scene domain"] = "object"
    parameters = client.view_api(return_format="dict", print_info=False)["named_endpoints"]["/reconstruct"]
    form = [given.get(p["label"], p.get("parameter_default")) for p in parameters["parameters"]]
    barrier.wait()
    start, rank = time.perf_counter(), None
    try:
        job = client.submit(*form, api_name="/reconstruct")
        while not job.done():  # the queue's ranks only fall as runs finish: the largest seen is where it joined
            seen = job.status().rank
            rank = seen if rank is None or (seen is not None and seen > rank) else rank
            time.sleep(0.05)
        outputs = job.result(timeout=1800)
        report = outputs[4] or ""
        status = "done" if "**Mesh**" in report else f"failed: {report[:120]}"
    except Exception as error:  # the client raises for a full queue, and for what the server refused
        status = f"refused: {' '.join(str(error).split())[:120]}"
    results[index] = (status, time.perf_counter() - start, time.perf_counter(), rank)
    client.close()


def run_clients(url: str, files, count: int) -> list:
    results: list = [None] * count
    barrier = threading.Barrier(count)
    threads = [threading.Thread(target=submit, args=(url, files, results, i, barrier)) for i in range(count)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return results


def session_files(root: Path) -> int:
    """The files in the server's temporary folder: the sessions' uploads and results."""
    # os.walk skips a folder the server removes while it is listed (Path.rglob raises).
    return sum(len(files) for _, _, files in os.walk(root))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--max-queue", type=int, default=8)
    parser.add_argument("--size", type=int, nargs=2, default=(128, 96), metavar=("W", "H"))
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="app-load-"))
    files = write_inputs(tmp, tuple(args.size))
    port = free_port()
    env = {**os.environ, "TMPDIR": str(tmp)}
    command = [sys.executable, "-m", "recon", "app", "--port", str(port), "--max-queue", str(args.max_queue)]
    server = subprocess.Popen(command, stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        line = server.stdout.readline()
        assert line.startswith("recon-app: serving"), line
        url = f"http://127.0.0.1:{port}/"
        (root,) = tmp.glob("recon-app-*")
        sampler = MemorySampler(server.pid)
        with sampler:
            (alone,) = run_clients(url, files, 1)
        one_client_peak = sampler.peak
        with sampler:
            results = run_clients(url, files, args.clients)
        many_peak = sampler.peak
        closed = time.perf_counter()
        # A session ends when the server's next heartbeat finds its client gone (Gradio beats every 15 s).
        while session_files(root) and time.perf_counter() - closed < 60:
            time.sleep(0.5)
        left, cleaned_s = session_files(root), time.perf_counter() - closed
        (after,) = run_clients(url, files, 1)
    finally:
        server.terminate()
        server.wait(timeout=120)

    done = sorted((r for r in results if r[0] == "done"), key=lambda r: r[2])
    refused = [r for r in results if r[0].startswith("refused")]
    failed = [r for r in results if r[0].startswith("failed")]
    size = f"{args.size[0]}x{args.size[1]}"
    print(f"## recon-app under load: {args.clients} clients at once, --max-queue {args.max_queue}, {size}")
    print()
    print("| measure | value |")
    print("|---|---:|")
    print(f"| one client alone: seconds | {alone[1]:.1f} ({alone[0]}) |")
    print(f"| completed | {len(done)} |")
    print(f"| refused at once (queue full) | {len(refused)} |")
    print(f"| failed | {len(failed)} |")
    if done:
        waits = [r[1] for r in done]
        spread = f"{min(waits):.1f} / {np.median(waits):.1f} / {max(waits):.1f}"
        print(f"| completed: seconds, first / median / last | {spread} |")
        ranked = [r[3] for r in done if r[3] is not None]  # done is in the order the answers came
        in_order = "yes" if ranked == sorted(ranked) else f"no: ranks {ranked}"
        print(f"| completed in queue order (the rank the queue gave each, {len(ranked)} ranked) | {in_order} |")
    if refused:
        print(f"| refused: seconds to the answer, longest | {max(r[1] for r in refused):.2f} |")
    print(f"| server peak RSS, one client (MiB) | {one_client_peak / 2**20:.0f} |")
    print(f"| server peak RSS, {args.clients} clients (MiB) | {many_peak / 2**20:.0f} |")
    print(f"| files (uploads, results) left after the clients closed | {left} (after {cleaned_s:.1f} s) |")
    print(f"| the next request | {after[0]} in {after[1]:.1f} s |")
    for status in sorted({r[0] for r in refused + failed}):
        print(f"\n{status}")


if __name__ == "__main__":
    main()
