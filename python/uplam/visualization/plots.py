"""Line plots: localization error over time (paper Fig. 4), calibration curves (Fig. 6)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from uplam.evaluation.calibration import CalibrationCurve
from uplam.localization.errors import FrameErrors
from uplam.visualization._figures import new_figure, save_png

_PANELS = (
    ("translational", "translational [m]"),
    ("lateral", "|lateral| [m]"),
    ("yaw", "|yaw| [deg]"),
)


def plot_error_over_time(
    variants: Mapping[str, Sequence[FrameErrors]],
    timestamps: np.ndarray,
    path: str | Path,
    *,
    title: str = "",
    dpi: int = 110,
) -> Path:
    """Absolute per-frame errors of each variant: the mean over its seeds as a line, the
    range over seeds shaded. variants: label -> one :class:`FrameErrors` per seed;
    timestamps: (N,) seconds."""
    if not variants:
        raise ValueError("variants: need at least one variant")
    t = np.asarray(timestamps, dtype=np.float64)
    fig = new_figure(figsize=(8.0, 6.5))
    axes = fig.subplots(len(_PANELS), 1, sharex=True)
    for label, runs in variants.items():
        if not runs:
            raise ValueError(f"variants[{label!r}]: no runs")
        for ax, (name, _) in zip(axes, _PANELS, strict=True):
            v = np.abs(np.stack([r.component(name) for r in runs]))
            if v.shape[1] != t.shape[0]:
                raise ValueError(f"timestamps: expected {v.shape[1]} values, got {t.shape[0]}")
            (line,) = ax.plot(t, v.mean(axis=0), lw=1.0, label=f"{label} ({len(runs)} seeds)")
            if len(runs) > 1:
                ax.fill_between(t, v.min(axis=0), v.max(axis=0), color=line.get_color(), alpha=0.2)
    for ax, (_, ylabel) in zip(axes, _PANELS, strict=True):
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return save_png(fig, path, dpi)


def plot_calibration_curves(
    curves: Mapping[str, CalibrationCurve],
    path: str | Path,
    *,
    title: str = "",
    dpi: int = 110,
) -> Path:
    """Accuracy vs confidence (1 - mean u~ per bin; empty bins left out) of each map, with the
    diagonal of perfect calibration; the legend gives each uECE in percent."""
    if not curves:
        raise ValueError("curves: need at least one curve")
    fig = new_figure(figsize=(5.0, 4.6))
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], color="gray", lw=0.8, ls=":", label="perfectly calibrated")
    for label, curve in curves.items():
        keep = curve.counts > 0
        ax.plot(
            curve.confidence[keep],
            curve.accuracy[keep],
            marker="o",
            ms=3,
            lw=1.2,
            label=f"{label} (uECE {100 * curve.uece:.1f} %)",
        )
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("confidence 1 - u~")
    ax.set_ylabel("accuracy")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return save_png(fig, path, dpi)
