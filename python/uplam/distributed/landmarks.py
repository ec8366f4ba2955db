"""Merging the landmark tables of many partial maps into one, with consistent ids.

Two levels, both in partition order (drives in the order given, chunks in frame order):

1. **Within a drive** the tracks are continued across chunk borders exactly as one
   :class:`uplam.mapping.MapBuilder` over the whole drive tracks them: the instances of a
   chunk's first frame with associated points (its *entry*) are matched to the instances of
   the previous chunk's last such frame (its *exit*) with the tracker's own rule
   (:func:`uplam.mapping.landmarks.greedy_match`: same class, within ``radius_m``, one to one,
   greedy by distance). Matched landmarks are the same landmark; the others are new. A chunk
   without associated points passes the exit on unchanged; one whose entry frame has no
   instances ends the tracks (as the tracker does).
2. **Across drives** each drive's table is matched to the landmarks accumulated from the
   drives before it, as ``PanopticMap.merge`` does: same class, the center (mean of all
   points so far) within ``radius_m``, one to one, greedy by distance.

Matched landmarks add their point sums, point counts and observations. Within a drive ids are
numbered 1, 2, 3, ... in order of first appearance (the tracker's ids); across drives they
follow ``merge``'s rule (an unmatched landmark keeps its id when it is free, else gets the next
id above both tables'). Consequently the landmark table does not depend on how drives are cut
into chunks: for one drive it is the table of ``MapBuilder`` (same ids; point sums equal up to
float64 rounding, ~1e-15 relative), and for several drives it is the table of the drives' maps
merged in order with ``PanopticMap.merge`` (same ids), so consolidating either gives the same.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uplam.mapping.landmarks import _FAR_CELL, LandmarkData, greedy_match


@dataclass(frozen=True, eq=False)
class TrackState:
    """The instances of one frame as the tracker keeps them: ids (n,) int64 (the partial
    map's own landmark ids), class_ids (n,) int64, centers (n, 3) float64 world frame."""

    ids: np.ndarray
    class_ids: np.ndarray
    centers: np.ndarray

    def __post_init__(self) -> None:
        n = np.asarray(self.ids).shape[0]
        object.__setattr__(self, "ids", np.asarray(self.ids, np.int64).reshape(n))
        object.__setattr__(self, "class_ids", np.asarray(self.class_ids, np.int64).reshape(n))
        object.__setattr__(self, "centers", np.asarray(self.centers, np.float64).reshape(n, 3))


@dataclass(frozen=True, eq=False)
class PartitionLandmarks:
    """One partial map's landmarks: drive: index of its drive; table: its landmark table (ids
    from 1); entry / exit: the tracker state after its first / last frame with associated
    points (None when no frame had any)."""

    drive: int
    table: LandmarkData
    entry: TrackState | None = None
    exit: TrackState | None = None


@dataclass(frozen=True, eq=False)
class LandmarkRemap:
    """The renaming of one partial map's landmark ids: ``old[i] -> new[i]`` ((L,) int32,
    ``old`` sorted)."""

    old: np.ndarray
    new: np.ndarray

    @classmethod
    def identity(cls, ids: np.ndarray) -> LandmarkRemap:
        a = np.asarray(ids, np.int32)
        return cls(a.copy(), a.copy())

    def then(self, second: LandmarkRemap) -> LandmarkRemap:
        """This renaming followed by ``second`` (which must know every id this one yields)."""
        return LandmarkRemap(self.old.copy(), second.apply(self.new))

    def apply(self, instances: np.ndarray) -> np.ndarray:
        """``instances`` (M,) int32 with every non-zero id renamed; an id the remap does not
        know raises ValueError."""
        inst = np.asarray(instances, np.int32)
        out = inst.copy()
        nz = np.flatnonzero(inst)
        if nz.size == 0:
            return out
        values = inst[nz]
        if self.old.size == 0:
            raise ValueError(f"instances: landmark id {int(values[0])} is not in the remap")
        pos = np.minimum(np.searchsorted(self.old, values), self.old.size - 1)
        bad = self.old[pos] != values
        if bad.any():
            raise ValueError(f"instances: landmark id {int(values[bad][0])} is not in the remap")
        out[nz] = self.new[pos]
        return out


# Below this many accumulated landmarks (or 8 per landmark of the table) a table is matched by
# scanning every accumulated center, about 30 ns per row, rather than through the hash (a
# fixed 0.1 ms or so per table plus its rows): the scan's cost stays bounded per table.
_SCAN_ROWS = 4096
_SCAN_PER_ROW = 8


class _Accumulator:
    """Landmarks in rows of first appearance, with their sums and ids (by default row + 1).

    The arrays grow by doubling their capacity, the centers are kept (recomputed only for the
    rows a table adds to) and, once :meth:`match` has more than ``_SCAN_ROWS`` rows to search
    (and 8 per row of the table), a hash of the centers by class and x, y cells of
    2 x ``radius_m``, kept up to date as centers move, finds the landmarks near a table:
    folding the tables costs time linear in their total size, not in it times the number of
    tables (the same tables, ids and renamings as scanning every row).
    """

    def __init__(self) -> None:
        self._n = 0
        self._ids = np.zeros(0, np.int64)
        self._used: set[int] = set()  # self.ids as a set, kept as rows are added
        self._top = 0  # max(self.ids), 0 when empty
        self._classes = np.zeros(0, np.int64)
        self._sums = np.zeros((0, 3))
        self._points = np.zeros(0, np.int64)
        self._observations = np.zeros(0, np.int64)
        self._centers = np.zeros((0, 3))
        self._index: _CenterIndex | None = None

    def __len__(self) -> int:
        return self._n

    @property
    def ids(self) -> np.ndarray:
        return self._ids[: self._n]

    @property
    def classes(self) -> np.ndarray:
        return self._classes[: self._n]

    @property
    def sums(self) -> np.ndarray:
        return self._sums[: self._n]

    @property
    def points(self) -> np.ndarray:
        return self._points[: self._n]

    @property
    def observations(self) -> np.ndarray:
        return self._observations[: self._n]

    def _reserve(self, rows: int) -> None:
        """Capacity for ``rows`` rows, at least doubled when it grows (amortized O(1))."""
        cap = self._ids.shape[0]
        if rows <= cap:
            return
        cap = max(rows, 2 * cap, 16)
        n = self._n

        def grown(a: np.ndarray) -> np.ndarray:
            out = np.zeros((cap, *a.shape[1:]), a.dtype)
            out[:n] = a[:n]
            return out

        self._ids, self._classes = grown(self._ids), grown(self._classes)
        self._sums, self._points = grown(self._sums), grown(self._points)
        self._observations, self._centers = grown(self._observations), grown(self._centers)

    def add(
        self, table: LandmarkData, target: np.ndarray, new_ids: np.ndarray | None = None
    ) -> np.ndarray:
        """Add ``table``'s rows to rows ``target`` (-1: new rows, appended in table order,
        with ids ``new_ids`` or row + 1); returns the rows every table row went to."""
        target = np.asarray(target, np.int64).copy()
        new = np.flatnonzero(target < 0)
        n = self._n
        target[new] = n + np.arange(new.size)
        ids = target[new] + 1 if new_ids is None else np.asarray(new_ids, np.int64)
        self._reserve(n + new.size)
        self._n = n + new.size
        self._ids[n : self._n] = ids
        self._used.update(ids.tolist())
        if ids.size:
            self._top = max(self._top, int(ids.max()))
        self._classes[n : self._n] = table.class_ids[new].astype(np.int64)
        # plain fancy-index adds are exact here: the targets of one table are distinct
        self._sums[target] += table.point_sums
        self._points[target] += table.num_points
        self._observations[target] += table.observations
        # the centers of these rows only (the same divisions as over every row)
        self._centers[target] = self._sums[target] / self._points[target][:, None]
        if self._index is not None:
            self._index.update(target, self._classes[target], self._centers[target])
        return target

    def match(self, table: LandmarkData, radius_m: float) -> np.ndarray:
        """Rows of this accumulator matched to ``table``'s rows by center (-1: none)."""
        target = np.full(len(table), -1, np.int64)
        if not len(table) or not len(self):
            return target
        table_centers = table.centers
        near = None
        if self._n > max(_SCAN_ROWS, _SCAN_PER_ROW * len(table)):
            # scanning every row would cost more than the table's size: the hash
            if self._index is None or self._index.radius_m != float(radius_m):
                rows = np.arange(self._n)
                self._index = _CenterIndex(float(radius_m), self._centers[0, :2])
                self._index.update(rows, self._classes[rows], self._centers[rows])
            near = self._index.near(table_centers, table.class_ids)
        if near is None:  # few rows, or a table center too far out to hash: every row
            near = np.arange(self._n)
        centers = self._centers[near]
        lo = table_centers.min(axis=0) - radius_m
        hi = table_centers.max(axis=0) + radius_m
        # only accumulated landmarks within the table's box can match (as before the hash:
        # the same rows, in the same order, reach greedy_match)
        near = near[np.all((centers >= lo) & (centers <= hi), axis=1)]
        if near.size:
            pairs = greedy_match(
                table_centers, table.class_ids, self._centers[near], self.classes[near], radius_m
            )
            for i, j in pairs:
                target[i] = near[j]
        return target

    def merge_ids(self, table: LandmarkData, target: np.ndarray) -> np.ndarray:
        """Ids of ``table``'s unmatched rows (``target`` -1) by :func:`merge_landmarks`'s rule:
        a landmark keeps its id when no landmark here uses it, else gets the next id above
        every id of both tables."""
        top = max(self._top, int(table.ids.max(initial=0)))
        next_id = top + 1
        taken: set[int] = set()  # ids given in this call (self._used grows only in add)
        out = []
        for i in np.flatnonzero(np.asarray(target) < 0):
            own = int(table.ids[i])
            if own in self._used or own in taken:
                own, next_id = next_id, next_id + 1
            taken.add(own)
            out.append(own)
        return np.array(out, np.int64)

    def data(self) -> LandmarkData:
        order = np.argsort(self.ids, kind="stable")
        return LandmarkData(
            ids=self.ids[order],
            class_ids=self.classes[order].astype(np.uint8),
            point_sums=self.sums.reshape(len(self), 3)[order],
            num_points=self.points[order],
            observations=self.observations[order],
        )


class _CenterIndex:
    """Rows of landmark centers hashed by (class, x cell, y cell), cells of 2 x ``radius_m``
    from a fixed ``origin``: a center within ``radius_m`` of a point lies in the point's cell
    or one of its eight neighbours however the division rounds (as in greedy_match's hash).
    Centers too far from the origin to hash are kept aside and always returned."""

    def __init__(self, radius_m: float, origin: np.ndarray) -> None:
        self.radius_m = radius_m
        self._origin = np.array(origin, np.float64)
        self._cells: dict[tuple[int, int, int], set[int]] = {}
        self._key_of: dict[int, tuple[int, int, int] | None] = {}  # row -> its key (None: far)
        self._far: set[int] = set()

    def _keys(self, centers: np.ndarray, classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) int64 keys (class, cx, cy) and the (n,) mask of centers hashed."""
        with np.errstate(over="ignore", invalid="ignore"):
            scaled = (centers[:, :2] - self._origin) / (2.0 * self.radius_m)
            hashed = np.all(np.abs(scaled) < _FAR_CELL, axis=1)
        keys = np.zeros((centers.shape[0], 3), np.int64)
        keys[:, 0] = classes
        keys[hashed, 1:] = np.floor(scaled[hashed]).astype(np.int64)
        return keys, hashed

    def update(self, rows: np.ndarray, classes: np.ndarray, centers: np.ndarray) -> None:
        """(Re)place ``rows`` at their (new) centers."""
        keys, hashed = self._keys(centers, classes)
        for row, key, ok in zip(rows.tolist(), keys.tolist(), hashed.tolist(), strict=True):
            new = (key[0], key[1], key[2]) if ok else None
            if row in self._key_of:
                old = self._key_of[row]
                if old == new:
                    continue
                if old is None:
                    self._far.discard(row)
                else:
                    cell = self._cells[old]
                    cell.discard(row)
                    if not cell:
                        del self._cells[old]
            self._key_of[row] = new
            if new is None:
                self._far.add(row)
            else:
                self._cells.setdefault(new, set()).add(row)

    def near(self, centers: np.ndarray, classes: np.ndarray) -> np.ndarray | None:
        """Sorted rows of the class of some center in ``centers`` whose cell is that center's
        or a neighbour (every row within ``radius_m`` of one, and the far rows); None when a
        center is too far out to hash."""
        keys, hashed = self._keys(centers, np.asarray(classes, np.int64))
        if not hashed.all():
            return None
        query = {
            (c, x + dx, y + dy)
            for c, x, y in set(map(tuple, keys.tolist()))
            for dx in (-1, 0, 1)
            for dy in (-1, 0, 1)
        }
        found: set[int] = set(self._far)
        for key in query:
            cell = self._cells.get(key)
            if cell:
                found.update(cell)
        return np.array(sorted(found), np.int64)


def _rows_of(table: LandmarkData, ids: np.ndarray) -> np.ndarray:
    pos = np.searchsorted(table.ids, ids)
    if ids.size and (np.any(pos >= table.ids.size) or np.any(table.ids[pos] != ids)):
        raise ValueError("entry/exit: track ids missing from the partition's landmark table")
    return pos


def _fold_drive(
    parts: Sequence[PartitionLandmarks], radius_m: float
) -> tuple[_Accumulator, list[np.ndarray]]:
    """Level 1: the chunks of one drive, tracks continued across the borders."""
    acc = _Accumulator()
    rows: list[np.ndarray] = []
    exit_rows: np.ndarray | None = None  # accumulator rows of the current exit instances
    exit_state: TrackState | None = None
    for part in parts:
        table = part.table
        target = np.full(len(table), -1, np.int64)
        if part.entry is not None and exit_state is not None and exit_rows is not None:
            for i, j in greedy_match(
                part.entry.centers,
                part.entry.class_ids,
                exit_state.centers,
                exit_state.class_ids,
                radius_m,
            ):
                target[_rows_of(table, part.entry.ids[i : i + 1])[0]] = exit_rows[j]
        placed = acc.add(table, target)
        rows.append(placed)
        if part.exit is not None:
            exit_state = part.exit
            exit_rows = placed[_rows_of(table, part.exit.ids)]
    return acc, rows


def merge_landmark_tables(
    parts: Sequence[PartitionLandmarks | LandmarkData], radius_m: float
) -> tuple[LandmarkData, list[LandmarkRemap]]:
    """Fold the landmarks of partial maps into one table (see the module docstring).

    parts: in partition order, the chunks of a drive consecutive and in frame order; a bare
    :class:`LandmarkData` counts as a drive of its own. Returns the merged table and, per part,
    the renaming of its ids to merged ids.
    """
    if not (np.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m: must be > 0 meters, got {radius_m}")
    items = [
        p if isinstance(p, PartitionLandmarks) else PartitionLandmarks(-1 - i, p)
        for i, p in enumerate(parts)
    ]
    groups: list[list[int]] = []
    for i, p in enumerate(items):
        if groups and items[groups[-1][0]].drive == p.drive:
            groups[-1].append(i)
        else:
            groups.append([i])
    drives_seen = [items[g[0]].drive for g in groups]
    if len(set(drives_seen)) != len(drives_seen):
        raise ValueError("parts: the partitions of a drive must be consecutive")
    total = _Accumulator()
    rows: list[np.ndarray] = [np.zeros(0, np.int64)] * len(items)
    for group in groups:
        drive_acc, drive_rows = _fold_drive([items[i] for i in group], radius_m)
        drive_table = drive_acc.data()
        # across drives PanopticMap.merge's rule, ids included, so that the consolidated
        # table equals merging the drives' maps in order and consolidating
        target = total.match(drive_table, radius_m)
        placed = total.add(drive_table, target, total.merge_ids(drive_table, target))
        for i, local in zip(group, drive_rows, strict=True):
            rows[i] = placed[local]
    if total.ids.size and int(total.ids.max()) > np.iinfo(np.int32).max:
        raise ValueError("landmark ids exceed int32, the instance layer's type")
    remaps = [
        LandmarkRemap(item.table.ids.astype(np.int32), total.ids[r].astype(np.int32))
        for item, r in zip(items, rows, strict=True)
    ]
    return total.data(), remaps
