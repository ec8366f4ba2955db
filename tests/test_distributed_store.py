"""The tile store (Zarr, one chunk per tile): round trip, window queries that read only the
tiles they touch, and clear errors for missing, corrupt, incomplete or foreign stores."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

zarr = pytest.importorskip("zarr")

from distributed_helpers import (  # noqa: E402
    FleetDriveLoader,
    make_drive,
    reference_map,
    sign_landmarks,
)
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


def test_relative_path_survives_a_change_of_folder(panoptic_map, store, monkeypatch):
    """A store opened by a relative path reads its own chunks after ``os.chdir``."""
    monkeypatch.chdir(store.path.parent)
    opened = TileStore("map.zarr")
    monkeypatch.chdir(store.path.parent.parent)
    w = panoptic_map.window()
    classes, instances = opened.class_layers("evidential", w)
    want = panoptic_map.layers("evidential", w)
    np.testing.assert_array_equal(classes, want.classes)
    np.testing.assert_array_equal(instances, want.instances)
    assert opened.load().raw_cells().equals(panoptic_map.raw_cells())


def test_group_tiles_must_be_positive(store):
    with pytest.raises(ValueError, match="group_tiles"):
        store.raw_cells(group_tiles=0)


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
    # also where zarr reads the chunks (stores whose chunks the store does not decode itself)
    through_zarr = TileStore(store.path)
    through_zarr._chunk_dirs = dict.fromkeys(through_zarr._chunk_dirs)
    with pytest.raises(TileStoreError, match="evidence"):
        through_zarr.load()
    chunk.write_bytes(b"junk")
    for s in (TileStore(store.path), through_zarr):
        with pytest.raises(TileStoreError, match=r"evidence.*cannot be decoded, corrupt"):
            s.class_layers("evidential", s.window())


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


def _random_raw(rng, k: int = 4):
    """Random raw cells (about 60 % of an 80 x 60 box around the origin) whose class sums
    tie often and reach their bounds (saturation), with landmark ids 0..3."""
    from uplam.mapping.panoptic_map import RawCells
    from uplam.mapping.quantization import (
        ALPHA_MAX,
        EVIDENCE_FRAC_BITS,
        LOG_ODDS_FRAC_BITS,
        LOG_ODDS_MAX,
    )

    iy, ix = np.divmod(np.flatnonzero(rng.random(80 * 60) < 0.6), 80)
    ix, iy = ix.astype(np.int64) - 40, iy.astype(np.int64) - 30
    m = ix.size
    n = rng.integers(1, 4, m).astype(np.uint32)
    unit = np.uint64(1 << EVIDENCE_FRAC_BITS)
    evidence = n[:, None].astype(np.uint64) * unit * rng.integers(1, 4, (m, k)).astype(np.uint64)
    top = n[:, None].astype(np.uint64) * unit * np.uint64(int(ALPHA_MAX))
    evidence = np.where(rng.random((m, k)) < 0.05, top, evidence)
    lo_unit = np.int64(1 << LOG_ODDS_FRAC_BITS)
    log_odds = n[:, None].astype(np.int64) * lo_unit * rng.integers(-2, 3, (m, k))
    bound = n[:, None].astype(np.int64) * lo_unit * np.int64(int(LOG_ODDS_MAX))
    log_odds = np.where(rng.random((m, k)) < 0.05, -bound, log_odds)
    log_odds = np.where(rng.random((m, k)) < 0.05, bound, log_odds)
    alpha = rng.choice(np.array([1.0, 2.0, 2.5, ALPHA_MAX], np.float32), (m, k))
    return RawCells(
        ix=ix,
        iy=iy,
        counts=n,
        evidence=evidence,
        log_odds=log_odds,
        latest_alpha=alpha,
        latest_timestamp=rng.choice([0.0, 1.5, 3.0], m),
        instances=np.where(rng.random(m) < 0.2, rng.integers(1, 4, m), 0).astype(np.int32),
    )


def _write_raw(raw, path, tile_size: int = 8):
    """A store of ``raw`` as it is, unchecked (``write_map`` needs a valid map)."""
    from uplam.classes import PAPER_TAXONOMY
    from uplam.distributed.partial import CellBlock, GridSpec, group_by_block, take_rows
    from uplam.distributed.store import create_store, finalize_store, write_block

    grid = GridSpec(0.1, tile_size, 4, 2)
    raw, blocks, offsets = group_by_block(raw, grid)
    tx, ty = np.floor_divide(raw.ix, tile_size), np.floor_divide(raw.iy, tile_size)
    target = create_store(
        path, grid, PAPER_TAXONOMY, (int(tx.min()), int(ty.min()), int(tx.max()), int(ty.max()))
    )
    stats = [
        write_block(
            target,
            CellBlock(
                (int(blocks[b, 0]), int(blocks[b, 1])),
                take_rows(raw, slice(int(offsets[b]), int(offsets[b + 1]))),
            ),
        )
        for b in range(blocks.shape[0])
    ]
    return finalize_store(target, stats, sign_landmarks([1, 2, 3]))


def test_class_layers_equal_the_maps_classes_with_ties(tmp_path):
    from uplam.classes import PAPER_TAXONOMY
    from uplam.mapping import PanopticMap

    rng = np.random.default_rng(7)
    raw = _random_raw(rng)
    pm = PanopticMap.from_raw_cells(raw, PAPER_TAXONOMY, 0.1, 8, sign_landmarks([1, 2, 3]))
    path = write_map(pm, tmp_path / "random.zarr", block_tiles=2).path
    # read through zarr (the path for chunks this module does not decode), and with a cache
    # of a few tiles (hits and evictions): the same layers
    through_zarr = TileStore(path, cached_tiles=0)
    through_zarr._chunk_dirs = dict.fromkeys(through_zarr._chunk_dirs)
    stores = (TileStore(path, cached_tiles=0), through_zarr, TileStore(path, cached_tiles=7))
    full = pm.window()
    windows = [full, GridWindow(full.ix0 - 9, full.iy0 - 9, 5, 5, 0.1)]
    for _ in range(12):
        nx, ny = (int(v) for v in rng.integers(1, 70, 2))
        ix0 = int(rng.integers(full.ix0 - 20, full.ix0 + full.nx))
        iy0 = int(rng.integers(full.iy0 - 20, full.iy0 + full.ny))
        windows.append(GridWindow(ix0, iy0, nx, ny, 0.1))
    for method in ("evidential", "log-odds-softmax", "latest"):
        for w in windows:
            ref = pm.layers(method, w, probabilities=False)
            for s in stores:
                classes, instances = s.class_layers(method, w, group_tiles=3)
                np.testing.assert_array_equal(classes, ref.classes)
                np.testing.assert_array_equal(instances, ref.instances)
                assert classes.dtype == np.uint8 and instances.dtype == np.int32
    assert len(stores[0]._class_cache) == 0 and len(stores[2]._class_cache) == 7
    with pytest.raises(ValueError, match="cached_tiles"):
        TileStore(path, cached_tiles=-1)


def test_threads_sharing_a_store_read_the_same_layers(tmp_path):
    import threading

    from uplam.classes import PAPER_TAXONOMY
    from uplam.mapping import PanopticMap

    rng = np.random.default_rng(8)
    pm = PanopticMap.from_raw_cells(
        _random_raw(rng), PAPER_TAXONOMY, 0.1, 8, sign_landmarks([1, 2, 3])
    )
    path = write_map(pm, tmp_path / "shared.zarr", block_tiles=2).path
    full = pm.window()
    windows = []
    for _ in range(24):
        nx, ny = (int(v) for v in rng.integers(1, 40, 2))
        ix0 = int(rng.integers(full.ix0 - 10, full.ix0 + full.nx))
        iy0 = int(rng.integers(full.iy0 - 10, full.iy0 + full.ny))
        windows.append(GridWindow(ix0, iy0, nx, ny, 0.1))
    expected = [pm.layers("evidential", w, probabilities=False) for w in windows]
    shared = TileStore(path, cached_tiles=3)  # hits and evictions in every thread
    failures: list[str] = []

    def read(offset: int) -> None:
        try:
            for i in range(len(windows)):
                j = (i + offset) % len(windows)
                classes, instances = shared.class_layers("evidential", windows[j], group_tiles=2)
                if not (
                    np.array_equal(classes, expected[j].classes)
                    and np.array_equal(instances, expected[j].instances)
                ):
                    failures.append(f"window {j}")
        except Exception as exc:  # reported below with the thread's window
            failures.append(repr(exc))

    threads = [threading.Thread(target=read, args=(k * 5,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert failures == []
    assert len(shared._class_cache) <= 3


def test_class_layers_refuse_values_a_map_refuses(tmp_path):
    from dataclasses import replace

    rng = np.random.default_rng(1)
    raw = _random_raw(rng)
    bad = {
        "evidential": ("evidence", lambda a: np.where(np.arange(a.shape[0])[:, None] == 5, 0, a)),
        "log-odds-softmax": (
            "log_odds",
            lambda a: np.where(np.arange(a.shape[0])[:, None] == 5, np.iinfo(np.int64).min, a),
        ),
        "latest": ("latest_alpha", lambda a: np.where(np.arange(a.shape[0])[:, None] == 5, 0.5, a)),
    }
    for method, (name, damage) in bad.items():
        broken = replace(raw, **{name: damage(getattr(raw, name)).astype(getattr(raw, name).dtype)})
        store = _write_raw(broken, tmp_path / f"{method}.zarr")
        for s in (store, TileStore(store.path)):
            with pytest.raises(TileStoreError, match=f"invalid cell values.*{name}"):
                s.class_layers(method, s.window())
        with pytest.raises(TileStoreError, match="invalid cell values"):
            store.load()
        # another aggregator's class does not read the damaged array
        other = "latest" if method != "latest" else "evidential"
        np.testing.assert_array_equal(
            store.class_layers(other, store.window())[0],
            _write_raw(raw, tmp_path / f"ok-{method}.zarr").class_layers(other, store.window())[0],
        )
    timestamps = replace(raw, latest_timestamp=np.where(np.arange(len(raw)) == 3, np.nan, 0.0))
    store = _write_raw(timestamps, tmp_path / "timestamps.zarr")
    with pytest.raises(TileStoreError, match="latest_timestamp"):
        store.class_layers("latest", store.window())
    ids = replace(raw, instances=np.where(np.arange(len(raw)) == 3, -2, 0).astype(np.int32))
    store = _write_raw(ids, tmp_path / "ids.zarr")
    with pytest.raises(TileStoreError, match="negative landmark id"):
        store.class_layers("evidential", store.window())


def test_passes_bound_the_dense_buffers_by_cells_not_tiles():
    """A block task writes (and a read decodes) at most PASS_EDGE_CELLS cells a side at a
    time, one tile where tiles are larger: for every tile size the configuration allows."""
    from uplam.distributed.store import PASS_EDGE_CELLS, tiles_per_pass

    assert tiles_per_pass(64) == 8  # a whole default block (8 x 8 tiles), as before
    assert tiles_per_pass(1024) == 1 and tiles_per_pass(512) == 1
    for t in range(8, 1025):  # mapping.tile_size_cells allows 8..1024
        n = tiles_per_pass(t)
        assert n >= 1 and n * t <= max(t, PASS_EDGE_CELLS)


def _spy_writes(monkeypatch):
    """Record the (rows, columns) extent of every write into a cell array of a store."""
    extents: list[tuple[int, int]] = []
    original = zarr.Array.__setitem__

    def spy(self, selection, value):
        if isinstance(selection, tuple):  # the index tables are written as arr[...]
            rows, cols = selection[0], selection[1]
            extents.append((rows.stop - rows.start, cols.stop - cols.start))
        return original(self, selection, value)

    monkeypatch.setattr(zarr.Array, "__setitem__", spy)
    return extents


def _store_files(path):
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in path.rglob("*") if p.is_file()}


def _through_zarr(monkeypatch):
    """Make write_block write every chunk through zarr (as for a store it cannot encode)."""
    import uplam.distributed.store as store_mod

    monkeypatch.setattr(store_mod, "_chunk_writer", lambda group, arr: None)


def _zarr_dense_copy(path, dest):
    """``dest``: the store at ``path`` with its cell arrays rewritten by zarr, each in one
    dense write over the whole array (zarr decides which chunks are written)."""
    shutil.copytree(path, dest)
    group = zarr.open_group(str(dest), mode="r+")
    for name in CELL_ARRAYS:
        values = np.asarray(group[name][...])
        shutil.rmtree(dest / name / "c", ignore_errors=True)
        group[name][...] = values
    return dest


def _sparse_map(rng, tile_size: int):
    """A map of random cells of which only a few per tile survive, many tiles none."""
    from uplam.classes import PAPER_TAXONOMY
    from uplam.mapping import PanopticMap
    from uplam.mapping.panoptic_map import RAW_FIELDS, RawCells

    raw = _random_raw(rng)
    keep = rng.random(len(raw)) < 0.03
    sparse = RawCells(**{n: getattr(raw, n)[keep] for n in RAW_FIELDS})
    spread = RawCells(**{**sparse.__dict__, "ix": sparse.ix * 3, "iy": sparse.iy * 3})
    return PanopticMap.from_raw_cells(
        spread, PAPER_TAXONOMY, 0.1, tile_size, sign_landmarks([1, 2, 3])
    )


@pytest.mark.parametrize("sparse", [False, True])
def test_blocks_write_the_bytes_zarr_writes(tmp_path, monkeypatch, sparse):
    """write_block encodes and writes the observed tiles' chunks itself: the store is, file
    for file and byte for byte, the one zarr writes (one tile at a time, or the whole arrays
    at once), for dense and sparse blocks (tiles of one cell, tiles and passes without
    cells, chunks of observed tiles whose values are all 0)."""
    from uplam.classes import PAPER_TAXONOMY
    from uplam.mapping import PanopticMap

    rng = np.random.default_rng(21 if sparse else 11)
    if sparse:
        pm = _sparse_map(rng, 8)
    else:
        pm = PanopticMap.from_raw_cells(
            _random_raw(rng), PAPER_TAXONOMY, 0.1, 8, sign_landmarks([1, 2, 3])
        )
    direct = write_map(pm, tmp_path / "direct.zarr", block_tiles=4).path
    files = _store_files(direct)
    assert not any(".partial" in f for f in files)
    # only observed tiles have chunks, and every observed tile a counts chunk
    st = TileStore(direct)
    counts = {f for f in files if f.startswith("counts/c/")}
    assert len(counts) == st.num_tiles
    assert files == _store_files(_zarr_dense_copy(direct, tmp_path / "dense.zarr"))
    _through_zarr(monkeypatch)
    extents = _spy_writes(monkeypatch)
    tiles = write_map(pm, tmp_path / "tiles.zarr", block_tiles=4).path
    cell_writes = [e for e in extents if 0 not in e]
    assert len(cell_writes) == st.num_tiles * len(CELL_ARRAYS) and set(cell_writes) == {(8, 8)}
    assert files == _store_files(tiles)
    assert st.raw_cells().equals(pm.raw_cells())


def test_a_block_is_stacked_in_passes_and_read_in_groups(tmp_path, monkeypatch):
    """The observed tiles of a block are stacked at most tiles_per_pass^2 at a time (one tile
    of 8 x 8 cells here): the same store, file for file and byte for byte, as one stack per
    block; reads decode one tile (and one array) at a time too, and give the map's cells."""
    import uplam.distributed.store as store_mod
    from uplam.classes import PAPER_TAXONOMY
    from uplam.mapping import PanopticMap

    rng = np.random.default_rng(11)
    pm = PanopticMap.from_raw_cells(
        _random_raw(rng), PAPER_TAXONOMY, 0.1, 8, sign_landmarks([1, 2, 3])
    )
    monkeypatch.setattr(store_mod, "PASS_EDGE_CELLS", 1 << 20)
    whole = write_map(pm, tmp_path / "whole.zarr", block_tiles=4).path
    monkeypatch.setattr(store_mod, "PASS_EDGE_CELLS", 8)  # one tile of 8 x 8 cells
    stacked: list[int] = []
    original_zeros = np.zeros

    def spy_zeros(shape, *args, **kwargs):
        if isinstance(shape, tuple) and len(shape) >= 3 and shape[1:3] == (8, 8):
            stacked.append(shape[0])
        return original_zeros(shape, *args, **kwargs)

    monkeypatch.setattr(store_mod.np, "zeros", spy_zeros)
    passes = write_map(pm, tmp_path / "passes.zarr", block_tiles=4).path
    monkeypatch.setattr(store_mod.np, "zeros", original_zeros)
    assert stacked and set(stacked) == {1}
    assert _store_files(whole) == _store_files(passes)
    groups: list[int] = []
    original = TileStore._read_group

    def spy_group(self, picked, rel, arrays):
        groups.append(len(picked))
        return original(self, picked, rel, arrays)

    monkeypatch.setattr(TileStore, "_read_group", spy_group)
    reopened = TileStore(passes)
    assert reopened.raw_cells().equals(pm.raw_cells())
    # one tile, one array at a time
    assert set(groups) == {1} and len(groups) == reopened.num_tiles * len(CELL_ARRAYS)


def test_a_store_of_large_tiles_is_written_one_tile_at_a_time(tmp_path, monkeypatch):
    """T = 512 (the largest tiles take 8 x 8 of them per default block, 4096 cells a side):
    every tile is stacked and written alone, through zarr too, and the store reads back
    exactly."""
    import uplam.distributed.store as store_mod
    from uplam.classes import PAPER_TAXONOMY
    from uplam.mapping import PanopticMap

    raw = _random_raw(np.random.default_rng(12))
    # spread the cells over 3 x 2 tiles of 512 cells
    spread = type(raw)(**{**raw.__dict__, "ix": raw.ix * 15, "iy": raw.iy * 15})
    pm = PanopticMap.from_raw_cells(spread, PAPER_TAXONOMY, 0.1, 512, sign_landmarks([1, 2, 3]))
    assert pm.num_tiles >= 4
    assert store_mod.tiles_per_pass(512) == 1
    st = write_map(pm, tmp_path / "large.zarr")  # block_tiles = 8
    assert st.raw_cells().equals(pm.raw_cells())
    _through_zarr(monkeypatch)
    extents = _spy_writes(monkeypatch)
    through = write_map(pm, tmp_path / "zarr.zarr")
    cell_writes = [e for e in extents if 0 not in e]
    assert cell_writes and set(cell_writes) == {(512, 512)}
    assert _store_files(st.path) == _store_files(through.path)


def test_the_tile_cache_is_bounded_by_bytes(tmp_path):
    """The class-layer cache keeps tiles within cache_mib (5 bytes per cell of a tile), the
    least recently used dropped first; cached_tiles caps the count on top."""
    from uplam.classes import PAPER_TAXONOMY
    from uplam.mapping import PanopticMap

    pm = PanopticMap.from_raw_cells(
        _random_raw(np.random.default_rng(13)), PAPER_TAXONOMY, 0.1, 8, sign_landmarks([1, 2, 3])
    )
    path = write_map(pm, tmp_path / "cache.zarr", block_tiles=2).path
    per_tile = 8 * 8 * 5
    full = pm.window()
    for mib, count, want in ((3.5 * per_tile / 2**20, None, 3), (1.0, 5, 5), (0, None, 0)):
        st = TileStore(path, cache_mib=mib, cached_tiles=count)
        classes, _ = st.class_layers("evidential", full)
        np.testing.assert_array_equal(classes, pm.layers("evidential", full).classes)
        assert len(st._class_cache) == want and st.cache_bytes == want * per_tile
    # the default: 20 MiB, 1024 tiles of 64 x 64 cells
    st = TileStore(path)
    st.class_layers("evidential", full)
    assert st._cache_budget == 1024 * 64 * 64 * 5
    assert len(st._class_cache) == st.num_tiles
    for bad in (-1, float("nan"), float("inf"), "20", True):
        with pytest.raises(ValueError, match="cache_mib"):
            TileStore(path, cache_mib=bad)
