"""Localization errors of one variant over seeds, in the ``metrics.json`` shape (SPEC 5).

Reuses :mod:`uplam.localization.errors`: each seed's run is summarized by its MAE and RMSE
over all frames; over seeds, the mean of each statistic and the sample standard deviation
(``ddof = 1``; 0 for a single seed) of the MAE are reported. Keys: ``trans``, ``lat``,
``long`` in meters and ``yaw_deg`` in degrees.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from uplam.localization.errors import ErrorSummary, aggregate_over_seeds

ERROR_KEYS: dict[str, str] = {
    "translational": "trans",
    "lateral": "lat",
    "longitudinal": "long",
    "yaw": "yaw_deg",
}
"""Component of :mod:`uplam.localization.errors` -> key in ``metrics.json``."""


def _round(value: float) -> float | None:
    return None if not np.isfinite(value) else round(float(value), 6)


def localization_entry(summaries: Sequence[ErrorSummary], seeds: Sequence[int]) -> dict[str, Any]:
    """``{"mae": {...}, "rmse": {...}, "mae_std": {...}, "seeds": [...]}`` of one variant.

    summaries: one :class:`ErrorSummary` per seed, in the order of ``seeds``.
    """
    if len(summaries) != len(seeds):
        raise ValueError(f"summaries ({len(summaries)}) and seeds ({len(seeds)}) differ in length")
    agg = aggregate_over_seeds(summaries)

    def pick(table: dict[str, float]) -> dict[str, float | None]:
        return {key: _round(table[name]) for name, key in ERROR_KEYS.items()}

    return {
        "mae": pick(agg.mean["mae"]),
        "rmse": pick(agg.mean["rmse"]),
        "mae_std": pick(agg.std["mae"]),
        "seeds": [int(s) for s in seeds],
    }
