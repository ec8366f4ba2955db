"""Shared helpers: the Agg backend and atomic PNG writes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from uplam.io.atomic import atomic_write


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig: Any, path: str | Path, dpi: int) -> Path:
    """Write ``fig`` as PNG atomically and close it."""
    out = Path(path)
    with atomic_write(out) as handle:
        fig.savefig(handle, format="png", dpi=dpi)
    pyplot().close(fig)
    return out
