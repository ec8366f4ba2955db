"""Fleet-scale map building on Dask (dask.distributed), and the on-disk tile store.

- :func:`build_map`: many drives -> one map; frames partitioned per drive and in chunks,
  partial maps built by workers with the Rust grid, merged tile block by tile block, landmark
  tables re-associated (same class, 0.5 m) with consistent ids; in this process when no
  scheduler is given. Drives whose map times overlap (no common clock) give a
  :class:`ClockOverlapWarning`.
- :class:`DriveSpec`: a drive as a worker opens it (path, dataloader, options, perception).
- :class:`TileStore`: a map on disk as a Zarr group, one chunk per tile, read window by window;
  :func:`write_map` writes an in-memory map as one.

Importing this package imports neither dask nor zarr; they are needed (``uplam[dask]``) only
for a scheduler and for the store.
"""

from uplam.distributed.build import BuildResult, ClockOverlapWarning, build_map
from uplam.distributed.drives import DriveSpec, Partition, plan_partitions
from uplam.distributed.landmarks import (
    LandmarkRemap,
    PartitionLandmarks,
    TrackState,
    merge_landmark_tables,
)
from uplam.distributed.partial import CellBlock, GridSpec, PartialMap
from uplam.distributed.store import (
    STORE_FORMAT,
    STORE_FORMAT_VERSION,
    TileStore,
    TileStoreError,
    write_map,
)

__all__ = [
    "STORE_FORMAT",
    "STORE_FORMAT_VERSION",
    "BuildResult",
    "CellBlock",
    "ClockOverlapWarning",
    "DriveSpec",
    "GridSpec",
    "LandmarkRemap",
    "PartialMap",
    "Partition",
    "PartitionLandmarks",
    "TileStore",
    "TileStoreError",
    "TrackState",
    "build_map",
    "merge_landmark_tables",
    "plan_partitions",
    "write_map",
]
