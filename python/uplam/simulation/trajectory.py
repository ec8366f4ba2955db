"""The vehicle's drive through the town: route, path, speed profile, poses at 10 Hz.

Route: a random walk on the road graph without U-turns. On each road the vehicle keeps the
center of one lane (right-hand traffic; the rightmost lane before a right turn, the leftmost
before a left turn, any lane when going straight); through a junction it follows a cubic
Hermite curve from the incoming lane's end to the outgoing lane's start (tangent length
1.17 x chord, which traces a quarter circle for a right-angle turn), so the path and its
heading are smooth.

Speed: the upper bound at each path point is the speed limit and ``sqrt(a_lat / |kappa|)``
in curves; at a junction the vehicle stops at the stop line with ``stop_probability`` (red
light, stop sign) and stands for ``stop_duration_s``. A forward pass limits acceleration, a
backward pass braking; time follows from constant acceleration between path points, and the
poses are sampled at ``1 / rate_hz``. The ground is flat, so poses have zero roll, pitch and
height: the vehicle frame's origin is on the ground under the rear axle (x forward, y left).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uplam.config.simulation import DriveConfig
from uplam.geometry import se3_from_se2
from uplam.simulation.network import Approach, RoadNetwork

PATH_SPACING_M = 0.25
HERMITE_TANGENT_SCALE = 1.17
REAR_AXLE_TO_FRONT_M = 3.7
"""The vehicle stops with its front at the stop line, the rear axle this far behind."""


@dataclass(frozen=True)
class RouteLeg:
    """One road of the route: traversed in ``direction`` (+1: a -> b) in lane ``lane``
    (0 = rightmost), from arc length ``s_from`` to ``s_to``."""

    road: int
    direction: int
    lane: int
    s_from: float
    s_to: float


@dataclass(frozen=True, eq=False)
class Trajectory:
    """timestamps: (N,) float64 s from 0; poses: (N, 4, 4) float64 world <- vehicle;
    speeds: (N,) float64 m/s; distance: (N,) float64 m driven since the first frame;
    legs: the route."""

    timestamps: np.ndarray
    poses: np.ndarray
    speeds: np.ndarray
    distance: np.ndarray
    legs: tuple[RouteLeg, ...]

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def length_m(self) -> float:
        return float(self.distance[-1]) if len(self) else 0.0


def _hermite(p0: np.ndarray, t0: np.ndarray, p1: np.ndarray, t1: np.ndarray) -> np.ndarray:
    chord = float(np.hypot(*(p1 - p0)))
    m = HERMITE_TANGENT_SCALE * chord
    n = max(int(np.ceil(chord * 1.6 / PATH_SPACING_M)), 2)
    u = np.linspace(0.0, 1.0, n)[:, None]
    h00 = 2 * u**3 - 3 * u**2 + 1
    h10 = u**3 - 2 * u**2 + u
    h01 = -2 * u**3 + 3 * u**2
    h11 = u**3 - u**2
    return h00 * p0 + h10 * m * t0 + h01 * p1 + h11 * m * t1


def _lane_offset(network: RoadNetwork, leg: RouteLeg) -> float:
    road = network.roads[leg.road]
    magnitude = (road.lanes_per_direction - leg.lane - 0.5) * road.lane_width
    return -magnitude if leg.direction > 0 else magnitude


def plan_route(
    network: RoadNetwork, min_length: float, rng: np.random.Generator
) -> tuple[RouteLeg, ...]:
    """Legs whose lane lengths add up to at least ``min_length`` meters."""
    road_i = int(rng.integers(len(network.roads)))
    direction = int(rng.choice([-1, 1]))
    sequence = [(road_i, direction)]
    total = network.roads[road_i].s_end - network.roads[road_i].s_start
    while total < min_length:
        road = network.roads[sequence[-1][0]]
        node = road.b if sequence[-1][1] > 0 else road.a
        options = [r for r in network.junctions[node].roads if r != road.index]
        nxt = int(rng.choice(options)) if options else road.index
        nroad = network.roads[nxt]
        sequence.append((nxt, 1 if nroad.a == node else -1))
        total += nroad.s_end - nroad.s_start
    legs: list[RouteLeg] = []
    for k, (ri, d) in enumerate(sequence):
        road = network.roads[ri]
        lanes = road.lanes_per_direction
        lane = int(rng.integers(lanes))
        if k + 1 < len(sequence):
            node = road.b if d > 0 else road.a
            heading_in = -road.end_direction(node)
            nroad = network.roads[sequence[k + 1][0]]
            heading_out = nroad.end_direction(node)
            cross = heading_in[0] * heading_out[1] - heading_in[1] * heading_out[0]
            if cross < -0.5:
                lane = 0
            elif cross > 0.5:
                lane = lanes - 1
        s_from, s_to = (road.s_start, road.s_end) if d > 0 else (road.s_end, road.s_start)
        if k == 0:
            span = max(road.s_end - road.s_start - 10.0, 0.0)
            start = road.s_start + float(rng.uniform(0.0, span))
            s_from = start if d > 0 else road.s_end - (start - road.s_start)
        legs.append(RouteLeg(ri, d, lane, float(s_from), float(s_to)))
    return tuple(legs)


def _route_path(
    network: RoadNetwork,
    legs: tuple[RouteLeg, ...],
    approaches: dict[tuple[int, int], Approach],
    stop_probability: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, list[float]]:
    """Dense path points (M, 2) and the arc lengths (along the path) of planned stops."""
    pieces: list[np.ndarray] = []
    stops: list[float] = []
    travelled = 0.0

    def add(points: np.ndarray) -> None:
        nonlocal travelled
        if pieces:
            points = points[1:]
            prev = pieces[-1][-1]
            if len(points):
                travelled += float(np.hypot(*(points[0] - prev)))
        if len(points) > 1:
            travelled += float(np.sum(np.hypot(*np.diff(points, axis=0).T)))
        pieces.append(points)

    for k, leg in enumerate(legs):
        road = network.roads[leg.road]
        t = _lane_offset(network, leg)
        n = max(int(np.ceil(abs(leg.s_to - leg.s_from) / PATH_SPACING_M)), 1) + 1
        s = np.linspace(leg.s_from, leg.s_to, n)
        start = travelled
        add(road.at(s, np.full_like(s, t)))
        node = road.b if leg.direction > 0 else road.a
        app = approaches[(road.index, node)]
        if k + 1 < len(legs) and app.has_stop_line and rng.random() < stop_probability:
            s_stop = app.s_stop - leg.direction * REAR_AXLE_TO_FRONT_M
            along = (s_stop - leg.s_from) * leg.direction
            if 0.0 < along < abs(leg.s_to - leg.s_from):
                stops.append(start + along)
        if k + 1 < len(legs):
            nxt = legs[k + 1]
            nroad = network.roads[nxt.road]
            p0, tan0 = road.frame(leg.s_to)
            p0 = road.at(leg.s_to, t)
            d0 = tan0 * leg.direction
            p1 = nroad.at(nxt.s_from, _lane_offset(network, nxt))
            _, tan1 = nroad.frame(nxt.s_from)
            d1 = tan1 * nxt.direction
            add(_hermite(p0, d0, p1, d1))
    return np.concatenate(pieces), stops


def _resample_path(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Uniform arc-length samples -> (xy, s, heading (unwrapped), curvature)."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-6])
    points = points[keep]
    s_raw = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    n = max(int(np.ceil(s_raw[-1] / PATH_SPACING_M)), 1) + 1
    s = np.linspace(0.0, s_raw[-1], n)
    xy = np.stack([np.interp(s, s_raw, points[:, 0]), np.interp(s, s_raw, points[:, 1])], 1)
    d = np.gradient(xy, s, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    kappa = np.gradient(heading, s)
    return xy, s, heading, kappa


def speed_profile(
    s: np.ndarray, kappa: np.ndarray, stops_s: list[float], config: DriveConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Speeds (M,) along the path and the indices of the stop points."""
    v_lim = np.minimum(
        config.speed_limit_mps,
        np.sqrt(config.max_lateral_accel_mps2 / np.maximum(np.abs(kappa), 1e-9)),
    )
    stop_idx = np.unique(np.clip(np.searchsorted(s, stops_s), 0, len(s) - 1)).astype(np.int64)
    v_lim[stop_idx] = 0.0
    v = v_lim.copy()
    v[0] = min(config.initial_speed_mps, v_lim[0])
    ds = np.diff(s)
    for i in range(1, len(s)):
        v[i] = min(v_lim[i], np.sqrt(v[i - 1] ** 2 + 2.0 * config.max_accel_mps2 * ds[i - 1]))
    for i in range(len(s) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2.0 * config.max_decel_mps2 * ds[i]))
    return v, stop_idx


def generate_trajectory(
    network: RoadNetwork,
    approaches: dict[tuple[int, int], Approach],
    config: DriveConfig,
    seed: int,
) -> Trajectory:
    """Deterministic for a seed: a drive of ``length_m`` meters, or of exactly
    ``num_frames`` frames when that is set."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD21E]))
    if config.num_frames is not None:
        need = config.num_frames / config.rate_hz * config.speed_limit_mps + 100.0
    else:
        need = config.length_m + 100.0
    legs = plan_route(network, need, rng)
    points, stops = _route_path(network, legs, approaches, config.stop_probability, rng)
    xy, s, heading, kappa = _resample_path(points)
    v, stop_idx = speed_profile(s, kappa, stops, config)
    ds = np.diff(s)
    vsum = np.maximum(v[:-1] + v[1:], 1e-9)
    t_knots = np.concatenate([[0.0], np.cumsum(2.0 * ds / vsum)])
    s_knots, v_knots = s.copy(), v.copy()
    if len(stop_idx) and config.stop_duration_s > 0:
        # standing still: the same s (at speed 0) at two times
        extra = np.zeros_like(t_knots)
        for i in stop_idx:
            extra[i + 1 :] += config.stop_duration_s
        t_stand = t_knots[stop_idx] + extra[stop_idx] + config.stop_duration_s
        t_knots = t_knots + extra
        order = np.argsort(np.concatenate([t_knots, t_stand]), kind="stable")
        s_knots = np.concatenate([s_knots, s[stop_idx]])[order]
        v_knots = np.concatenate([v_knots, np.zeros(len(stop_idx))])[order]
        t_knots = np.concatenate([t_knots, t_stand])[order]
    dt = 1.0 / config.rate_hz
    offset = config.time_offset_s
    if config.num_frames is not None:
        n = config.num_frames
    else:
        t_end = float(np.interp(config.length_m, s_knots, t_knots))
        n = max(int(np.floor((t_end - offset) / dt)) + 1, 1)
    times = np.arange(n) * dt
    # the route is sampled at times + offset; the frames' timestamps start at 0
    route_times = times + offset
    if route_times[-1] > t_knots[-1]:
        raise ValueError("the planned route is too short for the requested drive")
    # constant acceleration between knots, as the time stamps were computed
    k = np.clip(np.searchsorted(t_knots, route_times, side="right") - 1, 0, len(t_knots) - 2)
    tau = route_times - t_knots[k]
    seg = s_knots[k + 1] - s_knots[k]
    accel = np.where(
        seg > 0, (v_knots[k + 1] ** 2 - v_knots[k] ** 2) / np.maximum(2 * seg, 1e-12), 0.0
    )
    s_frames = np.minimum(s_knots[k] + v_knots[k] * tau + 0.5 * accel * tau**2, s_knots[k + 1])
    speeds = np.maximum(v_knots[k] + accel * tau, 0.0)
    x = np.interp(s_frames, s, xy[:, 0])
    y = np.interp(s_frames, s, xy[:, 1])
    yaw = np.interp(s_frames, s, heading)
    poses = np.stack([se3_from_se2(x[i], y[i], yaw[i]) for i in range(n)])
    return Trajectory(
        timestamps=times,
        poses=poses,
        speeds=speeds,
        distance=s_frames - s_frames[0],
        legs=legs,
    )
