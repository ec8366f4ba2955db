"""KITTI raw drives (Geiger et al., IJRR 2013) as a uplam :class:`~uplam.data.Dataset`.

Layout (the official KITTI raw download)::

    DATE/calib_cam_to_cam.txt       P_rect_0X, R_rect_00, S_rect_0X
    DATE/calib_velo_to_cam.txt      R, T: Velodyne -> unrectified camera 0
    DATE/calib_imu_to_velo.txt      R, T: IMU -> Velodyne (optional)
    DATE/DATE_drive_XXXX_sync/
        image_02/data/NNNNNNNNNN.png        rectified left colour camera
        velodyne_points/data/NNNNNNNNNN.bin float32 x, y, z, reflectance
        velodyne_points/timestamps.txt      optional
        oxts/data/NNNNNNNNNN.txt            optional GPS/IMU packets

The calibration files are looked up in the drive folder first, then in its parent.

Frames and conventions:

- Camera ``image_0X`` (default ``image_02``): intrinsics ``K = P_rect_0X[:, :3]`` and
  ``T_cam_lidar = [I | K^-1 P_rect_0X[:, 3]] @ R_rect_00 @ T_velo_to_cam``, so that
  ``K @ T_cam_lidar`` equals KITTI's projection ``P_rect_0X @ R_rect_00 @ T_velo_to_cam``
  (the camera frame is the rectified frame of camera X, x right, y down, z forward).
- Vehicle frame: the OXTS IMU frame (x forward, y left, z up, the uplam convention) when
  ``calib_imu_to_velo.txt`` exists, so ``T_vehicle_lidar = T_imu_velo``; without that file the
  Velodyne frame itself (also x forward, y left, z up) is the vehicle frame and
  ``T_vehicle_lidar`` is the identity.
- Ground-truth poses (only with ``oxts``): the standard KITTI conversion (as in the devkit and
  pykitti): Mercator projection with scale ``cos(lat_0)`` from the first latitude, Earth radius
  6378137 m, rotation ``Rz(yaw) Ry(pitch) Rx(roll)``; the world frame is East-North-Up with its
  origin at the first position. Poses are world <- IMU, i.e. world <- vehicle. A drive with
  oxts but no ``calib_imu_to_velo.txt`` raises, because the poses could not be related to the
  LiDAR.
- Timestamps: seconds since the drive's first scan, from ``velodyne_points/timestamps.txt``
  (else ``image_0X/timestamps.txt``); without either, ``index * 0.1`` (KITTI records at 10 Hz)
  and ``timestamp_source`` says so. ``time_origin_s``: the file's first line as POSIX
  seconds, its naive local date-time read as UTC (:func:`read_timestamps`): one clock for all
  KITTI drives, so maps of several drives keep the later drive in "latest"; None without a
  timestamps file.

Frames carry ``images = {camera: (H, W, 3) uint8 RGB}`` (grey cameras 00/01 are expanded to
three channels) and ``points (N, 4) float32`` (x, y, z, reflectance); no precomputed
perception.
"""

from __future__ import annotations

import calendar
import os
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import ClassVar

import numpy as np
from PIL import Image

from uplam._validation import decimal_numbers, sequence_index
from uplam.data.calibration import Calibration, CameraCalibration
from uplam.data.frame import Frame
from uplam.geometry.poses import invert_se3
from uplam.io.files import open_regular, read_regular_text

CAM_TO_CAM = "calib_cam_to_cam.txt"
VELO_TO_CAM = "calib_velo_to_cam.txt"
IMU_TO_VELO = "calib_imu_to_velo.txt"
KITTI_FRAME_PERIOD_S = 0.1
EARTH_RADIUS_M = 6378137.0
CAMERAS = ("image_00", "image_01", "image_02", "image_03")
# Size limits of the files read (only regular files are read, see uplam.io.files): far above
# real KITTI files, they stop a sparse or wrong file before it is read whole.
CALIB_MAX_BYTES = 16 * 2**20  # a calib_*.txt: a few kB
TIMESTAMPS_MAX_BYTES = 256 * 2**20  # 30 bytes per frame: 8 M frames
OXTS_MAX_BYTES = 2**20  # one packet: 30 numbers on a line
MAX_SCAN_POINTS = 2**26  # an HDL-64E scan has ~0.12 M points
IMAGE_MAX_BYTES = 256 * 2**20  # a 1242 x 375 PNG: ~1 MB


def read_calib_file(path: str | Path) -> dict[str, np.ndarray]:
    """Parse a KITTI ``key: v1 v2 ...`` calibration file into float64 arrays.

    Non-numeric values (``calib_time``) are skipped. A missing file raises FileNotFoundError;
    a line without ``:``, or numbers that are not finite plain decimals (``nan``, ``inf``,
    ``1_0``, non-ASCII digits: Python's ``float`` takes them), raise ValueError naming the
    file and line; so does a path that is no regular file (a FIFO, a device) or a file above
    :data:`CALIB_MAX_BYTES`.
    """
    p = Path(path)
    values: dict[str, np.ndarray] = {}
    text = read_regular_text(p, CALIB_MAX_BYTES, "KITTI calibration file", ValueError)
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise ValueError(f"{p}:{number}: expected 'key: values', got {line!r}")
        tokens = rest.split()
        try:
            [float(x) for x in tokens]
        except ValueError:
            continue  # calib_time and other text fields
        try:
            numbers = decimal_numbers(tokens)
        except ValueError as exc:
            raise ValueError(f"{p}:{number}: {key.strip()}: {exc}") from None
        values[key.strip()] = np.array(numbers, dtype=np.float64)
    return values


def _field(values: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    if key not in values:
        raise ValueError(f"{path}: missing field {key!r}")
    arr = values[key]
    if arr.size != size:
        raise ValueError(f"{path}: field {key!r} has {arr.size} numbers, expected {size}")
    return arr


def rigid_from_rt(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(4, 4) float64 transform from a (9,) row-major rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


@dataclass(frozen=True)
class KittiCalibration:
    """The raw KITTI calibration of one recording day (float64 throughout).

    P_rect: camera name -> (3, 4) projection of rectified camera X (from rectified camera 0);
    R_rect_00: (4, 4) rectifying rotation of camera 0 (homogeneous);
    T_velo_to_cam: (4, 4) Velodyne -> unrectified camera 0;
    T_imu_to_velo: (4, 4) IMU -> Velodyne, or None when calib_imu_to_velo.txt is absent;
    image_size: camera name -> (width, height) of the rectified images (S_rect_0X).
    """

    P_rect: dict[str, np.ndarray]
    R_rect_00: np.ndarray
    T_velo_to_cam: np.ndarray
    T_imu_to_velo: np.ndarray | None
    image_size: dict[str, tuple[int, int]]

    @classmethod
    def from_folder(cls, folder: str | Path) -> KittiCalibration:
        """Read the calibration files of ``folder`` (a drive folder or its date folder)."""
        cam_path = find_calibration_file(folder, CAM_TO_CAM)
        velo_path = find_calibration_file(folder, VELO_TO_CAM)
        if cam_path is None or velo_path is None:
            raise FileNotFoundError(
                f"{folder}: KITTI calibration not found; expected {CAM_TO_CAM} and "
                f"{VELO_TO_CAM} in the drive folder or its parent (the date folder)"
            )
        cam = read_calib_file(cam_path)
        velo = read_calib_file(velo_path)
        P_rect: dict[str, np.ndarray] = {}
        sizes: dict[str, tuple[int, int]] = {}
        for i, name in enumerate(CAMERAS):
            if f"P_rect_0{i}" in cam:
                P_rect[name] = _field(cam, f"P_rect_0{i}", 12, cam_path).reshape(3, 4)
                w, h = _field(cam, f"S_rect_0{i}", 2, cam_path)
                if not (np.isfinite([w, h]).all() and w >= 1 and h >= 1):
                    raise ValueError(f"{cam_path}: S_rect_0{i} must be pixels, got {w} {h}")
                sizes[name] = (round(w), round(h))
        R_rect = np.eye(4)
        R_rect[:3, :3] = _field(cam, "R_rect_00", 9, cam_path).reshape(3, 3)
        T_velo_to_cam = rigid_from_rt(
            _field(velo, "R", 9, velo_path), _field(velo, "T", 3, velo_path)
        )
        imu_path = find_calibration_file(folder, IMU_TO_VELO)
        T_imu_to_velo = None
        if imu_path is not None:
            imu = read_calib_file(imu_path)
            T_imu_to_velo = rigid_from_rt(
                _field(imu, "R", 9, imu_path), _field(imu, "T", 3, imu_path)
            )
        return cls(P_rect, R_rect, T_velo_to_cam, T_imu_to_velo, sizes)

    def projection(self, camera: str) -> np.ndarray:
        """KITTI's (3, 4) LiDAR -> pixel projection ``P_rect_0X @ R_rect_00 @ T_velo_to_cam``."""
        return self.P_rect[camera] @ self.R_rect_00 @ self.T_velo_to_cam

    def camera(
        self, camera: str, width: int | None = None, height: int | None = None
    ) -> CameraCalibration:
        """The uplam :class:`CameraCalibration` of ``camera`` (see the module docstring)."""
        if camera not in self.P_rect:
            raise ValueError(f"camera {camera!r}: no P_rect in the calibration")
        P = self.P_rect[camera]
        K = P[:, :3].copy()
        offset = np.eye(4)
        offset[:3, 3] = np.linalg.solve(K, P[:, 3])
        T_cam_lidar = offset @ self.R_rect_00 @ self.T_velo_to_cam
        w, h = self.image_size[camera]
        return CameraCalibration(
            name=camera,
            intrinsics=K,
            width=w if width is None else width,
            height=h if height is None else height,
            T_cam_lidar=T_cam_lidar,
        )

    @property
    def T_vehicle_lidar(self) -> np.ndarray:  # noqa: N802 (the name of the transform)
        """(4, 4) vehicle <- LiDAR: IMU <- Velodyne, or the identity without the IMU file."""
        if self.T_imu_to_velo is None:
            return np.eye(4)
        return invert_se3(self.T_imu_to_velo)


def find_calibration_file(folder: str | Path, name: str) -> Path | None:
    """``folder/name`` or ``folder/../name``, whichever exists first, else None."""
    base = Path(folder)
    for candidate in (base / name, base.parent / name):
        if candidate.is_file():
            return candidate
    return None


def oxts_poses(packets: np.ndarray, origin: Sequence[float] | None = None) -> np.ndarray:
    """World <- IMU poses (N, 4, 4) float64 from OXTS packets (N, 6+): lat, lon (degrees),
    alt (m), roll, pitch, yaw (radians).

    The standard KITTI conversion: Mercator with scale cos(lat_0), Earth radius 6378137 m;
    rotation Rz(yaw) Ry(pitch) Rx(roll); translation relative to the origin (East-North-Up
    world frame). origin: (lat, lon, alt) of the world frame's origin, which also sets lat_0;
    default: the first packet. Drives converted with the same origin share one world frame.
    """
    p = np.asarray(packets, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 6:
        raise ValueError(f"packets: expected shape (N, 6+), got {p.shape}")
    if origin is not None:
        ref = np.asarray(origin, dtype=np.float64)
        if ref.shape != (3,) or not np.all(np.isfinite(ref)) or abs(ref[0]) >= 90.0:
            raise ValueError(f"origin: expected (lat, lon, alt) with |lat| < 90, got {origin}")
    elif len(p):
        ref = p[0, :3]
    else:
        return np.zeros((0, 4, 4))
    lat, lon, alt, roll, pitch, yaw = (p[:, i] for i in range(6))
    scale = np.cos(np.deg2rad(ref[0]))

    def mercator(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray) -> np.ndarray:
        tx = scale * np.deg2rad(lon) * EARTH_RADIUS_M
        ty = scale * EARTH_RADIUS_M * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0))
        return np.stack([tx, ty, alt], axis=-1)

    t = mercator(lat, lon, alt)
    # default origin: subtract the first packet's own row, as the KITTI devkit does
    t = t - (t[:1] if origin is None else mercator(ref[:1], ref[1:2], ref[2:3]))
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    poses = np.tile(np.eye(4), (len(p), 1, 1))
    # R = Rz(yaw) @ Ry(pitch) @ Rx(roll), written out
    poses[:, 0, 0] = cy * cp
    poses[:, 0, 1] = cy * sp * sr - sy * cr
    poses[:, 0, 2] = cy * sp * cr + sy * sr
    poses[:, 1, 0] = sy * cp
    poses[:, 1, 1] = sy * sp * sr + cy * cr
    poses[:, 1, 2] = sy * sp * cr - cy * sr
    poses[:, 2, 0] = -sp
    poses[:, 2, 1] = cp * sr
    poses[:, 2, 2] = cp * cr
    poses[:, :3, 3] = t
    return poses


def parse_timestamps(path: str | Path) -> np.ndarray:
    """(N,) float64 seconds since the first line of a KITTI ``timestamps.txt``
    (``YYYY-MM-DD HH:MM:SS.fffffffff``, nanoseconds kept)."""
    return read_timestamps(path)[0]


def read_timestamps(path: str | Path) -> tuple[np.ndarray, float | None]:
    """A KITTI ``timestamps.txt``: (N,) float64 seconds since its first line, and the first
    line as POSIX seconds (None for an empty file).

    KITTI writes naive local date-times (the recording's, Karlsruhe); they are read as UTC,
    so the origin is offset from true POSIX time by the UTC offset, but the same for every
    KITTI drive, which is what mapping several drives on one clock needs. In float64 the
    origin (~1.3e9 s) keeps ~2.4e-7 s; the drive-relative times keep the nanoseconds."""
    p = Path(path)
    stamps: list[float] = []
    first: datetime | None = None
    first_fraction = 0.0
    content = read_regular_text(p, TIMESTAMPS_MAX_BYTES, "KITTI timestamps file", ValueError)
    for number, line in enumerate(content.splitlines(), start=1):
        text = line.strip()
        if not text:
            continue
        head, _, frac = text.partition(".")
        try:
            if frac and not (frac.isascii() and frac.isdigit()):
                raise ValueError(f"fraction of a second {frac!r} is not digits")
            moment = datetime.strptime(head, "%Y-%m-%d %H:%M:%S")
            fraction = float("0." + frac) if frac else 0.0
        except ValueError as exc:
            raise ValueError(f"{p}:{number}: not a KITTI timestamp: {text!r}") from exc
        if first is None:
            first, first_fraction = moment, fraction
        stamps.append((moment - first).total_seconds() + fraction)
        if len(stamps) > 1 and stamps[-1] <= stamps[-2]:
            # frames out of order or repeated: the latest-measurement map and the odometry
            # would take the file's order as the drive's
            raise ValueError(f"{p}:{number}: timestamp {text!r} is not after the line before")
    out = np.asarray(stamps, dtype=np.float64)
    if first is None:
        return out, None
    # whole seconds first: calendar.timegm is exact, the fraction adds one rounding
    origin = float(calendar.timegm(first.timetuple())) + first_fraction
    return out - out[0], origin


def read_velodyne_scan(path: str | Path) -> np.ndarray:
    """(N, 4) float32 x, y, z (m, Velodyne frame), reflectance of one ``.bin`` scan.

    A file whose size is not a multiple of 16 bytes is truncated or not a scan: ValueError;
    so is a path that is no regular file (a FIFO, a device) or a file of more than
    :data:`MAX_SCAN_POINTS` points.
    """
    p = Path(path)
    with open_regular(p, MAX_SCAN_POINTS * 16, "Velodyne scan", ValueError) as handle:
        size = os.fstat(handle.fileno()).st_size
        if size % 16:
            raise ValueError(f"{p}: {size} bytes is not a whole number of float32 x4 points")
        # count: the size checked, even if the file grows meanwhile
        return np.fromfile(handle, dtype="<f4", count=size // 4).reshape(-1, 4)


class KittiRawDataset:
    """One KITTI raw drive (``DATE/DATE_drive_XXXX_sync``), see the module docstring.

    path: the drive folder; cameras: which of image_00..image_03 to load (default image_02).
    origin: (lat, lon, alt) of the oxts world frame's origin (see :func:`oxts_poses`);
    default: the drive's first packet. Several drives mapped together need one origin (the
    partitioned build passes the first drive's).
    Attributes: ``calibration`` (uplam), ``kitti_calibration`` (the raw matrices),
    ``timestamps (N,)`` seconds since the first scan, ``timestamp_source``, ``time_origin_s``
    (POSIX seconds of the first timestamp, read as UTC, or None), ``gt_poses`` ((N, 4, 4)
    world <- vehicle from oxts, or None), ``geo_origin`` ((lat, lon, alt) of the world frame,
    or None without oxts), ``pose_source`` (text), ``spinning_lidar = True`` (scans are one
    360-degree Velodyne sweep each; odometry may deskew them by azimuth).
    """

    name: ClassVar[str] = "kitti"
    spinning_lidar: ClassVar[bool] = True

    def __init__(
        self,
        path: str | Path,
        cameras: Sequence[str] = ("image_02",),
        origin: Sequence[float] | None = None,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise FileNotFoundError(f"KITTI drive folder does not exist: {self.path}")
        self.camera_names = tuple(cameras)
        if not self.camera_names:
            raise ValueError("cameras: expected at least one of " + ", ".join(CAMERAS))
        for cam in self.camera_names:
            if cam not in CAMERAS:
                raise ValueError(f"cameras: unknown camera {cam!r}; KITTI has {CAMERAS}")
        self.kitti_calibration = KittiCalibration.from_folder(self.path)

        scan_dir = self.path / "velodyne_points" / "data"
        if not scan_dir.is_dir():
            raise FileNotFoundError(f"{self.path}: no velodyne_points/data folder")
        self.scan_files = sorted(scan_dir.glob("*.bin"))
        if not self.scan_files:
            raise ValueError(f"{scan_dir}: no .bin scans")
        stems = [f.stem for f in self.scan_files]
        self.image_files: dict[str, list[Path]] = {}
        for cam in self.camera_names:
            img_dir = self.path / cam / "data"
            if not img_dir.is_dir():
                raise FileNotFoundError(f"{self.path}: no {cam}/data folder")
            files = {f.stem: f for f in img_dir.glob("*.png")}
            missing = [s for s in stems if s not in files]
            extra = sorted(set(files) - set(stems))
            if missing or extra:
                raise ValueError(
                    f"{self.path}: {cam} and velodyne_points do not pair up: "
                    f"{len(missing)} scans without an image (e.g. {missing[:3]}), "
                    f"{len(extra)} images without a scan (e.g. {extra[:3]})"
                )
            self.image_files[cam] = [files[s] for s in stems]

        cams = {}
        for cam in self.camera_names:
            first = self.image_files[cam][0]
            try:
                with (
                    open_regular(first, IMAGE_MAX_BYTES, "KITTI image", ValueError) as handle,
                    Image.open(handle) as img,
                ):
                    width, height = img.size
            except (OSError, Image.DecompressionBombError) as exc:
                raise ValueError(f"{first}: cannot read the image ({exc})") from exc
            cams[cam] = self.kitti_calibration.camera(cam, width=width, height=height)
        self.calibration = Calibration(
            cameras=cams, T_vehicle_lidar=self.kitti_calibration.T_vehicle_lidar
        )

        self.timestamps, self.timestamp_source, self.time_origin_s = self._load_timestamps(
            len(stems)
        )
        self.geo_origin: tuple[float, float, float] | None = None
        self.gt_poses = self._load_oxts_poses(stems, origin)
        self.pose_source = (
            "oxts (GPS/IMU ground truth)" if self.gt_poses is not None else "none (no oxts)"
        )

    # Dataloader protocol -------------------------------------------------------------------
    @classmethod
    def detect(cls, path: Path) -> bool:
        """True for a folder with velodyne_points/data, an image_0X/data folder and the KITTI
        calibration files beside it or in its parent."""
        p = Path(path)
        if not (p / "velodyne_points" / "data").is_dir():
            return False
        if not any((p / cam / "data").is_dir() for cam in CAMERAS):
            return False
        return (
            find_calibration_file(p, CAM_TO_CAM) is not None
            and find_calibration_file(p, VELO_TO_CAM) is not None
        )

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, index: int) -> Frame:
        i = self._check_index(index)
        images = {cam: self.load_image(i, cam) for cam in self.camera_names}
        pose = None if self.gt_poses is None else self.gt_poses[i]
        return Frame(
            index=i,
            timestamp=float(self.timestamps[i]),
            points=self.load_points(i),
            calibration=self.calibration,
            images=images,
            pose_world_vehicle=pose,
        )

    # light accessors (odometry reads scans without decoding images) -------------------------
    def load_points(self, index: int) -> np.ndarray:
        """(N, 4) float32 scan ``index`` in the Velodyne frame (x, y, z, reflectance)."""
        return read_velodyne_scan(self.scan_files[self._check_index(index)])

    def load_image(self, index: int, camera: str = "image_02") -> np.ndarray:
        """(H, W, 3) uint8 RGB image ``index`` of ``camera``."""
        path = self.image_files[camera][self._check_index(index)]
        expected = self.calibration.cameras[camera]
        try:
            with (
                open_regular(path, IMAGE_MAX_BYTES, "KITTI image", ValueError) as handle,
                Image.open(handle) as img,
            ):
                if img.size != (expected.width, expected.height):
                    raise ValueError(
                        f"{path}: image of {img.width} x {img.height} pixels, the drive's "
                        f"first image is {expected.width} x {expected.height}"
                    )
                rgb = np.asarray(img.convert("RGB"), dtype=np.uint8)
        except (OSError, Image.DecompressionBombError) as exc:
            raise ValueError(f"{path}: cannot read the image ({exc})") from exc
        return rgb

    # internals ------------------------------------------------------------------------------
    def _check_index(self, index: int) -> int:
        return sequence_index(index, len(self), "a KITTI drive")

    def _load_timestamps(self, n: int) -> tuple[np.ndarray, str, float | None]:
        """Drive-relative seconds, where they come from, and the POSIX origin (or None)."""
        candidates = [self.path / "velodyne_points" / "timestamps.txt"]
        candidates += [self.path / cam / "timestamps.txt" for cam in self.camera_names]
        for candidate in candidates:
            # exists, not is_file: a FIFO or device is refused, not passed over for 10 Hz
            if candidate.exists():
                stamps, origin = read_timestamps(candidate)
                if stamps.size != n:
                    raise ValueError(f"{candidate}: {stamps.size} timestamps for {n} frames")
                return stamps, str(candidate.relative_to(self.path)), origin
        return np.arange(n, dtype=np.float64) * KITTI_FRAME_PERIOD_S, "assumed 10 Hz", None

    def _load_oxts_poses(
        self, stems: list[str], origin: Sequence[float] | None
    ) -> np.ndarray | None:
        oxts_dir = self.path / "oxts" / "data"
        if not oxts_dir.is_dir():
            return None
        if self.kitti_calibration.T_imu_to_velo is None:
            raise ValueError(
                f"{self.path}: oxts poses need {IMU_TO_VELO} to relate the IMU to the LiDAR"
            )
        packets = []
        for stem in stems:
            f = oxts_dir / f"{stem}.txt"
            if not f.exists():
                raise ValueError(f"{oxts_dir}: no oxts packet for frame {stem}")
            text = read_regular_text(f, OXTS_MAX_BYTES, "oxts packet", ValueError)
            try:
                values = np.array(text.split(), dtype=np.float64)
            except ValueError as exc:
                raise ValueError(f"{f}: not an oxts packet ({exc})") from exc
            if values.size < 6:
                raise ValueError(f"{f}: expected 30 oxts values, got {values.size}")
            packets.append(values[:6])
        table = np.stack(packets)
        poses = oxts_poses(table, origin)
        ref = table[0, :3] if origin is None else origin
        self.geo_origin = (float(ref[0]), float(ref[1]), float(ref[2]))
        return poses
