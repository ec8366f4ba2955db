"""Road network of the synthetic town: a jittered grid of junctions joined by straight and
curved roads (right-hand traffic).

Each road runs from junction ``a`` to junction ``b`` along a centerline sampled every
:data:`SAMPLE_SPACING_M` meters. Road coordinates: ``s`` is the arc length from ``a``
(meters), ``t`` the signed lateral offset, positive to the left of the direction a -> b.
Vehicles drive on the right, so traffic a -> b uses ``t < 0`` and traffic b -> a ``t > 0``.
Road sides are indexed 0 = right (``t < 0``), 1 = left (``t > 0``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uplam.config.simulation import TownConfig

SAMPLE_SPACING_M = 0.25
"""Arc-length spacing of the stored centerline samples."""

MIN_CURVE_RADIUS_M = 25.0
"""Curved roads are flattened until no point bends tighter than this."""

MIN_ARM_ANGLE_RAD = np.deg2rad(50.0)
"""Roads meeting at a junction are at least this far apart in direction."""


@dataclass(frozen=True, eq=False)
class Road:
    """One two-way road between junctions ``a`` and ``b``.

    points: (M, 2) float64 centerline from a to b (world, meters); s: (M,) arc length;
    tangents / normals: (M, 2) unit vectors (normal = tangent rotated +90 deg, the +t side);
    lanes_per_direction; lane_width (m); parking, bike: per side (0 right, 1 left) whether a
    parking bay / bike path runs behind the curb; s_start, s_end: the part outside the
    junction areas (set by :func:`generate_network`); curved, arterial: how it was built.
    """

    index: int
    a: int
    b: int
    points: np.ndarray
    s: np.ndarray
    tangents: np.ndarray
    lanes_per_direction: int
    lane_width: float
    parking: tuple[bool, bool]
    bike: tuple[bool, bool]
    curved: bool
    arterial: bool
    s_start: float = 0.0
    s_end: float = 0.0

    @property
    def normals(self) -> np.ndarray:
        return np.stack([-self.tangents[:, 1], self.tangents[:, 0]], axis=1)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def half_width(self) -> float:
        """Carriageway half width (m): the curbs are at t = +-half_width."""
        return self.lanes_per_direction * self.lane_width

    def frame(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Centerline point(s) and unit tangent(s) at arc length ``s`` (clamped to the road)."""
        sq = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        x = np.interp(sq, self.s, self.points[:, 0])
        y = np.interp(sq, self.s, self.points[:, 1])
        tx = np.interp(sq, self.s, self.tangents[:, 0])
        ty = np.interp(sq, self.s, self.tangents[:, 1])
        norm = np.hypot(tx, ty)
        return np.stack([x, y], axis=-1), np.stack([tx / norm, ty / norm], axis=-1)

    def at(self, s: np.ndarray | float, t: np.ndarray | float) -> np.ndarray:
        """World point(s) at road coordinates (s, t)."""
        p, tan = self.frame(s)
        t = np.asarray(t, dtype=np.float64)
        normal = np.stack([-tan[..., 1], tan[..., 0]], axis=-1)
        return p + normal * t[..., None]

    def end_direction(self, node: int) -> np.ndarray:
        """Unit direction in which the road leaves junction ``node``."""
        if node == self.a:
            return self.tangents[0]
        if node == self.b:
            return -self.tangents[-1]
        raise ValueError(f"road {self.index} does not touch junction {node}")


@dataclass(frozen=True, eq=False)
class Junction:
    """A node of the network; ``radius``: the junction area, where lanes carry no markings,
    is the disc of this radius (meters) around ``position``; roads: indices of the roads
    that meet here; cap_radius: the drivable disc at the node (the largest half width),
    which rounds the outer corner of a bend."""

    index: int
    position: np.ndarray
    radius: float
    roads: tuple[int, ...]
    signalized: bool
    cap_radius: float

    @property
    def degree(self) -> int:
        return len(self.roads)

    @property
    def is_intersection(self) -> bool:
        """Three or more roads meet (a degree-2 node is just a bend)."""
        return self.degree >= 3


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    roads: tuple[Road, ...]
    junctions: tuple[Junction, ...]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min xy, max xy) of all centerlines, meters."""
        pts = np.concatenate([r.points for r in self.roads])
        return pts.min(axis=0), pts.max(axis=0)

    def other_end(self, road: int, node: int) -> int:
        r = self.roads[road]
        return r.b if node == r.a else r.a

    @property
    def intersections(self) -> list[Junction]:
        return [j for j in self.junctions if j.is_intersection]


def _bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, p3: np.ndarray, n: int) -> np.ndarray:
    u = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3


def _resample(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Uniform arc-length resampling -> (points, s, unit tangents)."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    s_raw = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s_raw[-1] / spacing)), 1) + 1
    s = np.linspace(0.0, s_raw[-1], n)
    pts = np.stack([np.interp(s, s_raw, points[:, 0]), np.interp(s, s_raw, points[:, 1])], 1)
    tan = np.gradient(pts, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    return pts, s, tan


def _max_curvature(points: np.ndarray) -> float:
    d1 = np.gradient(points, axis=0)
    d2 = np.gradient(d1, axis=0)
    num = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    den = np.maximum(np.hypot(d1[:, 0], d1[:, 1]) ** 3, 1e-12)
    return float(np.max(num / den))


def _centerline(
    pa: np.ndarray, pb: np.ndarray, bulge: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Straight (bulge 0) or C-shaped cubic Bezier from pa to pb, flattened until its
    tightest bend has a radius >= MIN_CURVE_RADIUS_M."""
    chord = pb - pa
    normal = np.array([-chord[1], chord[0]]) / np.linalg.norm(chord)
    for _ in range(20):
        # control points offset by bulge / 0.75: a cubic's midpoint moves 3/4 of that
        off = normal * (bulge / 0.75)
        raw = _bezier(pa, pa + chord / 3 + off, pa + 2 * chord / 3 + off, pb, 400)
        pts, s, tan = _resample(raw, SAMPLE_SPACING_M)
        if bulge == 0.0 or 1.0 / max(_max_curvature(pts), 1e-12) >= MIN_CURVE_RADIUS_M:
            return pts, s, tan
        bulge *= 0.8
    return _resample(np.stack([pa, pb]), SAMPLE_SPACING_M)


def _connected(n_nodes: int, edges: list[tuple[int, int]]) -> bool:
    adj: dict[int, list[int]] = {i: [] for i in range(n_nodes)}
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen = {0}
    todo = [0]
    while todo:
        for nb in adj[todo.pop()]:
            if nb not in seen:
                seen.add(nb)
                todo.append(nb)
    return len(seen) == n_nodes


def _drop_edges(
    edges: list[tuple[int, int]], n_nodes: int, fraction: float, rng: np.random.Generator
) -> list[tuple[int, int]]:
    """Remove about ``fraction`` of the edges, keeping the graph connected, every node at
    degree >= 2 (no dead ends for the vehicle) and at least two intersections."""
    target = round(fraction * len(edges))
    kept = list(edges)
    for idx in rng.permutation(len(edges)):
        if target == 0:
            break
        edge = edges[idx]
        trial = [e for e in kept if e != edge]
        deg = np.bincount(np.array(trial).ravel(), minlength=n_nodes)
        enough = int(np.sum(deg >= 3)) >= 2
        if deg[edge[0]] >= 2 and deg[edge[1]] >= 2 and enough and _connected(n_nodes, trial):
            kept = trial
            target -= 1
    return kept


def _junction_radius(
    directions: list[np.ndarray], half_widths: list[float], corner_radius: float
) -> float:
    """Radius of the junction area around a node, where no lane markings are painted.

    The carriageways' edges meet at about max half width / sin(gap) from the node (gap: the
    smallest angle between neighbouring arms, at most 90 deg); the rounded curb corner of
    radius ``corner_radius`` reaches that much farther along the arms.
    """
    h_max = max(half_widths)
    angles = np.sort([np.arctan2(d[1], d[0]) for d in directions])
    gaps = np.diff(np.concatenate([angles, [angles[0] + 2 * np.pi]]))
    gap = float(np.clip(gaps.min(), MIN_ARM_ANGLE_RAD, np.pi / 2)) if len(gaps) > 1 else np.pi / 2
    return float(h_max / np.sin(gap) + corner_radius + 0.5)


def _arm_angles_ok(directions: list[np.ndarray]) -> bool:
    for i in range(len(directions)):
        for j in range(i + 1, len(directions)):
            cos = float(np.clip(directions[i] @ directions[j], -1.0, 1.0))
            if np.arccos(cos) < MIN_ARM_ANGLE_RAD:
                return False
    return True


def generate_network(config: TownConfig, rng: np.random.Generator) -> RoadNetwork:
    """A jittered ``grid_x`` x ``grid_y`` grid of junctions, some edges removed, some roads
    curved. The middle row and column are arterials with more lanes. Raises ValueError if the
    result has fewer than two intersections (nodes where >= 3 roads meet)."""
    gx, gy = config.grid_x, config.grid_y
    pos = np.array(
        [[i * config.block_size_m, j * config.block_size_m] for j in range(gy) for i in range(gx)],
        dtype=np.float64,
    )
    pos += rng.uniform(-config.node_jitter_m, config.node_jitter_m, size=pos.shape)

    def node(i: int, j: int) -> int:
        return j * gx + i

    edges: list[tuple[int, int]] = []
    arterial: dict[tuple[int, int], bool] = {}
    for j in range(gy):
        for i in range(gx):
            if i + 1 < gx:
                edges.append((node(i, j), node(i + 1, j)))
                arterial[edges[-1]] = gy > 1 and j == gy // 2
            if j + 1 < gy:
                edges.append((node(i, j), node(i, j + 1)))
                arterial[edges[-1]] = gx > 2 and i == gx // 2
    edges = _drop_edges(edges, len(pos), config.edge_drop_fraction, rng)
    n_curved = round(config.curved_road_fraction * len(edges))
    curved = set(rng.permutation(len(edges))[:n_curved].tolist())

    roads: list[Road] = []
    for k, (a, b) in enumerate(edges):
        lanes = (
            config.arterial_lanes_per_direction
            if arterial[(a, b)]
            else config.street_lanes_per_direction
        )
        bulge = 0.0
        if k in curved:
            bulge = float(rng.uniform(*config.curve_bulge_m)) * float(rng.choice([-1.0, 1.0]))
        pts, s, tan = _centerline(pos[a], pos[b], bulge)
        roads.append(
            Road(
                index=k,
                a=a,
                b=b,
                points=pts,
                s=s,
                tangents=tan,
                lanes_per_direction=lanes,
                lane_width=config.lane_width_m,
                parking=(
                    bool(rng.random() < config.parking_probability),
                    bool(rng.random() < config.parking_probability),
                ),
                bike=(
                    bool(rng.random() < config.bike_lane_probability),
                    bool(rng.random() < config.bike_lane_probability),
                ),
                curved=bulge != 0.0,
                arterial=arterial[(a, b)],
            )
        )

    # Straighten curved roads whose ends meet another road at too sharp an angle.
    for _ in range(len(roads)):
        changed = False
        for n in range(len(pos)):
            incident = [r for r in roads if n in (r.a, r.b)]
            dirs = [r.end_direction(n) for r in incident]
            if _arm_angles_ok(dirs):
                continue
            for r in incident:
                if r.curved:
                    pts, s, tan = _centerline(pos[r.a], pos[r.b], 0.0)
                    roads[r.index] = Road(
                        **{
                            **r.__dict__,
                            "points": pts,
                            "s": s,
                            "tangents": tan,
                            "curved": False,
                        }
                    )
                    changed = True
                    break
        if not changed:
            break

    junctions: list[Junction] = []
    for n in range(len(pos)):
        incident = [r for r in roads if n in (r.a, r.b)]
        radius = _junction_radius(
            [r.end_direction(n) for r in incident],
            [r.half_width for r in incident],
            config.corner_radius_m,
        )
        signalized = len(incident) >= 3 and bool(rng.random() < config.signalized_probability)
        junctions.append(
            Junction(
                n,
                pos[n].copy(),
                radius,
                tuple(r.index for r in incident),
                signalized,
                max(r.half_width for r in incident),
            )
        )

    final: list[Road] = []
    for r in roads:
        da = np.hypot(*(r.points - junctions[r.a].position).T)
        db = np.hypot(*(r.points - junctions[r.b].position).T)
        outside = (da >= junctions[r.a].radius) & (db >= junctions[r.b].radius)
        if not outside.any():
            raise ValueError(
                f"road {r.index} lies entirely inside its junctions; increase block_size_m"
            )
        idx = np.flatnonzero(outside)
        final.append(
            Road(**{**r.__dict__, "s_start": float(r.s[idx[0]]), "s_end": float(r.s[idx[-1]])})
        )
    network = RoadNetwork(tuple(final), tuple(junctions))
    if len(network.intersections) < 2:
        raise ValueError(
            f"the town has {len(network.intersections)} intersection(s); at least 2 are needed "
            "(use a larger grid or fewer dropped edges)"
        )
    return network


@dataclass(frozen=True)
class Approach:
    """Where traffic on ``road`` enters junction ``node``.

    side: the road side (0 right, 1 left of a -> b) of the incoming lanes; direction: +1 if
    the incoming traffic drives towards increasing s (it enters ``b``), else -1; s_stop: the
    stop line's center (arc length, m); crosswalk: (s0, s1) of the zebra, or None; stop line
    and crosswalk exist only at intersections (degree >= 3).
    """

    road: int
    node: int
    side: int
    direction: int
    s_stop: float
    crosswalk: tuple[float, float] | None
    has_stop_line: bool


def plan_approaches(
    network: RoadNetwork, config: TownConfig, rng: np.random.Generator
) -> dict[tuple[int, int], Approach]:
    """Stop line and crosswalk of every road end, keyed by (road index, junction index)."""
    out: dict[tuple[int, int], Approach] = {}
    half_stop = config.stop_line_width_m / 2.0
    for road in network.roads:
        for node, direction in ((road.b, +1), (road.a, -1)):
            junction = network.junctions[node]
            edge = road.s_end if direction > 0 else road.s_start
            crosswalk = None
            offset = 1.0
            if junction.is_intersection and rng.random() < config.crosswalk_probability:
                near, far = 0.5, 0.5 + config.crosswalk_length_m
                crosswalk = (
                    (edge - far, edge - near) if direction > 0 else (edge + near, edge + far)
                )
                offset = far + 1.0
            s_stop = edge - direction * (offset + half_stop)
            out[(road.index, node)] = Approach(
                road=road.index,
                node=node,
                side=0 if direction > 0 else 1,
                direction=direction,
                s_stop=float(s_stop),
                crosswalk=crosswalk,
                has_stop_line=junction.is_intersection,
            )
    return out
