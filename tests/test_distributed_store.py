"""The tile store (Zarr, one chunk per tile): round trip, window queries that read only the
tiles they touch, and clear errors for missing, corrupt, incomplete or foreign stores."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

zarr = pytest.importorskip("zarr")

from distributed_helpers import FleetDriveLoader, make_drive, reference_map  # noqa: E402
from uplam.config import UplamConfig  # noqa: E402
from uplam.distributed import TileStore, TileStoreError, write_map  # noqa: E402
from uplam.distributed.store import CELL_ARRAYS  # noqa: E402
from uplam.geometry import GridWindow  # noqa: E402
from uplam.mapping import MapBuilder  # noqa: E402


@pytest.fixture(scope="module")
def panoptic_map(tmp_path_factory):
    cfg = UplamConfig().with_overrides(["mapping.tile_size_cells=32"])
    path = make_drive(tmp_path_factory.mktemp("drive"))
    return reference_map([FleetDriveLoader(path, frames=10)], cfg)


@pytest.fixture(scope="module")
def written(panoptic_map, tmp_path_factory):
    return write_map(panoptic_map, tmp_path_factory.mktemp("store") / "map.zarr", block_tiles=2)


@pytest.fixture
def store(written, tmp_path):
    """A fresh copy per test (tests damage it)."""
    shutil.copytree(written.path, tmp_path / "map.zarr")
    return TileStore(tmp_path / "map.zarr")


def _chunk_file(store, name, tile):
    tx0, ty0 = store.header["origin_tile"]
    path = store.path / name / "c" / str(tile[1] - ty0) / str(tile[0] - tx0)
    if CELL_ARRAYS[name][1]:
        path = path / "0"
    return path


def test_round_trip_is_exact(panoptic_map, store):
    reopened = TileStore(store.path)
    assert reopened.num_cells == panoptic_map.num_cells
    assert reopened.num_tiles == panoptic_map.num_tiles
    assert reopened.window() == panoptic_map.window()
    assert reopened.load().raw_cells().equals(panoptic_map.raw_cells())
    lm = reopened.landmark_data
    for name in ("ids", "class_ids", "point_sums", "num_points", "observations"):
        np.testing.assert_array_equal(getattr(lm, name), getattr(panoptic_map.landmark_data, name))
    # one chunk per tile and array: chunks of unobserved tiles are not written
    counts_chunks = [p for p in (store.path / "counts" / "c").rglob("*") if p.is_file()]
    assert len(counts_chunks) == store.num_tiles
    assert store.disk_bytes > 0


def test_window_queries_match_the_map(panoptic_map, store):
    rng = np.random.default_rng(3)
    full = panoptic_map.window()
    windows = [
        full,
        GridWindow(full.ix0 - 50, full.iy0 - 7, 40, 30, 0.1),
        GridWindow(10**6, 0, 5, 5, 0.1),
    ]
    for _ in range(6):
        nx, ny = (int(v) for v in rng.integers(1, 120, 2))
        ix0 = int(rng.integers(full.ix0 - 20, full.ix0 + full.nx))
        iy0 = int(rng.integers(full.iy0 - 20, full.iy0 + full.ny))
        windows.append(GridWindow(ix0, iy0, nx, ny, 0.1))
    for w in windows:
        for method in ("evidential", "latest"):
            a = panoptic_map.layers(method, w)
            b = store.layers(method, w)
            np.testing.assert_array_equal(a.probabilities, b.probabilities)
            np.testing.assert_array_equal(a.classes, b.classes)
            np.testing.assert_array_equal(a.uncertainty, b.uncertainty)
            np.testing.assert_array_equal(a.counts, b.counts)
            np.testing.assert_array_equal(a.instances, b.instances)
    with pytest.raises(ValueError, match="resolution"):
        store.layers("evidential", GridWindow(0, 0, 2, 2, 0.2))


def test_window_reads_only_its_tiles(panoptic_map, store):
    t = store.tile_size
    first = tuple(int(v) for v in store.tiles[0])
    w = GridWindow(first[0] * t + 3, first[1] * t + 3, 5, 5, 0.1)
    assert store.tiles_in(w).tolist() == [0]
    expected = panoptic_map.layers("evidential", w)
    # remove every other tile's chunks: the window still reads, so it touched none of them
    for tile in store.tiles[1:]:
        for name in CELL_ARRAYS:
            # all-zero chunks (e.g. instances of a tile without landmarks) are not written
            _chunk_file(store, name, tuple(int(v) for v in tile)).unlink(missing_ok=True)
    got = TileStore(store.path).layers("evidential", w)
    np.testing.assert_array_equal(got.probabilities, expected.probabilities)
    # ... while a window over a removed tile fails clearly
    other = tuple(int(v) for v in store.tiles[1])
    with pytest.raises(TileStoreError, match=r"chunk missing or corrupt"):
        store.layers("evidential", GridWindow(other[0] * t, other[1] * t, 2, 2, 0.1))


def test_corrupt_chunk_raises(store):
    tile = tuple(int(v) for v in store.tiles[0])
    chunk = _chunk_file(store, "evidence", tile)
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2 :] = bytes(len(data) - len(data) // 2)
    chunk.write_bytes(bytes(data))
    with pytest.raises(TileStoreError, match="evidence"):
        TileStore(store.path).load()


def test_swapped_chunk_is_detected(store):
    # a valid, decodable chunk of another tile: only the checksum can tell
    a, b = (tuple(int(v) for v in store.tiles[i]) for i in (0, 1))
    shutil.copyfile(_chunk_file(store, "latest_alpha", b), _chunk_file(store, "latest_alpha", a))
    with pytest.raises(TileStoreError, match=r"tile \(.*\), array latest_alpha: chunk missing"):
        TileStore(store.path).load()


def _edit_header(path, **changes):
    meta = path / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["uplam"].update(changes)
    meta.write_text(json.dumps(doc))


def test_incomplete_foreign_and_newer_stores(store, tmp_path):
    _edit_header(store.path, complete=False)
    with pytest.raises(TileStoreError, match="incomplete"):
        TileStore(store.path)
    _edit_header(store.path, complete=True, version=99)
    with pytest.raises(TileStoreError, match="version 99"):
        TileStore(store.path)
    _edit_header(store.path, version=1)
    with pytest.raises(TileStoreError, match=r"format version 1 .* rebuild the store"):
        TileStore(store.path)
    _edit_header(store.path, version=2, format="something-else")
    with pytest.raises(TileStoreError, match="not a uplam-tile-store"):
        TileStore(store.path)
    with pytest.raises(TileStoreError, match="no such tile store"):
        TileStore(tmp_path / "nope")
    plain = tmp_path / "plain.zarr"
    zarr.open_group(str(plain), mode="w")
    with pytest.raises(TileStoreError, match="not a uplam tile store"):
        TileStore(plain)
    (tmp_path / "junk").mkdir()
    with pytest.raises(TileStoreError, match="not a"):
        TileStore(tmp_path / "junk")


def test_index_tampering_is_detected(store):
    _edit_header(store.path, num_cells=store.num_cells + 1)
    with pytest.raises(TileStoreError, match="num_cells"):
        TileStore(store.path)


def test_existing_path_and_overwrite(panoptic_map, store):
    with pytest.raises(FileExistsError):
        write_map(panoptic_map, store.path)
    again = write_map(panoptic_map, store.path, overwrite=True, block_tiles=3)
    assert again.load().raw_cells().equals(panoptic_map.raw_cells())


def test_empty_map(tmp_path):
    empty = MapBuilder().map
    st = write_map(empty, tmp_path / "empty.zarr")
    assert st.num_cells == 0 and st.num_tiles == 0
    assert st.load().num_cells == 0
    layers = st.layers("evidential", GridWindow(0, 0, 3, 2, 0.1))
    assert layers.classes.shape == (2, 3) and not layers.observed.any()
