"""Map figures: class rasters in the taxonomy's colors, the paper's Fig. 5 and Fig. 1.

Rasters follow the ``GridWindow`` layout (row = iy - iy0, column = ix - ix0) and are drawn
with the world x axis to the right and y up, in meters.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uplam.classes import VOID_ID, ClassTaxonomy
from uplam.data.ground_truth import GroundTruthMap
from uplam.evaluation.windows import align_to_window
from uplam.geometry.grid import GridWindow
from uplam.visualization._figures import new_figure, save_png

UNOBSERVED_RGB = (255, 255, 255)
"""Cells without information (never observed, or outside the ground truth)."""
BACKGROUND_RGB = (215, 215, 215)
"""Observed cells of none of the K classes (``VOID_ID``: sidewalk, buildings, ...)."""
CORRECT_RGB = (200, 225, 200)
WRONG_RGB = (200, 30, 30)


def colorize_classes(
    classes: np.ndarray, taxonomy: ClassTaxonomy, observed: np.ndarray | None = None
) -> np.ndarray:
    """(ny, nx, 3) uint8 RGB of a (ny, nx) uint8 class raster: class colors of ``taxonomy``,
    ``VOID_ID`` as background gray, cells with ``observed = False`` white."""
    cls = np.asarray(classes)
    palette = np.zeros((256, 3), np.uint8)
    palette[:] = BACKGROUND_RGB
    for c in taxonomy.classes:
        palette[c.id] = c.color
    rgb = palette[cls]
    if observed is not None:
        rgb[~np.asarray(observed, dtype=bool)] = UNOBSERVED_RGB
    return rgb


def _extent(window: GridWindow) -> tuple[float, float, float, float]:
    r = window.resolution
    return (
        window.ix0 * r,
        (window.ix0 + window.nx) * r,
        window.iy0 * r,
        (window.iy0 + window.ny) * r,
    )


@dataclass(frozen=True, eq=False)
class MapPanels:
    """A predicted map and the ground truth over one window.

    classes: (ny, nx) uint8 predicted classes (``VOID_ID`` = background or unobserved);
    uncertainty: (ny, nx) float32 u~ in [0, 1]; counts: (ny, nx) observations per cell;
    gt_classes, gt_known: the ground truth cropped to ``window``.
    """

    window: GridWindow
    classes: np.ndarray
    uncertainty: np.ndarray
    counts: np.ndarray
    gt_classes: np.ndarray
    gt_known: np.ndarray

    @classmethod
    def from_layers(
        cls,
        window: GridWindow,
        classes: np.ndarray,
        uncertainty: np.ndarray,
        counts: np.ndarray,
        ground_truth: GroundTruthMap,
    ) -> MapPanels:
        gw = ground_truth.window
        return cls(
            window,
            np.asarray(classes),
            np.asarray(uncertainty),
            np.asarray(counts),
            align_to_window(ground_truth.classes, gw, window, VOID_ID),
            align_to_window(ground_truth.known, gw, window, False),
        )

    @property
    def observed(self) -> np.ndarray:
        return self.counts > 0

    @property
    def evaluated(self) -> np.ndarray:
        """Cells the mapping metrics count: observed and known in the ground truth."""
        return self.observed & self.gt_known

    def crop(self, center_xy: Sequence[float], size_m: float) -> MapPanels:
        """A square sub-window of edge ``size_m`` around ``center_xy`` (world meters)."""
        r = self.window.resolution
        n = max(1, round(size_m / r))
        ix0 = int(np.floor(center_xy[0] / r)) - n // 2
        iy0 = int(np.floor(center_xy[1] / r)) - n // 2
        sub = GridWindow(ix0, iy0, n, n, r)

        def cut(a: np.ndarray, fill: float | int) -> np.ndarray:
            return align_to_window(a, self.window, sub, fill)

        return MapPanels(
            sub,
            cut(self.classes, VOID_ID),
            cut(self.uncertainty, 1.0),
            cut(self.counts, 0),
            cut(self.gt_classes, VOID_ID),
            cut(self.gt_known, False),
        )

    def error_rgb(self) -> np.ndarray:
        """(ny, nx, 3) uint8: evaluated cells light green where right, red where wrong."""
        rgb = np.full((*self.classes.shape, 3), UNOBSERVED_RGB, np.uint8)
        ev = self.evaluated
        right = self.classes == self.gt_classes
        rgb[ev & right] = CORRECT_RGB
        rgb[ev & ~right] = WRONG_RGB
        return rgb


def _unit_rgb(rgb: Sequence[int]) -> tuple[float, float, float]:
    """An 8-bit RGB colour as matplotlib's 0..1 floats."""
    r, g, b = rgb
    return (r / 255, g / 255, b / 255)


def plot_map_panels(
    rows: Sequence[tuple[str, MapPanels]],
    taxonomy: ClassTaxonomy,
    path: str | Path,
    *,
    title: str = "",
    dpi: int = 110,
    panel_inches: float = 3.4,
) -> Path:
    """The paper's Fig. 5: per row ground truth, predicted map, uncertainty map, error map.

    rows: (label, panels) per row, e.g. the whole map and a zoomed crop. Written as PNG.
    """
    if not rows:
        raise ValueError("rows: need at least one row of panels")
    from matplotlib.patches import Patch

    heights = [max(0.3, p.window.ny / max(p.window.nx, 1)) for _, p in rows]
    fig = new_figure(figsize=(4 * panel_inches, panel_inches * sum(heights) + 0.9))
    axes = fig.subplots(len(rows), 4, gridspec_kw={"height_ratios": heights}, squeeze=False)
    mappable = None
    for r, (label, p) in enumerate(rows):
        ext = _extent(p.window)
        gt = colorize_classes(p.gt_classes, taxonomy, p.gt_known)
        pred = colorize_classes(p.classes, taxonomy, p.observed)
        u = np.ma.masked_where(~p.observed, p.uncertainty)
        ax = axes[r]
        ax[0].imshow(gt, origin="lower", extent=ext, interpolation="nearest")
        ax[1].imshow(pred, origin="lower", extent=ext, interpolation="nearest")
        mappable = ax[2].imshow(
            u,
            origin="lower",
            extent=ext,
            cmap="magma_r",
            vmin=0.0,
            vmax=1.0,
            interpolation="nearest",
        )
        ax[3].imshow(p.error_rgb(), origin="lower", extent=ext, interpolation="nearest")
        ax[0].set_ylabel(f"{label}\ny [m]")
        for a in ax:
            a.set_xlabel("x [m]")
            a.tick_params(labelsize=7)
    for a, name in zip(
        axes[0], ("Ground truth", "Predicted map", "Uncertainty map", "Error map"), strict=True
    ):
        a.set_title(name, fontsize=10)
    handles = [Patch(color=_unit_rgb(c.color), label=c.name) for c in taxonomy.classes]
    handles += [
        Patch(color=_unit_rgb(BACKGROUND_RGB), label="background"),
        Patch(color=_unit_rgb(WRONG_RGB), label="wrong class"),
        Patch(color=_unit_rgb(CORRECT_RGB), label="right class"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    if mappable is not None:
        cax = axes[0, 2].inset_axes((1.03, 0.0, 0.04, 1.0))
        cbar = fig.colorbar(mappable, cax=cax)
        cbar.set_label("u~", fontsize=8)
        cbar.ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.subplots_adjust(left=0.05, right=0.97, bottom=0.12, top=0.9, wspace=0.35, hspace=0.3)
    return save_png(fig, path, dpi)


def plot_trajectory_on_map(
    panels: MapPanels,
    taxonomy: ClassTaxonomy,
    ground_truth_xy: np.ndarray,
    estimated_xy: np.ndarray,
    particles: Sequence[np.ndarray],
    path: str | Path,
    *,
    title: str = "",
    dpi: int = 110,
) -> Path:
    """The paper's Fig. 1: the predicted map with the ground-truth and estimated trajectories
    ((N, 2) world meters each) and particle clouds ((P, 2+) world x, y per snapshot)."""
    w = panels.window
    aspect = w.ny / max(w.nx, 1)
    fig = new_figure(figsize=(8.0, max(3.0, 8.0 * aspect) + 0.6))
    ax = fig.subplots()
    ax.imshow(
        colorize_classes(panels.classes, taxonomy, panels.observed),
        origin="lower",
        extent=_extent(w),
        interpolation="nearest",
    )
    gt = np.asarray(ground_truth_xy)
    est = np.asarray(estimated_xy)
    ax.plot(gt[:, 0], gt[:, 1], color="black", lw=1.2, label="ground truth", zorder=2)
    ax.plot(est[:, 0], est[:, 1], color="tab:red", lw=1.0, ls="--", label="estimate", zorder=2)
    for k, cloud in enumerate(particles):
        c = np.asarray(cloud)
        ax.scatter(
            c[:, 0],
            c[:, 1],
            s=3,
            color="tab:blue",
            alpha=0.5,
            label="particles" if k == 0 else None,
            zorder=3,
        )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return save_png(fig, path, dpi)
