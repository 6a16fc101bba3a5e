"""Scoring throughput of recon-eval, prediction excluded: NYUv2-size depth images per second on this machine.

Writes a 480×640 NYUv2 extract fixture (``recon.evaluation.fixtures``) of
``--frames`` frames and planted predictions, then times the whole runner
(decode the PNGs, mask, align, clip, every depth metric, CSV row) into a
fresh output folder, ``--repeats`` times; prints the median images/s. The
baseline in the same run is the metric computation alone (no I/O), so the
share of time spent reading files shows.

    python benchmarks/eval_throughput.py [--frames 60] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _timing import timed  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from recon.evaluation import fixtures  # noqa: E402
from recon.evaluation.alignment import align_depth  # noqa: E402
from recon.evaluation.benchmarks import get_benchmark, load_split  # noqa: E402
from recon.evaluation.datasets.archive import DataRoot  # noqa: E402
from recon.evaluation.metrics import depth_errors  # noqa: E402
from recon.evaluation.predictions import PredictionFolder  # noqa: E402
from recon.evaluation.runner import Source, evaluate  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fixture = fixtures.write_nyu_folder(tmp / "data", frames=args.frames)
        benchmark = get_benchmark("nyuv2-depth")
        root = DataRoot(fixture.root)
        reader = benchmark.make_reader(root)
        split = load_split(benchmark, root, fixture.split, custom=True)
        samples = [reader.load(line) for line in split.lines]
        predictions = fixtures.write_planted_predictions(samples, tmp / "pred")
        runs = iter(range(1_000_000))

        def score_run():
            out = tmp / f"out{next(runs)}"
            evaluate(benchmark, reader, split, Source(folder=PredictionFolder(predictions)), out, progress=False)

        preds = [np.load(predictions / f"{s.id}_depth.npy") for s in samples]

        def metrics_only():
            for sample, pred in zip(samples, preds):
                aligned = align_depth(pred, sample.depth_gt, sample.depth_valid, min_depth=1e-3, max_depth=10.0)
                depth_errors(aligned.depth, sample.depth_gt, sample.depth_valid)

        _, run_s = timed(score_run, args.repeats)
        _, metric_s = timed(metrics_only, args.repeats)
    n = args.frames
    print(f"{'stage':34s} {'s (median)':>10s} {'images/s':>9s}")
    print(f"{'metrics alone (baseline, no I/O)':34s} {metric_s:10.3f} {n / metric_s:9.1f}")
    print(f"{'recon-eval runner (PNG + npy + CSV)':34s} {run_s:10.3f} {n / run_s:9.1f}")


if __name__ == "__main__":
    main()
