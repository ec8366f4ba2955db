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


def alternating_best_times(
    fns: dict[str, Callable[[], object]], repeats: int, *, warm_up: bool = True
) -> dict[str, float]:
    """The shortest wall time of each of ``fns`` over ``repeats`` rounds, seconds. Each round
    calls every contender once, in turn, so that load on a shared machine falls on all of them
    alike; with ``warm_up``, one untimed call of each first."""
    if warm_up:
        for fn in fns.values():
            fn()
    best = {name: float("inf") for name in fns}
    for _ in range(max(1, repeats)):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def require(condition: bool, message: str) -> None:
    """Stop the benchmark (exit status 1) when its Rust and NumPy results disagree: a speed
    figure of a wrong result means nothing."""
    if not condition:
        raise SystemExit(f"parity check failed: {message}")
