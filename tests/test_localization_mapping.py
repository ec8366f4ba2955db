"""Localization against the real mapping stack: adapters from PanopticMap, local maps from
``build_local_map``, ``uplam map`` -> ``uplam localize``, and with the simulator
``uplam simulate`` -> ``uplam map`` -> ``uplam localize`` (skipped until it lands)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mapping_helpers import TinyDriveLoader
from uplam import mapping, simulation
from uplam.classes import VOID_ID
from uplam.cli import app
from uplam.config import UplamConfig
from uplam.data import registry
from uplam.geometry import GridWindow
from uplam.localization import GlobalMap, Localizer, LocalMap

FRAMES = 30


def tiny_map(tmp_path):
    drive = TinyDriveLoader(tmp_path, frames=3)
    builder = mapping.MapBuilder()
    for i in range(len(drive)):
        builder.integrate(drive[i], pose_world_vehicle=drive.gt_poses[i])
    return drive, builder.map


def test_adapters_of_a_tiny_drive(tmp_path):
    drive, pm = tiny_map(tmp_path)
    g = GlobalMap.from_panoptic_map(pm)
    layers = pm.layers("evidential")
    assert g.window == pm.window()
    np.testing.assert_array_equal(g.classes, layers.classes)
    np.testing.assert_array_equal(g.instances, layers.instances)
    assert set(g.classes_present().tolist()) >= {0, 2}  # road and the sign
    assert g.instances.max() > 0
    # filled from the observed cells: the dense layers of any window, also one reaching
    # beyond the map, in every aggregator
    w = pm.window()
    for method in ("evidential", "log-odds-softmax", "latest"):
        for window in (GridWindow(w.ix0 - 7, w.iy0 + 5, w.nx // 2, w.ny + 9, w.resolution), w):
            g = GlobalMap.from_panoptic_map(pm, method, window)
            dense = pm.layers(method, window, probabilities=False)
            np.testing.assert_array_equal(g.classes, dense.classes)
            np.testing.assert_array_equal(g.instances, dense.instances)
    single = mapping.build_local_map(drive[0])
    local = LocalMap.from_panoptic_map(single, "latest")
    cells = single.cells("latest")
    keep = cells.classes != VOID_ID
    assert len(local) == int(keep.sum()) > 100
    np.testing.assert_array_equal(local.instances, cells.instances[keep])
    assert local.instances.max() > 0  # the sign's landmark id, local to the frame


@pytest.fixture
def mapped_tiny_drive(tmp_path, monkeypatch):
    """A tiny drive folder and its map in tmp_path / "map", written by ``uplam map``."""
    monkeypatch.setitem(
        registry.BUILTIN_DATALOADERS, "tiny-drive", "mapping_helpers:TinyDriveLoader"
    )
    data = tmp_path / "drive"
    data.mkdir()
    (data / "tiny-drive.marker").write_text("")
    r = CliRunner().invoke(app, ["map", str(data), "--out", str(tmp_path / "map")])
    assert r.exit_code == 0, r.output
    return data


def test_localize_a_map_written_by_uplam_map(tmp_path, mapped_tiny_drive):
    data = mapped_tiny_drive
    runner = CliRunner()
    out = tmp_path / "loc"
    r = runner.invoke(
        app,
        [
            "localize",
            str(data),
            "--map",
            str(tmp_path / "map"),
            "--out",
            str(out),
            "--particles",
            "50",
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 4
    assert metrics["per_seed"]["0"]["stats"]["steps"] == 4
    assert (out / "trajectory_seed0.kitti").read_text().count("\n") == 4
    assert (out / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the map file itself is accepted too; a corrupt one is a clear error
    r = runner.invoke(
        app,
        [
            "localize",
            str(data),
            "--map",
            str(tmp_path / "map" / "map.npz"),
            "--out",
            str(tmp_path / "loc2"),
            "--particles",
            "20",
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    (tmp_path / "bad.npz").write_bytes(b"not a map")
    r = runner.invoke(
        app,
        ["localize", str(data), "--map", str(tmp_path / "bad.npz"), "--no-progress"],
    )
    assert r.exit_code == 2 and "error" in r.output


def test_localize_on_the_command_line_equals_the_dense_map(tmp_path, mapped_tiny_drive):
    """`uplam localize` scores in windows of a SparseGlobalMap: the trajectories are those of
    the dense GlobalMap over the map's bounding box, bit for bit."""
    data = mapped_tiny_drive
    out = tmp_path / "loc"
    args = ["localize", str(data), "--map", str(tmp_path / "map"), "--out", str(out)]
    r = CliRunner().invoke(app, [*args, "--particles", "40", "--seeds", "2", "--no-progress"])
    assert r.exit_code == 0, r.output
    pm = mapping.PanopticMap.load(tmp_path / "map" / "map.npz")
    cfg = UplamConfig().with_overrides(["localization.num_particles=40"])
    dataset = registry.DataloaderRegistry.default().open(data)
    runs = Localizer(GlobalMap.from_panoptic_map(pm), cfg).run(dataset, [0, 1], progress=False)
    for run in runs:
        written = np.load(out / f"trajectory_seed{run.seed}.npy")
        np.testing.assert_array_equal(written, run.poses())


def test_localize_records_its_seeds_and_refuses_maps_it_cannot_use(tmp_path, mapped_tiny_drive):
    data = mapped_tiny_drive
    runner = CliRunner()
    base = ["localize", str(data), "--map", str(tmp_path / "map"), "--particles", "20"]
    r = runner.invoke(app, [*base, "--seeds", "2", "--out", str(tmp_path / "a"), "--no-progress"])
    assert r.exit_code == 0, r.output
    config = tmp_path / "a" / "config.yaml"
    assert UplamConfig.from_yaml(config).evaluation.seeds == [0, 1]
    r = runner.invoke(
        app,
        [*base[:4], "--config", str(config), "--out", str(tmp_path / "b"), "--no-progress"],
    )
    assert r.exit_code == 0, r.output
    again = json.loads((tmp_path / "b" / "metrics.json").read_text())
    first = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert again["seeds"] == [0, 1]
    assert again["over_seeds"]["mean"] == first["over_seeds"]["mean"]
    for i in range(2):
        a = np.load(tmp_path / "a" / f"trajectory_seed{i}.npy")
        np.testing.assert_array_equal(a, np.load(tmp_path / "b" / f"trajectory_seed{i}.npy"))
    # a map of other classes, and a map without cells, are refused with a reason
    other = ["--set", "classes=[{name: road, color: [1, 2, 3]}]"]
    r = runner.invoke(app, [*base, *other, "--out", str(tmp_path / "c"), "--no-progress"])
    assert r.exit_code == 2 and "differ from the configuration" in r.output
    assert not (tmp_path / "c").exists()  # refused before the run: no empty output folder
    mapping.MapBuilder().map.save(tmp_path / "empty.npz")
    r = runner.invoke(
        app,
        [*base[:3], str(tmp_path / "empty.npz"), "--out", str(tmp_path / "d"), "--no-progress"],
    )
    assert r.exit_code != 0 and "no observed cells" in r.output


@pytest.fixture(scope="module")
def drive_and_map():
    cfg = UplamConfig().with_overrides([f"simulation.drive.num_frames={FRAMES}"])
    drive = simulation.SyntheticDrive(cfg)
    frames = [drive[i] for i in range(len(drive))]
    builder = mapping.MapBuilder(cfg)
    for frame in frames:
        builder.integrate(frame)
    return cfg, drive, frames, builder.map


class Frames:
    def __init__(self, drive, frames):
        self.gt_poses = drive.gt_poses
        self._frames = frames

    def __len__(self):
        return len(self._frames)

    def __getitem__(self, i):
        return self._frames[i]


def test_adapters_follow_the_panoptic_map(drive_and_map):
    cfg, _, frames, pm = drive_and_map
    g = GlobalMap.from_panoptic_map(pm, "evidential")
    layers = pm.layers("evidential")
    assert g.window == pm.window() and g.num_classes == pm.taxonomy.num_classes
    np.testing.assert_array_equal(g.classes, layers.classes)
    np.testing.assert_array_equal(g.instances, layers.instances)
    single = mapping.build_local_map(frames[5], None, cfg)
    local = LocalMap.from_panoptic_map(single)
    cells = single.cells("evidential")
    keep = cells.classes != VOID_ID
    assert len(local) == int(keep.sum()) > 500
    np.testing.assert_allclose(local.xy[:, 0], (cells.ix[keep] + 0.5) * single.resolution)
    np.testing.assert_allclose(local.xy[:, 1], (cells.iy[keep] + 0.5) * single.resolution)
    np.testing.assert_array_equal(local.uncertainty, cells.uncertainty[keep])


def test_localizer_with_local_maps_from_build_local_map(drive_and_map):
    cfg, drive, frames, pm = drive_and_map
    cfg = cfg.model_copy(deep=True)
    cfg.localization.init_offset = (0.0, 0.5, np.radians(2.0))
    g = GlobalMap.from_panoptic_map(pm, cfg.mapping.method)
    runs = Localizer(g, cfg).run(Frames(drive, frames), seeds=[0, 1], progress=False)
    for run in runs:
        assert run.statuses.count("ok") == FRAMES
        assert run.summary.mae["lateral"] < 0.15
        assert np.abs(run.errors.lateral[10:]).mean() < 0.1


@pytest.mark.slow
def test_simulate_map_localize_on_the_command_line(tmp_path):
    runner = CliRunner()
    data, maps, out = tmp_path / "drive", tmp_path / "map", tmp_path / "loc"
    r = runner.invoke(app, ["simulate", "--out", str(data), "--frames", "20"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["map", str(data), "--out", str(maps)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(
        app,
        [
            "localize",
            str(data),
            "--map",
            str(maps),
            "--out",
            str(out),
            "--seeds",
            "2",
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 20 and metrics["seeds"] == [0, 1]
    assert metrics["over_seeds"]["mean"]["mae"]["lateral"] < 0.2
    assert (out / "trajectory_seed1.tum").exists() and (out / "errors.png").exists()
    # odometry from a pose file (here the reference poses themselves: no noise at all)
    np.save(
        tmp_path / "poses.npy",
        simulation.SyntheticDrive(
            UplamConfig().with_overrides(["simulation.drive.num_frames=20"])
        ).gt_poses,
    )
    r = runner.invoke(
        app,
        [
            "localize",
            str(data),
            "--map",
            str(maps),
            "--out",
            str(tmp_path / "loc2"),
            "--odometry",
            f"file:{tmp_path / 'poses.npy'}",
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    metrics = json.loads((tmp_path / "loc2" / "metrics.json").read_text())
    assert metrics["odometry"].startswith("file:")
    assert metrics["over_seeds"]["mean"]["mae"]["translational"] < 0.2
