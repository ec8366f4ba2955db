"""Small synthetic scenes for the particle filter: a straight road raster and local maps
observed from it at a pose. Used by the tests, the benchmark and for trying the filter without
a mapped drive; a full simulated drive (camera, LiDAR) is :mod:`uplam.simulation`.
"""

from __future__ import annotations

import numpy as np

from uplam.classes import VOID_ID
from uplam.geometry.grid import GridWindow
from uplam.localization.maps import GlobalMap, LocalMap

DRIVABLE, MARKING, SIGN, LIGHT = 0, 1, 2, 3


def straight_road_map(
    length_m: float = 120.0,
    lanes: int = 2,
    lane_width_m: float = 3.5,
    resolution: float = 0.1,
    dash_m: float = 3.0,
    gap_m: float = 6.0,
    line_width_m: float = 0.15,
    sign_every_m: float = 20.0,
    light_every_m: float = 45.0,
    margin_m: float = 4.0,
    jitter_m: float = 0.0,
    seed: int = 0,
) -> GlobalMap:
    """A road along +x from x = 0 to ``length_m``, centered on y = 0, in the paper's classes.

    Drivable lanes; solid edge lines and dashed lane lines (``dash_m`` on, ``gap_m`` off) of
    class marking; 0.6 m square signs 1.2 m beside the road every ``sign_every_m`` (sides
    alternating) and 0.4 m square lights above the road edge every ``light_every_m``, each an
    instance (ids from 1). ``jitter_m`` moves each landmark along the road by a uniform offset
    in [-jitter_m, jitter_m] (seeded), so that the layout does not repeat. Everything else is
    ``VOID_ID``.
    """
    gen = np.random.default_rng(seed)
    half = lanes * lane_width_m / 2.0
    window = GridWindow.covering(
        (-margin_m, -half - margin_m), (length_m + margin_m, half + margin_m), resolution
    )
    xs, ys = window.cell_centers()
    x, y = np.meshgrid(xs, ys)
    classes = np.full(window.shape, VOID_ID, np.uint8)
    instances = np.zeros(window.shape, np.int32)
    on_road = (x >= 0) & (x <= length_m) & (np.abs(y) <= half)
    classes[on_road] = DRIVABLE
    edge = on_road & (np.abs(np.abs(y) - half + line_width_m / 2) <= line_width_m / 2)
    classes[edge] = MARKING
    dashed = (np.mod(x, dash_m + gap_m) < dash_m) & on_road
    for k in range(1, lanes):
        line_y = -half + k * lane_width_m
        classes[dashed & (np.abs(y - line_y) <= line_width_m / 2)] = MARKING
    next_id = 1
    sign_xs = np.arange(sign_every_m / 2, length_m, sign_every_m)
    light_xs = np.arange(light_every_m / 2, length_m, light_every_m)
    if jitter_m > 0:
        sign_xs = sign_xs + gen.uniform(-jitter_m, jitter_m, sign_xs.shape)
        light_xs = light_xs + gen.uniform(-jitter_m, jitter_m, light_xs.shape)
    for i, sx in enumerate(sign_xs):
        sy = (half + 1.5) * (1 if i % 2 == 0 else -1)
        box = (np.abs(x - sx) <= 0.3) & (np.abs(y - sy) <= 0.3)
        classes[box], instances[box] = SIGN, next_id
        next_id += 1
    for i, lx in enumerate(light_xs):
        ly = (half - 0.6) * (-1 if i % 2 == 0 else 1)
        box = (np.abs(x - lx) <= 0.2) & (np.abs(y - ly) <= 0.2)
        classes[box], instances[box] = LIGHT, next_id
        next_id += 1
    return GlobalMap(window, classes, instances, num_classes=4)


def observe_local_map(
    global_map: GlobalMap,
    pose: tuple[float, float, float] | np.ndarray,
    forward_m: tuple[float, float] = (-5.0, 25.0),
    lateral_m: float = 12.0,
    rng: np.random.Generator | int | None = None,
    flip_fraction: float = 0.0,
    dropout: float = 0.0,
    uncertainty_range: tuple[float, float] = (0.05, 0.3),
    flipped_uncertainty_range: tuple[float, float] = (0.6, 1.0),
) -> LocalMap:
    """The local map a vehicle at ``pose`` (x, y, yaw; world) would see of ``global_map``.

    Cells of a vehicle-frame grid (x in ``forward_m``, |y| <= ``lateral_m``) take the class
    and instance of the global cell under their center; cells over ``VOID_ID`` are dropped.
    Noise (seeded by ``rng``): a share ``dropout`` of cells is dropped, a share
    ``flip_fraction`` gets a wrong class and an uncertainty from
    ``flipped_uncertainty_range`` (uncertain cells are the wrong ones, as the evidential
    perception intends), the others an uncertainty from ``uncertainty_range``. Instance ids
    are renumbered 1..n (by global id), as a single-frame map numbers its own instances.
    """
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    res = global_map.resolution
    ix = np.arange(np.floor(forward_m[0] / res), np.ceil(forward_m[1] / res))
    iy = np.arange(np.floor(-lateral_m / res), np.ceil(lateral_m / res))
    gx, gy = np.meshgrid(ix, iy)
    local_xy = np.column_stack([(gx.ravel() + 0.5) * res, (gy.ravel() + 0.5) * res])
    px, py, yaw = (float(v) for v in pose)
    c, s = np.cos(yaw), np.sin(yaw)
    world = np.column_stack(
        [
            px + c * local_xy[:, 0] - s * local_xy[:, 1],
            py + s * local_xy[:, 0] + c * local_xy[:, 1],
        ]
    )
    rows, cols, inside = global_map.window.rows_cols(world)
    cls = np.full(len(world), VOID_ID, np.uint8)
    inst = np.zeros(len(world), np.int32)
    cls[inside] = global_map.classes[rows[inside], cols[inside]]
    inst[inside] = global_map.instances[rows[inside], cols[inside]]
    keep = cls != VOID_ID
    if dropout > 0:
        keep &= gen.random(len(world)) >= dropout
    local_xy, cls, inst = local_xy[keep], cls[keep], inst[keep]
    unc = gen.uniform(*uncertainty_range, size=len(cls)).astype(np.float32)
    if flip_fraction > 0 and len(cls):
        flip = gen.random(len(cls)) < flip_fraction
        shift = gen.integers(1, global_map.num_classes, size=int(flip.sum()))
        cls[flip] = ((cls[flip].astype(np.int64) + shift) % global_map.num_classes).astype(np.uint8)
        unc[flip] = gen.uniform(*flipped_uncertainty_range, size=int(flip.sum()))
    ids = np.unique(inst[inst > 0])
    local_ids = np.where(inst > 0, np.searchsorted(ids, inst) + 1, 0).astype(np.int32)
    return LocalMap(local_xy, cls, unc, local_ids, res)
