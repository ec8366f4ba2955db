"""LiDAR odometry with KISS-ICP (Vizzo et al., RA-L 2023) as a uplam pose source.

Pose spec ``kiss-icp`` or ``kiss-icp:key=value,...`` (``uplam map ... --poses kiss-icp``);
needs the optional extra ``uplam[kiss-icp]``. These poses are **odometry**: they drift over
distance and are not ground truth; the cache file says so.

- Scans: ``dataset.load_points(i)`` when the dataset has it (the KITTI loader reads scans
  without decoding images), else ``dataset[i].points``; x, y, z in the LiDAR frame as
  float64, non-finite rows dropped (and counted in the cache description).
- KISS-ICP runs with its own defaults (``kiss_icp.config.KISSConfig``: max range 100 m, min
  range 0 m, voxel size max_range / 100) unless options override them: ``max_range``,
  ``min_range``, ``voxel_size`` (m), ``max_points_per_voxel``, ``deskew`` (true/false; default
  true only for datasets that declare ``spinning_lidar = True``, e.g. KITTI: every point
  then gets the time ``0.5 * (1 - atan2(y, x) / pi)`` within the sweep, as KISS-ICP's own
  KITTI loader does).
- Frames: KISS-ICP estimates LiDAR poses ``T_lidar0_lidar_i``. They are returned as vehicle
  poses in a world frame equal to the vehicle frame of the first scan:
  ``T_world_vehicle_i = T_vehicle_lidar @ T_lidar0_lidar_i @ inv(T_vehicle_lidar)`` with the
  calibration's mounting, so ``poses[0]`` is the identity.
- Cache (when ``run_dir`` is given): ``run_dir/poses_kiss_icp.npy`` ((N, 4, 4) float64) and
  ``run_dir/poses_kiss_icp.json`` (source, kiss-icp version, configuration, frame count,
  scan fingerprint, dropped points, the note that these are odometry). A later call with the
  same run folder, options and scans reuses the cache instead of running KISS-ICP again.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from uplam.data.dataset import Dataset
from uplam.geometry.poses import invert_se3
from uplam.io.atomic import atomic_write, atomic_write_text

CACHE_POSES = "poses_kiss_icp.npy"
CACHE_INFO = "poses_kiss_icp.json"
SOURCE_NAME = "kiss-icp"
_FLOAT_OPTIONS = ("max_range", "min_range", "voxel_size")
_INT_OPTIONS = ("max_points_per_voxel",)
_BOOL_OPTIONS = ("deskew",)


def parse_options(argument: str) -> dict[str, Any]:
    """``"max_range=80,deskew=false"`` -> ``{"max_range": 80.0, "deskew": False}``."""
    options: dict[str, Any] = {}
    for item in filter(None, (part.strip() for part in (argument or "").split(","))):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"kiss-icp option {item!r}: expected key=value")
        try:
            if key in _FLOAT_OPTIONS:
                options[key] = float(value)
            elif key in _INT_OPTIONS:
                options[key] = int(value)
            elif key in _BOOL_OPTIONS:
                lowered = value.strip().lower()
                if lowered not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(value)
                options[key] = lowered in ("true", "1", "yes")
            else:
                raise KeyError(key)
        except KeyError:
            known = ", ".join(_FLOAT_OPTIONS + _INT_OPTIONS + _BOOL_OPTIONS)
            raise ValueError(f"kiss-icp: unknown option {key!r}; known: {known}") from None
        except ValueError:
            raise ValueError(f"kiss-icp option {key!r}: cannot read value {value!r}") from None
    return options


def sweep_timestamps(points: np.ndarray) -> np.ndarray:
    """(N,) float64 relative time in [0, 1] of each point of a spinning-LiDAR sweep, from its
    azimuth (KITTI's Velodyne starts and ends the sweep behind the car)."""
    return 0.5 * (1.0 - np.arctan2(points[:, 1], points[:, 0]) / np.pi)


def kiss_icp_poses(
    dataset: Dataset, argument: str = "", run_dir: Path | None = None, *, progress: bool = True
) -> np.ndarray:
    """Vehicle poses (N, 4, 4) float64 from KISS-ICP LiDAR odometry (see the module docstring);
    ``progress``: show a bar over the scans.

    Raises ImportError with an install hint when kiss-icp is missing, ValueError on a bad
    option or an empty dataset.
    """
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError as exc:
        raise ImportError(
            f"pose source 'kiss-icp' needs the kiss-icp package ({exc}); "
            "install it with pip install 'uplam[kiss-icp]'"
        ) from exc

    options = parse_options(argument)
    n = len(dataset)
    if n == 0:
        raise ValueError("kiss-icp: the dataset has no frames")
    spinning = bool(getattr(dataset, "spinning_lidar", False))
    deskew = bool(options.pop("deskew", spinning))
    config = KISSConfig()
    for key in ("max_range", "min_range"):
        if key in options:
            setattr(config.data, key, options[key])
    config.data.deskew = deskew
    if config.data.max_range <= config.data.min_range:
        raise ValueError(
            f"kiss-icp: max_range {config.data.max_range} must exceed min_range "
            f"{config.data.min_range}"
        )
    config.mapping.voxel_size = float(options.get("voxel_size", config.data.max_range / 100.0))
    if "max_points_per_voxel" in options:
        config.mapping.max_points_per_voxel = options["max_points_per_voxel"]

    load = _scan_loader(dataset)
    description: dict[str, Any] = {
        "source": SOURCE_NAME,
        "kind": "LiDAR odometry (KISS-ICP), not ground truth: drifts with distance",
        "kiss_icp_version": _kiss_icp_version(),
        "frames": n,
        "world_frame": "vehicle frame of the first scan (poses[0] = identity)",
        "config": config.model_dump(),
        "scans": _fingerprint(dataset, n),
    }
    cached = _read_cache(run_dir, description)
    if cached is not None:
        return cached

    odometry = KissICP(config=config)
    lidar_poses = np.empty((n, 4, 4), dtype=np.float64)
    dropped = 0
    # no tqdm object without a bar: constructing one starts tqdm's monitor thread
    scans = tqdm(range(n), desc="kiss-icp odometry", unit="scan") if progress else range(n)
    for i in scans:
        pts = np.asarray(load(i))[:, :3].astype(np.float64)
        finite = np.isfinite(pts).all(axis=1)
        dropped += int((~finite).sum())
        pts = np.ascontiguousarray(pts[finite])
        stamps = sweep_timestamps(pts) if deskew else np.empty(0, dtype=np.float64)
        odometry.register_frame(pts, stamps)
        lidar_poses[i] = odometry.last_pose

    T_vl = _mounting(dataset)
    poses = T_vl @ invert_se3(lidar_poses[0]) @ lidar_poses @ invert_se3(T_vl)
    description["dropped_nonfinite_points"] = dropped
    _write_cache(run_dir, poses, description)
    return poses


def _scan_loader(dataset: Dataset) -> Callable[[int], np.ndarray]:
    loader = getattr(dataset, "load_points", None)
    if callable(loader):
        return loader
    return lambda i: dataset[i].points


def _mounting(dataset: Dataset) -> np.ndarray:
    calibration = getattr(dataset, "calibration", None)
    if calibration is None:
        calibration = dataset[0].calibration
    return np.asarray(calibration.T_vehicle_lidar, dtype=np.float64)


def _kiss_icp_version() -> str:
    try:
        return version("kiss-icp")
    except PackageNotFoundError:
        return "unknown"


def _fingerprint(dataset: Dataset, n: int) -> str:
    """Names and sizes of the scan files when the dataset lists them, else the frame count."""
    files = getattr(dataset, "scan_files", None)
    digest = hashlib.sha256()
    if files is not None:
        for f in files:
            p = Path(f)
            digest.update(f"{p.name}:{p.stat().st_size};".encode())
    else:
        digest.update(f"{type(dataset).__name__}:{n}".encode())
    return digest.hexdigest()


def _read_cache(run_dir: Path | None, description: dict[str, Any]) -> np.ndarray | None:
    if run_dir is None:
        return None
    info_path, poses_path = Path(run_dir) / CACHE_INFO, Path(run_dir) / CACHE_POSES
    if not (info_path.is_file() and poses_path.is_file()):
        return None
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
        poses = np.load(poses_path, allow_pickle=False)
    except (OSError, ValueError):
        return None  # unreadable cache: recompute and overwrite it
    same = all(info.get(k) == description[k] for k in ("source", "frames", "config", "scans"))
    if not same or poses.shape != (description["frames"], 4, 4):
        return None
    return np.asarray(poses, dtype=np.float64)


def _write_cache(run_dir: Path | None, poses: np.ndarray, description: dict[str, Any]) -> None:
    if run_dir is None:
        return
    folder = Path(run_dir)
    with atomic_write(folder / CACHE_POSES) as handle:
        np.save(handle, poses, allow_pickle=False)
    atomic_write_text(folder / CACHE_INFO, json.dumps(description, indent=2) + "\n")
