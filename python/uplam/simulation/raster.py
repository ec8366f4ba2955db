"""Rasterize the road network into the BEV ground-material grid (0.10 m cells by default).

Cross-section of a road side, from the centerline outwards (right-hand traffic):
lanes (asphalt, with a dashed or solid center line, dashed lane lines and a solid edge line
inset ``edge_line_offset_m``), the curb (``curb_width_m``, class marking), then behind the curb
an optional parking bay and an optional bike path (both void, confusable with road), the
sidewalk (void, confusable), and grass up to the buildings. Junctions are discs of asphalt;
the curb follows the outline of all drivable area, so junction corners are rounded. Parking
bays end 8 m before a junction (the sidewalk takes their place there) and in the corners
between junction arms the sidewalk spans the full band width.

Road coordinates per cell come from a Euclidean distance transform onto densely sampled
centerline points, then an exact projection onto that sample's tangent line: for a cell
center c nearest to sample p with tangent T and normal N, ``t = (c - p) . N`` and
``s = s_p + (c - p) . T``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from uplam.config.simulation import TownConfig
from uplam.geometry import GridWindow
from uplam.simulation.materials import Material
from uplam.simulation.network import Approach, Road, RoadNetwork

NO_PARKING_NEAR_JUNCTION_M = 8.0
"""German StVO forbids parking within 5 m of an intersection; bays end a little earlier."""


@dataclass(frozen=True, eq=False)
class RoadCells:
    """Road coordinates of the cells of one road's window.

    rows, cols: slices of the town window; s, t: (h, w) float32 road coordinates (m).
    """

    road: int
    rows: slice
    cols: slice
    s: np.ndarray
    t: np.ndarray


def town_window(network: RoadNetwork, margin_m: float, resolution: float) -> GridWindow:
    lo, hi = network.bounds()
    return GridWindow.covering(
        (float(lo[0] - margin_m), float(lo[1] - margin_m)),
        (float(hi[0] + margin_m), float(hi[1] + margin_m)),
        resolution,
    )


def band_width(road: Road, side: int, config: TownConfig) -> float:
    """Distance from the carriageway edge to the outer edge of the sidewalk (m)."""
    w = config.curb_width_m + config.sidewalk_width_m
    if road.parking[side]:
        w += config.parking_width_m
    if road.bike[side]:
        w += config.bike_lane_width_m
    return w


def road_cells(road: Road, window: GridWindow, reach: float) -> RoadCells | None:
    """(s, t) of every cell within ``reach`` meters of the road's bounding box."""
    res = window.resolution
    lo = road.points.min(axis=0) - reach
    hi = road.points.max(axis=0) + reach
    c0 = max(int(np.floor(lo[0] / res)) - window.ix0, 0)
    c1 = min(int(np.floor(hi[0] / res)) - window.ix0 + 1, window.nx)
    r0 = max(int(np.floor(lo[1] / res)) - window.iy0, 0)
    r1 = min(int(np.floor(hi[1] / res)) - window.iy0 + 1, window.ny)
    if c1 <= c0 or r1 <= r0:
        return None
    h, w = r1 - r0, c1 - c0
    # samples every half cell, so every cell a centerline crosses holds a seed
    s_dense = np.arange(0.0, road.length + 1e-9, res / 2.0)
    p, tan = road.frame(s_dense)
    sc = np.floor(p[:, 0] / res).astype(np.int64) - window.ix0 - c0
    sr = np.floor(p[:, 1] / res).astype(np.int64) - window.iy0 - r0
    inside = (sc >= 0) & (sc < w) & (sr >= 0) & (sr < h)
    seed = np.full((h, w), -1, dtype=np.int64)
    seed[sr[inside], sc[inside]] = np.flatnonzero(inside)
    idx = ndimage.distance_transform_edt(seed < 0, return_distances=False, return_indices=True)
    nearest = seed[idx[0], idx[1]]
    xs = (np.arange(c0, c1) + window.ix0 + 0.5) * res
    ys = (np.arange(r0, r1) + window.iy0 + 0.5) * res
    dx = xs[None, :] - p[nearest, 0]
    dy = ys[:, None] - p[nearest, 1]
    tx, ty = tan[nearest, 0], tan[nearest, 1]
    t = dx * -ty + dy * tx
    s = s_dense[nearest] + dx * tx + dy * ty
    return RoadCells(
        road.index, slice(r0, r1), slice(c0, c1), s.astype(np.float32), t.astype(np.float32)
    )


def _disc_mask(window: GridWindow, center: np.ndarray, radius: float) -> tuple:
    """(rows slice, cols slice, mask) of cells whose centers lie within the disc."""
    res = window.resolution
    c0 = max(int(np.floor((center[0] - radius) / res)) - window.ix0, 0)
    c1 = min(int(np.floor((center[0] + radius) / res)) - window.ix0 + 1, window.nx)
    r0 = max(int(np.floor((center[1] - radius) / res)) - window.iy0, 0)
    r1 = min(int(np.floor((center[1] + radius) / res)) - window.iy0 + 1, window.ny)
    xs = (np.arange(c0, c1) + window.ix0 + 0.5) * res
    ys = (np.arange(r0, r1) + window.iy0 + 0.5) * res
    mask = (xs[None, :] - center[0]) ** 2 + (ys[:, None] - center[1]) ** 2 <= radius**2
    return slice(r0, r1), slice(c0, c1), mask


def _round_corners(
    drivable: np.ndarray, window: GridWindow, center: np.ndarray, reach: float, radius: float
) -> None:
    """Morphological closing (disc of ``radius`` m) of the drivable area within ``reach`` m of
    a junction: fills the concave corners between arms with curb arcs of that radius."""
    res = window.resolution
    rows, cols, _ = _disc_mask(window, center, reach + 2.0 * radius + 1.0)
    sub = drivable[rows, cols]
    dilated = ndimage.distance_transform_edt(~sub) * res <= radius
    closed = ndimage.distance_transform_edt(dilated) * res > radius
    xs = (np.arange(cols.start, cols.stop) + window.ix0 + 0.5) * res
    ys = (np.arange(rows.start, rows.stop) + window.iy0 + 0.5) * res
    near = (xs[None, :] - center[0]) ** 2 + (ys[:, None] - center[1]) ** 2 <= reach**2
    sub |= closed & near


def _dashed(s: np.ndarray, s0: float, config: TownConfig) -> np.ndarray:
    period = config.dash_length_m + config.dash_gap_m
    return np.mod(s - s0, period) < config.dash_length_m


def _paint(
    road: Road,
    cells: RoadCells,
    approaches: dict[tuple[int, int], Approach],
    config: TownConfig,
) -> np.ndarray:
    """Boolean (h, w) mask of painted cells of this road's carriageway (outside junctions)."""
    s, t = cells.s, cells.t
    at = np.abs(t)
    half_line = config.line_width_m / 2.0
    h = road.half_width
    paint = np.zeros(s.shape, dtype=bool)
    app_b = approaches[(road.index, road.b)]
    app_a = approaches[(road.index, road.a)]
    half_stop = config.stop_line_width_m / 2.0
    lines_from = app_a.s_stop + half_stop if app_a.has_stop_line else road.s_start
    lines_to = app_b.s_stop - half_stop if app_b.has_stop_line else road.s_end
    along_lines = (s >= lines_from) & (s <= lines_to)
    dashes = _dashed(s, lines_from, config)
    # center line: solid between multi-lane carriageways, dashed on two-lane streets
    center = at <= half_line
    paint |= center & along_lines & (dashes if road.lanes_per_direction == 1 else True)
    for k in range(1, road.lanes_per_direction):
        paint |= (np.abs(at - k * road.lane_width) <= half_line) & along_lines & dashes
    along_road = (s >= road.s_start) & (s <= road.s_end)
    paint |= (np.abs(at - (h - config.edge_line_offset_m)) <= half_line) & along_road
    inner = h - config.edge_line_offset_m
    for app in (app_a, app_b):
        if app.has_stop_line:
            incoming = (t < 0) if app.side == 0 else (t > 0)
            paint |= (np.abs(s - app.s_stop) <= half_stop) & incoming & (at <= inner)
        if app.crosswalk is not None:
            s0, s1 = app.crosswalk
            stripe = np.mod(t + h, 2.0 * config.crosswalk_stripe_m) < config.crosswalk_stripe_m
            paint |= (s >= s0) & (s <= s1) & stripe & (at <= inner)
    return paint & (at <= h) & along_road


def rasterize_network(
    network: RoadNetwork,
    approaches: dict[tuple[int, int], Approach],
    config: TownConfig,
    resolution: float,
) -> tuple[GridWindow, np.ndarray, list[RoadCells]]:
    """The town's ground materials: (window, materials (ny, nx) uint8, per-road cells)."""
    window = town_window(network, config.margin_m, resolution)
    ny, nx = window.shape
    drivable = np.zeros((ny, nx), dtype=bool)
    max_band = (
        config.curb_width_m
        + config.parking_width_m
        + config.bike_lane_width_m
        + config.sidewalk_width_m
    )
    all_cells: list[RoadCells] = []
    for road in network.roads:
        cells = road_cells(road, window, road.half_width + max_band + 1.0)
        if cells is None:
            continue
        all_cells.append(cells)
        carriage = (np.abs(cells.t) <= road.half_width) & (cells.s >= 0) & (cells.s <= road.length)
        drivable[cells.rows, cells.cols] |= carriage
    in_junction = np.zeros((ny, nx), dtype=bool)
    for j in network.junctions:
        rows, cols, mask = _disc_mask(window, j.position, j.radius)
        in_junction[rows, cols] |= mask
        rows, cols, mask = _disc_mask(window, j.position, j.cap_radius)
        drivable[rows, cols] |= mask
        _round_corners(drivable, window, j.position, j.radius, config.corner_radius_m)

    # distance from each cell center to the drivable area's edge (m)
    edge_dist = ndimage.distance_transform_edt(~drivable).astype(np.float32) * resolution
    edge_dist -= resolution / 2.0
    materials = np.full((ny, nx), int(Material.GRASS), dtype=np.uint8)

    # bands behind the curb, by the road that owns the cell
    cw = config.curb_width_m
    claimed = np.zeros((ny, nx), dtype=bool)
    for cells in all_cells:
        road = network.roads[cells.road]
        sub_mat = materials[cells.rows, cells.cols]
        sub_claim = claimed[cells.rows, cells.cols]
        sub_drv = drivable[cells.rows, cells.cols]
        e = np.abs(cells.t) - road.half_width
        along = (cells.s >= road.s_start) & (cells.s <= road.s_end)
        parking_ok = (cells.s >= road.s_start + NO_PARKING_NEAR_JUNCTION_M) & (
            cells.s <= road.s_end - NO_PARKING_NEAR_JUNCTION_M
        )
        for side in (0, 1):
            on_side = (cells.t < 0) if side == 0 else (cells.t > 0)
            base = along & on_side & ~sub_drv & ~sub_claim & (e > cw)
            lo = cw
            if road.parking[side]:
                band = base & (e <= lo + config.parking_width_m)
                sub_mat[band & parking_ok] = Material.PARKING
                sub_mat[band & ~parking_ok] = Material.SIDEWALK
                lo += config.parking_width_m
            if road.bike[side]:
                band = base & (e > lo) & (e <= lo + config.bike_lane_width_m)
                sub_mat[band] = Material.BIKE_LANE
                lo += config.bike_lane_width_m
            band = base & (e > lo) & (e <= lo + config.sidewalk_width_m)
            sub_mat[band] = Material.SIDEWALK
            sub_claim |= along & on_side & ~sub_drv & (e <= max_band)
    # corners between junction arms: sidewalk over the full band width
    corner = ~claimed & ~drivable & (edge_dist > cw) & (edge_dist <= max_band)
    materials[corner] = Material.SIDEWALK
    materials[~drivable & (edge_dist <= cw)] = Material.CURB
    materials[drivable] = Material.ASPHALT
    for cells in all_cells:
        road = network.roads[cells.road]
        paint = _paint(road, cells, approaches, config) & ~in_junction[cells.rows, cells.cols]
        materials[cells.rows, cells.cols][paint] = Material.PAINT
    return window, materials, all_cells
