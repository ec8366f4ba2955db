"""Copy-on-write grids: copies, snapshots, merged and consolidated maps stay independent.

The grid's tiles are shared between a map and its copies until one of them changes a tile
(rust/core/src/grid/panoptic.rs); these tests check that sharing never shows: whatever is done
to one map, every other map keeps its cells bit for bit.
"""

from __future__ import annotations

import numpy as np

from mapping_helpers import sign_scene
from uplam import _core
from uplam.data import Frame
from uplam.geometry import se3_from_se2
from uplam.mapping import MapBuilder, PanopticMap


def sign_frames(n, rng, drive=0.2, start=0):
    frames = []
    for i in range(start, start + n):
        calib, per, pts = sign_scene(rng)
        pose = se3_from_se2(drive * i, 0.0, 0.0)
        frames.append((Frame(i, 0.1 * i, pts, calib, perception={"front": per}), pose))
    return frames


def two_track_builder(rng) -> MapBuilder:
    """A builder whose landmark tracks consolidate into one (the sign is missed in the middle
    frame), so final_map renames ids in the instance layer."""
    (f0, p0), (f1, p1) = sign_frames(2, rng)
    ground_only = Frame(5, 0.5, f0.points[:3000], f0.calibration, perception=f0.perception)
    b = MapBuilder()
    for f, pose in [(f0, p0), (ground_only, p0), (f1, p1)]:
        b.integrate(f, None, pose)
    return b


def test_final_map_and_builder_map_stay_independent():
    rng = np.random.default_rng(4)
    b = two_track_builder(rng)
    snapshot = b.map
    saved = snapshot.raw_cells()
    final = b.final_map()
    final_saved = final.raw_cells()
    # consolidation renamed ids in the final map only
    assert set(np.unique(saved.instances).tolist()) == {0, 1, 2}
    assert set(np.unique(final_saved.instances).tolist()) == {0, 1}
    assert b.map.raw_cells().equals(saved)
    assert snapshot.raw_cells().equals(saved)
    # more frames into the builder change neither the snapshot nor the final map
    for f, pose in sign_frames(3, rng, start=10):
        b.integrate(f, None, pose)
    later = b.map.raw_cells()
    assert later.counts.sum() > saved.counts.sum()
    assert snapshot.raw_cells().equals(saved)
    assert final.raw_cells().equals(final_saved)
    assert b.map.num_cells == len(later.counts)
    assert snapshot.num_cells == len(saved.counts)
    # a second final map consolidates the later state; the first stays as it was
    assert b.final_map().num_cells == b.map.num_cells
    assert final.raw_cells().equals(final_saved)


def test_copies_merges_and_snapshots_leave_each_other_unchanged():
    rng = np.random.default_rng(7)
    a, other = MapBuilder(), MapBuilder()
    for f, pose in sign_frames(3, rng):
        a.integrate(f, None, pose)
    for f, pose in sign_frames(2, rng, drive=0.5, start=20):
        other.integrate(f, None, pose)
    m, o = a.map, other.map
    m_saved, o_saved = m.raw_cells(), o.raw_cells()
    c = m.copy()
    assert c.raw_cells().equals(m_saved)
    # a shared tile counts in every map that holds it (vector capacities may differ)
    assert abs(c.memory_bytes - m.memory_bytes) < 0.01 * m.memory_bytes
    assert c.num_cells == m.num_cells
    merged = m.merge(o)
    assert merged.num_cells >= m.num_cells
    consolidated = merged.consolidate_landmarks()
    assert m.raw_cells().equals(m_saved)
    assert o.raw_cells().equals(o_saved)
    assert c.raw_cells().equals(m_saved)
    merged_saved = merged.raw_cells()
    # the merge equals the merge into a map rebuilt from the raw cells (no sharing)
    rebuilt = PanopticMap.from_raw_cells(
        m_saved, m.taxonomy, m.resolution, m.tile_size, landmarks=m.landmark_data
    )
    assert rebuilt.merge(o).raw_cells().equals(merged_saved)
    # integrating into the builder after the snapshot changes no map taken from it
    for f, pose in sign_frames(2, rng, start=30):
        a.integrate(f, None, pose)
    for mm, saved in [(m, m_saved), (c, m_saved), (o, o_saved), (merged, merged_saved)]:
        assert mm.raw_cells().equals(saved)
    assert consolidated.num_cells == merged.num_cells


def test_grid_copy_then_remap_or_integrate_leaves_the_original():
    g = _core.PanopticGrid(0.5, 4, 2)
    n = 40
    pts = np.c_[np.arange(n) * 0.55 + 0.1, np.zeros(n), np.zeros(n)].astype(np.float32)
    alpha = np.full((n, 2), 2.0, np.float32)
    log_odds = np.zeros((n, 2), np.float32)
    ids = np.where(np.arange(n) % 7 == 0, 3, 0).astype(np.int32)
    g.integrate(pts, np.eye(4), alpha, log_odds, ids, 0.0)
    raw = g.raw()
    c = g.copy()
    c.remap_instances(np.array([3], np.int32), np.array([8], np.int32))
    assert set(np.unique(c.raw()["instances"]).tolist()) == {0, 8}
    c.integrate(pts + np.float32(1.0), np.eye(4), alpha, log_odds, None, 1.0)
    assert c.num_cells > g.num_cells
    for name, arr in g.raw().items():
        np.testing.assert_array_equal(arr, raw[name], err_msg=name)
    assert g.num_cells == len(raw["counts"])
