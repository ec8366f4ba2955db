"""Localizer over a dataset, trajectory files and the ``uplam localize`` command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from uplam.cli import app
from uplam.config import UplamConfig
from uplam.data import Calibration, Frame, GroundTruthMap
from uplam.geometry import se2_from_se3, se3_from_se2
from uplam.localization import Localizer, LocalMap, Odometry
from uplam.localization.localizer import LocalizationRun
from uplam.localization.synthetic import observe_local_map, straight_road_map
from uplam.localization.trajectory import kitti_text, read_tum, tum_text, write_npy, write_tum

ROAD = straight_road_map(length_m=60)


class RoadDrive:
    """An in-memory drive along the synthetic road: frames carry no sensor data, the local
    maps come from the road raster (``local_map``)."""

    name = "test-road"

    def __init__(self, path: Path | None = None, n: int = 25) -> None:
        xs = 5 + np.arange(n) * 1.0
        self.gt_poses = np.stack([se3_from_se2(x, -1.75, 0.0) for x in xs])
        self.gt_map = GroundTruthMap(ROAD.window, ROAD.classes, ROAD.instances)
        self._calibration = Calibration()

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (path / "road.txt").exists()

    def __len__(self) -> int:
        return len(self.gt_poses)

    def __getitem__(self, i: int) -> Frame:
        return Frame(
            i,
            0.1 * i,
            np.zeros((0, 3), np.float32),
            self._calibration,
            pose_world_vehicle=self.gt_poses[i],
        )


def local_map(frame: Frame) -> LocalMap:
    pose = se2_from_se3(frame.pose_world_vehicle)
    return observe_local_map(ROAD, pose, rng=frame.index, flip_fraction=0.05, dropout=0.1)


def test_localizer_runs_seeds_in_lockstep_and_reports_errors():
    cfg = UplamConfig()
    cfg.localization.init_offset = (0.0, 0.5, 0.02)
    cfg.localization.instance_mean = "observed"  # SPEC's "matched" can lose track, see docs
    runs = Localizer(ROAD, cfg, local_maps=local_map).run(RoadDrive(), seeds=[0, 1], progress=False)
    assert [r.seed for r in runs] == [0, 1]
    for run in runs:
        assert isinstance(run, LocalizationRun)
        assert run.estimates.shape == (25, 3) and run.covariances.shape == (25, 3, 3)
        assert run.summary is not None and run.errors is not None
        assert run.summary.mae["lateral"] < 0.15  # converged from 0.5 m off
        assert run.stats.steps == 25 and run.stats.resamplings == 25
        assert run.statuses.count("ok") == 25
        assert np.all(run.step_ms > 0)
        np.testing.assert_allclose(run.timestamps, 0.1 * np.arange(25))
        assert run.poses().shape == (25, 4, 4)
    assert not np.array_equal(runs[0].estimates, runs[1].estimates)
    again = Localizer(ROAD, cfg, local_maps=local_map).run(RoadDrive(), seeds=[1], progress=False)
    np.testing.assert_array_equal(again[0].estimates, runs[1].estimates)


def test_localizer_without_progress_makes_no_tqdm(monkeypatch):
    # a tqdm object, even a disabled one, starts tqdm's monitor thread in a library user's
    # process
    import uplam.localization.localizer as localizer_module

    def no_tqdm(*args, **kwargs):
        raise AssertionError("tqdm constructed with progress=False")

    monkeypatch.setattr(localizer_module, "tqdm", no_tqdm)
    runs = Localizer(ROAD, UplamConfig(), local_maps=local_map).run(
        RoadDrive(), seeds=[0], progress=False
    )
    assert len(runs) == 1


def test_localizer_inputs():
    drive = RoadDrive(n=4)
    loc = Localizer(ROAD, local_maps=local_map)
    inc = np.tile([1.0, 0.0, 0.0], (3, 1))
    odo = Odometry(inc, inc, np.ones(3))
    runs = loc.run(drive, odometry=odo, initial_pose=(5.0, -1.75, 0.0), progress=False)
    assert runs[0].estimates.shape == (4, 3)
    with pytest.raises(ValueError, match="increments"):
        loc.run(drive, odometry=np.zeros((2, 3)), progress=False)
    with pytest.raises(ValueError, match="initial_pose"):
        loc.run(drive, initial_pose=(np.nan, 0, 0), progress=False)
    with pytest.raises(ValueError, match="seeds"):
        loc.run(drive, seeds=[], progress=False)
    # NaN odometry is counted and skipped, not a crash
    bad = inc.copy()
    bad[1] = np.nan
    run = loc.run(drive, odometry=bad, progress=False)[0]
    assert run.stats.invalid_odometry == 1
    assert np.all(np.isfinite(run.estimates))


def test_trajectory_files_round_trip(tmp_path):
    poses = np.stack([se3_from_se2(x, 2 * x, 0.3 * x) for x in np.linspace(-3, 3, 7)])
    poses[2, :3, 3] += [0.0, 0.0, 1.5]
    t = np.linspace(0, 0.6, 7)
    write_tum(tmp_path / "a.tum", t, poses)
    t2, p2 = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(t2, t)
    np.testing.assert_allclose(p2, poses, atol=1e-6)
    rows = np.loadtxt(__import__("io").StringIO(kitti_text(poses)))
    np.testing.assert_allclose(rows.reshape(-1, 3, 4), poses[:, :3], atol=1e-8)
    write_npy(tmp_path / "a.npy", poses)
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy", allow_pickle=False), poses)
    with pytest.raises(ValueError, match="poses"):
        write_npy(tmp_path / "b.npy", poses[:, :3])


def test_cli_writes_trajectories_errors_metrics_and_plot(tmp_path, monkeypatch):
    from uplam.data import registry

    monkeypatch.setitem(registry.BUILTIN_DATALOADERS, "test-road", f"{__name__}:RoadDrive")
    monkeypatch.setattr(Localizer, "local_map", lambda self, frame: local_map(frame))
    data = tmp_path / "drive"
    data.mkdir()
    (data / "road.txt").write_text("road\n")
    out = tmp_path / "results"
    result = CliRunner().invoke(
        app,
        [
            "localize",
            str(data),
            "--map",
            "ground-truth",
            "--out",
            str(out),
            "--particles",
            "80",
            "--seeds",
            "2",
            "--set",
            "localization.init_sigma_xy_m=0.3",
            "--set",
            "localization.instance_mean=observed",
            "--no-progress",
        ],
    )
    assert result.exit_code == 0, result.output
    run = out
    for seed in (0, 1):
        for ext in ("tum", "kitti", "npy"):
            assert (run / f"trajectory_seed{seed}.{ext}").stat().st_size > 0
        assert (run / f"errors_seed{seed}.csv").read_text().startswith("frame,timestamp")
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["seeds"] == [0, 1] and metrics["frames"] == 25
    assert metrics["over_seeds"]["mean"]["mae"]["lateral"] < 0.2
    assert (run / "errors.png").read_bytes()[:4] == b"\x89PNG"
    cfg = UplamConfig.from_yaml(run / "config.yaml")
    assert cfg.localization.num_particles == 80
    assert "MAE over seeds" in result.output
    # the metrics table: one row per seed and the mean over seeds, with the numbers of metrics.json
    assert "Localization errors" in result.output and "mean ± std" in result.output
    seed0 = metrics["per_seed"]["0"]["errors"]["mae"]["translational"]
    assert f"{seed0:.3f}" in result.output

    bad = CliRunner().invoke(
        app,
        [
            "localize",
            str(data),
            "--map",
            str(tmp_path / "nomap"),
            "--out",
            str(out),
            "--no-progress",
        ],
    )
    assert bad.exit_code == 2 and "does not exist" in bad.output
    # without --out: results/<timestamp>/ and results/latest under run.results_dir
    monkeypatch.chdir(tmp_path)
    again = CliRunner().invoke(
        app, ["localize", str(data), "--map", "ground-truth", "--particles", "30", "--no-progress"]
    )
    assert again.exit_code == 0, again.output
    assert (tmp_path / "results" / "latest" / "metrics.json").exists()
    bad = CliRunner().invoke(
        app,
        [
            "localize",
            str(data),
            "--map",
            "ground-truth",
            "--set",
            "localization.nope=1",
            "--no-progress",
        ],
    )
    assert bad.exit_code == 2


class PoselessDrive(RoadDrive):
    """The road drive without reference poses (as a KITTI drive without oxts)."""

    def __init__(self, path: Path | None = None, n: int = 12) -> None:
        super().__init__(path, n)
        self.reference = self.gt_poses
        self.gt_poses = None

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (path / "poseless.txt").exists()

    def __len__(self) -> int:
        return len(self.reference)

    def __getitem__(self, i: int) -> Frame:
        return Frame(i, 0.1 * i, np.zeros((0, 3), np.float32), self._calibration)


def local_map_from_reference(drive: PoselessDrive):
    def build(frame: Frame) -> LocalMap:
        pose = se2_from_se3(drive.reference[frame.index])
        return observe_local_map(ROAD, pose, rng=frame.index, flip_fraction=0.05, dropout=0.1)

    return build


def test_reference_poses_from_outside_the_dataset(tmp_path, monkeypatch):
    drive = PoselessDrive()
    cfg = UplamConfig().with_overrides(["localization.init_sigma_xy_m=0.3"])
    loc = Localizer(ROAD, cfg, local_maps=local_map_from_reference(drive))
    with pytest.raises(ValueError, match="reference poses"):
        loc.run(drive, progress=False)
    with pytest.raises(ValueError, match="reference_poses"):
        loc.run(drive, reference_poses=drive.reference[:3], progress=False)
    scaled = drive.reference.copy()
    scaled[2, :3, :3] *= 2.0
    with pytest.raises(ValueError, match=r"reference_poses\[2\]: the 3x3 block is not a rotation"):
        loc.run(drive, reference_poses=scaled, progress=False)
    with pytest.raises(ValueError, match="seeds: must be >= 0"):
        loc.run(drive, seeds=[-1], reference_poses=drive.reference, progress=False)
    run = loc.run(drive, reference_poses=drive.reference, progress=False)[0]
    assert run.summary is not None and run.summary.mae["translational"] < 0.5

    # the same through the CLI: --poses file:PATH supplies the reference
    from uplam.data import registry

    monkeypatch.setitem(registry.BUILTIN_DATALOADERS, "test-poseless", f"{__name__}:PoselessDrive")
    monkeypatch.setattr(
        Localizer, "local_map", lambda self, frame: local_map_from_reference(drive)(frame)
    )
    data = tmp_path / "drive"
    data.mkdir()
    (data / "poseless.txt").write_text("x\n")
    np.save(tmp_path / "poses.npy", drive.reference)
    out = tmp_path / "out"
    args = ["localize", str(data), "--map", "ground-truth", "--out", str(out), "--no-progress"]
    args += ["--set", "localization.init_sigma_xy_m=0.3"]
    failed = CliRunner().invoke(app, args)
    assert failed.exit_code == 1 and "ground-truth map" not in failed.output
    result = CliRunner().invoke(app, [*args, "--poses", f"file:{tmp_path / 'poses.npy'}"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["reference_poses"].startswith("file:")
    assert metrics["over_seeds"]["mean"]["mae"]["translational"] < 0.5


def test_kitti_text_round_trips_exactly_at_utm_coordinates_and_tum_has_no_negative_zeros():
    poses = np.stack([se3_from_se2(5_300_000.123456789, 690_000.987654321, 0.0)] * 2)
    poses[1] = se3_from_se2(5_300_000.0004, -3.0e-13, np.pi / 2)
    rows = [list(map(float, line.split())) for line in kitti_text(poses).splitlines()]
    np.testing.assert_array_equal(np.array(rows).reshape(-1, 3, 4), poses[:, :3, :])
    text = tum_text(np.array([0.0, 0.1]), poses)
    assert "-0.000" not in text
