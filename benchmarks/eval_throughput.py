"""Scoring throughput of recon-eval, prediction excluded: NYUv2-size images per second on this machine.

Writes 480×640 fixtures (``recon.testing.miniatures``) of ``--frames``
frames with planted predictions: a NYUv2 depth extract and a DSINE-layout
normal set. It times the whole runner (decode the PNGs, mask, align, clip,
every metric, CSV row; for normals the pooled statistics too) into a fresh
output folder, ``--repeats`` times, and prints the median images/s. The
baseline in the same run is the depth metric computation alone (no I/O), so
the share of time spent reading files shows.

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

from recon.core.metrics import depth_errors  # noqa: E402
from recon.evaluation.alignment import align_depth  # noqa: E402
from recon.evaluation.predictions import PredictionFolder  # noqa: E402
from recon.evaluation.runs import Source, evaluate  # noqa: E402
from recon.testing import miniatures as fixtures  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fixture = fixtures.write_nyu_folder(tmp / "data", frames=args.frames)
        benchmark, reader, split, samples = fixtures.open_fixture("nyuv2-depth", fixture)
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

        normals = fixtures.write_dsine(tmp / "normals", frames=args.frames, shape=(480, 640))
        normal_benchmark, normal_reader, normal_split, normal_samples = fixtures.open_fixture("nyuv2-normal", normals)
        normal_predictions = fixtures.write_planted_predictions(normal_samples, tmp / "normal_pred")

        def score_normals():
            out = tmp / f"normal_out{next(runs)}"
            source = Source(folder=PredictionFolder(normal_predictions))
            evaluate(normal_benchmark, normal_reader, normal_split, source, out, progress=False)

        _, normal_s = timed(score_normals, args.repeats)
    n = args.frames
    print(f"{'stage':40s} {'s (median)':>10s} {'images/s':>9s}")
    print(f"{'depth metrics alone (baseline, no I/O)':40s} {metric_s:10.3f} {n / metric_s:9.1f}")
    print(f"{'recon-eval, NYUv2 depth (PNG + npy + CSV)':40s} {run_s:10.3f} {n / run_s:9.1f}")
    print(f"{'recon-eval, DSINE normals (PNG + npy + CSV)':40s} {normal_s:10.3f} {n / normal_s:9.1f}")


if __name__ == "__main__":
    main()
