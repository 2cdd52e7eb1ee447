"""Wall-clock timing shared by the CLI and the benchmarks: one loop, so every figure they
report is the same statistic (a median, which one slow call cannot move)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

__all__ = ["median_seconds"]


def median_seconds(run: Callable[[], object], repeats: int, warmup: int = 0) -> float:
    """Median wall time of `repeats` calls of `run`, after `warmup` untimed calls (first calls
    pay for loading, compiling and caches that later calls do not)."""
    for _ in range(warmup):
        run()
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        run()
        times.append(time.perf_counter() - began)
    return statistics.median(times)
