"""Plausibility checks of a drive (uplam.data.plausibility): each silent geometry mistake of the
audit gives its finding, good drives (simulated, KITTI) give none, and the CLI reports them."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from simulation_support import small_config
from uplam.cli import app
from uplam.config import ConfigError, UplamConfig
from uplam.config.models import LocalizationConfig
from uplam.data import Calibration, CameraCalibration
from uplam.data.plausibility import (
    MIN_MOVING_STEPS,
    check_calibration_plausibility,
    check_drive,
    check_localization_config,
    check_pose_plausibility,
    check_timestamps,
    measure_poses,
)
from uplam.datasets.folder import FolderDataset, write_drive
from uplam.simulation import SyntheticDrive

KITTI_DRIVE = Path("data/kitti_raw/2011_09_26/2011_09_26_drive_sfnd_sync")


def codes(findings) -> list[str]:
    return [f.code for f in findings]


@pytest.fixture(scope="module")
def drive() -> SyntheticDrive:
    """60 frames of the small town: poses, timestamps and calibration without rendering."""
    return SyntheticDrive(small_config(seed=1, frames=60))


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> Path:
    """A 4-frame drive folder (small images) to map and localize on the command line."""
    out = tmp_path_factory.mktemp("plausibility") / "town"
    write_drive(SyntheticDrive(small_config(seed=3, frames=4)), out, source={"generator": "test"})
    return out


def copy_with(written: Path, dst: Path, *, timestamps_scale: float = 1.0) -> Path:
    shutil.copytree(written, dst)
    stamps = np.loadtxt(dst / "timestamps.txt") * timestamps_scale
    (dst / "timestamps.txt").write_text("".join(f"{t!r}\n" for t in stamps.tolist()))
    return dst


# --- good drives give nothing ----------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_simulated_drives_give_no_finding(seed):
    d = SyntheticDrive(seed=seed)  # the demo's full drive, with its stops
    fig = measure_poses(d.gt_poses, d.timestamps)
    assert fig.forward == pytest.approx(1.0, abs=0.01) and fig.up == pytest.approx(1.0)
    assert check_drive(d, frames=0) == []
    assert check_pose_plausibility(d.gt_poses) == []  # without timestamps too


def test_standing_still_is_not_a_step():
    d = SyntheticDrive(seed=0)
    poses, stamps = d.gt_poses, d.timestamps
    fig = measure_poses(poses, stamps)
    assert fig.moving_steps < len(d) - 1  # the drive stands at a stop
    # a car waiting with odometry jitter of a few cm in every direction
    rng = np.random.default_rng(0)
    wait = np.repeat(poses[:1], 40, axis=0)
    wait[:, :2, 3] += rng.normal(0.0, 0.01, size=(40, 2))
    jittery = np.concatenate([wait, poses[1:]])
    jitter_stamps = np.concatenate([np.arange(40) * 0.1, stamps[1:] + 4.0])
    assert check_pose_plausibility(jittery, jitter_stamps) == []
    assert measure_poses(wait, np.arange(40) * 0.1).moving_steps == 0


def test_a_drive_of_a_few_frames_gives_no_finding(drive):
    poses, stamps = drive.gt_poses, drive.timestamps
    few = MIN_MOVING_STEPS - 2
    inverted = np.linalg.inv(poses[:few])
    assert check_pose_plausibility(inverted, stamps[:few]) == []  # too little to judge
    assert check_drive(SyntheticDrive(small_config(seed=2, frames=3))) == []
    assert check_pose_plausibility(poses[:1], stamps[:1]) == []
    assert check_timestamps(stamps[:1]) == []


def test_the_kitti_drive_gives_no_finding():
    places = (Path(__file__).resolve().parents[1] / ".." / "shared", Path("/work/shared"))
    shared = next((p for p in places if (p / KITTI_DRIVE).is_dir()), None)
    if shared is None:
        pytest.skip("the KITTI drive of ../shared (or /work/shared) is absent")
    from uplam.datasets.kitti import KittiRawDataset

    kitti = KittiRawDataset(shared / KITTI_DRIVE)
    assert check_drive(kitti) == []  # timestamps and calibration (it has no poses)
    pytest.importorskip("kiss_icp", reason="the kiss-icp extra gives the KITTI drive poses")
    from uplam.data.pose_sources import resolve_poses

    poses = resolve_poses("kiss-icp", kitti, None, progress=False)
    # it drives 7.6 m and then waits at a light, odometry jittering
    assert measure_poses(poses, kitti.timestamps).moving_steps >= MIN_MOVING_STEPS
    assert check_drive(kitti, poses=poses) == []


# --- each mistake gives its finding ----------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_inverted_or_transposed_poses_move_sideways_or_backwards(seed):
    d = SyntheticDrive(seed=seed)
    poses, stamps = d.gt_poses, d.timestamps
    transposed = poses.copy()
    transposed[:, :3, :3] = np.swapaxes(poses[:, :3, :3], 1, 2)
    for wrong in (np.linalg.inv(poses), transposed):
        found = check_pose_plausibility(wrong, stamps)
        assert codes(found) == ["poses-direction"]
        assert "median t_x/|t|" in found[0].message and "inverted" in found[0].message


def test_poses_in_millimetres_are_too_fast(drive):
    mm = drive.gt_poses
    mm[:, :3, 3] *= 1000.0
    found = check_pose_plausibility(mm, drive.timestamps)
    assert codes(found) == ["poses-too-fast"] and "millimetres" in found[0].message
    speed = measure_poses(mm, drive.timestamps).speed_mps
    assert speed is not None and speed > 1000.0
    assert codes(check_pose_plausibility(mm)) == ["poses-too-fast"]  # per step, no timestamps


def test_a_camera_style_vehicle_frame_or_a_world_z_down_is_not_upright(drive):
    # vehicle <- camera-style vehicle: x right, y down, z forward
    cam_style = np.eye(4)
    cam_style[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    found = check_pose_plausibility(drive.gt_poses @ cam_style, drive.timestamps)
    assert "poses-not-upright" in codes(found)
    assert measure_poses(drive.gt_poses @ cam_style).up == pytest.approx(0.0, abs=0.05)
    roll = np.diag([1.0, -1.0, -1.0, 1.0])  # world z down: 180 deg about x
    found = check_pose_plausibility(roll @ drive.gt_poses, drive.timestamps)
    assert codes(found) == ["poses-not-upright"] and "z axis down" in found[0].message


def test_timestamps_in_nanoseconds(drive):
    found = check_timestamps(drive.timestamps * 1e9)
    assert codes(found) == ["timestamps-unit"] and "nanoseconds" in found[0].message
    assert check_timestamps(drive.timestamps) == []
    assert codes(check_timestamps(drive.timestamps[::-1])) == ["timestamps-not-increasing"]
    # timestamps of another unit do not make the speed check guess
    assert check_pose_plausibility(drive.gt_poses, drive.timestamps * 1e9) == []


def test_an_inverted_t_cam_lidar_is_not_upright(drive):
    cal = drive.calibration
    assert check_calibration_plausibility(cal) == []
    (cam,) = cal.cameras.values()
    inverted = CameraCalibration(
        cam.name, cam.intrinsics, cam.width, cam.height, np.linalg.inv(cam.T_cam_lidar)
    )
    found = check_calibration_plausibility(Calibration({cam.name: inverted}, cal.T_vehicle_lidar))
    assert codes(found) == ["camera-not-upright"] and "not inverted" in found[0].message


def test_intrinsics_of_another_image_size(drive):
    cal = drive.calibration
    (cam,) = cal.cameras.values()

    def with_camera(K: np.ndarray, w: int, h: int) -> Calibration:
        return Calibration(
            {cam.name: CameraCalibration(cam.name, K, w, h, cam.T_cam_lidar)},
            cal.T_vehicle_lidar,
        )

    halved = with_camera(cam.intrinsics, cam.width // 2, cam.height // 2)
    found = check_calibration_plausibility(halved)
    assert codes(found) == ["camera-principal-point"] and "(1.00, 1.00)" in found[0].message
    swapped = cam.intrinsics.copy()
    swapped[0, 2], swapped[1, 2] = cam.intrinsics[1, 2], cam.intrinsics[0, 2]
    found = check_calibration_plausibility(with_camera(swapped, cam.width, cam.height))
    assert codes(found) == ["camera-principal-point"] and "swapped" in found[0].message
    # images halved after calibrating, the calibration kept
    sizes = {cam.name: (cam.width // 2, cam.height // 2)}
    found = check_calibration_plausibility(cal, sizes)
    assert codes(found) == ["camera-image-size", "camera-principal-point"]


def test_a_yaw_offset_in_degrees_is_refused_or_warned():
    with pytest.raises(ConfigError, match=r"init_offset.*radians"):
        UplamConfig().with_overrides(["localization.init_offset=[0, 0, 5]"])
    with pytest.raises(ValidationError, match=r"init_offset.*radians"):
        LocalizationConfig(init_offset=(0.0, 0.0, -4.0))
    assert check_localization_config(LocalizationConfig()) == []
    assert check_localization_config(LocalizationConfig(init_offset=(0.0, 0.5, 0.0873))) == []
    found = check_localization_config(LocalizationConfig(init_offset=(0.0, 0.0, 0.6)))
    assert codes(found) == ["config-yaw-degrees"] and "localization.init_offset" in found[0].message
    # a wide yaw sigma may be meant: a warning, never refused
    found = check_localization_config(LocalizationConfig(init_sigma_yaw_rad=3.0))
    assert codes(found) == ["config-yaw-degrees"] and "init_sigma_yaw_rad" in found[0].message
    uniform = LocalizationConfig(init_sigma_yaw_rad=3.0, init_mode="uniform")
    assert check_localization_config(uniform) == []
    assert f"{math.radians(5):.4f}" == "0.0873"  # the audit's 5 (degrees meant)


def test_check_drive_reads_a_drive_folder(written, tmp_path):
    assert check_drive(FolderDataset(written)) == []
    ns = copy_with(written, tmp_path / "ns", timestamps_scale=1e9)
    assert codes(check_drive(FolderDataset(ns))) == ["timestamps-unit"]


# --- the command line ------------------------------------------------------------------------


def test_uplam_map_warns_and_records_the_findings(written, tmp_path):
    ns = copy_with(written, tmp_path / "ns", timestamps_scale=1e9)
    runner = CliRunner()
    args = ["--no-progress", "--set", "mapping.resolution_m=0.5"]
    r = runner.invoke(app, ["map", str(ns), "--out", str(tmp_path / "bad"), *args])
    assert r.exit_code == 0, r.output
    # (the coarse cells also skip the scores, with a warning of their own)
    lines = [x for x in r.stderr.splitlines() if x.startswith(f"warning: {ns}: ")]
    assert len(lines) == 1 and lines[0].startswith(f"warning: {ns}: timestamps: the median")
    summary = json.loads((tmp_path / "bad" / "summary.json").read_text())
    assert summary["warnings"] == [lines[0].removeprefix("warning: ")]
    r = runner.invoke(app, ["map", str(written), "--out", str(tmp_path / "good"), *args])
    assert r.exit_code == 0, r.output
    assert f"warning: {written}: " not in r.stderr
    assert json.loads((tmp_path / "good" / "summary.json").read_text())["warnings"] == []


def test_uplam_map_of_several_drives_warns_per_drive(written, tmp_path):
    ns = copy_with(written, tmp_path / "ns", timestamps_scale=1e9)
    out = tmp_path / "fleet"
    args = ["--out", str(out), "--no-progress", "--set", "mapping.resolution_m=0.5"]
    r = CliRunner().invoke(app, ["map", str(written), str(ns), *args])
    assert r.exit_code == 0, r.output
    # the two drives' clocks both start at 0: the build's clock-overlap warning comes too
    lines = [
        x
        for x in r.stderr.splitlines()
        if x.startswith("warning: ") and "overlapping map times" not in x
    ]
    assert [x.split(": ")[1] for x in lines] == [str(ns)]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["warnings"][0] == lines[0].removeprefix("warning: ")
    assert len(summary["warnings"]) == 2 and "overlapping map times" in summary["warnings"][1]
    assert summary["datasets"] == [str(written), str(ns)]


def test_uplam_localize_warns_and_records_the_findings(written, tmp_path):
    out = tmp_path / "loc"
    args = ["--map", "ground-truth", "--out", str(out), "--particles", "10", "--seeds", "1"]
    args += ["--no-progress", "--set", "localization.init_offset=[0, 0, 0.6]"]
    r = CliRunner().invoke(app, ["localize", str(written), *args])
    assert r.exit_code == 0, r.output
    # the configuration's finding; the 34 deg offset also makes the filter note that it
    # compares few mapped cells at first (a warning of its own, after the run)
    lines = [x for x in r.stderr.splitlines() if x.startswith("warning: localization.")]
    assert len(lines) == 1 and lines[0].startswith("warning: localization.init_offset: ")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["warnings"][0] == lines[0].removeprefix("warning: ")


def test_uplam_localize_prints_the_filters_notes_once_and_records_them(
    written, tmp_path, monkeypatch
):
    # a threshold of 1 counts every update whose particles miss any mapped cell: the
    # lost-track note comes, in the command's own format, and lands in metrics.json.
    # Without pytest's root handlers, so that the command's logging.basicConfig installs its
    # own, as in a terminal (which printed every note once more per seed)
    import logging

    monkeypatch.setattr(logging.getLogger(), "handlers", [])
    out = tmp_path / "loc"
    args = ["--map", "ground-truth", "--out", str(out), "--particles", "10", "--seeds", "2"]
    args += ["--no-progress", "--set", "localization.low_overlap_fraction=1.0"]
    r = CliRunner().invoke(app, ["localize", str(written), *args])
    assert r.exit_code == 0, r.output
    notes = [x for x in r.stderr.splitlines() if "mapped" in x and x.startswith("warning: ")]
    assert notes and all(x.startswith(f"warning: {written}: ") for x in notes)
    assert "WARNING" not in r.stderr  # not also through the last-resort handler
    metrics = json.loads((out / "metrics.json").read_text())
    assert [x.removeprefix("warning: ") for x in notes] == [
        w for w in metrics["warnings"] if "mapped" in w
    ]
    assert all(s["stats"]["low_overlap_updates"] > 0 for s in metrics["per_seed"].values())
