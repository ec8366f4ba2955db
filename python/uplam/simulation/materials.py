"""Surface materials of the synthetic town and what each one is in the ground truth.

Every ground cell and every primitive has a material code (uint8). A material fixes the
ground-truth class (paper taxonomy: drivable 0, marking 1, sign 2, light 3, else void 255),
the base colour of the RGB rendering, the LiDAR reflectivity, and whether the simulated
perception may confuse it with the road (sidewalks, bike lanes, parking bays).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from uplam.classes import PAPER_TAXONOMY, VOID_ID

DRIVABLE = PAPER_TAXONOMY.id_of("drivable")
MARKING = PAPER_TAXONOMY.id_of("marking")
SIGN = PAPER_TAXONOMY.id_of("sign")
LIGHT = PAPER_TAXONOMY.id_of("light")


class Material(IntEnum):
    """Material codes shared with the Rust scene (255 = nothing hit, e.g. sky)."""

    ASPHALT = 0
    PAINT = 1  # lane lines, stop lines, crosswalk stripes
    CURB = 2
    SIDEWALK = 3
    BIKE_LANE = 4
    PARKING = 5
    GRASS = 6
    BUILDING = 7
    CAR = 8
    POLE = 9
    SIGN_PLATE = 10
    LIGHT_HOUSING = 11
    TREE = 12
    NONE = 255


@dataclass(frozen=True)
class MaterialInfo:
    """class_id: ground-truth class (VOID_ID for background); color: base RGB; reflectivity:
    diffuse LiDAR reflectivity 0..1 (retro-reflective paint and sign sheeting are high);
    confusable: the perception may take it for drivable."""

    class_id: int
    color: tuple[int, int, int]
    reflectivity: float
    confusable: bool = False


MATERIALS: dict[Material, MaterialInfo] = {
    Material.ASPHALT: MaterialInfo(DRIVABLE, (78, 78, 82), 0.10),
    Material.PAINT: MaterialInfo(MARKING, (225, 225, 220), 0.55),
    Material.CURB: MaterialInfo(MARKING, (165, 163, 158), 0.25),
    Material.SIDEWALK: MaterialInfo(VOID_ID, (140, 134, 128), 0.20, confusable=True),
    Material.BIKE_LANE: MaterialInfo(VOID_ID, (140, 72, 64), 0.15, confusable=True),
    Material.PARKING: MaterialInfo(VOID_ID, (98, 96, 96), 0.12, confusable=True),
    Material.GRASS: MaterialInfo(VOID_ID, (72, 110, 52), 0.30),
    Material.BUILDING: MaterialInfo(VOID_ID, (180, 165, 140), 0.25),
    Material.CAR: MaterialInfo(VOID_ID, (120, 120, 130), 0.35),
    Material.POLE: MaterialInfo(VOID_ID, (125, 128, 130), 0.30),
    Material.SIGN_PLATE: MaterialInfo(SIGN, (200, 40, 40), 0.80),
    Material.LIGHT_HOUSING: MaterialInfo(LIGHT, (35, 35, 38), 0.20),
    Material.TREE: MaterialInfo(VOID_ID, (50, 85, 40), 0.20),
}

SKY_COLOR = (150, 185, 225)


def class_lut() -> np.ndarray:
    """(256,) uint8: material code -> ground-truth class id (VOID_ID for background/none)."""
    lut = np.full(256, VOID_ID, dtype=np.uint8)
    for mat, info in MATERIALS.items():
        lut[int(mat)] = info.class_id
    return lut


def color_lut() -> np.ndarray:
    """(256, 3) float32 base colours 0..255; code 255 (nothing) is the sky."""
    lut = np.zeros((256, 3), dtype=np.float32)
    lut[:] = SKY_COLOR
    for mat, info in MATERIALS.items():
        lut[int(mat)] = info.color
    return lut


def reflectivity_lut() -> np.ndarray:
    """(256,) float32 LiDAR reflectivity per material code."""
    lut = np.zeros(256, dtype=np.float32)
    for mat, info in MATERIALS.items():
        lut[int(mat)] = info.reflectivity
    return lut


def confusable_lut() -> np.ndarray:
    """(256,) bool: surfaces the simulated perception may mistake for drivable."""
    lut = np.zeros(256, dtype=bool)
    for mat, info in MATERIALS.items():
        lut[int(mat)] = info.confusable
    return lut
