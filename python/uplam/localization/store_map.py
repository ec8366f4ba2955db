"""A global map read from a tile store window by window: localization in a fleet map that no
machine holds in memory.

:class:`TileStoreGlobalMap` reads only the stored tiles of each window the particle filter
asks for (:class:`~uplam.localization.windowed_map.WindowedGlobalMap`), so memory stays at a
few windows (and the store's cache of tile class layers, ``TileStore(cached_tiles=...)``)
whatever the map's size; the scores equal those of the whole map. The store's
cells are checked as :class:`~uplam.distributed.TileStore` checks them (checksums, cell
counts); a damaged tile raises :class:`~uplam.distributed.TileStoreError` when a window first
touches it. Needs the ``dask`` extra (zarr).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from uplam.geometry.grid import GridWindow
from uplam.localization.maps import GlobalMap
from uplam.localization.windowed_map import WindowedGlobalMap

if TYPE_CHECKING:
    from uplam.distributed.store import TileStore


class TileStoreGlobalMap(WindowedGlobalMap):
    """The ``method`` layer of a tile store (an open :class:`~uplam.distributed.TileStore` or
    its path) as a global map; the extent is the store's observed bounding box.

    A store does not record which classes occur, so :meth:`classes_present` reports all K.
    Random poses on the map's cells (``localization.init_mode = "uniform"``, random-particle
    injection) need every cell in memory: load the store into a
    :class:`~uplam.localization.SparseGlobalMap` for those.
    """

    can_sample_cells = False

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

    def __repr__(self) -> str:
        return (
            f"TileStoreGlobalMap({self.store.path}, {self.method!r}, {self.store.num_cells} cells)"
        )

    def classes_present(self) -> np.ndarray:
        """All K class ids (the store keeps no per-class census)."""
        return np.arange(self.num_classes, dtype=np.uint8)

    def informative_cells(self) -> np.ndarray:
        raise ValueError(
            f"{self.store.path}: random poses on the map (init_mode 'uniform', injection) need "
            "all of its cells in memory; use SparseGlobalMap.from_panoptic_map("
            "TileStore(path).load()) for them, or start from a pose"
        )

    def _crop(self, x0: int, y0: int, x1: int, y1: int) -> GlobalMap:
        window = GridWindow(x0, y0, x1 - x0 + 1, y1 - y0 + 1, self.resolution)
        classes, instances = self.store.class_layers(self.method, window)
        return GlobalMap(window, classes, instances, self.num_classes)
