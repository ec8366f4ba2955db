"""The landmark fold's accumulator (linear: amortized growth, kept centers, a hash of the
centers) gives exactly the tables, ids and renamings of the accumulator it replaced (kept
here as the reference: every center recomputed and every row scanned per table)."""

from __future__ import annotations

import numpy as np
import pytest

import uplam.distributed.landmarks as fold
from uplam.distributed.landmarks import PartitionLandmarks, TrackState, merge_landmark_tables
from uplam.mapping.landmarks import LandmarkData, greedy_match


class _ReferenceAccumulator:
    """The accumulator before the hash (uplam 0170fac), verbatim but for the name."""

    def __init__(self) -> None:
        self.ids = np.zeros(0, np.int64)
        self._used: set[int] = set()
        self.classes = np.zeros(0, np.int64)
        self.sums = np.zeros((0, 3))
        self.points = np.zeros(0, np.int64)
        self.observations = np.zeros(0, np.int64)

    def __len__(self) -> int:
        return int(self.classes.size)

    def add(self, table, target, new_ids=None):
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
        self.sums[target] += table.point_sums
        self.points[target] += table.num_points
        self.observations[target] += table.observations
        return target

    def match(self, table, radius_m):
        target = np.full(len(table), -1, np.int64)
        if not len(table) or not len(self):
            return target
        centers = self.sums / self.points[:, None]
        lo = table.centers.min(axis=0) - radius_m
        hi = table.centers.max(axis=0) + radius_m
        near = np.flatnonzero(np.all((centers >= lo) & (centers <= hi), axis=1))
        if near.size:
            pairs = greedy_match(
                table.centers, table.class_ids, centers[near], self.classes[near], radius_m
            )
            for i, j in pairs:
                target[i] = near[j]
        return target

    def merge_ids(self, table, target):
        top = max(int(self.ids.max()) if self.ids.size else 0, int(table.ids.max(initial=0)))
        next_id = top + 1
        taken: set[int] = set()
        out = []
        for i in np.flatnonzero(np.asarray(target) < 0):
            own = int(table.ids[i])
            if own in self._used or own in taken:
                own, next_id = next_id, next_id + 1
            taken.add(own)
            out.append(own)
        return np.array(out, np.int64)

    def data(self):
        order = np.argsort(self.ids, kind="stable")
        return LandmarkData(
            ids=self.ids[order],
            class_ids=self.classes[order].astype(np.uint8),
            point_sums=self.sums.reshape(len(self), 3)[order],
            num_points=self.points[order],
            observations=self.observations[order],
        )


def _table(rng, n, spread, step, offset=(0.0, 0.0, 0.0), classes=3):
    """n landmarks on a lattice of ``step`` meters (ties: equal distances, centers at exactly
    the radius) over ``spread`` meters, a few jittered; random sorted ids (collisions)."""
    lattice = rng.integers(0, max(1, int(spread / step)), (n, 3)).astype(np.float64) * step
    lattice[:, 2] *= 0.1
    jitter = np.where(rng.random((n, 1)) < 0.3, rng.normal(0, step / 3, (n, 3)), 0.0)
    centers = lattice + jitter + np.asarray(offset)
    points = rng.integers(1, 6, n).astype(np.int64)
    ids = np.sort(rng.choice(np.arange(1, 4 * n + 2), n, replace=False)).astype(np.int64)
    return LandmarkData(
        ids=ids,
        class_ids=rng.integers(1, classes + 1, n).astype(np.uint8),
        point_sums=centers * points[:, None],
        num_points=points,
        observations=rng.integers(1, 4, n).astype(np.int64),
    )


def _track(rng, table, k):
    rows = np.sort(rng.choice(len(table), min(k, len(table)), replace=False))
    return TrackState(
        table.ids[rows],
        table.class_ids[rows].astype(np.int64),
        table.centers[rows] + rng.normal(0, 0.05, (rows.size, 3)),
    )


def _fleet(rng, drives, per, spread, step):
    parts: list[PartitionLandmarks | LandmarkData] = []
    for d in range(drives):
        kind = rng.random()
        # on the lattice (ties between drives) for most drives
        offset = np.r_[rng.integers(-4, 5, 2) * spread / 4, 0.0]
        if rng.random() < 0.3:
            offset[:2] += rng.uniform(0, step, 2)
        if kind < 0.15:
            parts.append(LandmarkData.empty())
        elif kind < 0.5:  # a bare table: a drive of its own
            parts.append(_table(rng, int(rng.integers(1, per + 1)), spread, step, offset))
        else:  # a drive in chunks whose tracks continue across the borders
            for _ in range(int(rng.integers(1, 4))):
                t = _table(rng, int(rng.integers(1, per + 1)), spread, step, offset)
                entry = _track(rng, t, 3) if rng.random() < 0.8 else None
                exit_ = _track(rng, t, 3) if rng.random() < 0.8 else None
                parts.append(PartitionLandmarks(d, t, entry, exit_))
    return parts


def _same(parts, radius_m, monkeypatch):
    """The fold's results equal the reference's, with the default scan threshold and with
    every match through the hash; returns the merged table."""
    with monkeypatch.context() as m:
        m.setattr(fold, "_Accumulator", _ReferenceAccumulator)
        want, want_remaps = merge_landmark_tables(parts, radius_m)
    for hashed in (False, True):
        with monkeypatch.context() as m:
            if hashed:
                m.setattr(fold, "_SCAN_ROWS", 0)
                m.setattr(fold, "_SCAN_PER_ROW", 0)
            merged = _check(parts, radius_m, want, want_remaps)
    return merged


def _check(parts, radius_m, want, want_remaps):
    merged, remaps = merge_landmark_tables(parts, radius_m)
    for name in ("ids", "class_ids", "point_sums", "num_points", "observations"):
        got, ref = getattr(merged, name), getattr(want, name)
        assert got.dtype == ref.dtype and np.array_equal(got, ref), name
    assert len(remaps) == len(want_remaps)
    for got, ref in zip(remaps, want_remaps, strict=True):
        assert np.array_equal(got.old, ref.old) and np.array_equal(got.new, ref.new)
    return merged


@pytest.mark.parametrize("seed", range(40))
def test_the_fold_equals_the_reference(seed, monkeypatch):
    """Random fleets: landmarks seen again (matched, their centers moving across hash cells),
    ties of distance, colliding ids, empty tables, drives in chunks; dense and spread out."""
    rng = np.random.default_rng(seed)
    spread, step = [(2.0, 0.25), (6.0, 0.25), (30.0, 0.5), (4.0, 0.1)][seed % 4]
    parts = _fleet(rng, int(rng.integers(2, 40)), 12, spread, step)
    radius = [0.5, 0.25, 1.0][seed % 3]
    merged = _same(parts, radius, monkeypatch)
    if seed == 0:
        tables = [p.table if isinstance(p, PartitionLandmarks) else p for p in parts]
        assert 0 < len(merged) < sum(len(t) for t in tables)


def test_a_landmark_dragged_across_cells(monkeypatch):
    """A landmark matched again and again, each time by a heavier one 0.45 m further on: its
    center moves cell by cell (4 m, 4 cells of 1 m) and is still found where it went."""
    tables = []
    for k in range(10):
        points = np.array([10**k, 3], np.int64)
        centers = np.array([[0.45 * k, 0.0, 1.0], [-5.0 - k, 0.0, 1.0]])
        tables.append(
            LandmarkData(
                ids=np.array([1, 2], np.int64),
                class_ids=np.array([2, 2], np.uint8),
                point_sums=centers * points[:, None],
                num_points=points,
                observations=np.ones(2, np.int64),
            )
        )
    merged = _same(tables, 0.5, monkeypatch)
    assert merged.num_points.max() == sum(10**k for k in range(10))


def test_far_out_centers_and_a_changed_radius(monkeypatch):
    """Centers too far out to hash (kept aside, or every row searched), and one accumulator
    asked with two radii (the hash rebuilt): the reference's results."""
    rng = np.random.default_rng(5)
    far = _table(rng, 6, 2.0, 0.25, offset=(3e16, -2e16, 0.0))
    near = _table(rng, 6, 2.0, 0.25)
    _same([near, far, near, far, _table(rng, 5, 2.0, 0.25)], 0.5, monkeypatch)
    _same([far, near, far], 0.5, monkeypatch)
    monkeypatch.setattr(fold, "_SCAN_ROWS", 0)
    monkeypatch.setattr(fold, "_SCAN_PER_ROW", 0)
    acc, ref = fold._Accumulator(), _ReferenceAccumulator()
    tables = [_table(rng, 10, 3.0, 0.25) for _ in range(6)]
    for k, t in enumerate(tables):
        radius = 0.5 if k % 2 else 0.3
        got, want = acc.match(t, radius), ref.match(t, radius)
        assert np.array_equal(got, want)
        ids = acc.merge_ids(t, got)
        assert np.array_equal(ids, ref.merge_ids(t, want))
        assert np.array_equal(acc.add(t, got, ids), ref.add(t, want, ids))
    assert np.array_equal(acc.data().point_sums, ref.data().point_sums)


def test_the_fold_searches_only_near_landmarks(monkeypatch):
    """Disjoint drives (a fleet spread over a city, 20 landmarks each): past _SCAN_ROWS
    accumulated landmarks a drive's table is searched among the landmarks hashed near it,
    not among all of them (the search had grown with every drive folded: quadratic)."""
    drives, per = 600, 20
    parts = []
    for d in range(drives):
        base = np.array([(d % 100) * 200.0, (d // 100) * 200.0, 2.0])
        c = base + np.c_[np.arange(per) * 4.0, np.zeros(per), np.zeros(per)]
        points = np.full(per, 40, np.int64)
        table = LandmarkData(
            ids=np.arange(1, per + 1, dtype=np.int64),
            class_ids=np.full(per, 2, np.uint8),
            point_sums=c * 40,
            num_points=points,
            observations=np.full(per, 5, np.int64),
        )
        parts.append(PartitionLandmarks(d, table))
    found: list[int] = []
    original = fold._CenterIndex.near

    def spy(self, centers, classes):
        rows = original(self, centers, classes)
        found.append(-1 if rows is None else rows.size)
        return rows

    monkeypatch.setattr(fold._CenterIndex, "near", spy)
    merged, _ = merge_landmark_tables(parts, 0.5)
    assert len(merged) == drives * per
    scanned = fold._SCAN_ROWS // per  # drives matched by a scan of every row
    assert len(found) >= drives - scanned - 1
    assert min(found) >= 0 and max(found) <= per  # disjoint: at most its own few cells
