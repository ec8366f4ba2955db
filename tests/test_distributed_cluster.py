"""The build on a Dask LocalCluster (2 worker processes, 1 thread each): the same map as the
single-process build, also when a worker is killed mid-run or a task fails once."""

from __future__ import annotations

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")
pytest.importorskip("zarr")

from distributed_helpers import (  # noqa: E402
    LOADER,
    FleetDriveLoader,
    assert_same_map,
    make_drive,
    reference_map,
)
from uplam.config import UplamConfig  # noqa: E402
from uplam.distributed import DriveSpec, TileStore, build_map  # noqa: E402
from uplam.distributed.executor import local_cluster  # noqa: E402

OPTS_B = {"frames": 12, "seed": 1, "x0": 4.0, "y0": 0.4, "t0": 100.0}


@pytest.fixture(scope="module")
def client():
    cluster = local_cluster(2)
    client = distributed.Client(cluster)
    yield client
    client.close()
    cluster.close()


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    root = tmp_path_factory.mktemp("drives")
    return make_drive(root, "a"), make_drive(root, "b")


def _cfg(retries=2):
    return UplamConfig().with_overrides(
        [
            "distributed.chunk_frames=4",
            "distributed.block_tiles=1",
            "distributed.merge_fan_in=2",
            f"distributed.retries={retries}",
        ]
    )


def _specs(drives, **faults):
    a, b = drives
    return [
        DriveSpec(str(a), dataloader=LOADER, options={"frames": 12, **faults}),
        DriveSpec(str(b), dataloader=LOADER, options=OPTS_B),
    ]


@pytest.fixture(scope="module")
def reference(drives):
    a, b = drives
    return reference_map([FleetDriveLoader(a, frames=12), FleetDriveLoader(b, **OPTS_B)], _cfg())


def _wait_for_two_workers(client):
    client.wait_for_workers(2, timeout=60)


def test_two_workers_give_the_single_process_map(client, drives, reference, tmp_path):
    _wait_for_two_workers(client)
    result = build_map(_specs(drives), _cfg(), client=client, store=tmp_path / "map.zarr")
    assert result.workers == 2 and result.partitions == 6 and result.blocks > 1
    store = TileStore(tmp_path / "map.zarr")
    assert_same_map(reference, store.load())
    assert store.num_cells == reference.num_cells
    # the same partitioning in this process: bit-identical, landmark ids and sums included
    local = build_map(_specs(drives), _cfg())
    assert local.map.raw_cells().equals(store.load().raw_cells())
    for name in ("ids", "class_ids", "point_sums", "num_points", "observations"):
        np.testing.assert_array_equal(
            getattr(local.landmarks, name), getattr(result.landmarks, name), err_msg=name
        )
    assert result.reports.keys() == local.reports.keys()
    for name, column in local.reports.items():
        np.testing.assert_array_equal(result.reports[name], column, err_msg=name)


def test_in_memory_result_on_the_cluster(client, drives, reference, tmp_path):
    _wait_for_two_workers(client)
    result = build_map(_specs(drives), _cfg(), client=client)
    assert result.store is None
    assert_same_map(reference, result.map)
    # killed while only partial maps in memory exist: lost results are recomputed
    marker = tmp_path / "killed"
    result = build_map(
        _specs(drives, kill_once=str(marker), fault_at=10), _cfg(retries=0), client=client
    )
    assert marker.exists()
    assert_same_map(reference, result.map)


def test_killed_worker_does_not_change_the_map(client, drives, reference, tmp_path):
    _wait_for_two_workers(client)
    marker = tmp_path / "killed"
    # frame 6 is in the middle of the second partition of drive a: its worker exits there
    # (no retries: the scheduler reschedules tasks of a lost worker by itself)
    result = build_map(
        _specs(drives, kill_once=str(marker), fault_at=6),
        _cfg(retries=0),
        client=client,
        store=tmp_path / "map.zarr",
    )
    assert marker.exists(), "the fault did not happen"
    assert_same_map(reference, result.store.load())
    assert not (tmp_path / "map.zarr.partials").exists()


def test_failed_task_is_retried(client, drives, reference, tmp_path):
    _wait_for_two_workers(client)
    marker = tmp_path / "failed"
    result = build_map(
        _specs(drives, fail_once=str(marker), fault_at=5), _cfg(retries=1), client=client
    )
    assert marker.exists()
    assert_same_map(reference, result.map)


def test_failed_task_without_retries_raises(client, drives, tmp_path):
    _wait_for_two_workers(client)
    with pytest.raises(OSError, match="transient read error at frame 5"):
        build_map(
            _specs(drives, fail_once=str(tmp_path / "failed"), fault_at=5),
            _cfg(retries=0),
            client=client,
        )


def test_bad_drive_is_skipped_on_the_cluster(client, drives, reference, tmp_path):
    _wait_for_two_workers(client)
    bad = make_drive(tmp_path, "bad")
    a, b = _specs(drives)
    broken = DriveSpec(str(bad), dataloader=LOADER, options={"frames": 12, "broken_at": 9})
    cfg = _cfg().with_overrides(["distributed.skip_bad_drives=true"])
    result = build_map([a, broken, b], cfg, client=client, store=tmp_path / "map.zarr")
    assert [(s.drive, s.path) for s in result.skipped] == [(1, str(bad))]
    assert "test fault" in result.skipped[0].reason
    assert_same_map(reference, result.store.load(), same_ids=True)
    # in memory on the workers (no store, no partial files) too
    in_memory = build_map([a, broken, b], cfg, client=client)
    assert [s.drive for s in in_memory.skipped] == [1]
    assert_same_map(reference, in_memory.map, same_ids=True)
