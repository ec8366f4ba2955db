"""Plausibility checks of a drive: the geometry mistakes that load fine and map wrongly.

Poses that are inverted, transposed or in millimetres, a camera-style vehicle frame, timestamps
in nanoseconds, an inverted ``T_cam_lidar`` or intrinsics of another image size all pass the
format checks (they are valid numbers and rigid transforms) and give a wrong map without an
error. These functions measure a few figures that separate good drives from such mistakes and
return :class:`Finding` objects; they never raise (input the loaders refuse anyway gives no
finding here). ``uplam map`` and ``uplam localize`` print each finding as a warning and list it
in the run's summary. The thresholds (module constants) are wide enough not to fire on the
synthetic drives of ``uplam simulate`` nor on the real KITTI drive (docs/dataset-format.md,
"Checks uplam makes").
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from uplam.config.models import LocalizationConfig
from uplam.data.calibration import Calibration
from uplam.data.dataset import Dataset, gt_poses

STILL_STEP_M = 0.05
"""A step between two poses shorter than this (m) is standing still: its direction is
odometry jitter (KISS-ICP on a car waiting at a light moves a few cm in any direction)."""
STILL_SPEED_MPS = 1.0
"""With usable timestamps, a step slower than this (m/s) counts as standing still too."""
STILL_STEP_UNTIMED_M = 0.1
"""Without usable timestamps, a step shorter than this (m) is standing still: STILL_SPEED_MPS
at 10 Hz. (KISS-ICP on the KITTI car waiting at a light jitters up to 0.08 m per frame, 0.77 m/s:
STILL_STEP_M alone left a long wait close to the forward-share threshold.)"""
MIN_MOVING_STEPS = 10
"""The direction of travel is judged only from at least this many moving steps."""
FORWARD_COS = 0.7
"""A moving step goes forward when t_x / |t| >= this (within 45 deg of +x)."""
MIN_FORWARD_SHARE = 0.8
"""Warn when fewer of the moving steps than this share go forward. (A transposed rotation
changes nothing where the heading is near 0 or 180 deg, so the median alone can miss it.)"""
MAX_SPEED_MPS = 100.0
"""Warn when the median speed of the moving steps is above this (360 km/h)."""
MAX_STEP_M = 200.0
"""Without usable timestamps: warn when the median moving step is longer than this."""
MIN_UP = 0.7
"""Warn when the median z component of the vehicle's up axis in the world (R_zz) is below."""
FRAME_INTERVAL_S = (1e-3, 10.0)
"""The median frame interval of a drive in seconds lies within this range."""
PRINCIPAL_POINT_RANGE = (0.1, 0.9)
"""cx / width and cy / height of a camera lie within this range."""
MAX_DOWN_Z = -0.5
"""The camera's image-down axis in the vehicle frame has a z component below this (< 60 deg
from straight down)."""
MAX_YAW_RAD = 0.5
"""Warn about an initial yaw offset or yaw sigma above this (likely degrees)."""


@dataclass(frozen=True)
class Finding:
    """One implausible figure: ``code`` (stable, e.g. ``"poses-direction"``) and a one-line
    ``message`` saying what was measured and the likely cause."""

    code: str
    message: str


@dataclass(frozen=True)
class PoseFigures:
    """What :func:`measure_poses` measured (None where it could not).

    moving_steps: steps longer than STILL_STEP_M and faster than STILL_SPEED_MPS (without
        usable timestamps: longer than STILL_STEP_UNTIMED_M);
    forward: median over the moving steps of t_x / |t|, the step in the previous vehicle frame;
    forward_share: share of the moving steps with t_x / |t| >= FORWARD_COS;
    speed_mps: median speed of the moving steps (None without usable timestamps);
    step_m: median length of the moving steps; up: median R_zz of the poses.
    """

    moving_steps: int
    forward: float | None
    forward_share: float | None
    speed_mps: float | None
    step_m: float | None
    up: float | None


def _usable_poses(poses: object) -> np.ndarray | None:
    try:
        arr = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or not np.all(np.isfinite(arr)):
        return None
    return arr


def _usable_timestamps(timestamps: object, n: int | None = None) -> np.ndarray | None:
    """(n,) float64 strictly increasing timestamps with a plausible frame interval, else None."""
    if timestamps is None:
        return None
    try:
        t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if (n is not None and t.size != n) or t.size < 2 or not np.all(np.isfinite(t)):
        return None
    dt = np.diff(t)
    lo, hi = FRAME_INTERVAL_S
    if np.any(dt <= 0) or not lo <= float(np.median(dt)) <= hi:
        return None
    return t


def measure_poses(poses: np.ndarray, timestamps: np.ndarray | None = None) -> PoseFigures:
    """The figures of (N, 4, 4) poses world <- vehicle and their (N,) timestamps in seconds
    (ignored unless increasing with a median interval in FRAME_INTERVAL_S)."""
    arr = _usable_poses(poses)
    if arr is None or arr.shape[0] == 0:
        return PoseFigures(0, None, None, None, None, None)
    up = float(np.median(arr[:, 2, 2]))
    if arr.shape[0] < 2:
        return PoseFigures(0, None, None, None, None, up)
    # the step i-1 -> i in the vehicle frame of i-1: R_{i-1}^T (p_i - p_{i-1})
    delta = arr[1:, :3, 3] - arr[:-1, :3, 3]
    local = np.einsum("nji,nj->ni", arr[:-1, :3, :3], delta)
    length = np.linalg.norm(local, axis=1)
    t = _usable_timestamps(timestamps, arr.shape[0])
    speed = None
    if t is not None:
        speed = length / np.diff(t)
        moving = (length > STILL_STEP_M) & (speed > STILL_SPEED_MPS)
    else:
        moving = length > STILL_STEP_UNTIMED_M
    count = int(moving.sum())
    if count == 0:
        return PoseFigures(0, None, None, None, None, up)
    share = local[moving, 0] / length[moving]
    return PoseFigures(
        moving_steps=count,
        forward=float(np.median(share)),
        forward_share=float(np.mean(share >= FORWARD_COS)),
        speed_mps=None if speed is None else float(np.median(speed[moving])),
        step_m=float(np.median(length[moving])),
        up=up,
    )


def check_pose_plausibility(
    poses: np.ndarray, timestamps: np.ndarray | None = None
) -> list[Finding]:
    """Findings about (N, 4, 4) poses world <- vehicle (vehicle x forward, z up) with their
    (N,) timestamps in seconds (or None): the direction of travel, the speed, the up axis."""
    fig = measure_poses(poses, timestamps)
    found = []
    if (
        fig.forward is not None
        and fig.forward_share is not None
        and fig.moving_steps >= MIN_MOVING_STEPS
        and fig.forward_share < MIN_FORWARD_SHARE
    ):
        pct = 100.0 * fig.forward_share
        if fig.forward < -FORWARD_COS:
            found.append(
                Finding(
                    "poses-direction",
                    f"poses: the vehicle moves backward (-x) in most of its "
                    f"{fig.moving_steps} moving steps (median t_x/|t| = {fig.forward:.2f}): "
                    "is the rotation of the poses transposed, or are they vehicle <- world "
                    "(inverted)?",
                )
            )
        else:
            found.append(
                Finding(
                    "poses-direction",
                    f"poses: the vehicle moves forward (+x) in only {pct:.0f} % of its "
                    f"{fig.moving_steps} moving steps (median t_x/|t| = {fig.forward:.2f}): are "
                    "the poses world <- vehicle (not inverted), with x forward and the "
                    "rotation not transposed?",
                )
            )
    if fig.speed_mps is not None and fig.speed_mps > MAX_SPEED_MPS:
        found.append(
            Finding(
                "poses-too-fast",
                f"poses: the vehicle moves at a median {fig.speed_mps:.4g} m/s between frames "
                f"(more than {MAX_SPEED_MPS:g} m/s): are the poses in metres (not millimetres)?",
            )
        )
    elif fig.speed_mps is None and fig.step_m is not None and fig.step_m > MAX_STEP_M:
        found.append(
            Finding(
                "poses-too-fast",
                f"poses: the vehicle moves a median {fig.step_m:.4g} m from frame to frame "
                f"(more than {MAX_STEP_M:g} m): are the poses in metres (not millimetres)?",
            )
        )
    if fig.up is not None and fig.up < MIN_UP:
        cause = (
            "is the world z axis down (a 180 deg roll), or are the poses vehicle <- world?"
            if fig.up < -MIN_UP
            else "is the vehicle frame x forward, y left, z up (not a camera frame with y down, "
            "z forward)?"
        )
        found.append(
            Finding(
                "poses-not-upright",
                f"poses: the vehicle's z axis points up in the world by a median R_zz = "
                f"{fig.up:.2f} (1 for a level vehicle): {cause}",
            )
        )
    return found


def check_timestamps(timestamps: np.ndarray) -> list[Finding]:
    """Findings about (N,) frame timestamps in seconds: order and the median frame interval."""
    try:
        t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return []
    if t.size < 2 or not np.all(np.isfinite(t)):
        return []
    dt = np.diff(t)
    found = []
    back = int(np.sum(dt <= 0))
    if back:
        found.append(
            Finding(
                "timestamps-not-increasing",
                f"timestamps: {back} of {dt.size} frame intervals are zero or negative: are the "
                "frames in recording order, one timestamp per frame?",
            )
        )
    forward = dt[dt > 0]
    if forward.size:
        median = float(np.median(forward))
        lo, hi = FRAME_INTERVAL_S
        if not lo <= median <= hi:
            unit = "nanoseconds, microseconds or milliseconds" if median > hi else "another unit"
            found.append(
                Finding(
                    "timestamps-unit",
                    f"timestamps: the median frame interval is {median:.4g} s (expected "
                    f"{lo:g} s .. {hi:g} s): are the timestamps in seconds (not {unit})?",
                )
            )
    return found


def check_calibration_plausibility(
    calibration: Calibration, image_sizes: Mapping[str, tuple[int, int]] | None = None
) -> list[Finding]:
    """Findings about each camera of ``calibration``: the principal point within the image
    (``image_sizes``: camera -> (width, height) of its images in pixels when known, else the
    calibration's size) and an upright camera (its image-down axis, camera +y, pointing down,
    -z, in the vehicle frame through T_vehicle_lidar and T_cam_lidar)."""
    found = []
    sizes = dict(image_sizes or {})
    R_vehicle_lidar = calibration.T_vehicle_lidar[:3, :3]
    for name, cam in calibration.cameras.items():
        width, height = sizes.get(name, (cam.width, cam.height))
        if (width, height) != (cam.width, cam.height):
            found.append(
                Finding(
                    "camera-image-size",
                    f"camera {name}: the images are {width} x {height} px, the calibration says "
                    f"{cam.width} x {cam.height}: were the images resized after calibrating?",
                )
            )
        cx, cy = float(cam.intrinsics[0, 2]), float(cam.intrinsics[1, 2])
        # where the principal point lies, as fractions of the image's width and height
        at_x, at_y = cx / width, cy / height
        lo, hi = PRINCIPAL_POINT_RANGE
        if not (lo <= at_x <= hi and lo <= at_y <= hi):
            found.append(
                Finding(
                    "camera-principal-point",
                    f"camera {name}: the principal point (cx, cy) = ({cx:g}, {cy:g}) px lies at "
                    f"({at_x:.2f}, {at_y:.2f}) of the {width} x {height} image, far from its "
                    "centre: were the images resized or cropped without changing K, or are cx "
                    "and cy swapped?",
                )
            )
        # camera +y in the LiDAR frame is row 1 of R_cam_lidar (the column of its transpose)
        down = R_vehicle_lidar @ cam.T_cam_lidar[1, :3]
        if float(down[2]) > MAX_DOWN_Z:
            shown = ", ".join(f"{v:.2f}" for v in down)
            found.append(
                Finding(
                    "camera-not-upright",
                    f"camera {name}: its image-down axis (camera +y) points ({shown}) in the "
                    "vehicle frame, not down (-z): is T_cam_lidar camera <- lidar (not "
                    "inverted), with the camera frame x right, y down, z forward?",
                )
            )
    return found


def check_localization_config(config: LocalizationConfig) -> list[Finding]:
    """Findings about the ``localization`` section: a yaw offset or yaw sigma of the initial
    pose above MAX_YAW_RAD, which is most likely a value in degrees."""
    found = []
    yaw = float(config.init_offset[2])
    if abs(yaw) > MAX_YAW_RAD:
        found.append(
            Finding(
                "config-yaw-degrees",
                f"localization.init_offset: a yaw offset of {yaw:g} rad "
                f"({math.degrees(yaw):.0f} deg): is it in degrees? The field is radians "
                f"({yaw:g} deg = {math.radians(yaw):.4f} rad)",
            )
        )
    sigma = float(config.init_sigma_yaw_rad)
    if config.init_mode == "gaussian" and sigma > MAX_YAW_RAD:
        found.append(
            Finding(
                "config-yaw-degrees",
                f"localization.init_sigma_yaw_rad: {sigma:g} rad ({math.degrees(sigma):.0f} "
                "deg) spreads the initial particles over most headings: is it in degrees? The "
                f"field is radians ({sigma:g} deg = {math.radians(sigma):.4f} rad)",
            )
        )
    return found


def check_drive(
    dataset: Dataset, poses: np.ndarray | None = None, frames: int = 1
) -> list[Finding]:
    """All checks of a drive: its timestamps, its poses (``poses`` (N, 4, 4) world <- vehicle,
    else the dataset's ``gt_poses`` when it has them) and the calibration of its cameras, with
    the image sizes of at most ``frames`` frames read from the start of the drive. The
    dataset's ``timestamps`` and ``calibration`` attributes are used where it has them."""
    n = len(dataset)
    # the checks advise; any error reading the drive is the loader's to report when mapping
    read = []
    for i in range(min(max(frames, 0), n)):
        try:
            read.append(dataset[i])
        except Exception:
            break
    timestamps = getattr(dataset, "timestamps", None)
    if timestamps is None or np.size(timestamps) != n:
        timestamps = np.array([f.timestamp for f in read], dtype=np.float64)
    found = check_timestamps(timestamps)
    if poses is None:
        try:
            poses = gt_poses(dataset)
        except Exception:
            poses = None
    if poses is not None and np.shape(poses)[:1] == (n,):
        stamps = timestamps if np.size(timestamps) == n else None
        found += check_pose_plausibility(poses, stamps)
    calibration = getattr(dataset, "calibration", None)
    if read and not isinstance(calibration, Calibration):
        calibration = read[0].calibration
    if isinstance(calibration, Calibration):
        sizes: dict[str, tuple[int, int]] = {}
        for frame in read:
            for name, image in frame.images.items():
                sizes.setdefault(name, (int(image.shape[1]), int(image.shape[0])))
        found += check_calibration_plausibility(calibration, sizes)
    return found
