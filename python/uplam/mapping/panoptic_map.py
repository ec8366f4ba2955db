"""The panoptic BEV map: per-cell outputs of the three aggregators, landmarks, merge, files.

A :class:`PanopticMap` wraps the Rust grid (``uplam._core.PanopticGrid``) and the landmark
table. Every map holds all three aggregators; ``method`` picks which one a query shows:

- ``"evidential"`` (the method, SPEC 3): probabilities = normalized mean evidence
  ``sum_i alpha_i^k / sum_i S_i``; uncertainty u~ = ``-(sum_k p^k ln p^k) / ln K`` in [0, 1].
- ``"log-odds-softmax"`` (TrackletMapper baseline): probabilities = softmax over k of
  ``sum_i log(q_i^k / (1 - q_i^k))``; uncertainty u~ as above.
- ``"latest"``: the most recent measurement's p = alpha / S; uncertainty u = K / S.

Classes are the argmax (first maximum: smallest id). Unobserved cells: probabilities uniform
1/K, class ``VOID_ID``, uncertainty 1.0, count 0, instance 0. Dense layers follow
:class:`uplam.geometry.GridWindow`: arrays ``(ny, nx)``, row = iy - iy0, column = ix - ix0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from uplam import _core
from uplam._validation import as_array, readonly
from uplam.classes import ClassTaxonomy
from uplam.data.landmarks import LandmarkTable
from uplam.geometry.grid import GridWindow
from uplam.mapping.landmarks import LandmarkData, consolidate_landmarks, merge_landmarks
from uplam.mapping.quantization import EVIDENCE_FRAC_BITS, LOG_ODDS_FRAC_BITS

Method = Literal["evidential", "log-odds-softmax", "latest"]
METHODS: tuple[str, ...] = ("evidential", "log-odds-softmax", "latest")


def check_method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    return method


@dataclass(frozen=True, eq=False)
class MapLayers:
    """Dense layers of one aggregator over ``window`` (arrays ``(ny, nx)``, row = iy - iy0).

    probabilities: (ny, nx, K) float32, or None when not requested; classes: (ny, nx) uint8
    (``VOID_ID`` unobserved); uncertainty: (ny, nx) float32 (1.0 unobserved); counts:
    (ny, nx) uint32 measurements; instances: (ny, nx) int32 landmark ids (0 = none);
    num_classes: K, the map's class count (also without probabilities; None when unknown).
    """

    window: GridWindow
    method: str
    probabilities: np.ndarray | None
    classes: np.ndarray
    uncertainty: np.ndarray
    counts: np.ndarray
    instances: np.ndarray
    num_classes: int | None = None

    @property
    def observed(self) -> np.ndarray:
        """(ny, nx) bool: cells with at least one measurement."""
        return self.counts > 0


@dataclass(frozen=True, eq=False)
class SparseCells:
    """Observed cells of one aggregator, sorted by (iy, ix).

    ix, iy: (M,) int64 cell indices; classes (M,) uint8; uncertainty (M,) float32; instances
    (M,) int32; counts (M,) uint32; probabilities (M, K) float32 or None.
    """

    method: str
    ix: np.ndarray
    iy: np.ndarray
    classes: np.ndarray
    uncertainty: np.ndarray
    instances: np.ndarray
    counts: np.ndarray
    probabilities: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.ix.shape[0])


@dataclass(frozen=True, eq=False)
class RawCells:
    """The complete state of every observed cell, sorted by (iy, ix): what the aggregators
    keep and map files store. Sums are fixed-point integers, so they are exact and merge
    without rounding.

    ix, iy: (M,) int64; counts: (M,) uint32 measurements; evidence: (M, K) uint64 sums of
    alpha in quanta of 2^-20; log_odds: (M, K) int64 sums of log(q / (1 - q)) in quanta of
    2^-24; latest_alpha: (M, K) float32 alpha of the latest measurement; latest_timestamp: (M,)
    float64 seconds; instances: (M,) int32 landmark ids (0 = none).
    """

    ix: np.ndarray
    iy: np.ndarray
    counts: np.ndarray
    evidence: np.ndarray
    log_odds: np.ndarray
    latest_alpha: np.ndarray
    latest_timestamp: np.ndarray
    instances: np.ndarray

    def __len__(self) -> int:
        return int(self.ix.shape[0])

    def mean_alpha(self) -> np.ndarray:
        """(M, K) float64 mean evidence per cell: the paper's alpha_c^k times K."""
        return self.evidence.astype(np.float64) / 2.0**EVIDENCE_FRAC_BITS / self.counts[:, None]

    def log_odds_sums(self) -> np.ndarray:
        """(M, K) float64 sums of log(q / (1 - q))."""
        return self.log_odds.astype(np.float64) / 2.0**LOG_ODDS_FRAC_BITS

    def equals(self, other: RawCells) -> bool:
        """Bit-exact equality of every array."""
        return all(np.array_equal(getattr(self, name), getattr(other, name)) for name in RAW_FIELDS)


RAW_FIELDS = (
    "ix",
    "iy",
    "counts",
    "evidence",
    "log_odds",
    "latest_alpha",
    "latest_timestamp",
    "instances",
)


class PanopticMap:
    """An uncertainty-aware panoptic BEV map (see the module docstring).

    Usually built by :class:`uplam.mapping.MapBuilder` or read with :meth:`load`. A map does
    not change after it was handed out; :meth:`merge` returns a new one.
    """

    def __init__(
        self,
        grid: _core.PanopticGrid,
        taxonomy: ClassTaxonomy,
        landmarks: LandmarkData | None = None,
        *,
        track_radius_m: float = 0.5,
    ) -> None:
        if grid.num_classes != taxonomy.num_classes:
            raise ValueError(
                f"taxonomy: {taxonomy.num_classes} classes, the grid has {grid.num_classes}"
            )
        self._grid = grid
        self._taxonomy = taxonomy
        self._landmarks = landmarks if landmarks is not None else LandmarkData.empty()
        self._track_radius_m = float(track_radius_m)

    # properties -----------------------------------------------------------------------------
    @property
    def resolution(self) -> float:
        """Cell edge, meters."""
        return float(self._grid.resolution)

    @property
    def tile_size(self) -> int:
        """Tile edge, cells."""
        return int(self._grid.tile_size)

    @property
    def taxonomy(self) -> ClassTaxonomy:
        return self._taxonomy

    @property
    def num_classes(self) -> int:
        return self._taxonomy.num_classes

    @property
    def num_cells(self) -> int:
        """Observed cells (count > 0)."""
        return int(self._grid.num_cells)

    @property
    def num_tiles(self) -> int:
        return int(self._grid.num_tiles)

    @property
    def memory_bytes(self) -> int:
        """Bytes the grid holds (tiles, records, hash map, timestamp table). A tile shared with
        another map (copy-on-write, e.g. after :meth:`copy`, :meth:`consolidate_landmarks` or a
        :attr:`MapBuilder.map <uplam.mapping.MapBuilder.map>` snapshot) counts in full in every
        map that holds it: this is what the map would cost alone."""
        return int(self._grid.memory_bytes)

    @property
    def bytes_per_cell(self) -> float:
        """Grid memory / observed cells (nan for an empty map)."""
        return self.memory_bytes / self.num_cells if self.num_cells else float("nan")

    @property
    def track_radius_m(self) -> float:
        """Landmark association radius used by :meth:`merge`."""
        return self._track_radius_m

    @property
    def landmarks(self) -> LandmarkTable:
        """Landmark table: id, class, center (world, meters), observations (frames)."""
        return self._landmarks.table()

    @property
    def landmark_data(self) -> LandmarkData:
        """Landmarks with their point sums and point counts (exact merge state)."""
        return self._landmarks

    @property
    def timestamps(self) -> np.ndarray:
        """(F,) float64 distinct timestamps integrated, in first-seen order."""
        return self._grid.timestamps()

    def __repr__(self) -> str:
        return (
            f"PanopticMap({self.num_cells} cells, {len(self._landmarks)} landmarks, "
            f"{self.resolution} m, K={self.num_classes})"
        )

    # queries --------------------------------------------------------------------------------
    def window(self) -> GridWindow:
        """The bounding box of the observed cells (0 x 0 at the origin for an empty map)."""
        b = self._grid.bounds()
        if b is None:
            return GridWindow(0, 0, 0, 0, self.resolution)
        x0, y0, x1, y1 = b
        return GridWindow(int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1), self.resolution)

    def _check_window(self, window: GridWindow | None) -> GridWindow:
        if window is None:
            return self.window()
        if not isinstance(window, GridWindow):
            raise ValueError("window: expected a GridWindow")
        if not np.isclose(window.resolution, self.resolution, rtol=1e-9, atol=0.0):
            raise ValueError(
                f"window: resolution {window.resolution} m differs from the map's "
                f"{self.resolution} m"
            )
        return window

    def layers(
        self,
        method: str = "evidential",
        window: GridWindow | None = None,
        *,
        probabilities: bool = True,
    ) -> MapLayers:
        """Dense layers of ``method`` over ``window`` (default: :meth:`window`).

        ``probabilities=False`` skips the (ny, nx, K) array (``MapLayers.probabilities`` is
        then None), e.g. for image exports of large maps.
        """
        check_method(method)
        w = self._check_window(window)
        p, c, u, n, i = self._grid.dense(method, w.ix0, w.iy0, w.nx, w.ny, probabilities)
        return MapLayers(
            window=w,
            method=method,
            probabilities=p,
            classes=c,
            uncertainty=u,
            counts=n,
            instances=i,
            num_classes=self.taxonomy.num_classes,
        )

    def cells(self, method: str = "evidential", *, probabilities: bool = True) -> SparseCells:
        """Outputs of ``method`` for the observed cells, sorted by (iy, ix)."""
        check_method(method)
        ix, iy, p, c, u, n, i = self._grid.sparse(method, probabilities)
        return SparseCells(
            method=method,
            ix=ix,
            iy=iy,
            classes=c,
            uncertainty=u,
            instances=i,
            counts=n,
            probabilities=p,
        )

    def raw_cells(self) -> RawCells:
        """The exact state of every observed cell (see :class:`RawCells`)."""
        raw = self._grid.raw()
        return RawCells(**{name: readonly(raw[name]) for name in RAW_FIELDS})

    # combining ------------------------------------------------------------------------------
    def copy(self) -> PanopticMap:
        """An independent map with the same cells and landmarks (the grid's tiles are
        copy-on-write: the copy shares them until either grid changes one, so it costs
        O(tiles) time and no cell memory; the landmark arrays are read-only and shared). Maps
        have no ``==``: compare
        ``a.raw_cells().equals(b.raw_cells())`` and the landmark tables."""
        return PanopticMap(
            self._grid.copy(),
            self._taxonomy,
            self._landmarks,
            track_radius_m=self._track_radius_m,
        )

    def _radius(self, radius_m: float | None) -> float:
        """The landmark association radius, meters: ``radius_m`` or the map's own."""
        if radius_m is None:
            return self._track_radius_m
        radius = float(radius_m)
        if not (np.isfinite(radius) and radius > 0.0):
            raise ValueError(f"radius_m: must be a finite distance > 0 m, got {radius_m}")
        return radius

    def merge(self, other: PanopticMap, radius_m: float | None = None) -> PanopticMap:
        """The map of the union of both maps' frames (both maps stay unchanged).

        Sums and counts add exactly and "latest" resolves by timestamp (ties: lower u, then
        the alpha bit pattern), so for disjoint frame sets the cells equal those of the map
        built from all frames. Landmarks are re-associated (same class, within ``radius_m``,
        default :attr:`track_radius_m`) and ``other``'s ids in the instance layer are renamed
        to match; a cell claimed by two landmarks keeps the smaller id.
        """
        if not isinstance(other, PanopticMap):
            raise ValueError("other: expected a PanopticMap")
        if other.taxonomy != self.taxonomy:
            raise ValueError("other: the maps use different class taxonomies")
        if other.resolution != self.resolution or other.tile_size != self.tile_size:
            raise ValueError(
                f"other: grid {other.resolution} m / {other.tile_size} cells per tile differs "
                f"from {self.resolution} m / {self.tile_size}"
            )
        radius = self._radius(radius_m)
        landmarks, remap_from, remap_to = merge_landmarks(self._landmarks, other._landmarks, radius)
        grid = self._grid.copy()
        grid.merge_from(other._grid, remap_from, remap_to)
        return PanopticMap(grid, self._taxonomy, landmarks, track_radius_m=self._track_radius_m)

    def consolidate_landmarks(self, radius_m: float | None = None) -> PanopticMap:
        """This map with one landmark per object (this map stays unchanged).

        Landmarks of the same class whose centers lie within ``radius_m`` (default
        :attr:`track_radius_m`) become one, as :meth:`merge` re-associates two maps'
        landmarks (:func:`uplam.mapping.landmarks.consolidate_landmarks`); ids are renumbered
        1, 2, 3, ... in order of first appearance and renamed in the instance layer. Cells
        are otherwise unchanged. The new map shares this map's tiles (copy-on-write) but for
        those whose landmark ids change, so it costs memory in proportion to those tiles.
        """
        radius = self._radius(radius_m)
        landmarks, remap_from, remap_to = consolidate_landmarks(self._landmarks, radius)
        grid = self._grid.copy()
        grid.remap_instances(remap_from, remap_to)
        return PanopticMap(grid, self._taxonomy, landmarks, track_radius_m=self._track_radius_m)

    # files ----------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the map file (atomic; format in docs/map-format.md), creating missing
        parent folders. Returns the path."""
        from uplam.mapping.map_file import save_map

        return save_map(self, path)

    @classmethod
    def load(cls, path: str | Path) -> PanopticMap:
        """Read a map file; a corrupt, truncated or incompatible file raises MapFormatError."""
        from uplam.mapping.map_file import load_map

        return load_map(path)

    @classmethod
    def from_raw_cells(
        cls,
        raw: RawCells,
        taxonomy: ClassTaxonomy,
        resolution: float,
        tile_size: int = 64,
        landmarks: LandmarkData | None = None,
        *,
        track_radius_m: float = 0.5,
    ) -> PanopticMap:
        """Rebuild a map from its raw cells (every value is checked; bad ones raise)."""
        k = taxonomy.num_classes
        grid = _core.PanopticGrid.from_raw(
            float(resolution),
            int(tile_size),
            k,
            as_array(raw.ix, "ix", (None,), np.int64),
            as_array(raw.iy, "iy", (None,), np.int64),
            as_array(raw.counts, "counts", (None,), np.uint32),
            as_array(raw.evidence, "evidence", (None, k), np.uint64),
            as_array(raw.log_odds, "log_odds", (None, k), np.int64),
            as_array(raw.latest_alpha, "latest_alpha", (None, k), np.float32),
            as_array(raw.latest_timestamp, "latest_timestamp", (None,), np.float64),
            as_array(raw.instances, "instances", (None,), np.int32),
        )
        data = landmarks if landmarks is not None else LandmarkData.empty()
        known = set(int(x) for x in data.ids)
        used = set(int(x) for x in np.unique(raw.instances) if x > 0)
        if not used <= known:
            missing = sorted(used - known)[:5]
            raise ValueError(f"instances: landmark ids {missing} are not in the landmark table")
        return cls(grid, taxonomy, data, track_radius_m=track_radius_m)
