"""TileStoreGlobalMap: localization in a tile store, window by window, with the results of the
whole map in memory; `uplam localize --map` on a store; clear errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

zarr = pytest.importorskip("zarr")

from distributed_helpers import LOADER, FleetDriveLoader, make_drive, reference_map  # noqa: E402
from uplam.cli import app  # noqa: E402
from uplam.config import UplamConfig  # noqa: E402
from uplam.data import registry  # noqa: E402
from uplam.distributed import TileStoreError, write_map  # noqa: E402
from uplam.localization import (  # noqa: E402
    GlobalMap,
    Localizer,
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
    pf = ParticleFilter(stored, rng=0)
    with pytest.raises(ValueError, match="random poses on the map"):
        pf.initialize_uniform()
    cfg = UplamConfig().with_overrides(["localization.injection.enabled=true"]).localization
    with pytest.raises(ValueError, match="injection"):
        ParticleFilter(stored, cfg)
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


def test_store_arguments_and_a_uniform_start_are_refused_up_front(mapped):
    _, _, store = mapped
    for bad in (5, None):
        with pytest.raises(ValueError, match="store: expected a TileStore"):
            TileStoreGlobalMap(bad)  # type: ignore[arg-type]
    cfg = UplamConfig().with_overrides(["localization.init_mode=uniform"])
    with pytest.raises(ValueError, match="init_mode"):
        Localizer(TileStoreGlobalMap(store), cfg)


def test_localize_refuses_what_it_cannot_do_before_reading_frames(mapped, tmp_path, monkeypatch):
    path, _, store = mapped
    monkeypatch.setitem(registry.BUILTIN_DATALOADERS, "fleet-drive", LOADER)
    cfg_file = tmp_path / "config.yaml"
    CFG.save_yaml(cfg_file)
    base = ["localize", str(path), "--map", str(store.path), "--config", str(cfg_file)]
    runner = CliRunner()
    for extra, text in (
        (["--set", "localization.injection.enabled=true"], "localization.injection"),
        (["--set", "localization.init_mode=uniform"], "init_mode=uniform"),
        (["--set", "mapping.resolution_m=0.2"], "--config MAPDIR/config.yaml"),
    ):
        out = tmp_path / f"refused-{len(text)}"
        r = runner.invoke(app, [*base, *extra, "--out", str(out), "--no-progress"])
        assert r.exit_code == 2, r.output
        assert text in r.output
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
    from uplam.distributed import TileStore

    damaged = TileStore(broken)
    classes, _ = damaged.class_layers("evidential", w)
    np.testing.assert_array_equal(classes, store.layers("evidential", w).classes)
    with pytest.raises(TileStoreError):
        damaged.class_layers("log-odds-softmax", w)
