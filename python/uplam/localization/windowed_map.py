"""Global maps that the particle filter scores through dense windows around its particles.

A :class:`WindowedGlobalMap` holds (or can read) a map whose bounding box is too large for one
dense :class:`~uplam.localization.GlobalMap`. Before each update the filter asks it for a
window that holds every cell the local map can land on from any particle
(:meth:`WindowedGlobalMap.window_covering`); a new window is grown by ``margin_m`` on each side
and clipped to the map's extent, so that the following frames reuse it, and the last
``cached_windows`` windows are kept and shared by every filter that localizes in the map (e.g.
the seeds of a :class:`~uplam.localization.Localizer`).

The scores equal those in a dense ``GlobalMap`` over the whole extent, bit for bit: the scorer
places a cell independently of the window's origin, and a window that holds every placed cell
of the extent compares the same cells (cells beyond the extent are outside both).

Subclasses: :class:`~uplam.localization.SparseGlobalMap` (the cells in memory) and
:class:`~uplam.localization.TileStoreGlobalMap` (read from a tile store, window by window).
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections import OrderedDict

import numpy as np

from uplam._validation import as_integer
from uplam.classes import VOID_ID
from uplam.geometry.grid import GridWindow
from uplam.localization.maps import GlobalMap, check_window_resolution

# The scorer's limits on one dense window (uplam-core `GlobalRaster::new`: sides of at most
# 2^29 cells, fewer than 2^32 - 1 cells in all).
MAX_WINDOW_SIDE = 1 << 29
MAX_WINDOW_CELLS = (1 << 32) - 2
# A margin this many cells wide or more is refused (it would overflow the cell arithmetic).
_MAX_MARGIN_CELLS = float(1 << 40)


def checked_ranks(ranks: object, count: int) -> np.ndarray:
    """``ranks`` as a 1-D int64 array of ranks ``0 <= rank < count`` (a scalar gives one, an
    empty array of any dtype none); ValueError for other shapes, non-integers (floats, bools,
    text) or ranks out of range."""
    arr = np.asarray(ranks)
    if arr.ndim > 1:
        raise ValueError(f"ranks: expected a 1-D array of integers, got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(0, np.int64)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"ranks: expected integers, got {arr.dtype} values")
    low, high = int(arr.min()), int(arr.max())
    if low < 0 or high >= count:
        raise ValueError(f"ranks: expected 0 <= rank < {count}, got {low}..{high}")
    return arr.astype(np.int64).reshape(-1)


class WindowedGlobalMap(ABC):
    """A global map scored through cached dense windows (see the module docstring).

    extent: the map's window (cells outside it carry no information; for a mapping map its
    observed bounding box); num_classes: K; margin_m: meters added on each side of a requested
    window; cached_windows: how many windows are kept.
    """

    #: Whether the map can place random poses on its informative cells (uniform start,
    #: random-particle injection): through :meth:`informative_cells`, or by rank.
    can_sample_cells = True
    #: Whether :meth:`informative_centers` finds cells by rank without listing them all: the
    #: particle filter then asks the map at each draw (:meth:`num_informative_cells`,
    #: :meth:`informative_centers`) instead of keeping :meth:`informative_cells`.
    centers_by_rank = False

    def __init__(
        self,
        extent: GridWindow,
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
        try:
            margin = float("nan") if isinstance(margin_m, bool) else float(margin_m)
        except (TypeError, ValueError):
            margin = float("nan")
        if not (np.isfinite(margin) and 0 <= margin < _MAX_MARGIN_CELLS * extent.resolution):
            raise ValueError(
                f"margin_m: expected meters >= 0 and below 2^40 cells, got {margin_m!r}"
            )
        self.extent = extent
        self.num_classes = k
        self.margin_m = margin
        self._cache_size = as_integer(cached_windows, "cached_windows", minimum=1)
        self._cache: OrderedDict[tuple[int, int, int, int], GlobalMap] = OrderedDict()
        self._lock = threading.Lock()

    @property
    def resolution(self) -> float:
        return self.extent.resolution

    @abstractmethod
    def classes_present(self) -> np.ndarray:
        """Sorted class ids that occur in the map."""

    @abstractmethod
    def informative_cells(self) -> np.ndarray:
        """(N, 2) float64 world centers of the cells with a class (meters), sorted by (iy, ix)
        as :meth:`GlobalMap.informative_cells`."""

    def num_informative_cells(self) -> int:
        """N, the cells with a class (here: the rows of :meth:`informative_cells`)."""
        return int(self.informative_cells().shape[0])

    def informative_centers(self, ranks: np.ndarray) -> np.ndarray:
        """(n, 2) float64 world centers of the informative cells of ranks ``ranks`` (n
        integers ``0 <= rank < N``, a 1-D array or a scalar) in the (iy, ix) order of
        :meth:`informative_cells` (here: its rows)."""
        cells = self.informative_cells()
        return cells[checked_ranks(ranks, cells.shape[0])]

    @abstractmethod
    def _crop(self, x0: int, y0: int, x1: int, y1: int) -> GlobalMap:
        """The dense window of cells ``[x0, x1] x [y0, y1]`` (inclusive, inside the extent)."""

    def window_covering(self, x_min: float, y_min: float, x_max: float, y_max: float) -> GlobalMap:
        """A dense window holding every cell of the extent that a point in ``[x_min, x_max] x
        [y_min, y_max]`` (world meters) can fall in, from the cache when one holds it; a new
        window is grown by ``margin_m`` and clipped to the extent.

        Raises ValueError when the window would exceed the scorer's limits (2^29 cells a side,
        fewer than 2^32 - 1 in all): the particles are spread over too large an area.
        """
        try:
            bounds = np.array([x_min, y_min, x_max, y_max], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"bounds: expected four numbers (meters), got {(x_min, y_min, x_max, y_max)!r}"
            ) from None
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
                min(hi_x + grow, e.ix0 + max(e.nx, 1) - 1),
                min(hi_y + grow, e.iy0 + max(e.ny, 1) - 1),
            )
            nx, ny = key[2] - key[0] + 1, key[3] - key[1] + 1
            if nx > MAX_WINDOW_SIDE or ny > MAX_WINDOW_SIDE or nx * ny > MAX_WINDOW_CELLS:
                raise ValueError(
                    f"the particles are spread over {nx * r:.0f} x {ny * r:.0f} m ({ny} x {nx} "
                    "cells); one dense window holds fewer than 2^32 - 1 cells: start from a "
                    "pose, or localize in a smaller region"
                )
            window = self._crop(*key)
            self._cache[key] = window
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
            return window

    def classes_in(self, window: GridWindow) -> np.ndarray:
        """(ny, nx) uint8 classes over ``window`` (the map's resolution; ``VOID_ID`` beyond
        the extent), read without the cache: for figures of any part of the map."""
        check_window_resolution(window, self.resolution)
        e = self.extent
        x0, y0 = max(window.ix0, e.ix0), max(window.iy0, e.iy0)
        x1 = min(window.ix0 + window.nx, e.ix0 + e.nx) - 1
        y1 = min(window.iy0 + window.ny, e.iy0 + e.ny) - 1
        out = np.full(window.shape, VOID_ID, np.uint8)
        if x0 <= x1 and y0 <= y1:
            part = self._crop(x0, y0, x1, y1)
            out[y0 - window.iy0 : y1 + 1 - window.iy0, x0 - window.ix0 : x1 + 1 - window.ix0] = (
                part.classes
            )
        return out

    def cached_windows(self) -> list[GridWindow]:
        """The windows in the cache, the most recently used last."""
        with self._lock:
            return [w.window for w in self._cache.values()]

    def _clip_x(self, value: float) -> int:
        e = self.extent
        return int(min(max(value, e.ix0), e.ix0 + max(e.nx, 1) - 1))

    def _clip_y(self, value: float) -> int:
        e = self.extent
        return int(min(max(value, e.iy0), e.iy0 + max(e.ny, 1) - 1))
