"""Sensor calibration: camera intrinsics/extrinsics and the LiDAR mounting on the vehicle."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uplam import _core
from uplam._validation import as_array, as_pose, readonly

# A camera name is a folder name inside a drive (images/<camera>/, perception/<camera>/, ...):
# one plain path component, so that a name read from a shared drive or a config cannot point
# outside it ('..', '/', an absolute path) nor mean different folders on different systems.
MAX_NAME_LENGTH = 64
_SAFE_NAME = re.compile(r"[A-Za-z0-9_.\-]+", re.ASCII)
SAFE_NAME_RULE = (
    f"1 to {MAX_NAME_LENGTH} of the characters A-Z a-z 0-9 _ - . (it names a folder), "
    "not only dots, not ending in '.', not a Windows device name (CON, PRN, AUX, NUL, "
    "COM1-9, LPT1-9)"
)
# Windows reserves these folder names (with any extension) and drops trailing dots
_WINDOWS_DEVICES = frozenset(
    {"CON", "PRN", "AUX", "NUL"} | {f"{p}{i}" for p in ("COM", "LPT") for i in range(1, 10)}
)


def name_problem(value: object) -> str | None:
    """Why ``value`` cannot name a folder inside a drive, or None when it can: a str of 1 to
    64 ASCII letters, digits, ``_``, ``-`` or ``.``, not ending in ``.`` (so not ``.`` or
    ``..``, and no ``/``, ``\\``, NUL, absolute path), not a Windows device name."""
    if not isinstance(value, str):
        return f"expected a name (text), got {type(value).__name__}"
    if (
        len(value) > MAX_NAME_LENGTH
        or not _SAFE_NAME.fullmatch(value)
        or value.endswith(".")
        or value.split(".")[0].upper() in _WINDOWS_DEVICES
    ):
        shown = repr(value) if len(value) <= 80 else repr(value[:80]) + f"... ({len(value)} chars)"
        return f"{shown} is not a usable name; expected {SAFE_NAME_RULE}"
    return None


def safe_name(value: object, field: str) -> str:
    """``value`` if :func:`name_problem` finds none, else ValueError naming ``field``."""
    problem = name_problem(value)
    if problem is not None:
        raise ValueError(f"{field}: {problem}")
    return str(value)


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """One pinhole camera.

    intrinsics: (3, 3) float64 K (pixels); width, height: image size in pixels;
    T_cam_lidar: (4, 4) float64, camera <- lidar (camera frame: x right, y down, z forward).
    """

    name: str
    intrinsics: np.ndarray
    width: int
    height: int
    T_cam_lidar: np.ndarray

    def __post_init__(self) -> None:
        safe_name(self.name, "camera name")
        K = as_array(self.intrinsics, f"{self.name}.intrinsics", (3, 3), np.float64, copy=True)
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"{self.name}.intrinsics: focal lengths must be finite and > 0")
        # a pinhole K: depth is the third row's product, so any other third row (0 0 -1,
        # 0 0 0) turns depths and pixels into garbage; skew K[0, 1] is projected right
        if K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
            raise ValueError(
                f"{self.name}.intrinsics: expected a pinhole K [[fx, s, cx], [0, fy, cy], "
                f"[0, 0, 1]] (third row exactly 0 0 1), got {K.tolist()}"
            )
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(
                f"{self.name}: image size must be positive, got {self.width}x{self.height}"
            )
        object.__setattr__(self, "intrinsics", readonly(K))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        T = as_pose(self.T_cam_lidar, f"{self.name}.T_cam_lidar")
        object.__setattr__(self, "T_cam_lidar", readonly(T))

    def project(self, points_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project LiDAR points into this camera.

        points_lidar: (N, 3+) in the LiDAR frame (extra columns ignored).
        Returns ``(uv, depth)``: (N, 2) float64 pixel coordinates (u right, v down; pixel
        (0, 0) covers [0, 1) x [0, 1)) and (N,) float64 depth along the optical axis. Points
        with depth <= 0 get NaN pixel coordinates.
        """
        pts = np.asarray(points_lidar)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"points_lidar: expected shape (N, 3+), got {pts.shape}")
        if pts.dtype not in (np.float32, np.float64):
            pts = pts.astype(np.float64)
        # Rust, in parallel, without BLAS: numpy gave the (N, 3) @ (3, 3) products to OpenBLAS,
        # whose threads then spun beside the Rust pool (docs/mapping.md)
        return _core.project_points(np.ascontiguousarray(pts), self.T_cam_lidar, self.intrinsics)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "intrinsics": self.intrinsics.tolist(),
            "width": self.width,
            "height": self.height,
            "T_cam_lidar": self.T_cam_lidar.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CameraCalibration:
        try:
            return cls(
                name=data["name"],
                intrinsics=np.asarray(data["intrinsics"], dtype=np.float64),
                width=_whole_number(data["width"], "width"),
                height=_whole_number(data["height"], "height"),
                T_cam_lidar=np.asarray(data["T_cam_lidar"], dtype=np.float64),
            )
        except KeyError as exc:
            raise ValueError(f"camera calibration: missing field {exc}") from exc


@dataclass(frozen=True, eq=False)
class Calibration:
    """All sensors of a vehicle.

    cameras: camera name -> :class:`CameraCalibration`;
    T_vehicle_lidar: (4, 4) float64, vehicle <- lidar (the LiDAR mounting).
    """

    cameras: Mapping[str, CameraCalibration] = field(default_factory=dict)
    T_vehicle_lidar: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        cams = dict(self.cameras)
        folded: dict[str, str] = {}
        for key, cam in cams.items():
            if not isinstance(cam, CameraCalibration):
                raise ValueError(f"cameras[{key!r}]: expected a CameraCalibration")
            if cam.name != key:
                raise ValueError(f"cameras[{key!r}]: key differs from camera name {cam.name!r}")
            # one folder on case-insensitive file systems (Windows, macOS)
            other = folded.setdefault(key.lower(), key)
            if other != key:
                raise ValueError(
                    f"cameras: {other!r} and {key!r} differ only in case (they would share "
                    "one folder on Windows and macOS)"
                )
        object.__setattr__(self, "cameras", cams)
        T = as_pose(self.T_vehicle_lidar, "T_vehicle_lidar")
        object.__setattr__(self, "T_vehicle_lidar", readonly(T))

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.cameras)

    def to_dict(self) -> dict[str, Any]:
        return {
            "cameras": [c.to_dict() for c in self.cameras.values()],
            "T_vehicle_lidar": self.T_vehicle_lidar.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Calibration:
        cams = [CameraCalibration.from_dict(c) for c in data.get("cameras", [])]
        names = [c.name for c in cams]
        if len(set(names)) != len(names):
            twice = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"calibration: camera {', '.join(map(repr, twice))} listed twice")
        return cls(
            cameras={c.name: c for c in cams},
            T_vehicle_lidar=np.asarray(data.get("T_vehicle_lidar", np.eye(4)), dtype=np.float64),
        )


def _whole_number(value: Any, name: str) -> int:
    """``value`` as an int, refusing fractions and non-numbers (640.5 is not a width)."""
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or (isinstance(value, float) and not value.is_integer())
    ):
        raise ValueError(f"camera calibration: {name} must be a whole number, got {value!r}")
    return int(value)
