"""Spinning multi-beam LiDAR on the simulated vehicle.

Geometry: ``beams`` lasers at elevations evenly spread over [fov_down, fov_up] (the HDL-64E's
+2.0 / -24.8 deg by default; the real sensor's two laser blocks have slightly different
spacings), ``azimuth_steps`` firings per revolution, all fired from one pose (no motion skew
within a revolution, which a 10 Hz spin at 50 km/h would add: up to 1.4 m over the sweep;
motion-compensated drives, as KITTI's, are this case). Rays are cast exactly (Rust);
returns outside [min_range, max_range] and random dropouts give no point.

Noise and intensity: the range gets Gaussian noise of ``range_noise_m`` along the ray;
intensity = reflectivity(material) * (0.3 + 0.7 |cos(incidence)|) + Gaussian noise, clipped
to [0, 1] (KITTI's reflectance convention: paint and sign sheeting bright, asphalt dark).

Points are (N, 4) float32 x, y, z, intensity in the LiDAR frame (x forward, y left, z up),
beam-major in firing order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uplam import _core
from uplam.config.simulation import LidarSimConfig
from uplam.simulation.materials import reflectivity_lut


@dataclass(frozen=True, eq=False)
class LidarScan:
    """points: (N, 4) float32 LiDAR frame; per point, from the exact hit: material (N,)
    uint8, instance (N,) int32 ground-truth landmark id (0 = none), object (N,) int32
    (-1 = ground), beam (N,) int16 ring index."""

    points: np.ndarray
    material: np.ndarray
    instance: np.ndarray
    object: np.ndarray
    beam: np.ndarray


class LidarSimulator:
    """Casts one revolution per frame; ``T_vehicle_lidar`` is the mounting (no rotation)."""

    def __init__(self, config: LidarSimConfig) -> None:
        self.config = config
        self.elevations = np.linspace(config.fov_down_rad, config.fov_up_rad, config.beams)
        if config.beams == 1:
            self.elevations = np.array([0.5 * (config.fov_down_rad + config.fov_up_rad)])
        self.T_vehicle_lidar = np.eye(4)
        self.T_vehicle_lidar[:3, 3] = config.mount_xyz_m
        az = 2.0 * np.pi * np.arange(config.azimuth_steps) / config.azimuth_steps
        ce, se = np.cos(self.elevations)[:, None], np.sin(self.elevations)[:, None]
        self.directions = np.stack(
            [
                ce * np.cos(az)[None, :],
                ce * np.sin(az)[None, :],
                np.broadcast_to(se, (len(se), len(az))),
            ],
            axis=-1,
        )
        self._reflectivity = reflectivity_lut()

    def scan(
        self, scene: _core.SimScene, pose_world_vehicle: np.ndarray, rng: np.random.Generator
    ) -> LidarScan:
        cfg = self.config
        pose_world_lidar = np.ascontiguousarray(pose_world_vehicle @ self.T_vehicle_lidar)
        rec = scene.lidar_scan(
            pose_world_lidar,
            np.ascontiguousarray(self.elevations),
            cfg.azimuth_steps,
            cfg.min_range_m,
            cfg.max_range_m,
        )
        t = rec["t"]
        hit = np.isfinite(t)
        # draw the noise for every ray so that the stream does not depend on what was hit
        dropout = rng.random(t.shape) < cfg.dropout_probability
        range_noise = rng.normal(0.0, cfg.range_noise_m, size=t.shape)
        intensity_noise = rng.normal(0.0, cfg.intensity_noise, size=t.shape)
        keep = hit & ~dropout
        r = (t[keep] + range_noise[keep]).astype(np.float64)
        xyz = self.directions[keep] * r[:, None]
        cos_inc = rec["cos_incidence"][keep]
        material = rec["material"][keep]
        intensity = self._reflectivity[material] * (0.3 + 0.7 * cos_inc) + intensity_noise[keep]
        points = np.empty((xyz.shape[0], 4), dtype=np.float32)
        points[:, :3] = xyz
        points[:, 3] = np.clip(intensity, 0.0, 1.0)
        beam = np.broadcast_to(np.arange(cfg.beams, dtype=np.int16)[:, None], t.shape)[keep]
        return LidarScan(
            points=points,
            material=material,
            instance=rec["instance"][keep],
            object=rec["object"][keep],
            beam=np.ascontiguousarray(beam),
        )
