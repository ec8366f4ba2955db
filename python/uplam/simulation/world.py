"""The synthetic town: road network, ground materials, objects, ray-cast scene, ground truth.

``generate_world(town_config, seed)`` is deterministic: the same seed gives the same town
bit for bit. The ground-truth BEV map (:attr:`World.gt_map`) has the raster's 0.10 m cells:
``classes`` from the ground material of each cell (drivable asphalt, marking paint and curbs,
void for sidewalks, bike paths, parking bays, grass and building footprints), overlaid with the
BEV footprint of every sign and light (:func:`uplam.simulation.objects.landmark_footprint`),
whose cells also carry the landmark id in ``instances``. Every cell of the window is known.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from uplam import _core
from uplam.config.simulation import TownConfig
from uplam.data import GroundTruthMap, LandmarkTable
from uplam.geometry import GridWindow
from uplam.simulation.materials import Material, class_lut
from uplam.simulation.network import Approach, RoadNetwork, generate_network, plan_approaches
from uplam.simulation.objects import Landmark, SceneObjects, landmark_footprint, place_objects
from uplam.simulation.raster import rasterize_network

GT_RESOLUTION_M = 0.10


@dataclass(frozen=True, eq=False)
class World:
    """A generated town.

    window: the town's BEV grid; materials: (ny, nx) uint8 ground material codes
    (:class:`~uplam.simulation.materials.Material`); objects: every primitive with its
    material, object index and landmark id; landmarks: sign plates and light heads.
    """

    seed: int
    config: TownConfig
    network: RoadNetwork
    approaches: dict[tuple[int, int], Approach]
    window: GridWindow
    materials: np.ndarray
    objects: SceneObjects

    @property
    def landmarks(self) -> list[Landmark]:
        return self.objects.landmarks

    @cached_property
    def scene(self) -> _core.SimScene:
        """The ray-cast scene (Rust), built on first use."""
        arrays = self.objects.arrays()
        return _core.SimScene(
            arrays["boxes"],
            arrays["box_material"],
            arrays["box_object"],
            arrays["box_instance"],
            arrays["cylinders"],
            arrays["cylinder_material"],
            arrays["cylinder_object"],
            arrays["cylinder_instance"],
            np.ascontiguousarray(self.materials),
            (self.window.ix0, self.window.iy0),
            self.window.resolution,
            int(Material.GRASS),
        )

    @cached_property
    def object_colors(self) -> np.ndarray:
        """(n_objects, 3) float32 base colour of each object (RGB 0..255)."""
        return np.array(self.objects.object_color, dtype=np.float32).reshape(-1, 3)

    @cached_property
    def landmark_boxes(self) -> np.ndarray:
        """(max id + 1, 7) float64: row ``id`` is that landmark's box (cx, cy, half_depth,
        half_width, yaw, z0, z1); row 0 and unused ids are zero."""
        out = np.zeros((max((lm.id for lm in self.landmarks), default=0) + 1, 7))
        for lm in self.landmarks:
            out[lm.id] = lm.box
        return out

    @cached_property
    def sun_direction(self) -> np.ndarray:
        """(3,) float32 unit vector towards the sun: elevation 35-60 deg, azimuth per town."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5A1]))
        elev = np.deg2rad(rng.uniform(35.0, 60.0))
        az = rng.uniform(0.0, 2.0 * np.pi)
        return np.array(
            [np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)],
            dtype=np.float32,
        )

    @cached_property
    def landmark_table(self) -> LandmarkTable:
        """Ground-truth landmarks (observations = 0: the town's table, not a drive's)."""
        lms = self.landmarks
        return LandmarkTable(
            ids=np.array([lm.id for lm in lms], dtype=np.int64),
            class_ids=np.array([lm.class_id for lm in lms], dtype=np.uint8),
            centers=np.array([lm.center for lm in lms], dtype=np.float64).reshape(-1, 3),
            observations=np.zeros(len(lms), dtype=np.int64),
        )

    def ground_truth(self, landmarks: LandmarkTable | None = None) -> GroundTruthMap:
        """The BEV panoptic ground truth (see the module docstring)."""
        classes = class_lut()[self.materials]
        instances = np.zeros(self.window.shape, dtype=np.int32)
        for lm in self.landmarks:
            rows, cols = landmark_footprint(self.window, lm)
            classes[rows, cols] = lm.class_id
            instances[rows, cols] = lm.id
        return GroundTruthMap(
            window=self.window,
            classes=classes,
            instances=instances,
            known=np.ones(self.window.shape, dtype=bool),
            landmarks=self.landmark_table if landmarks is None else landmarks,
        )


def generate_world(config: TownConfig, seed: int) -> World:
    """Generate the town of ``seed``; raises ValueError for a layout without two
    intersections or roads swallowed by their junctions."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x70E1]))
    network = generate_network(config, rng)
    approaches = plan_approaches(network, config, rng)
    window, materials, _ = rasterize_network(network, approaches, config, GT_RESOLUTION_M)
    objects = place_objects(network, approaches, config, window, materials, rng)
    materials.setflags(write=False)
    return World(
        seed=int(seed),
        config=config,
        network=network,
        approaches=approaches,
        window=window,
        materials=materials,
        objects=objects,
    )
