"""Localization errors over seeds in the metrics.json shape (hand-made known answers)."""

from __future__ import annotations

import numpy as np
import pytest

from uplam.evaluation.localization import localization_entry
from uplam.localization.errors import ErrorSummary, frame_errors, summarize


def _summary(trans: float, lat: float, long: float, yaw: float) -> ErrorSummary:
    values = {"translational": trans, "lateral": lat, "longitudinal": long, "yaw": yaw}
    return ErrorSummary(mae=dict(values), rmse={k: 2 * v for k, v in values.items()}, frames=10)


def test_mean_and_sample_std_over_seeds():
    entry = localization_entry(
        [
            _summary(0.1, 0.01, 0.1, 0.2),
            _summary(0.3, 0.03, 0.2, 0.4),
            _summary(0.2, 0.02, 0.3, 0.6),
        ],
        [0, 1, 2],
    )
    assert entry["seeds"] == [0, 1, 2]
    assert entry["mae"] == pytest.approx({"trans": 0.2, "lat": 0.02, "long": 0.2, "yaw_deg": 0.4})
    assert entry["rmse"] == pytest.approx({"trans": 0.4, "lat": 0.04, "long": 0.4, "yaw_deg": 0.8})
    # sample std (ddof = 1) of (0.1, 0.3, 0.2) is 0.1
    assert entry["mae_std"] == pytest.approx(
        {"trans": 0.1, "lat": 0.01, "long": 0.1, "yaw_deg": 0.2}
    )


def test_single_seed_has_zero_std_and_lengths_must_match():
    entry = localization_entry([_summary(0.5, 0.1, 0.4, 1.0)], [7])
    assert entry["mae_std"] == {"trans": 0.0, "lat": 0.0, "long": 0.0, "yaw_deg": 0.0}
    assert entry["seeds"] == [7]
    with pytest.raises(ValueError, match="differ in length"):
        localization_entry([_summary(0.5, 0.1, 0.4, 1.0)], [0, 1])
    with pytest.raises(ValueError, match="at least one"):
        localization_entry([], [])


def test_from_frame_errors_end_to_end():
    # estimates 0.3 m ahead of a vehicle heading +y, yaw 1 degree off: long 0.3, lat 0
    gt = np.array([[0.0, 0.0, np.pi / 2], [0.0, 1.0, np.pi / 2]])
    est = gt + np.array([0.0, 0.3, np.radians(1.0)])
    entry = localization_entry([summarize(frame_errors(est, gt))], [0])
    assert entry["mae"] == pytest.approx(
        {"trans": 0.3, "lat": 0.0, "long": 0.3, "yaw_deg": 1.0}, abs=1e-9
    )
    assert entry["rmse"]["trans"] == pytest.approx(0.3)
