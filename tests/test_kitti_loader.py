"""KITTI raw loader: calibration, projection, frames, oxts poses, bad input (no torch)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from uplam.data.registry import DataloaderRegistry
from uplam.datasets.kitti import (
    KittiCalibration,
    KittiRawDataset,
    oxts_poses,
    parse_timestamps,
    read_calib_file,
    read_velodyne_scan,
)

DATE = "kitti_raw/2011_09_26"
DRIVE = "2011_09_26_drive_sfnd_sync"


@pytest.fixture(scope="module")
def date_dir(shared_dir: Path) -> Path:
    return shared_dir / "data" / DATE


@pytest.fixture(scope="module")
def drive(date_dir: Path) -> KittiRawDataset:
    return KittiRawDataset(date_dir / DRIVE)


def test_calibration_files_parse_to_their_known_values(date_dir: Path) -> None:
    cam = read_calib_file(date_dir / "calib_cam_to_cam.txt")
    assert "calib_time" not in cam  # text field skipped
    P2 = cam["P_rect_02"].reshape(3, 4)
    assert P2[0, 0] == pytest.approx(721.5377)
    assert P2[0, 2] == pytest.approx(609.5593)
    assert P2[1, 2] == pytest.approx(172.854)
    assert P2[:, 3] == pytest.approx([44.85728, 0.2163791, 0.002745884])
    assert cam["R_rect_00"][:3] == pytest.approx([0.9999239, 0.00983776, -0.007445048])
    assert cam["S_rect_02"] == pytest.approx([1242.0, 375.0])

    calib = KittiCalibration.from_folder(date_dir / DRIVE)  # found in the parent folder
    assert calib.T_velo_to_cam[0, :3] == pytest.approx([7.533745e-03, -9.999714e-01, -6.16602e-04])
    assert calib.T_velo_to_cam[:3, 3] == pytest.approx(
        [-4.069766e-03, -7.631618e-02, -2.717806e-01]
    )
    assert calib.T_imu_to_velo is not None
    assert calib.T_imu_to_velo[:3, 3] == pytest.approx([-0.8086759, 0.3195559, -0.7997231])
    assert calib.image_size["image_02"] == (1242, 375)
    # the vehicle frame is the IMU frame: vehicle <- lidar = (velo <- imu)^-1
    # (the file rounds rotations to 7 digits, so the rigid inverse is exact to ~1e-7)
    assert calib.T_vehicle_lidar @ calib.T_imu_to_velo == pytest.approx(np.eye(4), abs=1e-6)


def test_uplam_camera_equals_kitti_projection(date_dir: Path) -> None:
    calib = KittiCalibration.from_folder(date_dir)
    for name in ("image_02", "image_03"):
        cam = calib.camera(name)
        P = calib.P_rect[name] @ calib.R_rect_00 @ calib.T_velo_to_cam
        assert cam.intrinsics @ cam.T_cam_lidar[:3] == pytest.approx(P, abs=1e-9)
        assert cam.intrinsics == pytest.approx(calib.P_rect[name][:, :3])
        rng = np.random.default_rng(0)
        pts = np.column_stack(
            [rng.uniform(2, 40, 500), rng.uniform(-10, 10, 500), rng.normal(size=500)]
        )
        uv, depth = cam.project(pts)
        homo = np.column_stack([pts, np.ones(len(pts))]) @ P.T
        assert depth == pytest.approx(homo[:, 2])
        assert uv == pytest.approx(homo[:, :2] / homo[:, 2:], abs=1e-9)


def test_real_lidar_points_project_into_image_02(drive: KittiRawDataset) -> None:
    frame = drive[0]
    cam = frame.calibration.cameras["image_02"]
    pts = frame.points
    assert pts.shape[1] == 4 and pts.dtype == np.float32 and 100_000 < len(pts) < 130_000
    uv, depth = cam.project(pts)
    rng_m = np.linalg.norm(pts[:, :3], axis=1)
    inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0)
    inside &= (uv[:, 1] < cam.height) & (rng_m <= 40.0)
    assert 10_000 < inside.sum() < 30_000
    # what the camera sees lies ahead of the Velodyne (x forward) within its ~81 deg field
    ahead = pts[inside]
    assert np.all(ahead[:, 0] > 0)
    assert np.all(np.abs(np.arctan2(ahead[:, 1], ahead[:, 0])) < np.deg2rad(50))
    # ground points (about 1.73 m below the Velodyne) land in the lower image half
    ground = inside & (pts[:, 2] < -1.5) & (pts[:, 0] < 15)
    assert ground.sum() > 500 and np.all(uv[ground, 1] > cam.height / 2)
    # points above the Velodyne far away land in the upper half
    high = inside & (pts[:, 2] > 0.5) & (pts[:, 0] > 10)
    assert np.all(uv[high, 1] < 173)  # the principal point row is 172.85


def test_drive_frames_and_registry(drive: KittiRawDataset, date_dir: Path) -> None:
    assert len(drive) == 78
    registry = DataloaderRegistry.default()
    assert registry.guess(date_dir / DRIVE) == "kitti"
    assert not KittiRawDataset.detect(date_dir)
    frame = drive[77]
    assert frame.index == 77 and frame.timestamp == pytest.approx(7.7)
    assert drive.timestamp_source == "assumed 10 Hz"
    assert frame.images["image_02"].shape == (375, 1242, 3)
    assert frame.images["image_02"].dtype == np.uint8
    assert frame.perception == {} and frame.pose_world_vehicle is None
    assert drive.gt_poses is None and drive.pose_source.startswith("none")
    assert drive[-1].index == 77
    with pytest.raises(IndexError):
        drive[78]


def _mini_drive(tmp_path: Path, date_dir: Path, n: int = 3) -> Path:
    """A small KITTI drive with oxts and timestamps (real calibration, synthetic content)."""
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        (date).mkdir(parents=True, exist_ok=True)
        shutil.copy(date_dir / name, date / name)
    for sub in ("image_02/data", "velodyne_points/data", "oxts/data"):
        (drive / sub).mkdir(parents=True)
    rng = np.random.default_rng(1)
    stamps = []
    for i in range(n):
        stem = f"{i:010d}"
        Image.fromarray(rng.integers(0, 255, (375, 1242, 3), dtype=np.uint8)).save(
            drive / "image_02" / "data" / f"{stem}.png"
        )
        rng.normal(size=(50, 4)).astype("<f4").tofile(
            drive / "velodyne_points/data" / f"{stem}.bin"
        )
        packet = [49.0 + 1e-5 * i, 8.4 + 2e-5 * i, 110.0 + 0.1 * i, 0.01, -0.02, 0.3 + 0.05 * i]
        packet += [0.0] * 24
        (drive / "oxts/data" / f"{stem}.txt").write_text(" ".join(map(str, packet)) + "\n")
        stamps.append(f"2011-09-26 13:02:{25 + i // 10:02d}.{(i % 10) * 103_456_789:09d}")
    (drive / "velodyne_points" / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    return drive


def _reference_oxts_pose(packet: list[float], scale: float) -> np.ndarray:
    """KITTI devkit convertOxtsToPose, written independently for the comparison."""
    lat, lon, alt, roll, pitch, yaw = packet[:6]
    er = 6378137.0
    t = np.array(
        [
            scale * lon * np.pi * er / 180.0,
            scale * er * np.log(np.tan((90.0 + lat) * np.pi / 360.0)),
            alt,
        ]
    )
    rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    ry = np.array(
        [[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]]
    )
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = rz @ ry @ rx
    T[:3, 3] = t
    return T


def test_oxts_poses_and_timestamps(tmp_path: Path, date_dir: Path) -> None:
    drive_dir = _mini_drive(tmp_path, date_dir)
    ds = KittiRawDataset(drive_dir)
    assert ds.gt_poses is not None and ds.gt_poses.shape == (3, 4, 4)
    assert ds.pose_source.startswith("oxts")
    packets = [
        [49.0 + 1e-5 * i, 8.4 + 2e-5 * i, 110.0 + 0.1 * i, 0.01, -0.02, 0.3 + 0.05 * i]
        for i in range(3)
    ]
    scale = np.cos(49.0 * np.pi / 180.0)
    ref = np.stack([_reference_oxts_pose(p, scale) for p in packets])
    ref[:, :3, 3] -= ref[0, :3, 3]
    assert ds.gt_poses == pytest.approx(ref, abs=1e-6)
    assert ds.gt_poses[0, :3, 3] == pytest.approx([0, 0, 0])
    # 2e-5 deg of longitude at 49 deg N is about 1.46 m east per frame
    assert ds.gt_poses[1, 0, 3] == pytest.approx(2e-5 * np.pi / 180 * 6378137.0 * scale)
    assert ds[1].pose_world_vehicle == pytest.approx(ds.gt_poses[1])
    assert ds.timestamp_source == "velodyne_points/timestamps.txt"
    assert ds.timestamps == pytest.approx([0.0, 0.103456789, 0.206913578])
    assert oxts_poses(np.array(packets))[2] == pytest.approx(ds.gt_poses[2])
    assert ds.geo_origin == pytest.approx(packets[0][:3])
    # with another drive's origin the poses move into that drive's frame
    shifted = KittiRawDataset(drive_dir, origin=[49.0 - 1e-4, 8.4 - 1e-4, 100.0])
    assert shifted.geo_origin == pytest.approx([49.0 - 1e-4, 8.4 - 1e-4, 100.0])
    offset = shifted.gt_poses[:, :3, 3] - ds.gt_poses[:, :3, 3]
    assert offset == pytest.approx(np.tile(offset[0], (3, 1)), abs=1e-3)  # about one shift
    assert offset[0] == pytest.approx([7.303, 11.132, 10.0], rel=1e-3)  # east, north, up
    np.testing.assert_allclose(shifted.gt_poses[:, :3, :3], ds.gt_poses[:, :3, :3])
    with pytest.raises(ValueError, match="origin"):
        KittiRawDataset(drive_dir, origin=[95.0, 0.0, 0.0])


def test_oxts_poses_of_a_split_drive_share_the_first_origin() -> None:
    rng = np.random.default_rng(0)
    steps = rng.normal(0, 1e-5, (20, 2)).cumsum(axis=0)
    packets = np.c_[49.0 + steps[:, 0], 8.4 + steps[:, 1], np.full(20, 110.0), np.zeros((20, 3))]
    whole = oxts_poses(packets)
    second = oxts_poses(packets[12:], origin=packets[0, :3])
    np.testing.assert_allclose(second, whole[12:], atol=1e-6)
    assert not np.allclose(oxts_poses(packets[12:])[:, :3, 3], whole[12:, :3, 3], atol=1e-3)


def test_parse_timestamps_keeps_nanoseconds(tmp_path: Path) -> None:
    f = tmp_path / "timestamps.txt"
    f.write_text("2011-09-26 23:59:59.999999999\n2011-09-27 00:00:00.100000001\n")
    assert parse_timestamps(f) == pytest.approx([0.0, 0.100000002], abs=1e-9)
    f.write_text("yesterday\n")
    with pytest.raises(ValueError, match="not a KITTI timestamp"):
        parse_timestamps(f)


def test_bad_drives_raise_clear_errors(tmp_path: Path, date_dir: Path) -> None:
    drive_dir = _mini_drive(tmp_path, date_dir)
    bad = drive_dir / "velodyne_points/data/0000000001.bin"
    bad.write_bytes(b"\x00" * 30)
    with pytest.raises(ValueError, match="not a whole number"):
        read_velodyne_scan(bad)
    (drive_dir / "image_02/data/0000000002.png").unlink()
    with pytest.raises(ValueError, match="do not pair up"):
        KittiRawDataset(drive_dir)
    (drive_dir.parent / "calib_velo_to_cam.txt").unlink()
    with pytest.raises(FileNotFoundError, match="calibration not found"):
        KittiRawDataset(drive_dir)
    with pytest.raises(ValueError, match="unknown camera"):
        KittiRawDataset(date_dir / DRIVE, cameras=("image_09",))


def test_oxts_without_imu_calibration_raises(tmp_path: Path, date_dir: Path) -> None:
    drive_dir = _mini_drive(tmp_path, date_dir)
    (drive_dir.parent / "calib_imu_to_velo.txt").unlink()
    with pytest.raises(ValueError, match="calib_imu_to_velo"):
        KittiRawDataset(drive_dir)
    shutil.rmtree(drive_dir / "oxts")
    ds = KittiRawDataset(drive_dir)  # without oxts the Velodyne frame is the vehicle frame
    assert ds.calibration.T_vehicle_lidar == pytest.approx(np.eye(4))
    assert ds.gt_poses is None


def test_calibration_numbers_and_timestamps_that_float_would_take_are_refused(tmp_path):
    from uplam.datasets.kitti import parse_timestamps, read_calib_file

    calib = tmp_path / "calib.txt"
    calib.write_text("calib_time: 09-Jan-2012 13:57:47\nR: 1 0 0 0 1 0 0 0 1\n")
    assert read_calib_file(calib)["R"].tolist() == [1, 0, 0, 0, 1, 0, 0, 0, 1]
    for bad in ("nan", "inf", "1_0", "\uff11", "1e999"):
        calib.write_text(f"R: 1 0 0 0 {bad} 0 0 0 1\n")
        with pytest.raises(ValueError, match="not a finite decimal number"):
            read_calib_file(calib)
    stamps = tmp_path / "timestamps.txt"
    stamps.write_text("2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.074898194\n")
    assert parse_timestamps(stamps)[1] > 0.1
    for second in ("2011-09-26 13:02:25.964389445", "2011-09-26 13:02:25.000000000"):
        stamps.write_text(f"2011-09-26 13:02:25.964389445\n{second}\n")
        with pytest.raises(ValueError, match="is not after the line before"):
            parse_timestamps(stamps)
