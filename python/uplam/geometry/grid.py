"""BEV grid indexing and dense windows.

Cells are squares of ``resolution`` meters in the world x-y plane; the cell of a coordinate is
``floor(coordinate / resolution)`` on each axis. A dense window stores a rectangle of cells as
an array of shape ``(ny, nx)``: row ``iy - iy0`` (y grows with the row index), column
``ix - ix0``. Image exports flip rows so that +y points up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uplam import _core


def transform_points_se2(points: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Apply an SE(2) pose (x, y, yaw; meters, radians) to (N, 2) points -> (N, 2) float64."""
    arr = np.ascontiguousarray(points, dtype=np.float64)
    values = np.asarray(pose, dtype=np.float64)
    if values.shape != (3,):
        raise ValueError(f"pose: expected (x, y, yaw), got {pose!r}")
    x, y, yaw = (float(v) for v in values)
    return _core.transform_points_se2(arr, (x, y, yaw))


def cell_indices(points: np.ndarray, resolution: float) -> np.ndarray:
    """floor(points / resolution) for (N, 2) coordinates in meters -> (N, 2) int64 cells.

    Raises ValueError for a non-positive resolution or a non-finite coordinate.
    """
    arr = np.ascontiguousarray(points, dtype=np.float64)
    return _core.cell_indices(arr, float(resolution))


@dataclass(frozen=True)
class GridWindow:
    """A rectangle of cells: ``ix0 <= ix < ix0 + nx``, ``iy0 <= iy < iy0 + ny``."""

    ix0: int
    iy0: int
    nx: int
    ny: int
    resolution: float

    def __post_init__(self) -> None:
        for name in ("ix0", "iy0", "nx", "ny"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name}: expected an integer cell count/index, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.nx < 0 or self.ny < 0:
            raise ValueError(f"window size must be >= 0, got nx={self.nx}, ny={self.ny}")
        # cell indices are int64 (the grid's and the map file's), the window's end included
        low, high = -(2**63), 2**63 - 1
        if not (low <= self.ix0 and self.ix0 + self.nx <= high):
            raise ValueError(f"ix0, nx: cells {self.ix0} .. {self.ix0 + self.nx} exceed int64")
        if not (low <= self.iy0 and self.iy0 + self.ny <= high):
            raise ValueError(f"iy0, ny: cells {self.iy0} .. {self.iy0 + self.ny} exceed int64")
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution: must be > 0 meters, got {self.resolution}")

    @classmethod
    def covering(
        cls, xy_min: tuple[float, float], xy_max: tuple[float, float], resolution: float
    ) -> GridWindow:
        """The smallest window whose cells contain both corners (meters)."""
        lo = cell_indices(np.array([xy_min], dtype=np.float64), resolution)[0]
        hi = cell_indices(np.array([xy_max], dtype=np.float64), resolution)[0]
        return cls(
            int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1), resolution
        )

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx): the shape of a dense layer of this window."""
        return (self.ny, self.nx)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in meters, e.g. for matplotlib's ``extent``."""
        r = self.resolution
        return (self.ix0 * r, (self.ix0 + self.nx) * r, self.iy0 * r, (self.iy0 + self.ny) * r)

    def rows_cols(self, points_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, inside) of (N, 2) world points in this window's dense layout."""
        cells = cell_indices(points_xy, self.resolution)
        rows = cells[:, 1] - self.iy0
        cols = cells[:, 0] - self.ix0
        inside = (rows >= 0) & (rows < self.ny) & (cols >= 0) & (cols < self.nx)
        return rows, cols, inside

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (nx,) and y (ny,) coordinates of the cell centers, meters."""
        r = self.resolution
        return (
            (np.arange(self.nx) + self.ix0 + 0.5) * r,
            (np.arange(self.ny) + self.iy0 + 0.5) * r,
        )
