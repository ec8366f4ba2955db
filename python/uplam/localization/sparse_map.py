"""A global map kept as its observed cells, cropped into dense windows around the particles.

:class:`GlobalMap` is a dense raster over the map's bounding box (5 bytes per box cell), and
the box of a long drive is far larger than what it observed: a 3 km diagonal drive has a box of
0.9 G cells (4.5 GB) for a few percent of observed cells, and a box of 2^32 cells or more is
refused. :class:`SparseGlobalMap` keeps only the cells with a class (13 bytes each) and hands
the particle filter a dense :class:`GlobalMap` window that holds every cell the local map can
land on from any particle (:meth:`SparseGlobalMap.window_covering`), grown by ``margin_m`` so
that the next frames reuse it. A few recent windows are cached and shared by every filter that
localizes in the map (e.g. the seeds of a :class:`~uplam.localization.Localizer`).

Scores equal those in ``GlobalMap`` over the map's whole extent (the observed bounding box,
what :meth:`GlobalMap.from_panoptic_map` uses by default), bit for bit: the scorer places a cell
independently of the window's origin, and a window that holds every placed cell of the extent
compares the same cells (cells beyond the extent are outside both).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import TYPE_CHECKING

import numpy as np

from uplam._validation import as_array, as_integer
from uplam.classes import VOID_ID
from uplam.geometry.grid import GridWindow
from uplam.localization.maps import GlobalMap, _check_labels

if TYPE_CHECKING:
    from uplam.mapping import PanopticMap

# The scorer's limits on one dense window (uplam-core `GlobalRaster::new`).
_MAX_WINDOW_SIDE = 1 << 29
_MAX_WINDOW_CELLS = (1 << 32) - 1
# Cells are keyed by (rank of their row) << 32 | (ix - ix_min).
_COLUMN_BITS = 32


class SparseGlobalMap:
    """The cells of a global map that carry a class, sorted by (iy, ix).

    extent: the map's window (cells outside it carry no information; for a mapping map its
    observed bounding box); ix, iy: (M,) int64 cell indices inside ``extent``; classes: (M,)
    uint8 class ids ``< num_classes`` (``VOID_ID`` cells are dropped); instances: (M,) int32
    landmark ids (0 = none); margin_m: meters added on each side of a requested window, so
    that the following frames fall inside it; cached_windows: how many windows are kept.
    """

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
        if not isinstance(extent, GridWindow):
            raise ValueError(f"extent: expected a GridWindow, got {type(extent).__name__}")
        k = as_integer(num_classes, "num_classes")
        if not 1 <= k < VOID_ID:
            raise ValueError(f"num_classes: expected 1..{VOID_ID - 1}, got {num_classes}")
        ix = as_array(ix, "ix", (None,), np.int64, shape_text="(M,)")
        m = ix.shape[0]
        text = f"({m},)"
        iy = as_array(iy, "iy", (m,), np.int64, shape_text=text)
        classes = as_array(classes, "classes", (m,), np.uint8, shape_text=text)
        instances = as_array(instances, "instances", (m,), np.int32, shape_text=text)
        _check_labels(classes, k, "classes")
        if np.any(instances < 0):
            raise ValueError("instances: ids must be >= 0 (0 = none)")
        margin = float(margin_m)
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin_m: must be finite and >= 0 meters, got {margin_m!r}")
        self._cache_size = as_integer(cached_windows, "cached_windows", minimum=1)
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
        self.extent = extent
        self.num_classes = k
        self.margin_m = margin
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
        counts = np.bincount(classes, minlength=256)
        self._present = np.flatnonzero(counts[:VOID_ID]).astype(np.uint8)
        self._cache: OrderedDict[tuple[int, int, int, int], GlobalMap] = OrderedDict()
        self._lock = threading.Lock()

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
    @property
    def resolution(self) -> float:
        return self.extent.resolution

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
        as :meth:`GlobalMap.informative_cells`."""
        r = self.resolution
        ix = (self._keys & ((1 << _COLUMN_BITS) - 1)) + self._ix_min
        iy = self._rows[self._keys >> _COLUMN_BITS]
        return np.column_stack([(ix + 0.5) * r, (iy + 0.5) * r])

    def window_covering(self, x_min: float, y_min: float, x_max: float, y_max: float) -> GlobalMap:
        """A dense window holding every cell of the extent that a point in ``[x_min, x_max] x
        [y_min, y_max]`` (world meters) can fall in, from the cache when one holds it; a new
        window is grown by ``margin_m`` and clipped to the extent.

        Raises ValueError when the window would exceed the scorer's limits (2^29 cells a side,
        2^32 - 1 in all): the particles are spread over too large an area.
        """
        bounds = np.array([x_min, y_min, x_max, y_max], dtype=np.float64)
        if not np.all(np.isfinite(bounds)) or x_min > x_max or y_min > y_max:
            raise ValueError(
                f"bounds: expected finite x_min <= x_max, y_min <= y_max, got {bounds}"
            )
        r = self.resolution
        e = self.extent
        # one cell of slack on each side: a placed center can round into the next cell
        lo_x, hi_x = self._clip_x(np.floor(x_min / r) - 1), self._clip_x(np.floor(x_max / r) + 1)
        lo_y, hi_y = self._clip_y(np.floor(y_min / r) - 1), self._clip_y(np.floor(y_max / r) + 1)
        with self._lock:
            for key, window in self._cache.items():
                x0, y0, x1, y1 = key
                if x0 <= lo_x and hi_x <= x1 and y0 <= lo_y and hi_y <= y1:
                    self._cache.move_to_end(key)
                    return window
            grow = int(np.ceil(self.margin_m / r))
            key = (
                max(lo_x - grow, e.ix0),
                max(lo_y - grow, e.iy0),
                min(hi_x + grow, e.ix0 + e.nx - 1),
                min(hi_y + grow, e.iy0 + e.ny - 1),
            )
            window = self._crop(*key)
            self._cache[key] = window
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
            return window

    def cached_windows(self) -> list[GridWindow]:
        """The windows in the cache, the most recently used last."""
        with self._lock:
            return [w.window for w in self._cache.values()]

    # helpers ------------------------------------------------------------------------------
    def _clip_x(self, value: float) -> int:
        e = self.extent
        return int(min(max(value, e.ix0), e.ix0 + max(e.nx, 1) - 1))

    def _clip_y(self, value: float) -> int:
        e = self.extent
        return int(min(max(value, e.iy0), e.iy0 + max(e.ny, 1) - 1))

    def _crop(self, x0: int, y0: int, x1: int, y1: int) -> GlobalMap:
        """The dense window of cells ``[x0, x1] x [y0, y1]`` (inclusive)."""
        nx, ny = x1 - x0 + 1, y1 - y0 + 1
        if nx > _MAX_WINDOW_SIDE or ny > _MAX_WINDOW_SIDE or nx * ny > _MAX_WINDOW_CELLS:
            raise ValueError(
                f"the particles are spread over {nx * self.resolution:.0f} x "
                f"{ny * self.resolution:.0f} m ({ny} x {nx} cells); one dense window holds at "
                "most 2^32 - 1 cells: start from a pose, or localize in a smaller region"
            )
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
