"""Configuration of the synthetic town drive (``simulation`` section).

Units are in the field names (``_m`` meters, ``_rad`` radians, ``_px`` pixels, ``_s`` seconds,
``_mps`` m/s). Every default is a physical or typical value, and the reason for it is written
next to it; docs/simulation.md explains the models.
"""

from __future__ import annotations

import math

from pydantic import Field, field_validator, model_validator

from uplam.config.base import ConfigModel
from uplam.data.calibration import name_problem


class TownConfig(ConfigModel):
    """Road network, street furniture and landmarks of the generated town."""

    grid_x: int = Field(
        3, ge=2, le=12, description="grid nodes along x (a 3 x 3 grid: 5 junctions)"
    )
    grid_y: int = Field(3, ge=1, le=12, description="grid nodes along y")
    block_size_m: float = Field(
        85.0, ge=40.0, le=300.0, description="node spacing (European urban blocks: 60-120 m)"
    )
    node_jitter_m: float = Field(6.0, ge=0.0, le=20.0, description="random node displacement")
    curved_road_fraction: float = Field(
        0.35, ge=0.0, le=1.0, description="fraction of roads bent into a C-shaped curve"
    )
    curve_bulge_m: tuple[float, float] = Field(
        (8.0, 16.0), description="lateral bulge range of curved roads at their middle"
    )
    edge_drop_fraction: float = Field(
        0.1, ge=0.0, le=0.5, description="grid edges removed (never disconnecting, no dead ends)"
    )
    arterial_lanes_per_direction: int = Field(
        2, ge=1, le=4, description="lanes per direction on the middle row and column of the grid"
    )
    street_lanes_per_direction: int = Field(1, ge=1, le=4, description="lanes on other roads")
    lane_width_m: float = Field(3.25, ge=2.5, le=4.0, description="German urban standard 3.25 m")
    line_width_m: float = Field(0.12, ge=0.05, le=0.5, description="lane and edge lines (0.12 m)")
    dash_length_m: float = Field(3.0, gt=0.0, description="dashed lane line: dash length")
    dash_gap_m: float = Field(6.0, gt=0.0, description="dashed lane line: gap length")
    edge_line_offset_m: float = Field(
        0.25, ge=0.0, le=1.0, description="solid edge line inset from the carriageway edge"
    )
    stop_line_width_m: float = Field(0.5, gt=0.0, le=1.0, description="stop line width (0.5 m)")
    crosswalk_probability: float = Field(0.5, ge=0.0, le=1.0, description="per junction approach")
    crosswalk_length_m: float = Field(4.0, gt=0.0, description="zebra extent along the road")
    crosswalk_stripe_m: float = Field(0.5, gt=0.0, description="zebra stripe and gap width")
    corner_radius_m: float = Field(
        6.0, ge=1.0, le=20.0, description="curb radius of junction corners (urban: 5-8 m)"
    )
    curb_width_m: float = Field(0.15, gt=0.0, le=0.5, description="curb top width (marking)")
    parking_probability: float = Field(0.5, ge=0.0, le=1.0, description="per road side")
    parking_width_m: float = Field(2.2, gt=0.0, description="parking bay width behind the curb")
    parked_car_occupancy: float = Field(0.6, ge=0.0, le=1.0, description="occupied bay slots")
    bike_lane_probability: float = Field(0.4, ge=0.0, le=1.0, description="per road side")
    bike_lane_width_m: float = Field(1.6, gt=0.0, description="bike path width")
    sidewalk_width_m: float = Field(3.0, gt=0.0, description="sidewalk width")
    verge_width_m: tuple[float, float] = Field(
        (0.5, 3.0), description="grass strip between sidewalk and building front (range)"
    )
    building_length_m: tuple[float, float] = Field((10.0, 30.0), description="along the road")
    building_depth_m: tuple[float, float] = Field((8.0, 16.0), description="away from the road")
    building_height_m: tuple[float, float] = Field((6.0, 20.0), description="2 to 6 storeys")
    building_gap_m: tuple[float, float] = Field((0.0, 5.0), description="gap between buildings")
    tree_spacing_m: float = Field(
        18.0, gt=0.0, description="mean spacing of street trees on the verge, per road side"
    )
    sign_spacing_m: float = Field(
        45.0, gt=0.0, description="mean spacing of roadside traffic signs per road side"
    )
    signalized_probability: float = Field(
        0.6, ge=0.0, le=1.0, description="junctions (degree >= 3) with traffic lights"
    )
    overhead_light_probability: float = Field(
        0.4, ge=0.0, le=1.0, description="per signalized approach: extra light on a mast arm"
    )
    margin_m: float = Field(40.0, ge=10.0, description="town border beyond the outer roads")

    @field_validator(
        "curve_bulge_m",
        "verge_width_m",
        "building_length_m",
        "building_depth_m",
        "building_height_m",
        "building_gap_m",
    )
    @classmethod
    def _ordered_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        lo, hi = value
        if not (0.0 <= lo <= hi):
            raise ValueError(f"expected a range (low, high) with 0 <= low <= high, got {value}")
        return value


class DriveConfig(ConfigModel):
    """The vehicle's route and speed profile (right-hand traffic)."""

    length_m: float = Field(300.0, gt=0.0, description="driven distance (the demo: ~300 m)")
    num_frames: int | None = Field(
        None, ge=1, description="if set: exactly this many frames, whatever the length"
    )
    rate_hz: float = Field(10.0, gt=0.0, description="frame rate (KITTI-like 10 Hz)")
    speed_limit_mps: float = Field(13.9, gt=0.0, description="50 km/h urban limit")
    initial_speed_mps: float = Field(8.0, ge=0.0, description="speed at the first frame")
    max_lateral_accel_mps2: float = Field(2.0, gt=0.0, description="comfortable cornering")
    max_accel_mps2: float = Field(1.5, gt=0.0, description="comfortable acceleration")
    max_decel_mps2: float = Field(2.5, gt=0.0, description="comfortable braking")
    stop_probability: float = Field(
        0.25, ge=0.0, le=1.0, description="per junction: stop at the stop line (red light, sign)"
    )
    stop_duration_s: float = Field(2.0, ge=0.0, description="standstill time at a stop")
    time_offset_s: float = Field(
        0.0,
        ge=0.0,
        description="frame i is where the vehicle is at i / rate_hz + this offset (timestamps "
        "still start at 0): a second pass of the same route, sampled between the first's poses",
    )


class LidarSimConfig(ConfigModel):
    """Spinning LiDAR (defaults: Velodyne HDL-64E as on KITTI)."""

    beams: int = Field(64, ge=1, le=256)
    azimuth_steps: int = Field(1024, ge=8, le=8192, description="rays per revolution and beam")
    fov_up_rad: float = Field(math.radians(2.0), description="highest beam (HDL-64E: +2.0 deg)")
    fov_down_rad: float = Field(math.radians(-24.8), description="lowest beam (HDL-64E: -24.8 deg)")
    mount_xyz_m: tuple[float, float, float] = Field(
        (0.8, 0.0, 1.73), description="LiDAR origin in the vehicle frame (KITTI: 1.73 m high)"
    )
    min_range_m: float = Field(1.0, ge=0.0)
    max_range_m: float = Field(120.0, gt=0.0, description="HDL-64E nominal range")
    range_noise_m: float = Field(0.02, ge=0.0, description="1-sigma range noise (HDL-64E < 2 cm)")
    dropout_probability: float = Field(
        0.01, ge=0.0, lt=1.0, description="returns lost at random (dark or specular spots)"
    )
    intensity_noise: float = Field(0.03, ge=0.0, description="1-sigma noise on intensity 0..1")

    @model_validator(mode="after")
    def _check(self) -> LidarSimConfig:
        if not self.fov_down_rad < self.fov_up_rad:
            raise ValueError("fov_down_rad must be below fov_up_rad")
        if not self.min_range_m < self.max_range_m:
            raise ValueError("min_range_m must be below max_range_m")
        return self


class CameraSimConfig(ConfigModel):
    """Front pinhole camera (KITTI-like geometry at about half resolution)."""

    name: str = Field(
        "front", description="camera folder name in the drive: A-Z a-z 0-9 _ - ., 1 to 64"
    )
    width: int = Field(640, ge=16, le=4096, description="KITTI 1242 px halved, rounded to 32")
    height: int = Field(192, ge=16, le=4096, description="KITTI 375 px halved, rounded to 32")
    focal_px: float = Field(360.0, gt=0.0, description="KITTI 721 px halved: ~83 deg wide")
    mount_xyz_m: tuple[float, float, float] = Field(
        (1.07, 0.0, 1.65), description="camera center in the vehicle frame (KITTI: 1.65 m)"
    )
    pitch_down_rad: float = Field(0.0, ge=-0.5, le=0.5, description="optical axis below level")
    max_depth_m: float = Field(150.0, gt=0.0, description="farther surfaces render as sky")
    pixel_noise: float = Field(3.0, ge=0.0, description="1-sigma sensor noise, 8-bit levels")
    exposure_jitter: float = Field(
        0.12, ge=0.0, le=1.0, description="per-frame log-gain sigma (auto-exposure)"
    )

    @field_validator("name")
    @classmethod
    def _folder_name(cls, value: str) -> str:
        # the drive's images/<name>/ and perception/<name>/ folders: refused here, before
        # anything is simulated, rather than when the first frame is written
        problem = name_problem(value)
        if problem is not None:
            raise ValueError(problem)
        return value


class PerceptionSimConfig(ConfigModel):
    """Error model of the simulated evidential network (docs/simulation.md explains each).

    Per pixel and channel c (K classes + void): noisy score x_c = 2 (s_c + n_c) - 1, s_c the
    blurred score of the (perturbed) label, n_c smooth noise growing with distance; the
    predicted class is argmax x. The network is calibrated: its uncertainty u = K / S is the
    probability that this prediction is wrong under the noise, times a smooth log-normal
    miscalibration factor, within [min_uncertainty, max_uncertainty].
    """

    min_uncertainty: float = Field(
        0.005, gt=0.0, lt=0.5, description="u of the most confident pixels (S = K / u)"
    )
    max_uncertainty: float = Field(0.95, gt=0.5, lt=1.0, description="u of pixels without evidence")
    miscalibration_log_sigma: float = Field(
        0.3, ge=0.0, description="smooth log-normal factor on u (over/under-confidence)"
    )
    evidence_sharpness: float = Field(
        8.0, gt=0.0, description="beta: evidence split among classes as softmax(beta x)"
    )
    score_noise: float = Field(0.12, ge=0.0, description="1-sigma of n_c at the camera")
    noise_distance_m: float = Field(
        20.0, gt=0.0, description="n_c's sigma grows by its near value every this many m"
    )
    noise_correlation_px: float = Field(
        6.0, gt=0.0, description="spatial correlation length of n_c (the miscalibration: 2x)"
    )
    blur_sigma_px: float = Field(
        1.2, ge=0.0, le=1000.0, description="boundary blur of the scores s_c, pixels"
    )
    confusion_fraction: tuple[float, float, float] = Field(
        (0.06, 0.15, 0.3),
        description="share of sidewalk, bike path, parking bay area taken as drivable",
    )
    confusion_score: float = Field(
        0.6, gt=0.5, le=1.0, description="drivable score (vs 1.0 on real road) where confused"
    )
    landmark_miss_probability: float = Field(
        0.05, ge=0.0, le=1.0, description="missed detections of large, near landmarks"
    )
    landmark_half_area_px: float = Field(
        30.0, gt=0.0, description="visible area at which detection is (1 - 1/e) as likely"
    )
    false_detections_per_frame: float = Field(
        0.3, ge=0.0, description="mean count of spurious sign/light blobs per image"
    )
    leak_px: int = Field(2, ge=0, le=8, description="instance masks grow by up to this much")

    @field_validator("confusion_fraction")
    @classmethod
    def _fractions(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(0.0 <= v <= 1.0 for v in value):
            raise ValueError(f"each confusion fraction must be in [0, 1], got {value}")
        return value


class SimulationConfig(ConfigModel):
    """The synthetic town drive: ``uplam simulate`` and ``uplam.simulation.SyntheticDrive``."""

    seed: int = Field(0, ge=0, description="one seed for the town, the drive and all noise")
    sensor_seed: int | None = Field(
        None,
        ge=0,
        description="seed of the per-frame LiDAR, image and perception noise instead of seed "
        "(None: seed): the same town and route observed with fresh noise",
    )
    town: TownConfig = Field(default_factory=TownConfig)
    drive: DriveConfig = Field(default_factory=DriveConfig)
    lidar: LidarSimConfig = Field(default_factory=LidarSimConfig)
    camera: CameraSimConfig = Field(default_factory=CameraSimConfig)
    perception: PerceptionSimConfig = Field(default_factory=PerceptionSimConfig)
