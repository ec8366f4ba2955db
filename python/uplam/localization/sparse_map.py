"""A global map kept as its observed cells, cropped into dense windows around the particles.

:class:`GlobalMap` is a dense raster over the map's bounding box (6 bytes per box cell with
its packed labels), and the box of a long drive is far larger than what it observed: a 3 km
diagonal drive has a box of 0.45 G cells (2.7 GB) for 1 % of observed cells, and a box of
2^32 - 1 cells or more is refused. :class:`SparseGlobalMap` keeps only the cells with
a class (13 bytes each) and hands the particle filter dense windows around the particles
(:class:`~uplam.localization.windowed_map.WindowedGlobalMap`), with the same scores.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from uplam._validation import as_array
from uplam.classes import VOID_ID
from uplam.geometry.grid import GridWindow
from uplam.localization.maps import GlobalMap, _check_labels, _present_classes
from uplam.localization.windowed_map import WindowedGlobalMap, checked_ranks

if TYPE_CHECKING:
    from uplam.mapping import PanopticMap

# Cells are keyed by (rank of their row) << 32 | (ix - ix_min).
_COLUMN_BITS = 32


class SparseGlobalMap(WindowedGlobalMap):
    """The cells of a global map that carry a class, sorted by (iy, ix), in memory.

    extent: the map's window (cells outside it carry no information; for a mapping map its
    observed bounding box); ix, iy: (M,) int64 cell indices inside ``extent``; classes: (M,)
    uint8 class ids ``< num_classes`` (``VOID_ID`` cells are dropped); instances: (M,) int32
    landmark ids (0 = none); margin_m: meters added on each side of a requested window, so
    that the following frames fall inside it; cached_windows: how many windows are kept.
    """

    # random poses are drawn by rank from the cells' keys: no filter keeps its own list
    centers_by_rank = True

    def __init__(
        self,
        extent: GridWindow,
        ix: np.ndarray,
        iy: np.ndarray,
        classes: np.ndarray,
        instances: np.ndarray,
        num_classes: int,
        *,
        margin_m: float = 50.0,
        cached_windows: int = 4,
    ) -> None:
        super().__init__(extent, num_classes, margin_m=margin_m, cached_windows=cached_windows)
        k = self.num_classes
        ix = as_array(ix, "ix", (None,), np.int64, shape_text="(M,)")
        m = ix.shape[0]
        text = f"({m},)"
        iy = as_array(iy, "iy", (m,), np.int64, shape_text=text)
        classes = as_array(classes, "classes", (m,), np.uint8, shape_text=text)
        instances = as_array(instances, "instances", (m,), np.int32, shape_text=text)
        _check_labels(classes, k, "classes")
        if np.any(instances < 0):
            raise ValueError("instances: ids must be >= 0 (0 = none)")
        keep = classes != VOID_ID
        ix, iy, classes, instances = ix[keep], iy[keep], classes[keep], instances[keep]
        if ix.size:
            outside = (
                (ix < extent.ix0)
                | (ix >= extent.ix0 + extent.nx)
                | (iy < extent.iy0)
                | (iy >= extent.iy0 + extent.ny)
            )
            if np.any(outside):
                raise ValueError(f"ix, iy: {int(outside.sum())} cells lie outside the extent")
        order = np.lexsort((ix, iy))
        if np.any(order[1:] < order[:-1]):
            ix, iy, classes, instances = ix[order], iy[order], classes[order], instances[order]
        same = (ix[1:] == ix[:-1]) & (iy[1:] == iy[:-1])
        if np.any(same):
            j = int(np.flatnonzero(same)[0])
            raise ValueError(f"ix, iy: cell ({ix[j]}, {iy[j]}) is given more than once")
        self._ix_min = int(extent.ix0)
        if extent.nx >= 1 << _COLUMN_BITS:
            raise ValueError(
                f"extent: {extent.nx} cells wide; a sparse global map spans fewer than 2^32 "
                "cells in x"
            )
        starts = np.flatnonzero(np.diff(iy)) + 1 if iy.size else np.zeros(0, np.int64)
        row_starts = np.concatenate([[0], starts]).astype(np.int64) if iy.size else starts
        self._rows = iy[row_starts] if iy.size else np.zeros(0, np.int64)
        ranks = np.repeat(
            np.arange(self._rows.size, dtype=np.int64), np.diff(np.append(row_starts, iy.size))
        )
        self._keys = (ranks << _COLUMN_BITS) | (ix - self._ix_min)
        self._classes = classes
        self._instances = instances
        self._present = _present_classes(classes)

    # construction -------------------------------------------------------------------------
    @classmethod
    def from_panoptic_map(
        cls,
        pm: PanopticMap,
        method: str = "evidential",
        *,
        margin_m: float = 50.0,
        cached_windows: int = 4,
    ) -> SparseGlobalMap:
        """The classes and instances of ``pm``'s observed cells under ``method``; the extent is
        the observed bounding box (as :meth:`GlobalMap.from_panoptic_map`'s default)."""
        cells = pm.cells(method, probabilities=False)
        return cls(
            pm.window(),
            cells.ix,
            cells.iy,
            cells.classes,
            cells.instances,
            pm.taxonomy.num_classes,
            margin_m=margin_m,
            cached_windows=cached_windows,
        )

    @classmethod
    def from_global_map(
        cls, gm: GlobalMap, *, margin_m: float = 50.0, cached_windows: int = 4
    ) -> SparseGlobalMap:
        """The informative cells of a dense map; the extent is its window."""
        rows, cols = np.nonzero(gm.classes != VOID_ID)
        w = gm.window
        return cls(
            w,
            cols.astype(np.int64) + w.ix0,
            rows.astype(np.int64) + w.iy0,
            gm.classes[rows, cols],
            gm.instances[rows, cols],
            gm.num_classes,
            margin_m=margin_m,
            cached_windows=cached_windows,
        )

    # what the filter reads ----------------------------------------------------------------
    def __len__(self) -> int:
        """Cells with a class."""
        return int(self._keys.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes of the stored cells (the cached windows not included)."""
        return int(
            self._keys.nbytes + self._classes.nbytes + self._instances.nbytes + self._rows.nbytes
        )

    def classes_present(self) -> np.ndarray:
        """Sorted class ids that occur in the map."""
        return self._present

    def informative_cells(self) -> np.ndarray:
        """(N, 2) float64 world centers of the cells with a class (meters), sorted by (iy, ix)
        as :meth:`GlobalMap.informative_cells`: 16 bytes per cell. The particle filter does
        not call it (it draws by rank: :meth:`informative_centers`)."""
        return self._centers(self._keys)

    def num_informative_cells(self) -> int:
        """N, the cells with a class."""
        return int(self._keys.shape[0])

    def informative_centers(self, ranks: np.ndarray) -> np.ndarray:
        """(n, 2) float64 world centers of the cells of ranks ``ranks`` (``0 <= rank < N``,
        in the (iy, ix) order of :meth:`informative_cells`), without listing them all."""
        return self._centers(self._keys[checked_ranks(ranks, self._keys.shape[0])])

    def _centers(self, keys: np.ndarray) -> np.ndarray:
        r = self.resolution
        ix = (keys & ((1 << _COLUMN_BITS) - 1)) + self._ix_min
        iy = self._rows[keys >> _COLUMN_BITS]
        return np.column_stack([(ix + 0.5) * r, (iy + 0.5) * r])

    def _crop(self, x0: int, y0: int, x1: int, y1: int) -> GlobalMap:
        """The dense window of cells ``[x0, x1] x [y0, y1]`` (inclusive)."""
        nx, ny = x1 - x0 + 1, y1 - y0 + 1
        first = np.searchsorted(self._rows, y0, side="left")
        last = np.searchsorted(self._rows, y1, side="right")
        ranks = np.arange(first, last, dtype=np.int64)
        base = ranks << _COLUMN_BITS
        lo = np.searchsorted(self._keys, base + (x0 - self._ix_min), side="left")
        hi = np.searchsorted(self._keys, base + (x1 - self._ix_min), side="right")
        counts = hi - lo
        total = int(counts.sum())
        # concatenated ranges lo[i] .. hi[i]
        idx = np.arange(total, dtype=np.int64) + np.repeat(lo - np.cumsum(counts) + counts, counts)
        rows = np.repeat(self._rows[first:last] - y0, counts)
        cols = (self._keys[idx] & ((1 << _COLUMN_BITS) - 1)) + (self._ix_min - x0)
        classes = np.full((ny, nx), VOID_ID, np.uint8)
        instances = np.zeros((ny, nx), np.int32)
        classes[rows, cols] = self._classes[idx]
        instances[rows, cols] = self._instances[idx]
        window = GridWindow(x0, y0, nx, ny, self.resolution)
        return GlobalMap(window, classes, instances, self.num_classes)
