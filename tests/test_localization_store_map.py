"""TileStoreGlobalMap: localization in a tile store, window by window, with the results of the
whole map in memory; `uplam localize --map` on a store; clear errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

zarr = pytest.importorskip("zarr")

from distributed_helpers import (  # noqa: E402
    LOADER,
    FleetDriveLoader,
    make_drive,
    reference_map,
    sign_landmarks,
)
from uplam.classes import VOID_ID  # noqa: E402
from uplam.cli import app  # noqa: E402
from uplam.config import UplamConfig  # noqa: E402
from uplam.data import registry  # noqa: E402
from uplam.distributed import TileStore, TileStoreError, write_map  # noqa: E402
from uplam.localization import (  # noqa: E402
    GlobalMap,
    Localizer,
    LocalMap,
    ParticleFilter,
    SparseGlobalMap,
    TileStoreGlobalMap,
)

CFG = UplamConfig().with_overrides(["mapping.tile_size_cells=32"])


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    """(drive path, its map, the map's tile store)."""
    path = make_drive(tmp_path_factory.mktemp("drive"))
    pm = reference_map([FleetDriveLoader(path, frames=16)], CFG)
    store = write_map(pm, tmp_path_factory.mktemp("store") / "map.zarr", block_tiles=2)
    return path, pm, store


def test_windows_equal_the_map_in_memory(mapped):
    _, pm, store = mapped
    for method in ("evidential", "latest"):
        from_store = TileStoreGlobalMap(store, method, margin_m=0.5)
        in_memory = SparseGlobalMap.from_panoptic_map(pm, method, margin_m=0.5)
        assert from_store.extent == in_memory.extent == pm.window()
        for bounds in ((1.0, -2.0, 3.0, 1.0), (-50.0, -50.0, -40.0, -40.0), (5.0, 0.0, 30.0, 2.0)):
            a, b = from_store.window_covering(*bounds), in_memory.window_covering(*bounds)
            assert a.window == b.window
            np.testing.assert_array_equal(a.classes, b.classes)
            np.testing.assert_array_equal(a.instances, b.instances)


def test_localizer_in_the_store_equals_the_dense_map(mapped):
    path, pm, store = mapped
    cfg = CFG.with_overrides(["localization.num_particles=30"])
    dataset = FleetDriveLoader(path, frames=16)
    dense = Localizer(GlobalMap.from_panoptic_map(pm), cfg).run(dataset, [0, 1], progress=False)
    # a 0.5 m margin: the drive crosses several windows
    stored = TileStoreGlobalMap(store, margin_m=0.5, cached_windows=1)
    windowed = Localizer(stored, cfg).run(dataset, [0, 1], progress=False)
    for a, b in zip(dense, windowed, strict=True):
        np.testing.assert_array_equal(a.estimates, b.estimates)
        assert b.stats.updates == 16
    assert len(stored.cached_windows()) == 1


def test_localize_on_the_command_line_reads_the_store(mapped, tmp_path, monkeypatch):
    path, pm, store = mapped
    monkeypatch.setitem(registry.BUILTIN_DATALOADERS, "fleet-drive", LOADER)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    shutil.copytree(store.path, run_dir / "map.zarr")  # a run folder without map.npz
    cfg_file = tmp_path / "config.yaml"
    CFG.save_yaml(cfg_file)
    dense = Localizer(GlobalMap.from_panoptic_map(pm), CFG.with_overrides([])).run(
        FleetDriveLoader(path, frames=24), [0], progress=False
    )
    for target in (run_dir, run_dir / "map.zarr"):
        out = tmp_path / f"loc-{target.name}"
        args = ["localize", str(path), "--map", str(target), "--out", str(out)]
        r = CliRunner().invoke(
            app,
            [
                *args,
                "--config",
                str(cfg_file),
                "--particles",
                "100",
                "--seeds",
                "1",
                "--no-progress",
            ],
        )
        assert r.exit_code == 0, r.output
        np.testing.assert_array_equal(np.load(out / "trajectory_seed0.npy"), dense[0].poses())
        assert json.loads((out / "metrics.json").read_text())["frames"] == 24
    r = CliRunner().invoke(app, ["localize", str(path), "--map", str(tmp_path), "--no-progress"])
    assert r.exit_code != 0
    assert "neither map.npz nor a tile store" in r.output


def test_what_a_store_cannot_do_is_refused_clearly(mapped, tmp_path):
    _, _, store = mapped
    stored = TileStoreGlobalMap(store.path)
    assert stored.classes_present().tolist() == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="method"):
        TileStoreGlobalMap(store, "mean")
    # a damaged tile: refused when a window first touches it
    broken = tmp_path / "broken.zarr"
    shutil.copytree(store.path, broken)
    chunk = next(p for p in sorted((broken / "counts" / "c").rglob("*")) if p.is_file())
    chunk.write_bytes(b"junk")
    damaged = TileStoreGlobalMap(broken)
    with pytest.raises(TileStoreError):
        damaged.window_covering(-100.0, -100.0, 100.0, 100.0)


def test_store_arguments_are_refused_up_front():
    for bad in (5, None):
        with pytest.raises(ValueError, match="store: expected a TileStore"):
            TileStoreGlobalMap(bad)  # type: ignore[arg-type]


def test_a_map_that_cannot_list_its_cells_is_still_refused_random_poses(mapped):
    _, pm, _ = mapped

    class Unlisted(SparseGlobalMap):
        can_sample_cells = False

    unlisted = Unlisted.from_panoptic_map(pm)
    cfg = CFG.with_overrides(["localization.init_mode=uniform"])
    with pytest.raises(ValueError, match="init_mode=uniform: random poses on the map need"):
        Localizer(unlisted, cfg)
    inject = CFG.with_overrides(["localization.injection.enabled=true"]).localization
    with pytest.raises(ValueError, match=r"localization\.injection: random particles"):
        ParticleFilter(unlisted, inject)


def test_localize_refuses_what_it_cannot_do_before_reading_frames(mapped, tmp_path, monkeypatch):
    path, _, store = mapped
    monkeypatch.setitem(registry.BUILTIN_DATALOADERS, "fleet-drive", LOADER)
    cfg_file = tmp_path / "config.yaml"
    CFG.save_yaml(cfg_file)
    base = ["localize", str(path), "--map", str(store.path), "--config", str(cfg_file)]
    runner = CliRunner()
    extra = ["--set", "mapping.resolution_m=0.2"]
    out = tmp_path / "refused"
    r = runner.invoke(app, [*base, *extra, "--out", str(out), "--no-progress"])
    assert r.exit_code == 2, r.output
    assert "--config MAPDIR/config.yaml" in r.output
    assert not out.exists()
    # a map folder is no output folder: its config.yaml and metrics.json are the map's
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    shutil.copytree(store.path, run_dir / "map.zarr")
    r = runner.invoke(app, [*base, "--out", str(run_dir), "--no-progress"])
    assert r.exit_code == 2 and "holds a map" in r.output
    # a rerun with fewer seeds leaves no files of the seeds it did not run
    out = tmp_path / "loc"
    for seeds in ("2", "1"):
        r = runner.invoke(
            app, [*base, "--out", str(out), "--seeds", seeds, "--particles", "20", "--no-progress"]
        )
        assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.glob("*seed*")) == [
        "errors_seed0.csv",
        "trajectory_seed0.kitti",
        "trajectory_seed0.npy",
        "trajectory_seed0.tum",
    ]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["map_source"] == f"tile store {store.path}"


def test_class_layers_read_only_what_the_class_needs(mapped, tmp_path):
    from uplam.geometry import GridWindow

    _, pm, store = mapped
    w = pm.window()
    part = GridWindow(w.ix0 + 5, w.iy0 - 3, w.nx // 2, w.ny // 3, w.resolution)
    for method in ("evidential", "log-odds-softmax", "latest"):
        for window in (w, part):
            classes, instances = store.class_layers(method, window)
            ref = store.layers(method, window, probabilities=False)
            np.testing.assert_array_equal(classes, ref.classes)
            np.testing.assert_array_equal(instances, ref.instances)
    # a damaged chunk of an array the evidential class does not read is not read
    broken = tmp_path / "broken.zarr"
    shutil.copytree(store.path, broken)
    chunk = next(p for p in sorted((broken / "log_odds" / "c").rglob("*")) if p.is_file())
    chunk.write_bytes(b"junk")
    damaged = TileStore(broken)
    classes, _ = damaged.class_layers("evidential", w)
    np.testing.assert_array_equal(classes, store.layers("evidential", w).classes)
    with pytest.raises(TileStoreError):
        damaged.class_layers("log-odds-softmax", w)


# random poses on the map's cells (uniform start, injection) -----------------------------------
def _random_store_map(seed: int, tile_size: int = 24, shift: tuple[int, int] = (0, 0)):
    """A random map of irregular observed cells over about 7 x 5 tiles of ``tile_size`` cells
    around the origin (negative coordinates too), two tiles left unobserved, the density
    varying by row and column; with random class sums; every cell moved by ``shift`` cells."""
    from uplam.classes import PAPER_TAXONOMY
    from uplam.mapping import PanopticMap
    from uplam.mapping.panoptic_map import RawCells
    from uplam.mapping.quantization import EVIDENCE_FRAC_BITS, LOG_ODDS_FRAC_BITS

    rng = np.random.default_rng(seed)
    nx, ny, ix0, iy0 = 160, 110, -77, -59
    density = rng.uniform(0.0, 0.9, ny)[:, None] * rng.uniform(0.2, 1.0, nx)[None, :]
    observed = rng.random((ny, nx)) < density
    for tx, ty in ((-2, -1), (1, 1)):  # whole tiles without a cell
        r0, c0 = ty * tile_size - iy0, tx * tile_size - ix0
        observed[max(r0, 0) : r0 + tile_size, max(c0, 0) : c0 + tile_size] = False
    rows, cols = np.nonzero(observed)
    ix, iy = cols.astype(np.int64) + ix0 + shift[0], rows.astype(np.int64) + iy0 + shift[1]
    m, k = ix.size, 4
    n = rng.integers(1, 4, m).astype(np.uint32)
    unit = np.uint64(1 << EVIDENCE_FRAC_BITS)
    evidence = n[:, None].astype(np.uint64) * unit * rng.integers(1, 5, (m, k)).astype(np.uint64)
    lo_unit = np.int64(1 << LOG_ODDS_FRAC_BITS)
    raw = RawCells(
        ix=ix,
        iy=iy,
        counts=n,
        evidence=evidence,
        log_odds=n[:, None].astype(np.int64) * lo_unit * rng.integers(-2, 3, (m, k)),
        latest_alpha=rng.choice(np.array([1.0, 2.0, 3.5], np.float32), (m, k)),
        latest_timestamp=rng.choice([0.0, 1.5, 3.0], m),
        instances=np.where(rng.random(m) < 0.2, rng.integers(1, 4, m), 0).astype(np.int32),
    )
    return PanopticMap.from_raw_cells(
        raw, PAPER_TAXONOMY, 0.1, tile_size, sign_landmarks([1, 2, 3])
    )


@pytest.fixture(scope="module")
def random_store(tmp_path_factory):
    """(a random map, its tile store): tiles of 24 cells, some of them empty."""
    pm = _random_store_map(3)
    store = write_map(pm, tmp_path_factory.mktemp("random") / "map.zarr", block_tiles=2)
    assert store.num_tiles >= 20 and store.window().ix0 < 0 and store.window().iy0 < 0
    return pm, store


def _random_local(seed: int, m: int = 300, radius: float = 1.5) -> LocalMap:
    gen = np.random.default_rng(seed)
    return LocalMap(
        gen.uniform(-radius, radius, (m, 2)),
        gen.integers(0, 4, m).astype(np.uint8),
        gen.uniform(0.01, 1.0, m).astype(np.float32),
        gen.integers(0, 4, m).astype(np.int32),
        0.1,
    )


def test_store_census_counts_the_observed_cells_per_tile_row(random_store):
    pm, store = random_store
    per_row = store.observed_per_row(group_tiles=3)
    t = store.tile_size
    assert per_row.shape == (store.num_tiles, t) and per_row.dtype == np.int32
    raw = pm.raw_cells()
    tiles = store.tiles
    expect = np.zeros_like(per_row)
    key = {(int(a), int(b)): i for i, (a, b) in enumerate(tiles)}
    for x, y in zip(raw.ix, raw.iy, strict=True):
        expect[key[(int(x) // t, int(y) // t)], int(y) % t] += 1
    np.testing.assert_array_equal(per_row, expect)
    np.testing.assert_array_equal(store.observed_per_row(), per_row)
    # in a store every observed cell has a class: observed == informative, for every method
    for method in ("evidential", "log-odds-softmax", "latest"):
        cells = pm.cells(method, probabilities=False)
        assert np.all(cells.classes != VOID_ID)
        assert len(SparseGlobalMap.from_panoptic_map(pm, method)) == store.num_cells


def test_store_lists_the_cells_and_centers_of_the_map_in_memory(random_store):
    pm, store = random_store
    loaded = TileStore(store.path).load()
    rng = np.random.default_rng(0)
    for method in ("evidential", "latest"):
        from_store = TileStoreGlobalMap(TileStore(store.path, cached_tiles=5), method)
        in_memory = SparseGlobalMap.from_panoptic_map(loaded, method)
        assert from_store.can_sample_cells and from_store.centers_by_rank
        cells = in_memory.informative_cells()
        n = from_store.num_informative_cells()
        assert n == cells.shape[0] == store.num_cells
        np.testing.assert_array_equal(from_store.informative_cells(), cells)
        np.testing.assert_array_equal(GlobalMap.from_panoptic_map(pm).informative_cells(), cells)
        for ranks in (rng.integers(0, n, 500), np.array([0, n - 1, 0]), np.zeros(0, np.int64)):
            got = from_store.informative_centers(ranks)
            assert got.shape == (ranks.size, 2)
            np.testing.assert_array_equal(got, cells[ranks])
            np.testing.assert_array_equal(in_memory.informative_centers(ranks), cells[ranks])
        for bad in ([n], [-1], np.array([2**64 - 1], np.uint64), [1.0], ["3"], [[0, 1]]):
            with pytest.raises(ValueError, match="ranks: expected"):
                from_store.informative_centers(bad)
            with pytest.raises(ValueError, match="ranks: expected"):
                in_memory.informative_centers(bad)


@pytest.mark.parametrize("shift", [(3 << 31, -(1 << 31) - 17), (-(1 << 33) + 5, 5 << 31)])
def test_store_centers_far_from_the_origin(tmp_path, shift):
    # the census keeps rows as int32: iy = ty + row wrapped beyond 2^31 cells before the fix
    pm = _random_store_map(5, tile_size=16, shift=shift)
    store = write_map(pm, tmp_path / "far.zarr", block_tiles=2)
    from_store = TileStoreGlobalMap(store)
    cells = SparseGlobalMap.from_panoptic_map(TileStore(store.path).load()).informative_cells()
    np.testing.assert_array_equal(from_store.informative_cells(), cells)
    ranks = np.random.default_rng(1).integers(0, cells.shape[0], 200)
    np.testing.assert_array_equal(from_store.informative_centers(ranks), cells[ranks])


def test_filter_with_random_poses_in_a_store_equals_the_map_in_memory(random_store):
    _, store = random_store
    cfg = CFG.with_overrides(
        [
            "localization.num_particles=200",
            "localization.injection.enabled=true",
            "localization.injection.alpha_fast=0.9",
            "localization.injection.alpha_slow=0.05",
            "localization.injection.max_fraction=0.3",
        ]
    ).localization
    maps = [
        TileStoreGlobalMap(store, margin_m=0.5, cached_windows=2),
        SparseGlobalMap.from_panoptic_map(TileStore(store.path).load(), margin_m=0.5),
    ]
    filters = [ParticleFilter(m, cfg, rng=11) for m in maps]
    for pf in filters:
        pf.initialize_uniform()
    np.testing.assert_array_equal(filters[0].particles, filters[1].particles)
    for step in range(25):
        local = _random_local(step)
        estimates = [pf.step((0.2, 0.0, 0.05), local) for pf in filters]
        np.testing.assert_array_equal(estimates[0].pose, estimates[1].pose)
        np.testing.assert_array_equal(filters[0].particles, filters[1].particles)
        np.testing.assert_array_equal(filters[0].log_weights, filters[1].log_weights)
    assert filters[0].stats == filters[1].stats
    assert filters[0].stats.injected_particles > 0


def test_localizer_starts_uniformly_in_a_store(mapped):
    path, pm, store = mapped
    cfg = CFG.with_overrides(["localization.num_particles=40", "localization.init_mode=uniform"])
    dataset = FleetDriveLoader(path, frames=8)
    in_memory = Localizer(SparseGlobalMap.from_panoptic_map(pm), cfg).run(
        dataset, [0, 1], progress=False
    )
    stored = Localizer(TileStoreGlobalMap(store), cfg).run(dataset, [0, 1], progress=False)
    for a, b in zip(in_memory, stored, strict=True):
        np.testing.assert_array_equal(a.estimates, b.estimates)
        assert b.stats.updates == 8


def test_damaged_counts_are_refused_at_the_census(random_store, tmp_path):
    _, store = random_store
    broken = tmp_path / "broken.zarr"
    shutil.copytree(store.path, broken)
    chunk = sorted(p for p in (broken / "counts" / "c").rglob("*") if p.is_file())[-1]
    chunk.write_bytes(b"junk")
    damaged = TileStoreGlobalMap(broken)
    pf = ParticleFilter(damaged, rng=0)
    with pytest.raises(TileStoreError, match="counts"):
        pf.initialize_uniform()
    with pytest.raises(TileStoreError, match="counts"):
        TileStore(broken).observed_per_row()


def test_a_census_the_store_no_longer_matches_is_refused(random_store):
    from dataclasses import replace

    _, store = random_store
    stored = TileStoreGlobalMap(store)
    census = stored._cell_census()
    # as if a tile row had lost a cell after the census: its last rank points past the row
    ends = census.ends.copy()
    ends[3:] += 1
    stored._census = replace(census, ends=ends)
    for rank in (ends[3] - 2, ends[4] - 1):  # the row's last cell, the next row's
        stored.informative_centers(np.array([rank]))
    with pytest.raises(TileStoreError, match="fewer observed cells than its census"):
        stored.informative_centers(np.array([ends[3] - 1]))


def test_a_uniform_start_over_too_large_a_store_fails_at_the_first_update(tmp_path):
    from uplam.classes import PAPER_TAXONOMY
    from uplam.mapping import PanopticMap
    from uplam.mapping.panoptic_map import RawCells
    from uplam.mapping.quantization import EVIDENCE_FRAC_BITS

    # two observed cells 2^21 cells apart on both axes: a box of 2^42 cells
    ix = np.array([0, 1 << 21], np.int64)
    unit = np.uint64(1 << EVIDENCE_FRAC_BITS)
    raw = RawCells(
        ix=ix,
        iy=ix.copy(),
        counts=np.ones(2, np.uint32),
        evidence=np.full((2, 4), unit, np.uint64),
        log_odds=np.zeros((2, 4), np.int64),
        latest_alpha=np.ones((2, 4), np.float32),
        latest_timestamp=np.zeros(2),
        instances=np.zeros(2, np.int32),
    )
    pm = PanopticMap.from_raw_cells(raw, PAPER_TAXONOMY, 0.1, 32, sign_landmarks([]))
    store = write_map(pm, tmp_path / "far.zarr")
    pf = ParticleFilter(TileStoreGlobalMap(store), CFG.localization, rng=0)
    pf.initialize_uniform(num_particles=50)
    assert set(np.floor(pf.particles[:, 0] / 0.1).astype(np.int64)) == {0, 1 << 21}
    with pytest.raises(ValueError, match="the particles are spread over"):
        pf.update(_random_local(0))


def test_localize_starts_uniformly_and_injects_in_a_store(mapped, tmp_path, monkeypatch):
    path, pm, store = mapped
    monkeypatch.setitem(registry.BUILTIN_DATALOADERS, "fleet-drive", LOADER)
    cfg_file = tmp_path / "config.yaml"
    CFG.save_yaml(cfg_file)
    sets = ["localization.init_mode=uniform", "localization.injection.enabled=true"]
    out = tmp_path / "loc"
    args = ["localize", str(path), "--map", str(store.path), "--config", str(cfg_file)]
    for item in sets:
        args += ["--set", item]
    r = CliRunner().invoke(
        app, [*args, "--out", str(out), "--particles", "30", "--seeds", "1", "--no-progress"]
    )
    assert r.exit_code == 0, r.output
    cfg = CFG.with_overrides([*sets, "localization.num_particles=30"])
    in_memory = Localizer(SparseGlobalMap.from_panoptic_map(pm), cfg).run(
        FleetDriveLoader(path, frames=24), [0], progress=False
    )
    np.testing.assert_array_equal(np.load(out / "trajectory_seed0.npy"), in_memory[0].poses())
