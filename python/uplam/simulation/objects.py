"""Street furniture and occluders of the synthetic town, as ray-castable primitives.

Sizes and heights follow German practice (StVO / RiLSA) and common vehicle dimensions:

- traffic signs: plates 0.6 m (round, square, priority diamond) or 0.9 m (triangle, stop),
  lower edge 2.0-2.4 m above the sidewalk, 0.04 m thick (plate and mounting rails), on a
  60 mm post, 0.5 m behind the sidewalk's road-side edge, turned 5-15 deg towards the road;
- traffic lights: three-aspect heads 0.35 x 0.25 x 0.95 m with the lower edge at 2.3 m on a
  3.5 m pole 0.6 m behind the curb, 1 m past the stop line; some approaches also get a head
  on a mast arm over the incoming lanes (lower edge 4.7 m, above the 4.5 m clearance);
- buildings: boxes 10-30 m long, 8-16 m deep, 6-20 m high behind a grass verge;
- parked cars: 4.0-4.9 x 1.72-1.9 x 1.4-1.6 m, a body from 0.25 m and a cabin, in 5.5 m bays;
- street trees: 0.15 m trunks with cylindrical crowns 1.5-2.5 m in radius from 2.5 m up.

Landmarks are the sign plates and light heads (``Landmark``); their BEV footprint is defined
in :func:`landmark_footprint`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uplam.config.simulation import TownConfig
from uplam.geometry import GridWindow
from uplam.simulation.materials import LIGHT, SIGN, Material
from uplam.simulation.network import Approach, Road, RoadNetwork
from uplam.simulation.raster import NO_PARKING_NEAR_JUNCTION_M, band_width

PLATE_THICKNESS_M = 0.04
SIGN_POST_RADIUS_M = 0.03
LIGHT_POLE_RADIUS_M = 0.06
MAST_POLE_RADIUS_M = 0.09
LIGHT_HEAD_SIZE_M = (0.25, 0.35, 0.95)  # depth (facing axis), width, height
LIGHT_BOTTOM_M = 2.3
OVERHEAD_LIGHT_BOTTOM_M = 4.7
FOOTPRINT_MARGIN_M = 0.0
"""A landmark's BEV footprint is its ground projection grown by this much on every side
(0: the exact projection; see :func:`landmark_footprint`)."""
MIN_LANDMARK_SPACING_M = 8.0
JUNCTION_LANDMARK_SPACING_M = 2.0
PARKING_SLOT_M = 5.5

# (kind, plate width, plate height, front colour)
SIGN_KINDS: tuple[tuple[str, float, float, tuple[int, int, int]], ...] = (
    ("prohibitory", 0.6, 0.6, (205, 70, 65)),  # red ring on white: speed limit, no entry
    ("mandatory", 0.6, 0.6, (45, 85, 185)),  # blue disc
    ("information", 0.6, 0.6, (50, 95, 195)),  # blue square: parking, crosswalk
    ("warning", 0.9, 0.78, (225, 190, 180)),  # red-bordered white triangle
    ("supplementary", 0.6, 0.9, (230, 230, 225)),  # tall white plate
)
BUILDING_COLORS = (
    (205, 195, 175),
    (185, 165, 140),
    (215, 205, 195),
    (165, 110, 90),
    (190, 185, 175),
    (175, 180, 190),
)
CAR_COLORS = (
    (235, 235, 235),
    (25, 25, 28),
    (165, 168, 172),
    (95, 98, 104),
    (40, 60, 120),
    (150, 30, 30),
)


@dataclass(frozen=True)
class Landmark:
    """A sign plate or light head: id (> 0, the ground-truth instance id), class_id (sign
    or light), box = (cx, cy, half_depth, half_width, yaw, z0, z1) with local +x the facing
    direction (towards the traffic it serves); center: (x, y, z) of the box."""

    id: int
    class_id: int
    kind: str
    box: tuple[float, float, float, float, float, float, float]

    @property
    def center(self) -> np.ndarray:
        cx, cy, _, _, _, z0, z1 = self.box
        return np.array([cx, cy, 0.5 * (z0 + z1)])


@dataclass
class SceneObjects:
    """Primitives of all objects, in the layout ``uplam._core.SimScene`` takes."""

    boxes: list[tuple[float, ...]] = field(default_factory=list)
    box_material: list[int] = field(default_factory=list)
    box_object: list[int] = field(default_factory=list)
    box_instance: list[int] = field(default_factory=list)
    cylinders: list[tuple[float, ...]] = field(default_factory=list)
    cylinder_material: list[int] = field(default_factory=list)
    cylinder_object: list[int] = field(default_factory=list)
    cylinder_instance: list[int] = field(default_factory=list)
    object_kind: list[str] = field(default_factory=list)
    object_color: list[tuple[int, int, int]] = field(default_factory=list)
    landmarks: list[Landmark] = field(default_factory=list)

    def new_object(self, kind: str, color: tuple[int, int, int]) -> int:
        self.object_kind.append(kind)
        self.object_color.append(color)
        return len(self.object_kind) - 1

    def add_box(
        self,
        obj: int,
        material: Material,
        box: tuple[float, float, float, float, float, float, float],
        instance: int = 0,
    ) -> None:
        self.boxes.append(tuple(float(v) for v in box))
        self.box_material.append(int(material))
        self.box_object.append(obj)
        self.box_instance.append(instance)

    def add_cylinder(
        self,
        obj: int,
        material: Material,
        cyl: tuple[float, float, float, float, float],
        instance: int = 0,
    ) -> None:
        self.cylinders.append(tuple(float(v) for v in cyl))
        self.cylinder_material.append(int(material))
        self.cylinder_object.append(obj)
        self.cylinder_instance.append(instance)

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "boxes": np.array(self.boxes, dtype=np.float64).reshape(-1, 7),
            "box_material": np.array(self.box_material, dtype=np.uint8),
            "box_object": np.array(self.box_object, dtype=np.int32),
            "box_instance": np.array(self.box_instance, dtype=np.int32),
            "cylinders": np.array(self.cylinders, dtype=np.float64).reshape(-1, 5),
            "cylinder_material": np.array(self.cylinder_material, dtype=np.uint8),
            "cylinder_object": np.array(self.cylinder_object, dtype=np.int32),
            "cylinder_instance": np.array(self.cylinder_instance, dtype=np.int32),
        }


def box_cells(
    window: GridWindow,
    cx: float,
    cy: float,
    hx: float,
    hy: float,
    yaw: float,
    *,
    conservative: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the window cells under a yaw-rotated rectangle.

    conservative: every cell whose square touches the rectangle (separating-axis test);
    otherwise the cells whose centers lie inside it.
    """
    res = window.resolution
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    ex, ey = c * hx + s * hy, s * hx + c * hy
    c0 = max(int(np.floor((cx - ex) / res)) - window.ix0 - 1, 0)
    c1 = min(int(np.floor((cx + ex) / res)) - window.ix0 + 2, window.nx)
    r0 = max(int(np.floor((cy - ey) / res)) - window.iy0 - 1, 0)
    r1 = min(int(np.floor((cy + ey) / res)) - window.iy0 + 2, window.ny)
    if c1 <= c0 or r1 <= r0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    xs = (np.arange(c0, c1) + window.ix0 + 0.5) * res
    ys = (np.arange(r0, r1) + window.iy0 + 0.5) * res
    dx = xs[None, :] - cx
    dy = ys[:, None] - cy
    cos, sin = np.cos(yaw), np.sin(yaw)
    du = dx * cos + dy * sin
    dv = -dx * sin + dy * cos
    half = res / 2.0 if conservative else 0.0
    inside = (np.abs(du) <= hx + half * (c + s)) & (np.abs(dv) <= hy + half * (c + s))
    if conservative:
        inside &= (np.abs(dx) <= ex + half) & (np.abs(dy) <= ey + half)
    rows, cols = np.nonzero(inside)
    return rows + r0, cols + c0


def landmark_footprint(window: GridWindow, lm: Landmark) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of a landmark's BEV footprint.

    The footprint is every cell that touches the ground projection of the plate or head box
    (grown by FOOTPRINT_MARGIN_M on each side, 0 by default): the cells the object occupies
    at the grid's resolution, one or two cells across a 0.04 m plate. Of the LiDAR points on
    plates and heads, 96 % fall into their footprint under the default 2 cm range noise
    (measured on the demo drive); the others are range noise and count as mapping errors.
    An earlier 0.1 m margin tripled the footprint (33 instead of about 11 cells for a 0.6 m
    plate), which no map of LiDAR points can fill.
    """
    cx, cy, hx, hy, yaw, _, _ = lm.box
    return box_cells(
        window,
        cx,
        cy,
        hx + FOOTPRINT_MARGIN_M,
        hy + FOOTPRINT_MARGIN_M,
        yaw,
        conservative=True,
    )


def _yaw(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _rot(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


class _Placer:
    """Places objects one by one, keeping landmarks apart and buildings off paved ground."""

    def __init__(
        self,
        network: RoadNetwork,
        approaches: dict[tuple[int, int], Approach],
        config: TownConfig,
        window: GridWindow,
        materials: np.ndarray,
        rng: np.random.Generator,
    ) -> None:
        self.net = network
        self.approaches = approaches
        self.cfg = config
        self.window = window
        self.materials = materials
        self.rng = rng
        self.out = SceneObjects()
        self.landmark_xy: list[np.ndarray] = []

    # geometry helpers ---------------------------------------------------------------------
    def side_point(self, road: Road, side: int, s: float, e: float) -> tuple[np.ndarray, ...]:
        """World point e meters beyond the curb line on ``side`` at arc length s, the road's
        tangent there and the unit vector from that point towards the road."""
        p, tan = road.frame(s)
        normal = np.array([-tan[1], tan[0]])
        outward = -normal if side == 0 else normal
        return p + outward * (road.half_width + e), tan, -outward

    def landmark_free(self, xy: np.ndarray, spacing: float = MIN_LANDMARK_SPACING_M) -> bool:
        return all(np.hypot(*(xy - q)) >= spacing for q in self.landmark_xy)

    def cells_are(self, rows: np.ndarray, cols: np.ndarray, allowed: set[int]) -> bool:
        if rows.size == 0:
            return False
        vals = np.unique(self.materials[rows, cols])
        return set(vals.tolist()) <= allowed

    # landmarks ----------------------------------------------------------------------------
    def add_sign(
        self, base: np.ndarray, facing: np.ndarray, kind_index: int, bottom: float
    ) -> None:
        kind, width, height, color = SIGN_KINDS[kind_index]
        facing = facing / np.linalg.norm(facing)
        lm_id = len(self.out.landmarks) + 1
        post = self.out.new_object("sign_post", (125, 128, 130))
        plate = self.out.new_object("sign_" + kind, color)
        center = base + facing * (SIGN_POST_RADIUS_M + PLATE_THICKNESS_M / 2 + 0.005)
        box = (
            float(center[0]),
            float(center[1]),
            PLATE_THICKNESS_M / 2,
            width / 2,
            _yaw(facing),
            bottom,
            bottom + height,
        )
        self.out.add_box(plate, Material.SIGN_PLATE, box, instance=lm_id)
        self.out.add_cylinder(
            post, Material.POLE, (base[0], base[1], SIGN_POST_RADIUS_M, 0.0, bottom + height + 0.05)
        )
        self.out.landmarks.append(Landmark(lm_id, SIGN, kind, box))
        self.landmark_xy.append(center.copy())

    def add_light(
        self, center_xy: np.ndarray, facing: np.ndarray, bottom: float, kind: str
    ) -> None:
        depth, width, height = LIGHT_HEAD_SIZE_M
        facing = facing / np.linalg.norm(facing)
        lm_id = len(self.out.landmarks) + 1
        head = self.out.new_object("light_" + kind, (35, 35, 38))
        box = (
            float(center_xy[0]),
            float(center_xy[1]),
            depth / 2,
            width / 2,
            _yaw(facing),
            bottom,
            bottom + height,
        )
        self.out.add_box(head, Material.LIGHT_HOUSING, box, instance=lm_id)
        self.out.landmarks.append(Landmark(lm_id, LIGHT, kind, box))
        self.landmark_xy.append(np.asarray(center_xy, dtype=np.float64).copy())

    def junction_landmarks(self) -> None:
        cfg = self.cfg
        for (road_i, node), app in self.approaches.items():
            junction = self.net.junctions[node]
            if not app.has_stop_line:
                continue
            road = self.net.roads[road_i]
            side = app.side
            e = cfg.curb_width_m + 0.6
            if road.bike[side] and not road.parking[side]:
                e += cfg.bike_lane_width_m
            s = app.s_stop + app.direction * 1.0
            base, tan, to_road = self.side_point(road, side, s, e)
            if not self.landmark_free(base, JUNCTION_LANDMARK_SPACING_M):
                continue  # another approach's landmark stands here already
            facing = -tan * app.direction  # towards the incoming traffic
            if junction.signalized:
                pole = self.out.new_object("signal_pole", (110, 112, 115))
                overhead = bool(self.rng.random() < cfg.overhead_light_probability)
                radius = MAST_POLE_RADIUS_M if overhead else LIGHT_POLE_RADIUS_M
                top = 6.2 if overhead else 3.5
                self.out.add_cylinder(pole, Material.POLE, (base[0], base[1], radius, 0.0, top))
                offset = radius + LIGHT_HEAD_SIZE_M[0] / 2 + 0.02
                self.add_light(base + facing * offset, facing, LIGHT_BOTTOM_M, "pole")
                if overhead:
                    reach = e + road.half_width / 2.0
                    arm_center = base + to_road * (reach / 2.0)
                    arm = self.out.new_object("mast_arm", (110, 112, 115))
                    self.out.add_box(
                        arm,
                        Material.POLE,
                        (arm_center[0], arm_center[1], 0.07, reach / 2.0, _yaw(facing), 5.7, 5.85),
                    )
                    head_xy = base + to_road * reach + facing * 0.2
                    self.add_light(head_xy, facing, OVERHEAD_LIGHT_BOTTOM_M, "overhead")
            else:
                kind = 2 if road.arterial else 3  # priority road vs give-way triangle
                self.add_sign(base, facing, kind, float(self.rng.uniform(2.0, 2.2)))

    def roadside_signs(self) -> None:
        cfg = self.cfg
        for road in self.net.roads:
            for side in (0, 1):
                e = cfg.curb_width_m + 0.5
                if road.parking[side]:
                    e += cfg.parking_width_m
                if road.bike[side]:
                    e += cfg.bike_lane_width_m
                s = road.s_start + 5.0 + float(self.rng.exponential(cfg.sign_spacing_m))
                while s < road.s_end - 5.0:
                    base, tan, to_road = self.side_point(road, side, s, e)
                    if self.landmark_free(base):
                        traffic = tan if side == 0 else -tan
                        turn = np.deg2rad(self.rng.uniform(5.0, 15.0))
                        # turned towards the road: rotate -traffic towards to_road
                        facing = -traffic
                        sign = np.sign(facing[0] * to_road[1] - facing[1] * to_road[0])
                        facing = _rot(facing, float(sign) * turn)
                        kind = int(self.rng.integers(len(SIGN_KINDS)))
                        self.add_sign(base, facing, kind, float(self.rng.uniform(2.0, 2.4)))
                    s += max(float(self.rng.exponential(cfg.sign_spacing_m)), 5.0)

    # occluders ----------------------------------------------------------------------------
    def parked_cars(self) -> None:
        cfg = self.cfg
        for road in self.net.roads:
            for side in (0, 1):
                if not road.parking[side]:
                    continue
                s = road.s_start + NO_PARKING_NEAR_JUNCTION_M + PARKING_SLOT_M / 2
                while s < road.s_end - NO_PARKING_NEAR_JUNCTION_M - PARKING_SLOT_M / 2:
                    if self.rng.random() < cfg.parked_car_occupancy:
                        self.add_car(road, side, s + float(self.rng.normal(0.0, 0.3)))
                    s += PARKING_SLOT_M

    def add_car(self, road: Road, side: int, s: float) -> None:
        cfg = self.cfg
        center, tan, _ = self.side_point(road, side, s, cfg.curb_width_m + cfg.parking_width_m / 2)
        length = float(self.rng.uniform(4.0, 4.9))
        width = float(self.rng.uniform(1.72, 1.9))
        height = float(self.rng.uniform(1.4, 1.6))
        yaw = _yaw(tan) + float(self.rng.normal(0.0, 0.02))
        rows, cols = box_cells(
            self.window, center[0], center[1], length / 2, width / 2, yaw, conservative=False
        )
        if not self.cells_are(rows, cols, {int(Material.PARKING)}):
            return
        color = CAR_COLORS[int(self.rng.integers(len(CAR_COLORS)))]
        car = self.out.new_object("car", color)
        belt = 0.25 + 0.55 * (height - 0.25)
        self.out.add_box(
            car, Material.CAR, (center[0], center[1], length / 2, width / 2, yaw, 0.25, belt)
        )
        back = -0.1 * length
        cab = center + np.array([np.cos(yaw), np.sin(yaw)]) * back
        self.out.add_box(
            car,
            Material.CAR,
            (cab[0], cab[1], 0.28 * length, 0.45 * width, yaw, belt, height),
        )

    def buildings(self) -> None:
        cfg = self.cfg
        allowed = {int(Material.GRASS)}
        for road in self.net.roads:
            for side in (0, 1):
                band = band_width(road, side, cfg)
                s = road.s_start + float(self.rng.uniform(0.0, 5.0))
                while s < road.s_end:
                    length = float(self.rng.uniform(*cfg.building_length_m))
                    depth = float(self.rng.uniform(*cfg.building_depth_m))
                    height = float(self.rng.uniform(*cfg.building_height_m))
                    verge = float(self.rng.uniform(*cfg.verge_width_m))
                    placed = False
                    for attempt_length in (length, 0.6 * length):
                        front, tan, to_road = self.side_point(
                            road, side, s + attempt_length / 2, band + verge
                        )
                        center = front - to_road * (depth / 2)
                        yaw = _yaw(tan)
                        rows, cols = box_cells(
                            self.window,
                            center[0],
                            center[1],
                            attempt_length / 2,
                            depth / 2,
                            yaw,
                            conservative=True,
                        )
                        if self.cells_are(rows, cols, allowed):
                            self.materials[rows, cols] = Material.BUILDING
                            color = BUILDING_COLORS[int(self.rng.integers(len(BUILDING_COLORS)))]
                            obj = self.out.new_object("building", color)
                            self.out.add_box(
                                obj,
                                Material.BUILDING,
                                (
                                    center[0],
                                    center[1],
                                    attempt_length / 2,
                                    depth / 2,
                                    yaw,
                                    0.0,
                                    height,
                                ),
                            )
                            s += attempt_length + float(self.rng.uniform(*cfg.building_gap_m))
                            placed = True
                            break
                    if not placed:
                        s += 3.0

    def trees(self) -> None:
        cfg = self.cfg
        for road in self.net.roads:
            for side in (0, 1):
                band = band_width(road, side, cfg)
                s = road.s_start + float(self.rng.exponential(cfg.tree_spacing_m))
                while s < road.s_end:
                    base, _, _ = self.side_point(road, side, s, band + 0.8)
                    rows, cols = box_cells(
                        self.window, base[0], base[1], 0.5, 0.5, 0.0, conservative=True
                    )
                    if self.cells_are(rows, cols, {int(Material.GRASS)}) and self.landmark_free(
                        base, 5.0
                    ):
                        tree = self.out.new_object("tree", (55, 90, 45))
                        crown_r = float(self.rng.uniform(1.5, 2.5))
                        crown_z0 = float(self.rng.uniform(2.5, 3.2))
                        crown_z1 = crown_z0 + float(self.rng.uniform(3.0, 5.0))
                        self.out.add_cylinder(
                            tree, Material.TREE, (base[0], base[1], 0.15, 0.0, crown_z0)
                        )
                        self.out.add_cylinder(
                            tree, Material.TREE, (base[0], base[1], crown_r, crown_z0, crown_z1)
                        )
                    s += max(float(self.rng.exponential(cfg.tree_spacing_m)), 6.0)


def place_objects(
    network: RoadNetwork,
    approaches: dict[tuple[int, int], Approach],
    config: TownConfig,
    window: GridWindow,
    materials: np.ndarray,
    rng: np.random.Generator,
) -> SceneObjects:
    """Landmarks first (junction signals and signs, then roadside signs), then parked cars,
    buildings and trees. Marks building footprints as BUILDING in ``materials`` (in place)."""
    placer = _Placer(network, approaches, config, window, materials, rng)
    placer.junction_landmarks()
    placer.roadside_signs()
    placer.parked_cars()
    placer.buildings()
    placer.trees()
    return placer.out
