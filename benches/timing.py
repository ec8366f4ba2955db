"""Timing helper shared by the benchmark scripts (run as ``python benches/bench_*.py``, which puts
this folder on ``sys.path``)."""

from __future__ import annotations

import time
from collections.abc import Callable


def best_time(fn: Callable[[], object], repeats: int, *, warm_up: bool = True) -> float:
    """The shortest wall time of ``repeats`` calls of ``fn``, in seconds; with ``warm_up``, one
    untimed call first (caches, lazy initialisation, thread pools)."""
    if warm_up:
        fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)
