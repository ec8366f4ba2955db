"""KISS-ICP pose source on the first real KITTI scans (needs the kiss-icp extra)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from uplam.datasets.kitti import KittiRawDataset
from uplam.geometry import se2_from_se3
from uplam.odometry.kiss_icp_odometry import (
    CACHE_INFO,
    CACHE_POSES,
    kiss_icp_poses,
    parse_options,
    sweep_timestamps,
)

DRIVE = "data/kitti_raw/2011_09_26/2011_09_26_drive_sfnd_sync"


class FirstScans:
    """The first ``n`` scans of a KITTI drive, for a short odometry run."""

    spinning_lidar = True

    def __init__(self, drive: KittiRawDataset, n: int) -> None:
        self._drive = drive
        self.calibration = drive.calibration
        self.scan_files = drive.scan_files[:n]

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, i: int):
        return self._drive[i]

    def load_points(self, i: int) -> np.ndarray:
        return self._drive.load_points(i)


def test_options_and_sweep_times() -> None:
    assert parse_options("") == {}
    assert parse_options("max_range=80, deskew=false,max_points_per_voxel=5") == {
        "max_range": 80.0,
        "deskew": False,
        "max_points_per_voxel": 5,
    }
    with pytest.raises(ValueError, match="unknown option"):
        parse_options("speed=3")
    with pytest.raises(ValueError, match="cannot read"):
        parse_options("deskew=maybe")
    with pytest.raises(ValueError, match="key=value"):
        parse_options("deskew")
    pts = np.array([[-1.0, -1e-9, 0], [0, 1, 0], [1, 0, 0], [0, -1, 0], [-1, 1e-9, 0]])
    assert sweep_timestamps(pts) == pytest.approx([1.0, 0.25, 0.5, 0.75, 0.0], abs=1e-9)


def test_kiss_icp_on_real_scans_is_plausible_and_cached(shared_dir, tmp_path, monkeypatch) -> None:
    pytest.importorskip("kiss_icp")
    ds = FirstScans(KittiRawDataset(shared_dir / DRIVE), 12)
    poses = kiss_icp_poses(ds, "", tmp_path)
    assert poses.shape == (12, 4, 4) and poses.dtype == np.float64
    assert poses[0] == pytest.approx(np.eye(4), abs=1e-6)  # KITTI rotations have 7 digits
    xyyaw = se2_from_se3(poses)
    # the car drives straight ahead at about 2 m/s (10 Hz), no sideways jumps
    steps = np.diff(xyyaw[:, 0])
    assert np.all(steps > 0.1) and np.all(steps < 0.4)
    assert np.all(np.abs(xyyaw[:, 1]) < 0.2) and np.all(np.abs(xyyaw[:, 2]) < np.deg2rad(2))
    info = json.loads((tmp_path / CACHE_INFO).read_text())
    assert info["source"] == "kiss-icp" and "not ground truth" in info["kind"]
    assert info["frames"] == 12 and info["config"]["data"]["deskew"] is True
    assert np.load(tmp_path / CACHE_POSES) == pytest.approx(poses)

    import kiss_icp.kiss_icp

    def refuse(*_a, **_k):
        raise AssertionError("the cache should have been used")

    monkeypatch.setattr(kiss_icp.kiss_icp, "KissICP", refuse)
    assert kiss_icp_poses(ds, "", tmp_path) == pytest.approx(poses)
    with pytest.raises(AssertionError, match="cache"):  # other options: no cache hit
        kiss_icp_poses(ds, "deskew=false", tmp_path)


def test_kiss_icp_missing_package_message(monkeypatch, shared_dir) -> None:
    import builtins

    real_import = builtins.__import__

    def no_kiss(name, *args, **kwargs):
        if name.startswith("kiss_icp"):
            raise ImportError("No module named 'kiss_icp'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_kiss)
    with pytest.raises(ImportError, match=r"uplam\[kiss-icp\]"):
        kiss_icp_poses(FirstScans(KittiRawDataset(shared_dir / DRIVE), 2))


def test_empty_dataset_is_rejected(shared_dir: Path) -> None:
    pytest.importorskip("kiss_icp")
    with pytest.raises(ValueError, match="no frames"):
        kiss_icp_poses(FirstScans(KittiRawDataset(shared_dir / DRIVE), 0))
