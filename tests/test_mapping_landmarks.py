"""Landmarks (SPEC 3): MAD filtering, centers, tracking, instance layer, re-association."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from mapping_helpers import reference_instances, reference_track, sign_scene, transform_rows
from uplam import UplamConfig
from uplam.data import Frame
from uplam.geometry import se3_from_se2
from uplam.mapping import AssociationCounts, AugmentedPoints, LandmarkTracker, MapBuilder
from uplam.mapping.landmarks import (
    FrameInstance,
    LandmarkData,
    consolidate_landmarks,
    extract_instances,
    greedy_match,
    merge_landmarks,
)

THINGS = (2, 3)


def instance_points(rng, n_inst=6, k=4):
    """Augmented points of several instances (two cameras), with range outliers."""
    rows = []
    for _ in range(n_inst):
        cam = int(rng.integers(0, 2))
        inst = int(rng.integers(1, 5))
        n = int(rng.integers(5, 30))
        center = rng.uniform(-20, 20, 3)
        pts = center + rng.normal(0, 0.2, (n, 3))
        out = rng.random(n) < 0.2
        pts[out] *= rng.uniform(1.5, 3.0, (out.sum(), 1))
        cls = rng.choice([2, 3, 0], size=n, p=[0.6, 0.3, 0.1])
        rows += [(p, c, cam, inst) for p, c in zip(pts, cls, strict=True)]
    # background without instances
    rows += [(rng.uniform(-20, 20, 3), 0, 0, 0) for _ in range(40)]
    pts = np.array([r[0] for r in rows], np.float32)
    labels = np.array([r[1] for r in rows])
    alpha = np.ones((len(rows), k), np.float32)
    alpha[np.arange(len(rows)), labels] = 5.0
    return AugmentedPoints(
        points=pts,
        alpha=alpha,
        uncertainty=(k / alpha.sum(axis=1)).astype(np.float32),
        instance=np.array([r[3] for r in rows], np.int32),
        log_odds=np.log(alpha / (alpha.sum(axis=1, keepdims=True) - alpha)).astype(np.float32),
        camera=np.array([r[2] for r in rows], np.int16),
        source_index=np.arange(len(rows), dtype=np.int64),
        cameras=("a", "b"),
        counts=AssociationCounts(total=len(rows), associated=len(rows)),
    )


@pytest.mark.parametrize("seed", range(5))
def test_instance_filtering_matches_reference(seed):
    rng = np.random.default_rng(seed)
    aug = instance_points(rng)
    pose = se3_from_se2(3.0, -1.0, 0.7)
    world = transform_rows(pose, aug.points)
    got = extract_instances(aug, pose, THINGS, mad_factor=1.5, min_points=10)
    labels = np.argmax(aug.alpha, axis=1)
    ref = reference_instances(aug.camera, aug.instance, labels, aug.points, world, THINGS, 1.5, 10)
    assert [(g.camera, g.instance) for g in got] == [r[0] for r in ref]
    assert len(ref) >= 1
    for g, (_, cls, center, kept) in zip(got, ref, strict=True):
        assert g.class_id == cls
        np.testing.assert_array_equal(g.point_index, kept)
        np.testing.assert_allclose(g.center, center, rtol=1e-5)


def test_mad_rejection_and_minimum_points():
    k = 4
    r = np.r_[np.full(12, 10.0), 10.1, 10.2, 30.0]  # median 10, MAD 0: only r == 10 stays
    pts = np.c_[r, np.zeros_like(r), np.zeros_like(r)].astype(np.float32)
    alpha = np.ones((r.size, k), np.float32)
    alpha[:, 2] = 4
    aug = AugmentedPoints(
        pts,
        alpha,
        np.full(r.size, 4 / 7, np.float32),
        np.full(r.size, 1, np.int32),
        alpha / 7,
        np.zeros(r.size, np.int16),
        np.arange(r.size),
        ("a",),
        AssociationCounts(),
    )
    (inst,) = extract_instances(aug, np.eye(4), THINGS, 1.5, 10)
    assert inst.num_points == 12 and inst.center[0] == pytest.approx(10.0)
    assert extract_instances(aug, np.eye(4), THINGS, 1.5, 13) == []


def test_match_radius_is_inclusive_and_same_class_only():
    here = np.zeros((1, 3))
    at_radius = np.array([[0.5, 0.0, 0.0]])
    assert greedy_match(here, np.array([2]), at_radius, np.array([2]), 0.5) == [(0, 0)]
    assert greedy_match(here, np.array([2]), at_radius * 1.001, np.array([2]), 0.5) == []
    assert greedy_match(here, np.array([2]), at_radius, np.array([3]), 0.5) == []


@pytest.mark.parametrize("seed", range(5))
def test_tracking_matches_reference(seed):
    rng = np.random.default_rng(seed)
    base = rng.uniform(-5, 5, (6, 3))
    classes = rng.choice([2, 3], 6)
    frames = []
    for _ in range(8):
        present = rng.random(6) < 0.7
        frames.append(
            [(int(classes[j]), base[j] + rng.normal(0, 0.25, 3)) for j in range(6) if present[j]]
        )
        base += rng.normal(0, 0.1, base.shape)
    tracker = LandmarkTracker(0.5)
    got = []
    for frame in frames:
        insts = [
            FrameInstance(c, np.asarray(x), np.zeros(0, np.int64), 0, i + 1)
            for i, (c, x) in enumerate(frame)
        ]
        got.append(tracker.update(insts).tolist())
    assert got == reference_track(frames, 0.5)
    assert all(len(set(ids)) == len(ids) for ids in got)  # unique within a frame


def sign_frames(n, rng, drive=0.2):
    frames = []
    for i in range(n):
        calib, per, pts = sign_scene(rng)
        pose = se3_from_se2(drive * i, 0.0, 0.0)
        frames.append((Frame(i, 0.1 * i, pts, calib, perception={"front": per}), pose))
    return frames


def test_sign_becomes_one_landmark_with_its_cells():
    rng = np.random.default_rng(0)
    b = MapBuilder()
    frames = sign_frames(4, rng, drive=0.0)
    for f, pose in frames:
        rep = b.integrate(f, None, pose)
        assert rep.instances == 1 and rep.instances_dropped == 0
    m = b.map
    table = m.landmarks
    assert len(table) == 1 and table.class_ids[0] == 2 and table.observations[0] == 4
    # sign at (12, 1, 1.5) in the LiDAR frame; LiDAR mounted at (0.5, 0, 1.7)
    np.testing.assert_allclose(table.centers[0], [12.5, 1.0, 3.2], atol=0.05)
    layers = m.layers()
    ids = np.unique(layers.instances)
    assert ids.tolist() == [0, 1]
    rows, cols = np.nonzero(layers.instances == 1)
    xs = (cols + layers.window.ix0 + 0.5) * m.resolution
    assert np.all(np.abs(xs - 12.5) < 0.3)  # the far outliers were rejected, not stored
    assert np.all(layers.classes[rows, cols] == 2)


def test_tracks_survive_an_empty_scan_but_not_a_scan_without_the_sign():
    rng = np.random.default_rng(1)
    (f0, _), (f1, _) = sign_frames(2, rng)
    b = MapBuilder()
    b.integrate(f0, None, np.eye(4))
    empty = Frame(9, 1.0, np.zeros((0, 3), np.float32), f0.calibration, perception=f0.perception)
    b.integrate(empty, None, np.eye(4))
    b.integrate(f1, None, np.eye(4))
    assert b.map.landmarks.ids.tolist() == [1]
    ground_only = Frame(10, 2.0, f0.points[:3000], f0.calibration, perception=f0.perception)
    b.integrate(ground_only, None, np.eye(4))
    b.integrate(f1, None, np.eye(4))
    assert b.map.landmarks.ids.tolist() == [1, 2]


def test_too_few_points_drop_the_instance_and_are_counted():
    rng = np.random.default_rng(2)
    calib, per, pts = sign_scene(rng, n_sign=9, n_outliers=0)
    cfg = UplamConfig()
    b = MapBuilder(cfg)
    rep = b.integrate(Frame(0, 0.0, pts, calib, perception={"front": per}), None, np.eye(4))
    assert rep.instances == 0 and rep.instances_dropped == 1
    assert len(b.map.landmarks) == 0 and b.map.layers().instances.max() == 0


def test_merge_reassociates_landmarks_and_renames_instances():
    rng = np.random.default_rng(3)
    frames = sign_frames(6, rng, drive=0.0)
    whole, a, bb = MapBuilder(), MapBuilder(), MapBuilder()
    for i, (f, pose) in enumerate(frames):
        whole.integrate(f, None, pose)
        (a if i < 3 else bb).integrate(f, None, pose)
    merged = a.map.merge(bb.map)
    assert merged.raw_cells().equals(whole.map.raw_cells())
    wt, mt = whole.map.landmarks, merged.landmarks
    assert mt.ids.tolist() == wt.ids.tolist() == [1]
    assert mt.observations.tolist() == [6]
    np.testing.assert_allclose(mt.centers, wt.centers, rtol=1e-12)
    for bad in (float("nan"), -1.0):
        with pytest.raises(ValueError, match="radius_m"):
            a.map.merge(bb.map, radius_m=bad)
        with pytest.raises(ValueError, match="radius_m"):
            a.map.consolidate_landmarks(radius_m=bad)


def test_merge_keeps_distinct_landmarks_apart():
    def data(ids, classes, centers, n=10):
        c = np.asarray(centers, float)
        return LandmarkData(
            np.asarray(ids, np.int64),
            np.asarray(classes, np.uint8),
            c * n,
            np.full(len(ids), n, np.int64),
            np.ones(len(ids), np.int64),
        )

    a = data([1, 2], [2, 3], [[0, 0, 0], [5, 0, 0]])
    b = data([1, 2, 3], [2, 2, 3], [[0.3, 0, 0], [5, 0, 0], [50, 0, 0]])
    merged, old, new = merge_landmarks(a, b, 0.5)
    # b1 matches a1; b2 (sign at a light's place) does not match a2; b3 is new
    assert dict(zip(old.tolist(), new.tolist(), strict=True)) == {1: 1, 2: 4, 3: 3}
    assert merged.ids.tolist() == [1, 2, 3, 4]
    np.testing.assert_allclose(merged.centers[0], [0.15, 0, 0])
    assert merged.observations.tolist() == [2, 1, 1, 1]
    assert merged.class_ids.tolist() == [2, 3, 3, 2]


def _landmarks(ids, classes, centers, n=10, observations=None):
    c = np.asarray(centers, float).reshape(-1, 3)
    obs = np.ones(len(ids), np.int64) if observations is None else observations
    return LandmarkData(
        np.asarray(ids, np.int64),
        np.asarray(classes, np.uint8),
        c * np.asarray(n, float).reshape(-1, 1),
        np.broadcast_to(np.asarray(n, np.int64), (len(ids),)).copy(),
        np.asarray(obs, np.int64),
    )


def reference_consolidation(data, radius):
    """Plain reference: the landmarks one at a time, in id order, merged with merge_landmarks."""
    acc, target = LandmarkData.empty(), {}
    for i in range(len(data)):
        one = LandmarkData(
            np.array([1], np.int64),
            data.class_ids[i : i + 1],
            data.point_sums[i : i + 1],
            data.num_points[i : i + 1],
            data.observations[i : i + 1],
        )
        acc, _, new = merge_landmarks(acc, one, radius)
        target[int(data.ids[i])] = int(new[0])
    return acc, target


def test_consolidation_joins_the_fragments_of_one_track():
    # a sign seen three times with breaks (ids 1, 3, 6), a light next to it, another sign 2 m
    # away (ids 2, 5), a light fragment 0.6 m off its light (kept apart)
    data = _landmarks(
        [1, 2, 3, 4, 5, 6, 7],
        [2, 2, 2, 3, 2, 2, 3],
        [[0, 0, 2], [2, 0, 2], [0.1, 0, 2], [0.2, 0, 2], [2.05, 0, 2], [0.05, 0.1, 2], [0.8, 0, 2]],
        n=[10, 20, 30, 10, 10, 40, 10],
        observations=np.array([1, 2, 3, 1, 1, 4, 1]),
    )
    out, old, new = consolidate_landmarks(data, 0.5)
    assert dict(zip(old.tolist(), new.tolist(), strict=True)) == {
        1: 1, 2: 2, 3: 1, 4: 3, 5: 2, 6: 1, 7: 4
    }  # fmt: skip
    assert out.ids.tolist() == [1, 2, 3, 4]
    assert out.class_ids.tolist() == [2, 2, 3, 3]
    assert out.num_points.tolist() == [80, 30, 10, 10]
    assert out.observations.tolist() == [8, 3, 1, 1]
    np.testing.assert_allclose(out.centers[0], [(0.1 * 30 + 0.05 * 40) / 80, 0.05, 2.0])
    ref, target = reference_consolidation(data, 0.5)
    assert target == dict(zip(old.tolist(), new.tolist(), strict=True))
    np.testing.assert_allclose(ref.point_sums, out.point_sums, rtol=1e-12)


def test_consolidation_of_nothing_and_bad_radius():
    out, old, new = consolidate_landmarks(LandmarkData.empty(), 0.5)
    assert len(out) == 0 and old.size == 0 and new.size == 0
    with pytest.raises(ValueError, match="radius_m"):
        consolidate_landmarks(LandmarkData.empty(), 0.0)


@pytest.mark.parametrize("seed", range(6))
def test_consolidation_matches_the_sequential_merge_reference(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    # clusters of fragments (spread ~0.2 m) around a few objects, two classes
    objects = rng.uniform(-3, 3, (max(1, n // 4), 3))
    pick = rng.integers(0, objects.shape[0], n)
    centers = objects[pick] + rng.normal(0, 0.2, (n, 3))
    classes = rng.integers(2, 4, n)
    counts = rng.integers(1, 50, n)
    data = _landmarks(np.sort(rng.choice(1000, n, replace=False)) + 1, classes, centers, counts)
    out, old, new = consolidate_landmarks(data, 0.5)
    ref, target = reference_consolidation(data, 0.5)
    assert dict(zip(old.tolist(), new.tolist(), strict=True)) == target
    np.testing.assert_array_equal(out.ids, ref.ids)
    np.testing.assert_array_equal(out.class_ids, ref.class_ids)
    np.testing.assert_array_equal(out.num_points, ref.num_points)
    np.testing.assert_array_equal(out.observations, ref.observations)
    np.testing.assert_allclose(out.point_sums, ref.point_sums, rtol=1e-12, atol=1e-12)
    # nothing lost; every landmark keeps its class
    assert out.num_points.sum() == data.num_points.sum()
    assert np.all(out.class_ids[new - 1] == data.class_ids)


def test_final_map_renames_the_instance_layer_and_keeps_the_cells():
    rng = np.random.default_rng(4)
    # the vehicle moves 0.2 m per frame; the sign is missed in the middle frame: two tracks
    (f0, p0), (f1, p1) = sign_frames(2, rng, drive=0.2)
    ground_only = Frame(5, 0.5, f0.points[:3000], f0.calibration, perception=f0.perception)
    frames = [(f0, p0), (ground_only, p0), (f1, p1)]
    b = MapBuilder()
    for f, pose in frames:
        b.integrate(f, None, pose)
    raw = b.map
    assert raw.landmarks.ids.tolist() == [1, 2]
    final = b.final_map()
    assert final.landmarks.ids.tolist() == [1]
    assert final.landmarks.observations.tolist() == [2]
    r0, r1 = raw.layers(), final.layers()
    assert set(np.unique(r0.instances).tolist()) == {0, 1, 2}
    np.testing.assert_array_equal(r1.instances, np.where(r0.instances > 0, 1, 0))
    np.testing.assert_array_equal(r1.classes, r0.classes)
    np.testing.assert_array_equal(r1.counts, r0.counts)
    assert b.map.landmarks.ids.tolist() == [1, 2]  # the builder keeps the tracker's ids
    off = MapBuilder(UplamConfig.model_validate({"landmarks": {"consolidate": False}}))
    for f, pose in frames:
        off.integrate(f, None, pose)
    assert off.final_map().landmarks.ids.tolist() == [1, 2]


def test_threads_share_one_builder_without_losing_or_doubling_frames():
    frames = sign_frames(16, np.random.default_rng(4), drive=0.0)
    serial = MapBuilder()
    for f, pose in frames:
        serial.integrate(f, None, pose)
    shared, errors, stop = MapBuilder(), [], threading.Event()

    def integrate(part):
        for f, pose in part:
            shared.integrate(f, None, pose)

    def snapshots():
        while not stop.is_set():
            try:
                snap = shared.map
                snap.layers()
                _ = snap.num_cells, shared.num_cells
            except Exception as exc:  # any error here is the finding
                errors.append(exc)

    reader = threading.Thread(target=snapshots)
    reader.start()
    try:
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(integrate, [frames[0::2], frames[1::2]]))
    finally:
        stop.set()
        reader.join()
    assert errors == []
    assert shared.map.raw_cells().equals(serial.map.raw_cells())
    kept = sum(r.instances for r in shared.reports)
    assert kept == 16 and int(shared.map.landmark_data.observations.sum()) == kept


def test_landmark_arrays_handed_out_are_read_only_and_not_shared():
    b = MapBuilder()
    for f, pose in sign_frames(2, np.random.default_rng(5), drive=0.0):
        b.integrate(f, None, pose)
    m = b.map
    copy = m.copy()
    with pytest.raises(ValueError, match="read-only"):
        m.landmark_data.num_points[0] = 999
    counts = np.array([7], np.int64)
    data = LandmarkData(
        np.array([1]), np.array([2], np.uint8), np.ones((1, 3)), counts, np.array([1])
    )
    counts[0] = 1
    assert data.num_points.tolist() == [7]
    assert copy.landmark_data.num_points.tolist() == m.landmark_data.num_points.tolist()


def test_builder_refuses_a_config_section():
    with pytest.raises(ValueError, match=r"config: expected a uplam\.config\.UplamConfig"):
        MapBuilder(UplamConfig().mapping)  # type: ignore[arg-type]


def _greedy_match_dense(ca, cla, cb, clb, radius_m):  # type: ignore[no-untyped-def]
    """Plain NumPy reference: every pair's distance, then greedy by (distance, i, j)."""
    ca, cb = np.asarray(ca, np.float64).reshape(-1, 3), np.asarray(cb, np.float64).reshape(-1, 3)
    if not len(ca) or not len(cb):
        return []
    with np.errstate(invalid="ignore", over="ignore"):
        d = np.sqrt(((ca[:, None, :] - cb[None, :, :]) ** 2).sum(axis=2))
        ok = (np.asarray(cla)[:, None] == np.asarray(clb)[None, :]) & (d <= radius_m)
    ii, jj = np.nonzero(ok)
    pairs, used_a, used_b = [], set(), set()
    for i, j in zip(*(a[np.lexsort((jj, ii, d[ii, jj]))] for a in (ii, jj)), strict=True):
        if i not in used_a and j not in used_b:
            used_a.add(int(i))
            used_b.add(int(j))
            pairs.append((int(i), int(j)))
    return pairs


@pytest.mark.parametrize("seed", range(40))
def test_greedy_match_equals_the_all_pairs_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    radius = float(rng.choice([0.05, 0.5, 1.0, 3.0]))
    offset = rng.choice([0.0, -250.0, 5.4e6])  # UTM-sized world coordinates too
    na, nb = (int(v) for v in rng.integers(0, 120, 2))
    # clusters a few radii wide, so most tables have pairs, near misses and ties
    hubs = rng.uniform(-20, 20, (6, 3))
    ca = hubs[rng.integers(0, 6, na)] + rng.normal(0, radius, (na, 3)) + offset
    cb = hubs[rng.integers(0, 6, nb)] + rng.normal(0, radius, (nb, 3)) + offset
    if nb and na:
        cb[: nb // 4] = ca[rng.integers(0, na, nb // 4)]  # exact duplicates: distance ties
        cb[nb // 4 : nb // 2, :2] = ca[rng.integers(0, na, nb // 2 - nb // 4), :2] + radius
    if seed % 5 == 0 and na > 3 and nb > 3:
        ca[0] = np.nan
        cb[1] = np.inf
        ca[2] = cb[2] = 1e300  # beyond the hash's cells: paired with everything
        ca[3] = [1e300, 1e300 + 1e284, 0.0]
    cla = rng.integers(0, 3, na)
    clb = rng.integers(0, 3, nb)
    got = greedy_match(ca, cla, cb, clb, radius)
    assert got == _greedy_match_dense(ca, cla, cb, clb, radius)
    assert len({i for i, _ in got}) == len(got) == len({j for _, j in got})


def test_greedy_match_of_large_tables_needs_no_all_pairs_array() -> None:
    # 60,000 x 60,000 float64 distances would be 28.8 GB; the hash needs the pairs only
    rng = np.random.default_rng(7)
    n = 60_000
    ca = np.c_[rng.uniform(0, 20_000, (n, 2)), np.full(n, 2.0)]
    cb = ca + rng.normal(0, 0.05, ca.shape)
    classes = rng.integers(2, 4, n)
    pairs = greedy_match(ca, classes, cb, classes, 0.5)
    assert len(pairs) >= 0.99 * n
    assert all(i == j for i, j in pairs[:1000])
