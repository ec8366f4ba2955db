"""Uncertainty calibration of a map: uECE and the calibration curve (SPEC 5)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CalibrationCurve:
    """Per equal-width bin of u~ on [0, 1]: cell count, mean u~, accuracy; and uECE.

    ``confidence`` is 1 - mean u~ per bin (the curve is accuracy vs confidence). Empty bins hold
    NaN and count 0. ``uece`` is a fraction in [0, 1].
    """

    bin_edges: np.ndarray
    counts: np.ndarray
    mean_uncertainty: np.ndarray
    accuracy: np.ndarray
    uece: float

    @property
    def confidence(self) -> np.ndarray:
        return 1.0 - self.mean_uncertainty

    @property
    def num_bins(self) -> int:
        return int(self.counts.shape[0])


def calibration_curve(
    uncertainty: np.ndarray, correct: np.ndarray, bins: int = 10
) -> CalibrationCurve:
    """Bin cells by u~ into ``bins`` equal-width bins of [0, 1]: a cell goes into bin
    ``floor(u~ * bins)`` (u~ = 1 into the last); the reported ``edges`` are ``linspace(0, 1)``,
    which can differ from that rule by one rounding step exactly at an edge (e.g. u~ = 0.7).

    uECE = sum_b |B_b| / n * |error_b - uncertainty_b|, error_b = 1 - accuracy_b.
    uncertainty: (n,) values in [0, 1]; correct: (n,) bool.
    """
    if bins < 1:
        raise ValueError(f"bins: expected >= 1, got {bins}")
    u = np.asarray(uncertainty, dtype=np.float64).ravel()
    c = np.asarray(correct, dtype=bool).ravel()
    if u.shape != c.shape:
        raise ValueError(f"uncertainty, correct: lengths differ ({u.shape[0]} vs {c.shape[0]})")
    if u.size and (not np.all(np.isfinite(u)) or u.min() < 0.0 or u.max() > 1.0):
        raise ValueError("uncertainty: values must be finite and in [0, 1]")
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.minimum((u * bins).astype(np.int64), bins - 1)
    counts = np.bincount(idx, minlength=bins)
    sum_u = np.bincount(idx, weights=u, minlength=bins)
    sum_c = np.bincount(idx, weights=c.astype(np.float64), minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_u = np.where(counts > 0, sum_u / counts, np.nan)
        acc = np.where(counts > 0, sum_c / counts, np.nan)
    n = int(counts.sum())
    if n == 0:
        value = float("nan")
    else:
        gap = np.abs((1.0 - acc) - mean_u)
        value = float(np.sum(np.where(counts > 0, counts / n * gap, 0.0)))
    return CalibrationCurve(edges, counts, mean_u, acc, value)


def uece(uncertainty: np.ndarray, correct: np.ndarray, bins: int = 10) -> float:
    """The uECE fraction of :func:`calibration_curve`."""
    return calibration_curve(uncertainty, correct, bins).uece
