"""Figures of localization runs (matplotlib, Agg backend: no display needed): the errors over
the frames, and the trajectories on the map."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from uplam.classes import VOID_ID, ClassTaxonomy
from uplam.geometry.grid import GridWindow
from uplam.io.atomic import atomic_write
from uplam.localization.localizer import LocalizationRun
from uplam.localization.maps import GlobalMap
from uplam.localization.windowed_map import WindowedGlobalMap

_PANELS = (
    ("lateral", "lateral [m]"),
    ("longitudinal", "longitudinal [m]"),
    ("translational", "translational [m]"),
    ("yaw", "yaw [deg]"),
)


def plot_errors(runs: Sequence[LocalizationRun], path: str | Path, title: str = "") -> None:
    """Per-frame errors of every run (one line per seed), four panels, written as PNG."""
    from uplam.visualization._figures import new_figure

    usable = [r for r in runs if r.errors is not None]
    if not usable:
        raise ValueError("runs: none has errors (the dataset has no reference poses)")
    fig = new_figure(figsize=(9, 9))
    axes = fig.subplots(4, 1, sharex=True)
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


def map_overview(
    global_map: GlobalMap | WindowedGlobalMap,
    region: GridWindow,
    near_xy: np.ndarray,
    *,
    max_side: int = 1600,
    near_m: float = 60.0,
    chunk_cells: int = 2048,
    taxonomy: ClassTaxonomy | None = None,
) -> tuple[np.ndarray, int]:
    """The classes of ``region`` at most ``max_side`` pixels a side: one pixel per ``s x s``
    cells, the class of highest priority among them: a thing class of ``taxonomy`` before any
    stuff class, and within each the highest class id (so small landmarks stay visible in any
    taxonomy, and thin stuff such as markings where its id is above the surface's; without
    ``taxonomy`` every class counts as stuff: the highest id wins; ``VOID_ID`` only where all
    are void). Only the parts within ``near_m`` of the
    points ``near_xy (N, 2)`` (world meters) are read, in chunks of ``chunk_cells`` cells a
    side, so a long drive through a large map (a tile store) reads its corridor, not the box.

    Returns the (rows, cols) uint8 image, row 0 at ``region.iy0`` (y up with the row
    index), and ``s``.
    """
    res = global_map.resolution
    stride = max(1, int(np.ceil(max(region.nx, region.ny) / max_side)))
    nx, ny = -(-region.nx // stride) * stride, -(-region.ny // stride) * stride
    span = max(stride, (chunk_cells // stride) * stride)
    image = np.full((ny // stride, nx // stride), VOID_ID, np.uint8)
    # rank per class id: 0 void, 1 + id for stuff, 257 + id for things; back by `classes_of`
    rank_of = np.arange(1, 257, dtype=np.int16)
    rank_of[VOID_ID] = 0
    if taxonomy is not None:
        things = np.asarray(taxonomy.thing_ids, dtype=np.int64)
        rank_of[things] += 256
    class_of = np.full(513, VOID_ID, np.uint8)
    class_of[rank_of[rank_of > 0]] = np.flatnonzero(rank_of > 0).astype(np.uint8)
    pts = np.asarray(near_xy, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    reach = int(np.ceil(near_m / res))
    grid = np.array([-(-nx // span), -(-ny // span)])  # chunks along x, y
    chunks: list[tuple[int, int]] = []
    if pts.size:
        cells = np.floor(pts / res).astype(np.int64) - np.array([region.ix0, region.iy0])
        lo = np.clip((cells - reach) // span, 0, grid - 1)
        hi = np.clip((cells + reach) // span, 0, grid - 1)
        inside = np.all(hi >= lo, axis=1) & np.all(cells + reach >= 0, axis=1)
        inside &= np.all(cells - reach < np.array([nx, ny]), axis=1)
        picked = np.zeros((int(grid[1]), int(grid[0])), bool)
        for (x0, y0), (x1, y1) in zip(lo[inside], hi[inside], strict=True):
            picked[y0 : y1 + 1, x0 : x1 + 1] = True
        chunks = [(int(cx), int(cy)) for cy, cx in zip(*np.nonzero(picked), strict=True)]
    for cx, cy in chunks:
        x0, y0 = cx * span, cy * span
        w = GridWindow(
            region.ix0 + x0, region.iy0 + y0, min(span, nx - x0), min(span, ny - y0), res
        )
        classes = global_map.classes_in(w)
        rank = rank_of[classes]
        h, wd = rank.shape
        pooled = rank.reshape(h // stride, stride, wd // stride, stride).max(axis=(1, 3))
        image[y0 // stride : (y0 + h) // stride, x0 // stride : (x0 + wd) // stride] = class_of[
            pooled
        ]
    return image, stride


def plot_trajectories_on_map(
    runs: Sequence[LocalizationRun],
    global_map: GlobalMap | WindowedGlobalMap,
    taxonomy: ClassTaxonomy,
    path: str | Path,
    *,
    title: str = "",
    margin_m: float = 20.0,
    max_side: int = 1000,
) -> None:
    """The map around the runs with the reference trajectory (when known) and each seed's
    estimate, as PNG (1100 pixels wide: the map raster of at most ``max_side`` pixels a side
    is drawn at about one raster pixel per image pixel). Cells without a class are white; the
    legend names the classes."""
    from matplotlib.patches import Patch

    from uplam.visualization._figures import new_figure
    from uplam.visualization.maps import colorize_classes

    if not runs:
        raise ValueError("runs: nothing to draw")
    paths = [r.estimates[:, :2] for r in runs]
    reference = runs[0].ground_truth
    if reference is not None:
        paths.insert(0, reference[:, :2])
    xy = np.concatenate(paths)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    res = global_map.resolution
    lo = np.floor((xy.min(axis=0) - margin_m) / res).astype(np.int64)
    hi = np.floor((xy.max(axis=0) + margin_m) / res).astype(np.int64)
    # no further than the map reaches: an estimate lost far away is drawn beside the image
    e = global_map.window if isinstance(global_map, GlobalMap) else global_map.extent
    grow = int(np.ceil(margin_m / res))
    lo = np.clip(lo, [e.ix0 - grow, e.iy0 - grow], [e.ix0 + e.nx + grow, e.iy0 + e.ny + grow])
    hi = np.clip(hi, lo, [e.ix0 + e.nx + grow, e.iy0 + e.ny + grow])
    region = GridWindow(int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1), res)
    image, stride = map_overview(global_map, region, xy, max_side=max_side, taxonomy=taxonomy)
    x0, y0 = region.ix0 * res, region.iy0 * res
    extent = (x0, x0 + image.shape[1] * stride * res, y0, y0 + image.shape[0] * stride * res)
    aspect = image.shape[0] / max(image.shape[1], 1)
    fig = new_figure(figsize=(10.0, min(14.0, max(3.5, 9.0 * aspect)) + 0.8))
    ax = fig.subplots()
    ax.imshow(
        colorize_classes(image, taxonomy, image != VOID_ID),
        origin="lower",
        extent=extent,
        interpolation="nearest",
    )
    handles = []
    if reference is not None:
        (line,) = ax.plot(
            reference[:, 0], reference[:, 1], color="black", lw=2.4, alpha=0.55, zorder=2
        )
        line.set_label("reference")
        handles.append(line)
    for run in runs:
        est = run.estimates
        (line,) = ax.plot(
            est[:, 0], est[:, 1], lw=1.0, zorder=3, label=f"estimate, seed {run.seed}"
        )
        handles.append(line)
    start = reference[0] if reference is not None else runs[0].estimates[0]
    (dot,) = ax.plot(start[0], start[1], "o", color="tab:green", ms=6, zorder=4)
    dot.set_label("start (reference)" if reference is not None else "start (seed estimate)")
    handles.append(dot)
    shown = set(np.unique(image[image != VOID_ID]).tolist())
    patches = [
        Patch(facecolor=(c.color[0] / 255, c.color[1] / 255, c.color[2] / 255), label=c.name)
        for c in taxonomy.classes
        if c.id in shown
    ]
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if len(runs) <= 10:
        ax.legend(handles=handles + patches, loc="upper right", fontsize=8)
    cell = f"{res * stride:g} m" if stride > 1 else f"{res:g} m"
    ax.set_title((title + "\n" if title else "") + f"map pixels of {cell}", fontsize=10)
    fig.tight_layout()
    with atomic_write(Path(path)) as handle:
        fig.savefig(handle, format="png", dpi=110)
