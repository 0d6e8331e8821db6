"""Shared bits of the benchmarks: where the development data lives (``../shared`` beside
the repository, as in CI, or ``$IPFN_SHARED``) and the median timer."""

import os
import statistics
import time
from pathlib import Path

SHARED = Path(os.environ.get("IPFN_SHARED", Path(__file__).resolve().parents[2] / "shared"))


def median_time(fn, repeats: int, warmup: int = 0) -> float:
    """Median wall-clock seconds of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)
