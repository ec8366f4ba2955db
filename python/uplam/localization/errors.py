"""Localization errors (SPEC 5): per frame lateral, longitudinal, translational and yaw
errors; their MAE and RMSE; mean and standard deviation over seeds.

Per frame, with the estimate ``(x, y, yaw)`` and the ground truth ``(x_g, y_g, yaw_g)``:

- ``longitudinal`` and ``lateral``: the position error ``(x - x_g, y - y_g)`` rotated into the
  ground-truth heading frame, i.e. along (x forward) and across (y left) the true heading,
  meters, signed;
- ``translational``: the Euclidean position error, meters, >= 0;
- ``yaw``: ``wrap(yaw - yaw_g)`` in degrees, signed, in [-180, 180).

``MAE`` = mean of the absolute values, ``RMSE`` = square root of the mean square. Over seeds,
each statistic's mean and sample standard deviation (``ddof = 1``; 0 for one seed).

Typical use::

    errs = frame_errors(estimated_poses, gt_poses)   # (N, 3) or (N, 4, 4) each
    summary = summarize(errs)                       # summary.mae["lateral"], ...
    over_seeds = aggregate_over_seeds([summary_0, summary_1, summary_2])
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uplam.geometry.poses import se2_from_se3, wrap_angle
from uplam.io.atomic import atomic_write_text

COMPONENTS: tuple[str, ...] = ("translational", "lateral", "longitudinal", "yaw")
"""Error components in report order; distances in meters, yaw in degrees."""


def as_se2(poses: np.ndarray, name: str) -> np.ndarray:
    """(N, 3) float64 (x, y, yaw) from (N, 3) planar or (N, 4, 4) poses."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim == 3 and p.shape[1:] == (4, 4):
        p = se2_from_se3(p)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3) or (N, 4, 4), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: contains NaN or inf")
    return p


@dataclass(frozen=True, eq=False)
class FrameErrors:
    """Per-frame errors, each (N,) float64: lateral and longitudinal (meters, signed, in the
    ground-truth heading frame), translational (meters), yaw (degrees, signed)."""

    lateral: np.ndarray
    longitudinal: np.ndarray
    translational: np.ndarray
    yaw: np.ndarray

    def __len__(self) -> int:
        return int(self.translational.shape[0])

    def component(self, name: str) -> np.ndarray:
        if name not in COMPONENTS:
            raise ValueError(f"component: expected one of {', '.join(COMPONENTS)}, got {name!r}")
        return getattr(self, name)

    def to_csv(self, path: str | Path, timestamps: np.ndarray | None = None) -> None:
        """Write ``frame, timestamp, lateral_m, longitudinal_m, translational_m, yaw_deg``."""
        atomic_write_text(Path(path), self.to_csv_text(timestamps))

    def to_csv_text(self, timestamps: np.ndarray | None = None) -> str:
        n = len(self)
        t = np.full(n, np.nan) if timestamps is None else np.asarray(timestamps, np.float64)
        if t.shape != (n,):
            raise ValueError(f"timestamps: expected shape ({n},), got {t.shape}")
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(
            ["frame", "timestamp", "lateral_m", "longitudinal_m", "translational_m", "yaw_deg"]
        )
        for i in range(n):
            writer.writerow(
                [
                    i,
                    f"{t[i]:.6f}",
                    f"{self.lateral[i]:.6f}",
                    f"{self.longitudinal[i]:.6f}",
                    f"{self.translational[i]:.6f}",
                    f"{self.yaw[i]:.6f}",
                ]
            )
        return buf.getvalue()


def frame_errors(estimated: np.ndarray, ground_truth: np.ndarray) -> FrameErrors:
    """Errors of N estimates against N ground-truth poses ((N, 3) or (N, 4, 4) each)."""
    est = as_se2(estimated, "estimated")
    gt = as_se2(ground_truth, "ground_truth")
    if est.shape != gt.shape:
        raise ValueError(f"estimated {est.shape} and ground_truth {gt.shape} differ in length")
    dx, dy = est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1]
    c, s = np.cos(gt[:, 2]), np.sin(gt[:, 2])
    return FrameErrors(
        lateral=-s * dx + c * dy,
        longitudinal=c * dx + s * dy,
        translational=np.hypot(dx, dy),
        yaw=np.degrees(wrap_angle(est[:, 2] - gt[:, 2])),
    )


@dataclass(frozen=True)
class ErrorSummary:
    """MAE and RMSE of each component (``COMPONENTS``; meters, yaw in degrees) over
    ``frames`` frames."""

    mae: dict[str, float]
    rmse: dict[str, float]
    frames: int

    def to_dict(self) -> dict[str, object]:
        return {"mae": dict(self.mae), "rmse": dict(self.rmse), "frames": self.frames}


def summarize(errors: FrameErrors, frames: slice | np.ndarray | None = None) -> ErrorSummary:
    """MAE and RMSE of every component, optionally over a subset of frames (a slice or a
    boolean / index array), e.g. to skip a convergence period."""
    mae: dict[str, float] = {}
    rmse: dict[str, float] = {}
    count = 0
    for name in COMPONENTS:
        v = errors.component(name)
        if frames is not None:
            v = v[frames]
        count = int(v.shape[0])
        mae[name] = float(np.mean(np.abs(v))) if count else float("nan")
        rmse[name] = float(np.sqrt(np.mean(v * v))) if count else float("nan")
    return ErrorSummary(mae, rmse, count)


@dataclass(frozen=True)
class SeedAggregate:
    """Mean and standard deviation over seeds of each statistic: ``mean["mae"]["lateral"]``,
    ``std["rmse"]["yaw"]``, ...; ``seeds``: how many runs."""

    mean: dict[str, dict[str, float]]
    std: dict[str, dict[str, float]]
    seeds: int

    def to_dict(self) -> dict[str, object]:
        return {"mean": self.mean, "std": self.std, "seeds": self.seeds}


def aggregate_over_seeds(summaries: Sequence[ErrorSummary]) -> SeedAggregate:
    """Mean and sample standard deviation (ddof = 1; 0 for a single run) over seeds."""
    if not summaries:
        raise ValueError("summaries: need at least one run")
    mean: dict[str, dict[str, float]] = {}
    std: dict[str, dict[str, float]] = {}
    for stat in ("mae", "rmse"):
        mean[stat], std[stat] = {}, {}
        for name in COMPONENTS:
            values = np.array([getattr(s, stat)[name] for s in summaries], dtype=np.float64)
            mean[stat][name] = float(values.mean())
            std[stat][name] = float(values.std(ddof=1)) if values.size > 1 else 0.0
    return SeedAggregate(mean, std, len(summaries))
