"""A global map read from a tile store window by window: localization in a fleet map that no
machine holds in memory.

:class:`TileStoreGlobalMap` reads only the stored tiles of each window the particle filter
asks for (:class:`~uplam.localization.windowed_map.WindowedGlobalMap`), so memory stays at a
few windows (and the store's cache of tile class layers, ``TileStore(cache_mib=20)``)
whatever the map's size and tile size; the scores equal those of the whole map. The store's
cells are checked as :class:`~uplam.distributed.TileStore` checks them (checksums, cell
counts); a damaged tile raises :class:`~uplam.distributed.TileStoreError` when a window first
touches it. Needs the ``dask`` extra (zarr).

Random poses on the map's cells (``localization.init_mode = "uniform"``, random-particle
injection) come from a census of the store, made once at the first draw: the observed cells
of every row of every stored tile (:meth:`~uplam.distributed.TileStore.observed_per_row`,
each tile's ``counts`` chunk read and checked once), kept as (tile, row, count) segments in
the (iy, ix) order of the map's cells. A drawn rank is found among the segments by bisection
and its cell in the class layer of that one tile; memory follows the tiles (at most
``T`` segments of 16 bytes per tile), not the cells. In a store every observed cell has a
class, so the observed cells are the informative ones.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from uplam.classes import VOID_ID
from uplam.geometry.grid import GridWindow
from uplam.localization.maps import GlobalMap
from uplam.localization.windowed_map import WindowedGlobalMap, checked_ranks

if TYPE_CHECKING:
    from uplam.distributed.store import TileStore


@dataclass(frozen=True, eq=False)
class _Census:
    """The observed cells of a store as segments of tile rows in (iy, ix) order of the cells:
    segment s holds ranks ``ends[s - 1] .. ends[s] - 1`` (from 0 for s = 0), in row ``rows[s]``
    of stored tile ``tiles[s]``; only segments with cells, 16 bytes each."""

    tiles: np.ndarray  # (S,) int32
    rows: np.ndarray  # (S,) int32
    ends: np.ndarray  # (S,) int64

    @property
    def total(self) -> int:
        return int(self.ends[-1]) if self.ends.size else 0


class TileStoreGlobalMap(WindowedGlobalMap):
    """The ``method`` layer of a tile store (an open :class:`~uplam.distributed.TileStore` or
    its path) as a global map; the extent is the store's observed bounding box.

    A store does not record which classes occur, so :meth:`classes_present` reports all K.
    Random poses on the map's cells (``localization.init_mode = "uniform"``, random-particle
    injection) are drawn by rank from a census of the observed cells per tile row, made once
    (reading every tile's ``counts`` chunk) and shared by every filter in the map; each draw
    reads the class layers of the tiles its cells lie in (through the store's tile cache).
    The poses are those a :class:`~uplam.localization.SparseGlobalMap` of the loaded store
    gives with the same random numbers. A uniform start still needs one dense window over the
    box of all particles (grown by the local map's reach and the margin): where it would
    exceed the scorer's limit (2^29 cells a side, fewer than 2^32 - 1 cells; likely when the
    map's cells spread over a box that large), the first update fails (``window_covering``:
    the particles are spread over too large an area).
    """

    centers_by_rank = True

    def __init__(
        self,
        store: TileStore | str | Path,
        method: str = "evidential",
        *,
        margin_m: float = 50.0,
        cached_windows: int = 4,
    ) -> None:
        from uplam.distributed.store import TileStore
        from uplam.mapping.panoptic_map import check_method

        if isinstance(store, TileStore):
            opened = store
        elif isinstance(store, (str, Path)):
            opened = TileStore(store)
        else:
            raise ValueError(
                f"store: expected a TileStore or the path of one, got {type(store).__name__}"
            )
        check_method(method)
        if opened.num_cells == 0:
            raise ValueError(f"{opened.path}: has no observed cells; there is nothing to match")
        super().__init__(
            opened.window(), opened.num_classes, margin_m=margin_m, cached_windows=cached_windows
        )
        self.store = opened
        self.method = method
        self.taxonomy = opened.taxonomy
        self._census: _Census | None = None
        self._census_lock = threading.Lock()

    def __repr__(self) -> str:
        return (
            f"TileStoreGlobalMap({self.store.path}, {self.method!r}, {self.store.num_cells} cells)"
        )

    def classes_present(self) -> np.ndarray:
        """All K class ids (the store keeps no per-class census)."""
        return np.arange(self.num_classes, dtype=np.uint8)

    def informative_cells(self) -> np.ndarray:
        """(N, 2) float64 world centers of the observed cells (meters), sorted by (iy, ix):
        all N of them, 16 bytes per cell, read tile by tile. The particle filter does not
        call it (it draws by rank: :meth:`informative_centers`)."""
        return self.informative_centers(np.arange(self.num_informative_cells(), dtype=np.int64))

    def num_informative_cells(self) -> int:
        """N, the observed cells (from the census; the first call makes it)."""
        return self._cell_census().total

    def informative_centers(self, ranks: np.ndarray) -> np.ndarray:
        """(n, 2) float64 world centers of the observed cells of ranks ``ranks`` (``0 <= rank
        < N``, in (iy, ix) order), as the rows of :meth:`informative_cells`. Reads the class
        layer of each tile the cells lie in (``TileStore.class_layers``, its tile cache).
        Raises :class:`~uplam.distributed.TileStoreError` when a tile row holds fewer observed
        cells than the census counted (the store changed since)."""
        from uplam.distributed.store import TileStoreError

        census = self._cell_census()
        g = checked_ranks(ranks, census.total)
        seg = np.searchsorted(census.ends, g, side="right")
        offsets = g - np.where(seg > 0, census.ends[seg - 1], 0)
        tiles, rows = census.tiles[seg], census.rows[seg]
        t = self.store.tile_size
        coords = self.store.tiles
        ix = np.empty(g.size, np.int64)
        iy = np.empty(g.size, np.int64)
        for tile in np.unique(tiles):
            at = np.flatnonzero(tiles == tile)
            tx, ty = (int(v) * t for v in coords[tile])
            window = GridWindow(tx, ty, t, t, self.resolution)
            classes, _ = self.store.class_layers(self.method, window)
            observed = classes != VOID_ID
            # per row, the observed columns first, in increasing order
            columns = np.argsort(~observed, axis=1, kind="stable")
            r, k = rows[at], offsets[at]
            if np.any(k >= np.count_nonzero(observed, axis=1)[r]):
                raise TileStoreError(
                    f"{self.store.path}: tile ({tx // t}, {ty // t}) has fewer observed cells "
                    "than its census counted; the store changed since it was opened"
                )
            # int64 before the sum: ty + an int32 row stays int32 (and wraps beyond 2^31 cells)
            ix[at] = tx + columns[r, k].astype(np.int64)
            iy[at] = ty + r.astype(np.int64)
        res = self.resolution
        return np.column_stack([(ix + 0.5) * res, (iy + 0.5) * res])

    def _cell_census(self) -> _Census:
        """The census of observed cells per tile row (made once, by one thread)."""
        with self._census_lock:
            if self._census is None:
                self._census = self._make_census()
            return self._census

    def _make_census(self) -> _Census:
        per_row = self.store.observed_per_row()  # (num_tiles, T), tiles sorted by (ty, tx)
        ty = self.store.tiles[:, 1]
        # cells in (iy, ix) order: by tile row ty, then row r, then tile (tx order = index);
        # one band of tiles of equal ty at a time, only the rows that hold cells
        starts = np.flatnonzero(np.r_[True, ty[1:] != ty[:-1]]) if ty.size else ty
        ends = np.r_[starts[1:], ty.size]
        tiles, rows, counts = [], [], []
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            band = per_row[a:b].T  # (T, tiles of the band): row-major = (row, tile) order
            r, k = np.nonzero(band)
            tiles.append((k + a).astype(np.int32))
            rows.append(r.astype(np.int32))
            counts.append(band[r, k])
        if not tiles:
            return _Census(np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.int64))
        return _Census(
            np.concatenate(tiles),
            np.concatenate(rows),
            np.cumsum(np.concatenate(counts), dtype=np.int64),
        )

    def _crop(self, x0: int, y0: int, x1: int, y1: int) -> GlobalMap:
        window = GridWindow(x0, y0, x1 - x0 + 1, y1 - y0 + 1, self.resolution)
        classes, instances = self.store.class_layers(self.method, window)
        return GlobalMap(window, classes, instances, self.num_classes)
