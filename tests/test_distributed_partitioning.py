"""The partitioned build in this process (no dask): partitions, the landmark fold, the
block-wise merge, against the single-process MapBuilder."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from distributed_helpers import (
    LOADER,
    FleetDriveLoader,
    assert_same_map,
    make_drive,
    match_landmarks,
    reference_map,
)
from uplam.config import UplamConfig
from uplam.distributed import (
    DriveSpec,
    TileStore,
    TileStoreError,
    build_map,
    merge_landmark_tables,
    plan_partitions,
)
from uplam.distributed.landmarks import LandmarkRemap
from uplam.distributed.partial import GridSpec, build_partial, group_by_block, merge_raw
from uplam.mapping.landmarks import LandmarkData, merge_landmarks


def _cfg(chunk=5, block=1, fan=2):
    return UplamConfig().with_overrides(
        [
            f"distributed.chunk_frames={chunk}",
            f"distributed.block_tiles={block}",
            f"distributed.merge_fan_in={fan}",
        ]
    )


@pytest.fixture
def drive(tmp_path):
    return make_drive(tmp_path)


def test_import_needs_neither_dask_nor_zarr():
    code = (
        "import sys, uplam.distributed, uplam.cli.app, uplam.mapping; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed', 'zarr')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_plan_partitions_chunks_every_drive_in_order(drive):
    a = DriveSpec(str(drive), dataloader=LOADER, options={"frames": 12}).resolved()
    b = DriveSpec(str(drive), dataloader=LOADER, options={"frames": 7}, start=2).resolved()
    parts = plan_partitions([a, b], 5)
    assert [(p.drive, p.start, p.stop) for p in parts] == [
        (0, 0, 5),
        (0, 5, 10),
        (0, 10, 12),
        (1, 2, 7),
    ]
    assert [p.index for p in parts] == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="chunk_frames"):
        plan_partitions([a], 0)


def test_drive_spec_validation(drive):
    with pytest.raises(ValueError, match="JSON"):
        DriveSpec(str(drive), options={"x": object()})
    with pytest.raises(ValueError, match="frame range"):
        DriveSpec(str(drive), start=5, stop=2)
    with pytest.raises(ValueError, match="poses"):
        DriveSpec(str(drive), poses=np.zeros((3, 3)))
    spec = DriveSpec(
        str(drive), dataloader=LOADER, options={"frames": 6}, poses=np.zeros((2, 4, 4))
    )
    with pytest.raises(ValueError, match=r"2 poses given for frames 0\.\.6"):
        spec.resolved()
    with pytest.raises(ImportError, match="no_such_module"):
        DriveSpec(str(drive), dataloader="no_such_module:Loader").resolved()
    with pytest.raises(KeyError, match="unknown dataloader"):
        DriveSpec(str(drive), dataloader="nope").resolved()


@pytest.mark.parametrize(("chunk", "block", "fan"), [(1, 1, 2), (5, 1, 2), (7, 2, 3), (100, 8, 4)])
def test_in_process_build_equals_single_process(drive, chunk, block, fan):
    cfg = _cfg(chunk, block, fan)
    ds = FleetDriveLoader(drive, frames=20)
    ref = reference_map([ds], cfg)
    result = build_map([DriveSpec(str(drive), dataloader=LOADER, options={"frames": 20})], cfg)
    # one drive, static landmarks: tracking across the chunk borders is unambiguous, so even
    # the ids equal the single-process ones
    assert_same_map(ref, result.map, same_ids=True)
    assert result.partitions == -(-20 // chunk)
    assert result.counters["frames"] == 20
    np.testing.assert_array_equal(result.reports["index"], np.arange(20))
    assert result.reports["integrated"].sum() == result.counters["integrated"]


def test_two_overlapping_drives(tmp_path):
    cfg = _cfg(4, 1, 2)
    a, b = make_drive(tmp_path, "a"), make_drive(tmp_path, "b")
    opts_b = {"frames": 14, "seed": 1, "x0": 5.0, "y0": 0.4, "t0": 100.0}
    ref = reference_map([FleetDriveLoader(a, frames=14), FleetDriveLoader(b, **opts_b)], cfg)
    result = build_map(
        [
            DriveSpec(str(a), dataloader=LOADER, options={"frames": 14}),
            DriveSpec(str(b), dataloader=LOADER, options=opts_b),
        ],
        cfg,
    )
    assert_same_map(ref, result.map)
    # both drives saw some landmarks: they were associated across the drives
    lone = reference_map([FleetDriveLoader(a, frames=14)], cfg)
    assert len(result.landmarks) < len(lone.landmarks) + len(
        reference_map([FleetDriveLoader(b, **opts_b)], cfg).landmarks
    )
    assert set(result.reports["drive"].tolist()) == {0, 1}


def test_poses_given_with_the_drive(drive):
    cfg = _cfg(3)
    ds = FleetDriveLoader(drive, frames=8)
    shifted = ds.gt_poses.copy()
    shifted[:, 0, 3] += 10.0
    result = build_map(
        [
            DriveSpec(
                str(drive),
                dataloader=LOADER,
                options={"frames": 8},
                poses=shifted[2:6],
                start=2,
                stop=6,
            )
        ],
        cfg,
    )
    from uplam.mapping import MapBuilder

    builder = MapBuilder(cfg)
    for i in range(2, 6):
        builder.integrate(ds[i], pose_world_vehicle=shifted[i])
    assert_same_map(builder.final_map(), result.map, same_ids=True)


def _table(rows):
    """rows: (id, class, center, num_points, observations)."""
    return LandmarkData(
        ids=np.array([r[0] for r in rows], np.int64),
        class_ids=np.array([r[1] for r in rows], np.uint8),
        point_sums=np.array([np.asarray(r[2]) * r[3] for r in rows], np.float64).reshape(-1, 3),
        num_points=np.array([r[3] for r in rows], np.int64),
        observations=np.array([r[4] for r in rows], np.int64),
    )


def test_landmark_fold_across_drives_follows_merges_ids():
    t1 = _table([(1, 2, (0, 0, 2), 10, 1), (2, 3, (5, 0, 2), 10, 2)])
    t2 = _table([(1, 3, (5.2, 0, 2), 30, 3), (2, 2, (9, 0, 2), 10, 1), (3, 2, (0.3, 0, 2), 10, 1)])
    merged, remaps = merge_landmark_tables([t1, t2], 0.5)
    # t2's unmatched id 2 is taken by t1: it gets the next id above both tables, 4
    np.testing.assert_array_equal(merged.ids, [1, 2, 4])
    np.testing.assert_array_equal(merged.class_ids, [2, 3, 2])
    np.testing.assert_array_equal(merged.observations, [2, 5, 1])
    np.testing.assert_array_equal(merged.num_points, [20, 40, 10])
    np.testing.assert_allclose(merged.centers[1], [(5 * 10 + 5.2 * 30) / 40, 0, 2])
    np.testing.assert_array_equal(remaps[0].new, [1, 2])
    np.testing.assert_array_equal(remaps[1].old, [1, 2, 3])
    np.testing.assert_array_equal(remaps[1].new, [2, 4, 1])
    # the same table as PanopticMap.merge (greedy, same class, radius; the same ids), so a
    # consolidation of either gives the same landmarks
    by_merge, _, new = merge_landmarks(t1, t2, 0.5)
    match_landmarks(by_merge, merged)
    np.testing.assert_array_equal(by_merge.ids, merged.ids)
    np.testing.assert_array_equal(new, remaps[1].new)


def test_landmark_fold_single_table_and_empty():
    t = _table([(1, 2, (0, 0, 0), 12, 1), (2, 2, (3, 0, 0), 12, 1)])
    merged, remaps = merge_landmark_tables([t], 0.5)
    np.testing.assert_array_equal(merged.ids, t.ids)
    np.testing.assert_array_equal(remaps[0].old, remaps[0].new)
    merged, remaps = merge_landmark_tables([LandmarkData.empty(), LandmarkData.empty()], 0.5)
    assert len(merged) == 0 and all(r.old.size == 0 for r in remaps)
    with pytest.raises(ValueError, match="radius_m"):
        merge_landmark_tables([t], 0.0)


def test_landmark_remap_apply():
    remap = LandmarkRemap(np.array([1, 4], np.int32), np.array([7, 2], np.int32))
    np.testing.assert_array_equal(remap.apply(np.array([0, 4, 1, 0], np.int32)), [0, 2, 7, 0])
    with pytest.raises(ValueError, match="landmark id 3"):
        remap.apply(np.array([3], np.int32))
    with pytest.raises(ValueError, match="landmark id 1"):
        LandmarkRemap.identity(np.zeros(0)).apply(np.array([1], np.int32))


def test_group_by_block_and_merge_raw(drive):
    cfg = _cfg()
    m = reference_map([FleetDriveLoader(drive, frames=6)], cfg)
    grid = GridSpec(0.1, 64, 4, 2)
    raw, blocks, offsets = group_by_block(m.raw_cells(), grid)
    span = grid.block_cells
    for b in range(blocks.shape[0]):
        rows = slice(offsets[b], offsets[b + 1])
        assert np.all(np.floor_divide(raw.ix[rows], span) == blocks[b, 0])
        assert np.all(np.floor_divide(raw.iy[rows], span) == blocks[b, 1])
    assert offsets[-1] == len(raw) == m.num_cells
    # merging the blocks back gives the map's cells, sorted by (iy, ix)
    assert merge_raw(grid, [raw]).equals(m.raw_cells())
    assert len(merge_raw(grid, [])) == 0


def test_loader_defined_in_a_function_is_refused(tmp_path):
    class LocalLoader(FleetDriveLoader):
        name = "local"

    # a worker imports loaders by module and name; this one has no importable name
    with pytest.raises(ValueError, match="top level"):
        DriveSpec(str(tmp_path), dataloader="local").resolved(
            registry=_registry_with("local", LocalLoader)
        )


def _registry_with(name, loader):
    from uplam.data.registry import DataloaderRegistry

    reg = DataloaderRegistry({})
    reg.register(name, loader)
    return reg


def test_tracker_state_is_readable(drive):
    from uplam.mapping import MapBuilder

    ds = FleetDriveLoader(drive, frames=3)
    builder = MapBuilder()
    ids, classes, centers = builder.tracker.previous
    assert ids.shape == (0,) and centers.shape == (0, 3)
    builder.integrate(ds[0])
    ids, classes, centers = builder.tracker.previous
    table = builder.map.landmark_data
    assert ids.size > 0 and set(ids.tolist()) <= set(table.ids.tolist())
    np.testing.assert_array_equal(classes, table.class_ids[np.searchsorted(table.ids, ids)])
    ids[:] = 99  # a copy: the tracker is unchanged
    assert 99 not in builder.tracker.previous[0]


@pytest.mark.parametrize("chunk", [1, 4, 9, 40])
def test_landmarks_do_not_depend_on_the_chunking(drive, chunk):
    # 40 frames: landmarks leave the view and come back (tracks break and restart), frame 12
    # has no points (tracks go on) and frame 20 no landmark (tracks end): the table must
    # still equal MapBuilder's, ids included, for every cut
    opts = {"frames": 40, "empty_frames": [12], "bare_frames": [20]}
    cfg = _cfg(chunk, 2, 3)
    ref = reference_map([FleetDriveLoader(drive, **opts)], cfg)
    result = build_map([DriveSpec(str(drive), dataloader=LOADER, options=opts)], cfg)
    assert_same_map(ref, result.map, same_ids=True)


def _state(ids, classes, centers):
    from uplam.distributed import TrackState

    return TrackState(np.array(ids), np.array(classes), np.array(centers, float).reshape(-1, 3))


def test_track_continuation_rules():
    from uplam.distributed import PartitionLandmarks

    a = (0.0, 0.0, 2.0)
    near = (0.2, 0.0, 2.0)
    t0 = _table([(1, 2, a, 10, 3)])
    t1 = _table([(1, 2, near, 10, 2)])
    # continued: the entry of chunk 1 matches the exit of chunk 0
    p0 = PartitionLandmarks(0, t0, _state([1], [2], [a]), _state([1], [2], [a]))
    p1 = PartitionLandmarks(0, t1, _state([1], [2], [near]), _state([1], [2], [near]))
    merged, remaps = merge_landmark_tables([p0, p1], 0.5)
    assert len(merged) == 1 and merged.observations[0] == 5
    # a chunk without associated points in between passes the exit on
    idle = PartitionLandmarks(0, LandmarkData.empty(), None, None)
    merged, _ = merge_landmark_tables([p0, idle, p1], 0.5)
    assert len(merged) == 1
    # a chunk whose entry frame had no instances ends the tracks: a new landmark, even though
    # it is within the radius (the single-process tracker does the same)
    ended = PartitionLandmarks(0, LandmarkData.empty(), _state([], [], []), _state([], [], []))
    merged, remaps = merge_landmark_tables([p0, ended, p1], 0.5)
    assert len(merged) == 2
    np.testing.assert_array_equal(remaps[2].new, [2])
    # another drive is associated by center instead
    other = PartitionLandmarks(1, t1, _state([1], [2], [near]), _state([1], [2], [near]))
    merged, _ = merge_landmark_tables([p0, ended, p1, other], 0.5)
    assert len(merged) == 2 and merged.observations.sum() == 3 + 2 + 2
    with pytest.raises(ValueError, match="consecutive"):
        merge_landmark_tables([p0, other, p1], 0.5)
    bad = PartitionLandmarks(0, t1, _state([7], [2], [near]), None)
    with pytest.raises(ValueError, match="missing"):
        merge_landmark_tables([p0, bad], 0.5)


def test_store_build_uses_and_removes_scratch_files(drive, tmp_path):
    pytest.importorskip("zarr")
    cfg = _cfg(4, 1, 2)
    ref = reference_map([FleetDriveLoader(drive, frames=10)], cfg)
    spec = DriveSpec(str(drive), dataloader=LOADER, options={"frames": 10})
    result = build_map([spec], cfg, store=tmp_path / "m.zarr")
    assert_same_map(ref, result.store.load(), same_ids=True)
    assert not (tmp_path / "m.zarr.partials").exists()
    # a build failing while building partial maps removes its scratch files and writes no
    # store (the store is created once every partial map exists)
    bad = DriveSpec(
        str(drive),
        dataloader=LOADER,
        options={"frames": 10, "fail_once": str(tmp_path / "f"), "fault_at": 6},
    )
    with pytest.raises(OSError, match="transient"):
        build_map([bad], cfg, store=tmp_path / "n.zarr")
    assert not (tmp_path / "n.zarr.partials").exists()
    with pytest.raises(FileExistsError):
        build_map([spec], cfg, store=tmp_path / "m.zarr")
    again = build_map([spec], cfg, store=tmp_path / "m.zarr", overwrite=True)
    assert again.store.num_cells == ref.num_cells
    with pytest.raises(TileStoreError, match="no such tile store"):
        TileStore(tmp_path / "n.zarr")


def test_partial_file_round_trip_and_errors(drive, tmp_path):
    from uplam.distributed.partial import read_partial_block, write_partial_file

    cfg = _cfg(10, 1, 2)
    spec = DriveSpec(str(drive), dataloader=LOADER, options={"frames": 5}).resolved()
    partial = build_partial(plan_partitions([spec], 10)[0], cfg.model_dump(mode="json"))
    path = write_partial_file(partial, tmp_path / "p.npz")
    for b in range(partial.blocks.shape[0]):
        block = (int(partial.blocks[b, 0]), int(partial.blocks[b, 1]))
        assert read_partial_block(path, block).equals(partial.block_rows(block))
    with pytest.raises(ValueError, match="not in this partial map"):
        read_partial_block(path, (10**6, 0))
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        read_partial_block(path, block)
    with pytest.raises(FileNotFoundError, match="missing"):
        read_partial_block(tmp_path / "nope.npz", block)


def test_relative_paths_become_absolute(drive, tmp_path, monkeypatch):
    monkeypatch.chdir(drive.parent)
    resolved = DriveSpec(drive.name, dataloader=LOADER, options={"frames": 2}).resolved()
    assert resolved.path == str(drive.resolve())


def test_build_map_bad_arguments(drive, tmp_path):
    spec = DriveSpec(str(drive), dataloader=LOADER, options={"frames": 2})
    with pytest.raises(ValueError, match="at least one drive"):
        build_map([])
    with pytest.raises(ValueError, match="either client or scheduler"):
        build_map([spec], client=object(), scheduler="local")
    with pytest.raises(FileNotFoundError):
        build_map([DriveSpec(str(tmp_path / "no-such-drive"))])


def test_build_map_bad_scheduler_and_store(drive, tmp_path):
    pytest.importorskip("distributed")
    pytest.importorskip("zarr")
    spec = DriveSpec(str(drive), dataloader=LOADER, options={"frames": 2})
    with pytest.raises(ValueError, match="scheduler: expected 'local' or an address"):
        build_map([spec], scheduler="nowhere")
    with pytest.raises(ValueError, match="workers: must be >= 1"):
        build_map([spec], scheduler="local", workers=0)
    (tmp_path / "taken.zarr").mkdir()
    with pytest.raises(FileExistsError, match="already exists"):
        build_map([spec], store=tmp_path / "taken.zarr")


def test_gnss_drives_are_reopened_in_the_first_drives_world_frame():
    from uplam.distributed.drives import ResolvedDrive, share_world_frame

    def drive(path, origin, options=None):
        return ResolvedDrive(
            path, "m:C", dict(options or {}), "precomputed", "cpu", None, 0, 5, True, origin
        )

    a, b = (49.0, 8.4, 110.0), (49.01, 8.41, 112.0)
    plain = drive("p", None)
    out = share_world_frame(
        [plain, drive("a", a), drive("b", b), drive("c", b, {"origin": [0, 0, 0]})]
    )
    assert out[0] is plain and out[1].options == {}
    assert out[2].options == {"origin": list(a)} and out[2].geo_origin == a
    assert out[3].options == {"origin": [0, 0, 0]}  # an explicit origin stays
    same = [drive("a", a), drive("a2", a)]
    assert share_world_frame(same) == same


def _assert_identical(a, b):
    """The same cells, bit for bit, and the same landmark table, ids included."""
    ra, rb = a.raw_cells(), b.raw_cells()
    for name in ra.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name), err_msg=name)
    la, lb = a.landmark_data, b.landmark_data
    np.testing.assert_array_equal(la.ids, lb.ids)
    np.testing.assert_array_equal(la.class_ids, lb.class_ids)
    np.testing.assert_array_equal(la.num_points, lb.num_points)
    np.testing.assert_allclose(la.point_sums, lb.point_sums, rtol=1e-12)


def test_partials_dir_holds_the_partial_map_files(tmp_path, monkeypatch):
    import uplam.distributed.partial as partial_mod

    a, b = make_drive(tmp_path, "a"), make_drive(tmp_path, "b")
    specs = [
        DriveSpec(str(a), dataloader=LOADER, options={"frames": 10}),
        DriveSpec(str(b), dataloader=LOADER, options={"frames": 7, "seed": 1, "x0": 3.0}),
    ]
    cfg = _cfg(4, 1, 2)
    in_memory = build_map(specs, cfg)
    written = []
    original = partial_mod.write_partial_file

    def spy(partial, path):
        written.append(Path(path))
        assert Path(path).parent.parent == tmp_path / "scratch"
        return original(partial, path)

    monkeypatch.setattr(partial_mod, "write_partial_file", spy)
    (tmp_path / "scratch").mkdir()
    from_files = build_map(specs, cfg, partials_dir=tmp_path / "scratch")
    assert len(written) == from_files.partitions == 3 + 2
    assert written[0].parent.name.startswith(".partials-")
    assert list((tmp_path / "scratch").iterdir()) == []  # the build's folder is removed
    _assert_identical(in_memory.map, from_files.map)
    with pytest.raises(FileNotFoundError, match="partials_dir"):
        build_map(specs, cfg, partials_dir=tmp_path / "missing")


def _fleet(tmp_path, bad_options):
    a, bad, b = (make_drive(tmp_path, n) for n in ("a", "bad", "b"))
    good_a = DriveSpec(str(a), dataloader=LOADER, options={"frames": 10})
    good_b = DriveSpec(str(b), dataloader=LOADER, options={"frames": 7, "seed": 1, "x0": 3.0})
    broken = DriveSpec(str(bad), dataloader=LOADER, options={"frames": 9, **bad_options})
    return good_a, broken, good_b


@pytest.mark.parametrize(
    "bad_options", [{"broken_at": 5}, {"broken_open": True}], ids=["frame", "open"]
)
def test_skip_bad_drives_gives_the_map_of_the_other_drives(tmp_path, bad_options):
    from uplam.distributed.build import SkippedDrive, failed_part_way

    good_a, broken, good_b = _fleet(tmp_path, bad_options)
    cfg = _cfg(4, 1, 2)
    with pytest.raises(ValueError, match="test fault"):
        build_map([good_a, broken, good_b], cfg)  # without the option: as before
    expected = build_map([good_a, good_b], cfg)
    for partials_dir in (None, tmp_path):
        got = build_map(
            [good_a, broken, good_b], cfg, skip_bad_drives=True, partials_dir=partials_dir
        )
        assert got.skipped == (SkippedDrive(1, broken.path, got.skipped[0].reason),)
        assert "test fault" in got.skipped[0].reason
        _assert_identical(expected.map, got.map)
        assert sorted(set(got.reports["drive"].tolist())) == [0, 2]  # indices as given
        assert got.counters == expected.counters
    # the configuration's switch does the same
    on = cfg.with_overrides(["distributed.skip_bad_drives=true"])
    assert len(build_map([good_a, broken, good_b], on).skipped) == 1
    with pytest.raises(ValueError, match="every drive was skipped") as info:
        build_map([broken], on)
    assert failed_part_way(info.value)


def test_skip_bad_drives_into_a_store(tmp_path):
    pytest.importorskip("zarr")
    good_a, broken, good_b = _fleet(tmp_path, {"broken_at": 8})
    cfg = _cfg(4, 1, 2)
    expected = build_map([good_a, good_b], cfg)
    got = build_map([good_a, broken, good_b], cfg, skip_bad_drives=True, store=tmp_path / "m.zarr")
    assert [s.drive for s in got.skipped] == [1]
    _assert_identical(expected.map, got.store.load())
    assert not any(".partials" in p.name for p in tmp_path.iterdir())


def test_skip_bad_drives_retries_a_transient_error_first(drive, tmp_path):
    cfg = _cfg(4, 1, 2)
    spec = DriveSpec(str(drive), dataloader=LOADER, options={"frames": 10})
    flaky = DriveSpec(
        str(drive),
        dataloader=LOADER,
        options={"frames": 10, "fail_once": str(tmp_path / "f"), "fault_at": 6},
    )
    got = build_map([flaky], cfg, skip_bad_drives=True)
    assert (tmp_path / "f").exists() and got.skipped == ()
    _assert_identical(build_map([spec], cfg).map, got.map)


def test_the_same_drive_through_another_path_is_refused(tmp_path):
    import os

    a = make_drive(tmp_path, "a")
    (a / "meta.json").write_text("{}")
    # a folder of hard links to a's files (cp -al): another folder, the same meta.json
    linked = tmp_path / "linked"
    linked.mkdir()
    for f in a.iterdir():
        os.link(f, linked / f.name)
    # a copy of meta.json alone is not recognised (see below for a drive folder's recording)
    copy = make_drive(tmp_path, "copy")
    (copy / "meta.json").write_text("{}")
    (tmp_path / "alias").symlink_to(a)

    def spec(path, start=0, stop=None):
        return DriveSpec(
            str(path), dataloader=LOADER, options={"frames": 6}, start=start, stop=stop
        )

    cfg = _cfg(4, 1, 2)
    for other in (linked, tmp_path / "alias"):
        with pytest.raises(ValueError, match="counted twice"):
            build_map([spec(a), spec(other)], cfg)
    with pytest.raises(ValueError, match=f"the same drive as {a}"):
        build_map([spec(a), spec(linked)], cfg)
    # disjoint frame ranges of the same drive through either path are fine, and so is a copy
    assert build_map([spec(a, 0, 3), spec(linked, 3)], cfg).counters["frames"] == 6
    assert build_map([spec(a), spec(copy)], cfg).counters["frames"] == 12
    # a copy of a drive folder's recording (meta.json, timestamps.txt and the first scan
    # alike) is the same drive; another first scan (or other timestamps) is another recording
    for folder in (a, copy):
        (folder / "timestamps.txt").write_text("0.0\n0.1\n")
        (folder / "lidar").mkdir()
        (folder / "lidar" / "000000.bin").write_bytes(bytes(range(64)))
        (folder / "lidar" / "000001.bin").write_bytes(b"other")
    with pytest.raises(ValueError, match=f"the same drive as {a}"):
        build_map([spec(a), spec(copy)], cfg)
    (copy / "lidar" / "000000.bin").write_bytes(bytes(range(1, 65)))
    assert build_map([spec(a), spec(copy)], cfg).counters["frames"] == 12
    (copy / "lidar" / "000000.bin").write_bytes(bytes(range(64)))
    (copy / "timestamps.txt").write_text("5.0\n5.1\n")
    assert build_map([spec(a), spec(copy)], cfg).counters["frames"] == 12


def test_one_registry_per_build(tmp_path, monkeypatch):
    from uplam.data import registry

    monkeypatch.setitem(registry.BUILTIN_DATALOADERS, "fleet-drive", LOADER)
    calls = []
    original = registry.DataloaderRegistry.default.__func__

    def counting(cls):
        calls.append(1)
        return original(cls)

    monkeypatch.setattr(registry.DataloaderRegistry, "default", classmethod(counting))
    drives = [make_drive(tmp_path, f"d{i}") for i in range(4)]
    # guessed loaders (no dataloader given): one registry for all four drives
    result = build_map([str(d) for d in drives], _cfg(100, 1, 2))
    assert result.partitions == 4 and len(calls) == 1
