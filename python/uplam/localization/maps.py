"""The two maps the particle filter compares (SPEC 4), as plain arrays.

- :class:`GlobalMap`: a dense raster over a :class:`~uplam.geometry.GridWindow` in the world
  frame: ``classes (ny, nx) uint8`` (``VOID_ID`` = no information) and ``instances (ny, nx)
  int32`` (0 = none). Built from a mapping :class:`~uplam.mapping.PanopticMap`
  (:meth:`GlobalMap.from_panoptic_map`), a :class:`~uplam.data.GroundTruthMap`, or arrays.
- :class:`LocalMap`: the cells of one frame's map in the vehicle frame: centers ``xy (M, 2)
  float64`` (meters, x forward, y left), ``classes (M,) uint8``, ``uncertainty (M,) float32``
  (u~ in [0, 1]) and ``instances (M,) int32``. Built from the single-frame map of
  :func:`uplam.mapping.build_local_map` (:meth:`LocalMap.from_panoptic_map`) or arrays.

Both maps use the same resolution; cell index = ``floor(coordinate / resolution)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from uplam import _core
from uplam._validation import as_array, as_integer, readonly
from uplam.classes import VOID_ID
from uplam.data.ground_truth import GroundTruthMap
from uplam.geometry.grid import GridWindow

if TYPE_CHECKING:
    from uplam.mapping import PanopticMap

# Packed labels keep the class in bits 0-6 (see uplam-core `pack_labels`).
_MAX_PACKED_CLASSES = 127
# uplam-core `MAX_LOCAL_CELLS`: local cells farther along x or y are not placed.
_MAX_LOCAL_CELLS = 2_097_152.0


def _check_labels(classes: np.ndarray, num_classes: int, name: str) -> None:
    bad = (classes >= num_classes) & (classes != VOID_ID)
    if np.any(bad):
        values = sorted({int(v) for v in np.unique(classes[bad])})
        raise ValueError(
            f"{name}: class ids must be < {num_classes} or VOID_ID ({VOID_ID}); found {values[:10]}"
        )


@dataclass(frozen=True, eq=False)
class GlobalMap:
    """A dense world-frame panoptic raster over ``window``.

    classes: (ny, nx) uint8, class ids ``0 .. K-1`` or ``VOID_ID`` (no information);
    instances: (ny, nx) int32 landmark ids, 0 = none (negative ids are an error);
    num_classes: K. Row = iy - iy0, column = ix - ix0 (``GridWindow`` layout).
    """

    window: GridWindow
    classes: np.ndarray
    instances: np.ndarray
    num_classes: int
    _labels: np.ndarray = field(init=False, repr=False)
    _flagged: bool = field(init=False, repr=False)
    _present: np.ndarray | None = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.window, GridWindow):
            raise ValueError(f"window: expected a GridWindow, got {type(self.window).__name__}")
        _check_scorable(self.window)
        ny, nx = self.window.shape
        text = f"({ny}, {nx})"
        k = as_integer(self.num_classes, "num_classes")
        if not 1 <= k < VOID_ID:
            raise ValueError(f"num_classes: expected 1..{VOID_ID - 1}, got {self.num_classes}")
        classes = as_array(self.classes, "classes", (ny, nx), np.uint8, shape_text=text)
        instances = as_array(self.instances, "instances", (ny, nx), np.int32, shape_text=text)
        _check_labels(classes, k, "classes")
        if np.any(instances < 0):
            raise ValueError("instances: ids must be >= 0 (0 = none)")
        if k <= _MAX_PACKED_CLASSES:
            labels, flagged = _core.pack_global_labels(classes, instances, k), True
        else:
            labels, flagged = classes, False
        object.__setattr__(self, "num_classes", k)
        object.__setattr__(self, "classes", readonly(classes))
        object.__setattr__(self, "instances", readonly(instances))
        object.__setattr__(self, "_labels", readonly(labels))
        object.__setattr__(self, "_flagged", flagged)
        # on first use: a histogram of the raster costs more than the rest of the checks, and
        # the windows a windowed map crops for the filter never need it
        object.__setattr__(self, "_present", None)

    @property
    def resolution(self) -> float:
        return self.window.resolution

    @classmethod
    def from_panoptic_map(
        cls,
        pm: PanopticMap,
        method: str = "evidential",
        window: GridWindow | None = None,
    ) -> GlobalMap:
        """The classes and instances of a mapping ``PanopticMap`` over ``window`` (those of
        ``pm.layers(method, window)``).

        ``window`` defaults to the map's observed bounding box. Unobserved cells are
        ``VOID_ID`` and so carry no information. The raster is filled from the observed cells,
        5 bytes per window cell (peak RSS 10.7 bytes per window cell with the packed labels,
        22.0 through the dense layers): a long diagonal drive has a bounding box many times
        its cells.
        """
        win = pm._check_window(window)
        _check_scorable(win)  # before allocating the raster
        cells = pm.cells(method, probabilities=False)
        rows, cols = cells.iy - win.iy0, cells.ix - win.ix0
        inside = (rows >= 0) & (rows < win.ny) & (cols >= 0) & (cols < win.nx)
        rows, cols = rows[inside], cols[inside]
        classes = np.full(win.shape, VOID_ID, np.uint8)
        instances = np.zeros(win.shape, np.int32)
        classes[rows, cols] = cells.classes[inside]
        instances[rows, cols] = cells.instances[inside]
        return cls(
            window=win, classes=classes, instances=instances, num_classes=pm.taxonomy.num_classes
        )

    @classmethod
    def from_ground_truth(cls, gt: GroundTruthMap, num_classes: int) -> GlobalMap:
        """A ground-truth BEV map; cells with ``known = False`` become ``VOID_ID``."""
        classes = np.where(gt.known, gt.classes, VOID_ID).astype(np.uint8)
        instances = np.where(gt.known, gt.instances, 0).astype(np.int32)
        return cls(gt.window, classes, np.maximum(instances, 0), num_classes)

    def informative_cells(self) -> np.ndarray:
        """(N, 2) float64 world centers of the cells with a class (meters)."""
        rows, cols = np.nonzero(self.classes != VOID_ID)
        r = self.resolution
        return np.column_stack(
            [(cols + self.window.ix0 + 0.5) * r, (rows + self.window.iy0 + 0.5) * r]
        )

    def classes_present(self) -> np.ndarray:
        """Sorted class ids that occur in the map (computed once)."""
        present = self._present
        if present is None:  # two threads may both compute it: the same array
            present = readonly(_present_classes(self.classes))
            object.__setattr__(self, "_present", present)
        return present

    def classes_in(self, window: GridWindow) -> np.ndarray:
        """(ny, nx) uint8 classes over ``window`` (same resolution; ``VOID_ID`` outside the
        map's window)."""
        check_window_resolution(window, self.resolution)
        w = self.window
        out = np.full(window.shape, VOID_ID, np.uint8)
        x0, x1 = max(w.ix0, window.ix0), min(w.ix0 + w.nx, window.ix0 + window.nx)
        y0, y1 = max(w.iy0, window.iy0), min(w.iy0 + w.ny, window.iy0 + window.ny)
        if x0 < x1 and y0 < y1:
            out[y0 - window.iy0 : y1 - window.iy0, x0 - window.ix0 : x1 - window.ix0] = (
                self.classes[y0 - w.iy0 : y1 - w.iy0, x0 - w.ix0 : x1 - w.ix0]
            )
        return out

    def core_arguments(self) -> dict[str, Any]:
        """Keyword arguments of ``uplam._core.score_particles`` for this map."""
        w = self.window
        return {
            "global_labels": self._labels,
            "global_instances": self.instances,
            "flagged": self._flagged,
            "window": (int(w.ix0), int(w.iy0), float(w.resolution)),
            "num_classes": self.num_classes,
        }


def check_window_resolution(window: object, resolution: float) -> None:
    """Raise ValueError unless ``window`` is a GridWindow of ``resolution`` meters."""
    if not isinstance(window, GridWindow):
        raise ValueError(f"window: expected a GridWindow, got {type(window).__name__}")
    if not np.isclose(window.resolution, resolution, rtol=1e-9, atol=0.0):
        raise ValueError(
            f"window: resolution {window.resolution} m differs from the map's {resolution} m"
        )


def _check_scorable(window: GridWindow) -> None:
    """Raise ValueError for a window the Rust scorer refuses (uplam-core `GlobalRaster::new`:
    at most 2^29 cells a side, fewer than 2^32 - 1 in all)."""
    if window.nx > 1 << 29 or window.ny > 1 << 29 or window.nx * window.ny >= (1 << 32) - 1:
        raise ValueError(
            f"window: {window.ny} x {window.nx} cells; a dense global map holds fewer than "
            "2^32 - 1 cells (at most 2^29 a side): use a SparseGlobalMap, which scores in "
            "windows around the particles"
        )


def _present_classes(classes: np.ndarray) -> np.ndarray:
    """Sorted ids (VOID_ID excluded) occurring in a uint8 label array."""
    flat = classes.ravel()
    counts = np.zeros(256, np.int64)
    # in slices: bincount widens its input to int64, 8 bytes per cell of a whole raster at once
    step = 1 << 22
    for start in range(0, flat.size, step):
        counts += np.bincount(flat[start : start + step], minlength=256)
    counts[VOID_ID] = 0
    return np.flatnonzero(counts).astype(np.uint8)


@dataclass(frozen=True, eq=False)
class LocalMap:
    """One frame's cells in the vehicle frame (x forward, y left; meters).

    xy: (M, 2) float64 cell centers; classes: (M,) uint8 class ids (cells with ``VOID_ID``
    are dropped on construction: they carry no information); uncertainty: (M,) float32 map
    uncertainty u~ in [0, 1]; instances: (M,) int32 instance ids (0 = none, ids are local to
    the frame); resolution: meters per cell, the global map's.
    """

    xy: np.ndarray
    classes: np.ndarray
    uncertainty: np.ndarray
    instances: np.ndarray
    resolution: float
    _reach: float | None = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        xy = as_array(self.xy, "xy", (None, 2), np.float64, shape_text="(M, 2)")
        m = xy.shape[0]
        text = f"({m},)"
        classes = as_array(self.classes, "classes", (m,), np.uint8, shape_text=text)
        unc = as_array(self.uncertainty, "uncertainty", (m,), np.float32, shape_text=text)
        inst = as_array(self.instances, "instances", (m,), np.int32, shape_text=text)
        if np.any(inst < 0):
            raise ValueError("instances: ids must be >= 0 (0 = none)")
        try:
            resolution = float(self.resolution)
        except (TypeError, ValueError):
            resolution = float("nan")
        if not (np.isfinite(resolution) and resolution > 0):
            raise ValueError(f"resolution: must be > 0 meters, got {self.resolution!r}")
        if not np.all(np.isfinite(xy)):
            raise ValueError("xy: cell centers contain NaN or inf")
        if not np.all(np.isfinite(unc) & (unc >= 0) & (unc <= 1)):
            raise ValueError("uncertainty: u~ must be finite and in [0, 1]")
        keep = classes != VOID_ID
        if not np.all(keep):
            xy, classes, unc, inst = xy[keep], classes[keep], unc[keep], inst[keep]
        object.__setattr__(self, "xy", readonly(np.ascontiguousarray(xy)))
        object.__setattr__(self, "classes", readonly(np.ascontiguousarray(classes)))
        object.__setattr__(self, "uncertainty", readonly(np.ascontiguousarray(unc)))
        object.__setattr__(self, "instances", readonly(np.ascontiguousarray(inst)))
        object.__setattr__(self, "resolution", resolution)

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @classmethod
    def empty(cls, resolution: float) -> LocalMap:
        return cls(
            np.zeros((0, 2)),
            np.zeros(0, np.uint8),
            np.zeros(0, np.float32),
            np.zeros(0, np.int32),
            resolution,
        )

    @classmethod
    def from_cells(
        cls,
        ix: np.ndarray,
        iy: np.ndarray,
        classes: np.ndarray,
        uncertainty: np.ndarray,
        instances: np.ndarray,
        resolution: float,
    ) -> LocalMap:
        """From vehicle-frame cell indices ``ix, iy (M,)``; centers are ``(i + 0.5) * res``."""
        ix = np.asarray(ix, dtype=np.float64)
        iy = np.asarray(iy, dtype=np.float64)
        xy = np.column_stack([(ix + 0.5) * resolution, (iy + 0.5) * resolution])
        return cls(xy, classes, uncertainty, instances, resolution)

    @classmethod
    def from_panoptic_map(cls, pm: PanopticMap, method: str = "evidential") -> LocalMap:
        """The observed cells of a single-frame map in the vehicle frame
        (:func:`uplam.mapping.build_local_map`), via ``pm.cells(method)``."""
        cells = pm.cells(method, probabilities=False)
        return cls.from_cells(
            cells.ix, cells.iy, cells.classes, cells.uncertainty, cells.instances, pm.resolution
        )

    def classes_present(self) -> np.ndarray:
        """Sorted class ids that occur in the local map."""
        return _present_classes(self.classes)

    def reach_m(self) -> float:
        """The largest distance of a cell center from the vehicle (meters; 0 when empty),
        leaving out cells the scorer skips (more than 2^21 cells out along x or y); computed
        once."""
        reach = self._reach
        if reach is None:
            xy = self.xy
            if len(xy) == 0:
                reach = 0.0
            else:
                if float(np.max(np.abs(xy))) / self.resolution > _MAX_LOCAL_CELLS:
                    xy = xy[np.all(np.abs(xy / self.resolution) <= _MAX_LOCAL_CELLS, axis=1)]
                squares = np.einsum("ij,ij->i", xy, xy)
                reach = float(np.sqrt(np.max(squares))) if len(squares) else 0.0
            object.__setattr__(self, "_reach", reach)
        return reach

    def check_against(self, global_map: GlobalMap) -> None:
        """Raise ValueError when this map cannot be compared with ``global_map``."""
        if not np.isclose(self.resolution, global_map.resolution, rtol=1e-9, atol=0.0):
            raise ValueError(
                f"local map resolution {self.resolution} m differs from the global map's "
                f"{global_map.resolution} m"
            )
        _check_labels(self.classes, global_map.num_classes, "local classes")
