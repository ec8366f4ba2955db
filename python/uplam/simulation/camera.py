"""Pinhole camera on the simulated vehicle: ground-truth label images and an RGB image.

Geometry: intrinsics ``[[f, 0, W/2], [0, f, H/2], [0, 0, 1]]``; OpenCV camera frame (x right,
y down, z forward), mounted at ``mount_xyz_m`` in the vehicle frame looking forward, pitched
down by ``pitch_down_rad``. The default 640 x 192 px with f = 360 px is KITTI's colour camera
(1242 x 375 px, f = 721 px, 1.65 m high) at about half resolution: the same 83 x 30 deg field
of view, a 3.3 : 1 aspect, both sides multiples of 32 for networks, and a quarter of the
pixels, which keeps the whole drive within its time budget.

Rendering casts the ray through every pixel center against the scene (Rust); the nearest hit
per pixel is what a depth-buffered rasterizer keeps, computed exactly. Ground pixels (the
plane z = 0) look up the ground-truth BEV raster at the hit point; objects carry their
material and landmark id. The label images are therefore exact: class = the material's
ground-truth class (``VOID_ID`` for background and sky), instance = landmark id (0 = none).

The RGB image: each material's or object's base colour (sign fronts in their sign colours,
backs and edges grey; light heads with three lamps, one lit), Lambert shading under a sun
fixed per town, a world-anchored texture (two scales of value noise on 0.08 m and 0.6 m
voxels, so a surface looks the same from frame to frame), distance haze, a sky gradient,
per-frame exposure and white-balance jitter (auto-exposure) and Gaussian pixel noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uplam import _core
from uplam.classes import VOID_ID
from uplam.config.simulation import CameraSimConfig
from uplam.data import CameraCalibration
from uplam.geometry import invert_se3
from uplam.simulation.materials import SKY_COLOR, Material, class_lut, color_lut
from uplam.simulation.world import World

SIGN_BACK_COLOR = (150.0, 150.0, 155.0)
LAMP_COLORS = ((230.0, 40.0, 30.0), (240.0, 170.0, 20.0), (40.0, 220.0, 90.0))
LAMP_RADIUS_M = 0.09
LAMP_HEIGHTS = (0.82, 0.5, 0.18)  # red top, amber, green bottom; fraction of the head height
LAMP_DIM = 0.25
LAMP_PHASE_FRAMES = 100
AMBIENT = 0.55
TEXTURES = ((0.08, 0.07, 0x5EED), (0.6, 0.06, 0xC0A5))  # voxel size m, amplitude, salt
HAZE_DISTANCE_M = 400.0
SKY_GRADIENT = (0.85, 1.1)  # sky brightness at the top and the bottom row
WHITE_BALANCE_JITTER = 0.03

# the camera frame's axes (x right, y down, z forward) in the vehicle frame, as columns
_R_VEHICLE_CAMERA_LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class CameraRender:
    """Per pixel (H, W): depth float64 (m along the optical axis, inf = sky), material uint8
    (255 = sky), object int32 (-1 = ground/sky), instance int32 (landmark id), face uint8;
    normal and point (H, W, 3) float32 in the world frame (point NaN for sky)."""

    depth: np.ndarray
    material: np.ndarray
    object: np.ndarray
    instance: np.ndarray
    face: np.ndarray
    normal: np.ndarray
    point: np.ndarray


class CameraSimulator:
    """One pinhole camera; ``calibration`` relates it to the LiDAR (T_cam_lidar)."""

    def __init__(self, config: CameraSimConfig, T_vehicle_lidar: np.ndarray) -> None:
        self.config = config
        w, h, f = config.width, config.height, config.focal_px
        self.intrinsics = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
        p = config.pitch_down_rad
        pitch = np.array(
            [[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]]
        )
        self.T_vehicle_camera = np.eye(4)
        self.T_vehicle_camera[:3, :3] = pitch @ _R_VEHICLE_CAMERA_LEVEL
        self.T_vehicle_camera[:3, 3] = config.mount_xyz_m
        T_cam_lidar = invert_se3(self.T_vehicle_camera) @ T_vehicle_lidar
        self.calibration = CameraCalibration(config.name, self.intrinsics, w, h, T_cam_lidar)
        self._class_lut = class_lut()
        self._color_lut = color_lut()

    @property
    def name(self) -> str:
        return self.config.name

    def render(self, scene: _core.SimScene, pose_world_vehicle: np.ndarray) -> CameraRender:
        cfg = self.config
        pose = np.ascontiguousarray(pose_world_vehicle @ self.T_vehicle_camera)
        rec = scene.render_camera(pose, self.intrinsics, cfg.width, cfg.height, cfg.max_depth_m)
        return CameraRender(
            depth=rec["t"],
            material=rec["material"],
            object=rec["object"],
            instance=rec["instance"],
            face=rec["face"],
            normal=rec["normal"],
            point=rec["point"],
        )

    def labels(self, render: CameraRender) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth (classes (H, W) uint8 with VOID_ID, instances (H, W) int32)."""
        classes = self._class_lut[render.material]
        instances = np.where(classes == VOID_ID, 0, render.instance).astype(np.int32)
        return classes, instances

    def rgb(
        self, render: CameraRender, world: World, frame_index: int, rng: np.random.Generator
    ) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of a render (Rust: ``uplam._core.shade_rgb``)."""
        cfg = self.config
        gain = float(np.exp(rng.normal(0.0, cfg.exposure_jitter)))
        balance = 1.0 + rng.normal(0.0, WHITE_BALANCE_JITTER, size=3)
        noise_seed = int(rng.integers(0, 2**63))
        return _core.shade_rgb(
            render.material,
            render.object,
            render.face,
            render.instance,
            render.normal,
            render.point,
            render.depth,
            self._color_lut,
            world.object_colors,
            world.landmark_boxes,
            sign_material=int(Material.SIGN_PLATE),
            sign_back_color=list(SIGN_BACK_COLOR),
            light_material=int(Material.LIGHT_HOUSING),
            # each light cycles through its phases every 10 s, offset by its id
            lamp_phase=frame_index // LAMP_PHASE_FRAMES,
            lamp_radius=LAMP_RADIUS_M,
            lamp_heights=list(LAMP_HEIGHTS),
            lamp_colors=[list(c) for c in LAMP_COLORS],
            lamp_dim=LAMP_DIM,
            sun=[float(v) for v in world.sun_direction],
            ambient=AMBIENT,
            diffuse=1.0 - AMBIENT,
            textures=list(TEXTURES),
            haze_distance=HAZE_DISTANCE_M,
            sky_color=list(SKY_COLOR),
            sky_gradient=SKY_GRADIENT,
            exposure=[float(gain * b) for b in balance],
            pixel_noise=cfg.pixel_noise,
            noise_seed=noise_seed,
        )
