"""Timing helper shared by the benchmark scripts."""

from __future__ import annotations

import statistics
import time


def timed(run, repeats: int):
    """(result of the last call, median wall time in seconds) of ``repeats`` calls of ``run()``."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = run()
        times.append(time.perf_counter() - start)
    return result, statistics.median(times)
