"""Shared helpers: figures that need no display and atomic PNG writes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from uplam.io.atomic import atomic_write


def new_figure(**kwargs: Any) -> Any:
    """A ``matplotlib.figure.Figure`` of its own, outside pyplot: drawing it needs no display
    and changes no backend of the caller's (``matplotlib.use`` would switch theirs), and it is
    freed with its last reference."""
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def save_png(fig: Any, path: str | Path, dpi: int) -> Path:
    """Write ``fig`` as PNG atomically."""
    out = Path(path)
    with atomic_write(out) as handle:
        fig.savefig(handle, format="png", dpi=dpi)
    return out
