"""Error plot of localization runs (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from uplam.io.atomic import atomic_write
from uplam.localization.localizer import LocalizationRun

_PANELS = (
    ("lateral", "lateral [m]"),
    ("longitudinal", "longitudinal [m]"),
    ("translational", "translational [m]"),
    ("yaw", "yaw [deg]"),
)


def plot_errors(runs: Sequence[LocalizationRun], path: str | Path, title: str = "") -> None:
    """Per-frame errors of every run (one line per seed), four panels, written as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    usable = [r for r in runs if r.errors is not None]
    if not usable:
        raise ValueError("runs: none has errors (the dataset has no reference poses)")
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for run in usable:
        errors = run.errors
        if errors is None:  # filtered out above; narrows the type
            continue
        frames = np.arange(len(errors))
        for ax, (name, _) in zip(axes, _PANELS, strict=True):
            ax.plot(frames, errors.component(name), lw=0.9, label=f"seed {run.seed}")
    for ax, (_, label) in zip(axes, _PANELS, strict=True):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="k", lw=0.5)
    axes[-1].set_xlabel("frame")
    if len(usable) <= 10:
        axes[0].legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_write(Path(path)) as handle:
        fig.savefig(handle, format="png", dpi=120)
    plt.close(fig)
