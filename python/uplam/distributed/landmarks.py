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

from uplam.mapping.landmarks import LandmarkData, greedy_match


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


class _Accumulator:
    """Landmarks in rows of first appearance, with their sums and ids (by default row + 1)."""

    def __init__(self) -> None:
        self.ids = np.zeros(0, np.int64)
        self._used: set[int] = set()  # self.ids as a set, kept as rows are added
        self.classes = np.zeros(0, np.int64)
        self.sums = np.zeros((0, 3))
        self.points = np.zeros(0, np.int64)
        self.observations = np.zeros(0, np.int64)

    def __len__(self) -> int:
        return int(self.classes.size)

    def add(
        self, table: LandmarkData, target: np.ndarray, new_ids: np.ndarray | None = None
    ) -> np.ndarray:
        """Add ``table``'s rows to rows ``target`` (-1: new rows, appended in table order,
        with ids ``new_ids`` or row + 1); returns the rows every table row went to."""
        target = np.asarray(target, np.int64).copy()
        new = np.flatnonzero(target < 0)
        target[new] = len(self) + np.arange(new.size)
        grow = new.size
        ids = target[new] + 1 if new_ids is None else np.asarray(new_ids, np.int64)
        self.ids = np.concatenate([self.ids, ids])
        self._used.update(ids.tolist())
        self.classes = np.concatenate([self.classes, table.class_ids[new].astype(np.int64)])
        self.sums = np.concatenate([self.sums, np.zeros((grow, 3))])
        self.points = np.concatenate([self.points, np.zeros(grow, np.int64)])
        self.observations = np.concatenate([self.observations, np.zeros(grow, np.int64)])
        # plain fancy-index adds are exact here: the targets of one table are distinct
        self.sums[target] += table.point_sums
        self.points[target] += table.num_points
        self.observations[target] += table.observations
        return target

    def match(self, table: LandmarkData, radius_m: float) -> np.ndarray:
        """Rows of this accumulator matched to ``table``'s rows by center (-1: none)."""
        target = np.full(len(table), -1, np.int64)
        if not len(table) or not len(self):
            return target
        centers = self.sums / self.points[:, None]
        lo = table.centers.min(axis=0) - radius_m
        hi = table.centers.max(axis=0) + radius_m
        # only accumulated landmarks within the table's box can match (fewer rows to hash)
        near = np.flatnonzero(np.all((centers >= lo) & (centers <= hi), axis=1))
        if near.size:
            pairs = greedy_match(
                table.centers, table.class_ids, centers[near], self.classes[near], radius_m
            )
            for i, j in pairs:
                target[i] = near[j]
        return target

    def merge_ids(self, table: LandmarkData, target: np.ndarray) -> np.ndarray:
        """Ids of ``table``'s unmatched rows (``target`` -1) by :func:`merge_landmarks`'s rule:
        a landmark keeps its id when no landmark here uses it, else gets the next id above
        every id of both tables."""
        top = max(int(self.ids.max()) if self.ids.size else 0, int(table.ids.max(initial=0)))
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
