"""Landmarks (SPEC 3): per-frame instances of sign and light, outlier rejection, tracking.

Per frame, an *instance* is the set of augmented points that share a camera and a pixel
instance id l > 0 and whose argmax class is a thing class; its class is the most frequent
argmax among them (ties: smaller class id). Outliers: points whose LiDAR range |p| differs
from the instance's median range by more than ``mad_factor`` (1.5) x the median absolute
deviation are rejected (kept: ``|r - median| <= mad_factor * MAD``, so with MAD = 0 only points
at the median range stay). Instances with fewer than ``min_points`` (10) points left are
dropped. The center is the mean of the kept points in the world frame.

Tracking: each instance is matched to the closest center (3D Euclidean) of the same class
among the instances of the previous frame, within ``track_radius_m`` (0.5 m); matches are made
one to one, greedily in increasing distance (ties: lower current, then lower previous index).
Matched instances keep the previous id; the others get new ids 1, 2, 3, ... in the order of
their (camera, l). A frame whose scan has no associated points leaves the tracker unchanged (a
sensor drop-out does not break tracks); a frame with points but no instances ends all tracks.

The landmark table accumulates, per id, the sum and number of kept points over all frames
(center = sum / number, so a landmark's center is the mean of all its kept points) and the
number of frames it was observed in (``observations``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uplam._validation import readonly
from uplam.data.landmarks import LandmarkTable
from uplam.mapping.association import AugmentedPoints


@dataclass(frozen=True, eq=False)
class FrameInstance:
    """One filtered instance of one frame.

    class_id: its class; center: (3,) float64 world frame, meters; point_index: (n,) int64
    rows of the kept points in the frame's AugmentedPoints; camera, instance: its key.
    """

    class_id: int
    center: np.ndarray
    point_index: np.ndarray
    camera: int
    instance: int

    @property
    def num_points(self) -> int:
        return int(self.point_index.size)


def extract_instances(
    augmented: AugmentedPoints,
    pose_world_lidar: np.ndarray,
    thing_ids: Sequence[int],
    mad_factor: float = 1.5,
    min_points: int = 10,
) -> list[FrameInstance]:
    """The filtered instances of one frame, sorted by (camera, instance id).

    pose_world_lidar: (4, 4) float64 world <- lidar; centers are means of the kept points
    moved into the world frame (with :func:`transform_xyz`, the grid's operation order).
    """
    pose = np.asarray(pose_world_lidar, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"pose_world_lidar: expected shape (4, 4), got {pose.shape}")
    if not thing_ids:
        return []
    labels = np.argmax(augmented.alpha, axis=1)
    things = np.asarray(sorted(thing_ids), dtype=np.int64)
    cand = np.flatnonzero((augmented.instance > 0) & np.isin(labels, things))
    if cand.size == 0:
        return []
    cam = augmented.camera[cand].astype(np.int64)
    inst = augmented.instance[cand].astype(np.int64)
    order = np.lexsort((cand, inst, cam))
    cand, cam, inst = cand[order], cam[order], inst[order]
    starts = np.flatnonzero(np.r_[True, (np.diff(cam) != 0) | (np.diff(inst) != 0)])
    ends = np.r_[starts[1:], cand.size]
    xyz = augmented.points.astype(np.float64)
    out: list[FrameInstance] = []
    for s, e in zip(starts, ends, strict=True):
        members = cand[s:e]
        votes = np.bincount(labels[members], minlength=int(things.max()) + 1)
        class_id = int(np.argmax(votes))
        r = np.sqrt((xyz[members] ** 2).sum(axis=1))
        med = np.median(r)
        mad = np.median(np.abs(r - med))
        kept = members[np.abs(r - med) <= mad_factor * mad]
        if kept.size < min_points:
            continue
        out.append(
            FrameInstance(
                class_id=class_id,
                center=transform_xyz(pose, augmented.points[kept]).mean(axis=0),
                point_index=kept,
                camera=int(cam[s]),
                instance=int(inst[s]),
            )
        )
    return out


# Coordinates / (2 r) beyond this are rounded by more than a quarter cell (float64 has 52
# fraction bits), so such centers are paired with every center of the other table instead.
_FAR_CELL = 2.0**50


def _pairs_within(
    ca: np.ndarray, classes_a: np.ndarray, cb: np.ndarray, classes_b: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Every pair (i, j) of the same class whose x and y both differ by at most ``radius_m``
    (a superset of the pairs within ``radius_m`` in 3D), through a hash of x, y cells of
    2 * radius_m: a pair within the radius lies in the same or a neighbouring cell however
    the division rounds. Linear in the tables' sizes plus the pairs found."""
    # relative to a common origin, so cell coordinates stay small for UTM-sized centers
    finite_a = np.flatnonzero(np.isfinite(ca).all(axis=1))
    finite_b = np.flatnonzero(np.isfinite(cb).all(axis=1))
    if finite_a.size == 0 or finite_b.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    origin = np.minimum(ca[finite_a, :2].min(axis=0), cb[finite_b, :2].min(axis=0))
    scaled_a = (ca[finite_a, :2] - origin) / (2.0 * radius_m)
    scaled_b = (cb[finite_b, :2] - origin) / (2.0 * radius_m)
    near_a = np.all(np.abs(scaled_a) < _FAR_CELL, axis=1)
    near_b = np.all(np.abs(scaled_b) < _FAR_CELL, axis=1)
    cells_a = np.floor(scaled_a[near_a]).astype(np.int64)
    cells_b = np.floor(scaled_b[near_b]).astype(np.int64)
    rows_a, rows_b = finite_a[near_a], finite_b[near_b]

    # b's occupied cells, keyed (class, cx, cy), and b's rows grouped by cell
    keys_b = np.column_stack([np.asarray(classes_b, np.int64)[rows_b], cells_b])
    cell_keys, cell_of_b = np.unique(keys_b, axis=0, return_inverse=True)
    cell_of_b = cell_of_b.reshape(-1)
    by_cell = rows_b[np.argsort(cell_of_b, kind="stable")]
    counts = np.bincount(cell_of_b, minlength=len(cell_keys))
    starts = np.cumsum(counts) - counts

    # a's nine neighbouring cells, looked up among b's cells
    offsets = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.int64)
    query_rows = np.repeat(rows_a, len(offsets))
    query_keys = np.column_stack(
        [
            np.asarray(classes_a, np.int64)[query_rows],
            (cells_a[:, None, :] + offsets[None, :, :]).reshape(-1, 2),
        ]
    )
    both = np.concatenate([cell_keys, query_keys])
    _, where = np.unique(both, axis=0, return_inverse=True)
    where = where.reshape(-1)
    cell_at = np.full(len(cell_keys) + len(query_keys), -1, np.int64)
    cell_at[where[: len(cell_keys)]] = np.arange(len(cell_keys))
    hit_cell = cell_at[where[len(cell_keys) :]]
    hit = hit_cell >= 0
    query_rows, hit_cell = query_rows[hit], hit_cell[hit]
    n = counts[hit_cell]
    ii = np.repeat(query_rows, n)
    first = np.repeat(starts[hit_cell] - (np.cumsum(n) - n), n)
    jj = by_cell[np.arange(int(n.sum())) + first]

    # far-out centers (rare): against every finite center of the other table
    far_a, far_b = finite_a[~near_a], finite_b[~near_b]
    extra_i = [np.repeat(far_a, finite_b.size), np.repeat(rows_a, far_b.size)]
    extra_j = [np.tile(finite_b, far_a.size), np.tile(far_b, rows_a.size)]
    ii = np.concatenate([ii, *extra_i])
    jj = np.concatenate([jj, *extra_j])
    same = np.asarray(classes_a, np.int64)[ii] == np.asarray(classes_b, np.int64)[jj]
    return ii[same], jj[same]


def greedy_match(
    centers_a: np.ndarray,
    classes_a: np.ndarray,
    centers_b: np.ndarray,
    classes_b: np.ndarray,
    radius_m: float,
) -> list[tuple[int, int]]:
    """One-to-one pairs (i in a, j in b) of the same class within ``radius_m`` (3D), chosen
    greedily by increasing distance (ties: lower i, then lower j).

    Candidate pairs come from a spatial hash, so time and memory follow the tables' sizes
    and the pairs near each other, not their product (a city's tables of 50,000 landmarks
    each would need a 50,000 x 50,000 distance array)."""
    ca = np.asarray(centers_a, dtype=np.float64).reshape(-1, 3)
    cb = np.asarray(centers_b, dtype=np.float64).reshape(-1, 3)
    if ca.shape[0] == 0 or cb.shape[0] == 0:
        return []
    ii, jj = _pairs_within(ca, np.asarray(classes_a), cb, np.asarray(classes_b), radius_m)
    with np.errstate(over="ignore"):  # centers near float64's limit: inf, no match
        d = np.sqrt(((ca[ii] - cb[jj]) ** 2).sum(axis=1))
    close = d <= radius_m
    ii, jj, d = ii[close], jj[close], d[close]
    order = np.lexsort((jj, ii, d))
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for i, j in zip(ii[order].tolist(), jj[order].tolist(), strict=True):
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        pairs.append((i, j))
    return pairs


def transform_xyz(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) float64 ``pose @ p`` evaluated as ``((r0 px + r1 py) + r2 pz) + t`` per row,
    the order the Rust grid uses, so both agree on cells bit for bit."""
    p = np.asarray(points).astype(np.float64)
    r, t = pose[:3, :3], pose[:3, 3]
    return np.stack(
        [((r[i, 0] * p[:, 0] + r[i, 1] * p[:, 1]) + r[i, 2] * p[:, 2]) + t[i] for i in range(3)],
        axis=1,
    ).reshape(-1, 3)


class LandmarkTracker:
    """Frame-to-frame tracking of instances (see the module docstring)."""

    def __init__(self, radius_m: float = 0.5, next_id: int = 1) -> None:
        if not (np.isfinite(radius_m) and radius_m > 0):
            raise ValueError(f"radius_m: must be > 0 meters, got {radius_m}")
        self.radius_m = float(radius_m)
        self.next_id = int(next_id)
        self._prev_ids = np.zeros(0, np.int64)
        self._prev_classes = np.zeros(0, np.int64)
        self._prev_centers = np.zeros((0, 3))

    @property
    def previous(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The instances the next frame is matched against (those of the last frame with
        associated points): ids (n,) int64, class ids (n,) int64, centers (n, 3) float64
        world frame; copies. Lets a map built from a later chunk of the drive continue the
        tracks (``uplam.distributed``)."""
        return self._prev_ids.copy(), self._prev_classes.copy(), self._prev_centers.copy()

    def update(self, instances: Sequence[FrameInstance]) -> np.ndarray:
        """Ids (n,) int64 of this frame's instances; they become the previous frame."""
        centers = np.array([i.center for i in instances], dtype=np.float64).reshape(-1, 3)
        classes = np.array([i.class_id for i in instances], dtype=np.int64)
        ids = np.zeros(len(instances), np.int64)
        for i, j in greedy_match(
            centers, classes, self._prev_centers, self._prev_classes, self.radius_m
        ):
            ids[i] = self._prev_ids[j]
        for i in range(len(instances)):
            if ids[i] == 0:
                ids[i] = self.next_id
                self.next_id += 1
        self._prev_ids, self._prev_classes, self._prev_centers = ids, classes, centers
        return ids


@dataclass(frozen=True, eq=False)
class LandmarkData:
    """Accumulated landmarks: what map files store.

    ids: (L,) int64 > 0, sorted; class_ids: (L,) uint8; point_sums: (L, 3) float64 sum of the
    kept points (world, meters); num_points: (L,) int64; observations: (L,) int64 frames.
    The arrays are read-only copies of those given, so a map that hands them out, and its
    copies, cannot be changed through them.
    """

    ids: np.ndarray
    class_ids: np.ndarray
    point_sums: np.ndarray
    num_points: np.ndarray
    observations: np.ndarray

    def __post_init__(self) -> None:
        for name in ("ids", "class_ids", "point_sums", "num_points", "observations"):
            object.__setattr__(self, name, readonly(np.array(getattr(self, name))))
        n = self.ids.shape[0]
        for name, shape in [
            ("ids", (n,)),
            ("class_ids", (n,)),
            ("point_sums", (n, 3)),
            ("num_points", (n,)),
            ("observations", (n,)),
        ]:
            if getattr(self, name).shape != shape:
                raise ValueError(f"landmarks.{name}: expected shape {shape}")
        if n and (np.any(np.diff(self.ids) <= 0) or self.ids[0] <= 0):
            raise ValueError("landmarks.ids: must be > 0, unique and sorted")
        if n and int(self.num_points.min()) <= 0:
            raise ValueError("landmarks.num_points: every landmark needs at least one point")
        if not np.all(np.isfinite(self.point_sums)):
            raise ValueError("landmarks.point_sums: contains NaN or inf")

    @classmethod
    def empty(cls) -> LandmarkData:
        return cls(
            np.zeros(0, np.int64),
            np.zeros(0, np.uint8),
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
        )

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def centers(self) -> np.ndarray:
        """(L, 3) float64 mean of all kept points, world frame."""
        return self.point_sums / self.num_points[:, None]

    def table(self) -> LandmarkTable:
        return LandmarkTable(
            ids=self.ids.copy(),
            class_ids=self.class_ids.copy(),
            centers=self.centers,
            observations=self.observations.copy(),
        )


class LandmarkAccumulator:
    """Mutable per-id sums while a map is being built."""

    def __init__(self, data: LandmarkData | None = None) -> None:
        self._rows: dict[int, list] = {}
        if data is not None:
            for i in range(len(data)):
                self._rows[int(data.ids[i])] = [
                    int(data.class_ids[i]),
                    data.point_sums[i].copy(),
                    int(data.num_points[i]),
                    int(data.observations[i]),
                ]

    def add(self, landmark_id: int, class_id: int, point_sum: np.ndarray, num_points: int) -> None:
        row = self._rows.get(landmark_id)
        if row is None:
            self._rows[landmark_id] = [class_id, np.array(point_sum, np.float64), num_points, 1]
            return
        if row[0] != class_id:
            raise ValueError(
                f"landmark {landmark_id}: class {class_id} differs from its class {row[0]}"
            )
        row[1] = row[1] + point_sum
        row[2] += num_points
        row[3] += 1

    def data(self) -> LandmarkData:
        ids = sorted(self._rows)
        if not ids:
            return LandmarkData.empty()
        rows = [self._rows[i] for i in ids]
        return LandmarkData(
            ids=np.array(ids, np.int64),
            class_ids=np.array([r[0] for r in rows], np.uint8),
            point_sums=np.array([r[1] for r in rows], np.float64).reshape(-1, 3),
            num_points=np.array([r[2] for r in rows], np.int64),
            observations=np.array([r[3] for r in rows], np.int64),
        )


def consolidate_landmarks(
    data: LandmarkData, radius_m: float
) -> tuple[LandmarkData, np.ndarray, np.ndarray]:
    """One landmark per physical object: fragments of a track re-associated.

    Frame-to-frame tracking (SPEC 3) starts a new id whenever an instance was not kept in
    the previous frame (a missed detection, fewer than ``min_points`` points far away), so
    one sign seen on and off gets several ids with centers a few centimeters apart. This
    applies :meth:`PanopticMap.merge`'s rule within one table: landmarks in increasing id
    order, each joins the landmark so far of the same class whose center (the mean of its
    points so far, world frame) is nearest within ``radius_m`` (3D; ties: the lower id), or
    starts a new one. Sums, point counts and observations add; new ids are 1, 2, 3, ... in
    order of first appearance. Deterministic.

    Returns the consolidated data and the renaming ``(remap_from, remap_to)`` of every old id
    (int32 arrays) for the instance layer.
    """
    if not (np.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m: must be > 0 meters, got {radius_m}")
    n = len(data)
    if n == 0:
        return LandmarkData.empty(), np.zeros(0, np.int32), np.zeros(0, np.int32)
    sums: list[np.ndarray] = []
    points: list[int] = []
    observations: list[int] = []
    classes: list[int] = []
    # spatial hash of the current centers, cells of radius_m, so a query reads 27 cells
    buckets: dict[tuple[int, int, int, int], list[int]] = {}
    keys: list[tuple[int, int, int, int]] = []
    target = np.zeros(n, np.int64)

    def key_of(center: np.ndarray, class_id: int) -> tuple[int, int, int, int]:
        c = np.floor(center / radius_m).astype(np.int64)
        return (class_id, int(c[0]), int(c[1]), int(c[2]))

    for i in range(n):
        class_id = int(data.class_ids[i])
        center = data.point_sums[i] / data.num_points[i]
        kc, kx, ky, kz = key_of(center, class_id)
        best, best_d = -1, np.inf
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    for c in buckets.get((kc, kx + dx, ky + dy, kz + dz), ()):
                        d = float(np.sqrt(((sums[c] / points[c] - center) ** 2).sum()))
                        if d <= radius_m and (d < best_d or (d == best_d and c < best)):
                            best, best_d = c, d
        if best < 0:
            best = len(sums)
            sums.append(data.point_sums[i].astype(np.float64).copy())
            points.append(int(data.num_points[i]))
            observations.append(int(data.observations[i]))
            classes.append(class_id)
            keys.append(key_of(center, class_id))
            buckets.setdefault(keys[best], []).append(best)
        else:
            sums[best] = sums[best] + data.point_sums[i]
            points[best] += int(data.num_points[i])
            observations[best] += int(data.observations[i])
            moved = key_of(sums[best] / points[best], class_id)
            if moved != keys[best]:
                buckets[keys[best]].remove(best)
                buckets.setdefault(moved, []).append(best)
                keys[best] = moved
        target[i] = best + 1
    out = LandmarkData(
        ids=np.arange(1, len(sums) + 1, dtype=np.int64),
        class_ids=np.array(classes, np.uint8),
        point_sums=np.array(sums, np.float64).reshape(-1, 3),
        num_points=np.array(points, np.int64),
        observations=np.array(observations, np.int64),
    )
    if max(int(data.ids.max()), len(sums)) > np.iinfo(np.int32).max:
        raise ValueError("landmark ids exceed int32, the instance layer's type")
    return out, data.ids.astype(np.int32), target.astype(np.int32)


def merge_landmarks(
    a: LandmarkData, b: LandmarkData, radius_m: float
) -> tuple[LandmarkData, np.ndarray, np.ndarray]:
    """Re-associate two landmark tables.

    Each landmark of ``b`` is matched one to one to a landmark of ``a`` of the same class whose
    center is within ``radius_m`` (greedy by distance, as tracking). Matched landmarks take
    a's id and add their sums and counts; unmatched ones keep their id when ``a`` does not use
    it, else get a new id above every id of both tables. Returns the merged data and the
    renaming of b's ids as ``(remap_from, remap_to)`` (int32 arrays).
    """
    pairs = greedy_match(b.centers, b.class_ids, a.centers, a.class_ids, radius_m)
    target = {int(b.ids[i]): int(a.ids[j]) for i, j in pairs}
    used = set(int(x) for x in a.ids)
    next_id = max([0, *used, *(int(x) for x in b.ids)]) + 1
    for bid in (int(x) for x in b.ids):
        if bid in target:
            continue
        if bid in used:
            target[bid] = next_id
            next_id += 1
        else:
            target[bid] = bid
        used.add(target[bid])
    acc = LandmarkAccumulator(a)
    for i in range(len(b)):
        new_id = target[int(b.ids[i])]
        row = acc._rows.get(new_id)
        if row is None:
            acc._rows[new_id] = [
                int(b.class_ids[i]),
                b.point_sums[i].copy(),
                int(b.num_points[i]),
                int(b.observations[i]),
            ]
        else:
            row[1] = row[1] + b.point_sums[i]
            row[2] += int(b.num_points[i])
            row[3] += int(b.observations[i])
    old = np.array(sorted(target), np.int64)
    new = np.array([target[int(x)] for x in old], np.int64)
    if old.size and max(int(old.max()), int(new.max())) > np.iinfo(np.int32).max:
        raise ValueError("landmark ids exceed int32, the instance layer's type")
    return acc.data(), old.astype(np.int32), new.astype(np.int32)
