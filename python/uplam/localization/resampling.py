"""Resampling of a weighted particle set and the effective sample size.

The draws run in Rust (``uplam._core.resample``) on a PCG64 stream seeded from the caller's
``numpy.random.Generator``, so the same generator state gives the same draws.

Methods (indices come back ascending): ``systematic`` (low variance, the default: one uniform
offset, each copy count is ``floor(N w_i)`` or ``ceil(N w_i)``), ``stratified`` (one uniform
per stratum), ``multinomial`` (independent draws), ``residual`` (``floor(N w_i)`` copies, the
rest drawn multinomially from the residuals).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from uplam import _core

ResamplingMethod = Literal["systematic", "stratified", "multinomial", "residual"]
METHODS: tuple[str, ...] = ("systematic", "stratified", "multinomial", "residual")


def draw_seed(rng: np.random.Generator) -> int:
    """A u64 seed for the core's PCG64, taken from ``rng``."""
    return int(rng.integers(0, 2**63, dtype=np.int64))


def resample_indices(
    weights: np.ndarray, n: int, method: ResamplingMethod, rng: np.random.Generator
) -> np.ndarray:
    """(n,) int64 parent indices drawn from (P,) non-negative weights (normalized here).

    Raises ValueError for an unknown method or weights that are negative, non-finite or all
    zero.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if int(n) < 0:
        raise ValueError(f"n: the number of draws must be >= 0, got {n}")
    w = np.ascontiguousarray(weights, dtype=np.float64)
    return _core.resample(w, int(n), method, draw_seed(rng))


def normalized_weights(log_weights: np.ndarray) -> np.ndarray:
    """exp(log w - logsumexp(log w)): (P,) weights summing to 1. All NaN when no weight is
    finite or any is NaN (the filter replaces NaN scores before it gets here)."""
    lw = np.asarray(log_weights, dtype=np.float64)
    top = np.max(lw) if lw.size else -np.inf
    if not np.isfinite(top):
        return np.full(lw.shape, np.nan)
    w = np.exp(lw - top)
    return w / w.sum()


def effective_sample_size(log_weights: np.ndarray) -> float:
    """1 / sum(w_i^2) of the normalized weights (0 when no weight is usable)."""
    w = normalized_weights(log_weights)
    if not np.all(np.isfinite(w)):
        return 0.0
    return float(1.0 / np.sum(w * w))
