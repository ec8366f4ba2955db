"""Ray casting (Rust vs a NumPy reference), LiDAR and camera geometry against the truth."""

from __future__ import annotations

import numpy as np
import pytest

from uplam import _core
from uplam.classes import VOID_ID
from uplam.config.simulation import SimulationConfig
from uplam.simulation import SyntheticDrive


# --- a plain NumPy reference for ray vs yaw-box / vertical cylinder / ground ----------------
def ref_box(o, d, box):
    cx, cy, hx, hy, yaw, z0, z1 = box
    c, s = np.cos(yaw), np.sin(yaw)
    px, py = o[:, 0] - cx, o[:, 1] - cy
    lo_ = np.stack([c * px + s * py, -s * px + c * py, o[:, 2]], 1)
    ld = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    lo, hi = np.array([-hx, -hy, z0]), np.array([hx, hy, z1])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - lo_) / ld
        t2 = (hi - lo_) / ld
    tn = np.where(ld == 0, np.where((lo_ >= lo) & (lo_ <= hi), -np.inf, np.inf), np.minimum(t1, t2))
    tf = np.where(ld == 0, np.where((lo_ >= lo) & (lo_ <= hi), np.inf, -np.inf), np.maximum(t1, t2))
    t_enter, t_exit = tn.max(1), tf.min(1)
    return np.where((t_enter <= t_exit) & (t_enter > 1e-9), t_enter, np.inf)


def ref_cylinder(o, d, cyl):
    cx, cy, r, z0, z1 = cyl
    ox, oy = o[:, 0] - cx, o[:, 1] - cy
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = ox * d[:, 0] + oy * d[:, 1]
    cc = ox**2 + oy**2 - r**2
    disc = b * b - a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0))) / a
    z = o[:, 2] + t * d[:, 2]
    side = np.where((a > 0) & (disc >= 0) & (t > 1e-9) & (z >= z0) & (z <= z1), t, np.inf)
    best = side
    for zc, sign in ((z1, 1.0), (z0, -1.0)):
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (zc - o[:, 2]) / d[:, 2]
        x, y = ox + tc * d[:, 0], oy + tc * d[:, 1]
        ok = ((o[:, 2] - zc) * sign > 0) & (tc > 1e-9) & (x * x + y * y <= r * r)
        best = np.minimum(best, np.where(ok, tc, np.inf))
    return best


def ref_ground(o, d):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[:, 2] / d[:, 2]
    return np.where((d[:, 2] < 0) & (o[:, 2] > 0), t, np.inf)


def make_scene(boxes, cylinders, ground=None):
    ground = np.zeros((10, 10), np.uint8) if ground is None else ground
    boxes = np.asarray(boxes, np.float64)
    boxes = boxes.reshape(-1, 7) if boxes.ndim == 1 else boxes
    nb, nc = len(boxes), len(cylinders)
    return _core.SimScene(
        boxes,
        np.full(nb, 7, np.uint8),
        np.arange(nb, dtype=np.int32),
        np.arange(1, nb + 1, dtype=np.int32),
        np.asarray(cylinders, np.float64).reshape(-1, 5),
        np.full(nc, 9, np.uint8),
        np.arange(nb, nb + nc, dtype=np.int32),
        np.zeros(nc, np.int32),
        ground,
        (0, 0),
        1.0,
        6,
    )


def test_ray_casting_matches_numpy_reference():
    rng = np.random.default_rng(7)
    boxes = np.column_stack(
        [
            rng.uniform(-20, 20, 40),
            rng.uniform(-20, 20, 40),
            rng.uniform(0.05, 3, 40),
            rng.uniform(0.05, 3, 40),
            rng.uniform(-np.pi, np.pi, 40),
            rng.uniform(0, 2, 40),
            rng.uniform(2.5, 8, 40),
        ]
    )
    cyls = np.column_stack(
        [
            rng.uniform(-20, 20, 30),
            rng.uniform(-20, 20, 30),
            rng.uniform(0.03, 1.5, 30),
            rng.uniform(0, 1, 30),
            rng.uniform(1.5, 6, 30),
        ]
    )
    scene = make_scene(boxes, cyls)
    n = 5000
    origins = np.column_stack(
        [rng.uniform(-25, 25, n), rng.uniform(-25, 25, n), rng.uniform(0.2, 10, n)]
    )
    dirs = rng.normal(size=(n, 3))
    dirs[: n // 10, 2] = 0.0  # rays parallel to the ground and to box tops
    hit = scene.cast_rays(origins, dirs, np.array([np.inf]))
    all_t = np.stack(
        [ref_box(origins, dirs, b) for b in boxes]
        + [ref_cylinder(origins, dirs, c) for c in cyls]
        + [ref_ground(origins, dirs)],
        axis=1,
    )
    ref_t = all_t.min(axis=1)
    # origins inside a solid see nothing of it in either implementation
    np.testing.assert_allclose(hit["t"], ref_t, rtol=1e-9, atol=1e-9)
    first = all_t.argmin(axis=1)
    finite = np.isfinite(ref_t)
    ground = first == len(boxes) + len(cyls)
    obj = np.where(ground, -1, first)
    np.testing.assert_array_equal(hit["object"][finite], obj[finite])


def test_scene_rejects_bad_input():
    good_box = [[0, 0, 1, 1, 0, 0, 1]]
    with pytest.raises(ValueError, match="boxes"):
        make_scene(np.zeros((1, 6)), [])
    with pytest.raises(ValueError, match="primitives"):
        make_scene([[0, 0, 1, np.nan, 0, 0, 1]], [])
    with pytest.raises(ValueError, match="primitives"):
        make_scene([[0, 0, 1, 1, 0, 2, 1]], [])
    scene = make_scene(good_box, [])
    with pytest.raises(ValueError, match="pose_world_lidar"):
        scene.lidar_scan(np.ones((4, 4)), np.zeros(2), 8, 0.5, 10.0)
    with pytest.raises(ValueError, match="elevations"):
        scene.lidar_scan(np.eye(4), np.zeros((2, 2)), 8, 0.5, 10.0)
    with pytest.raises(ValueError, match="max_range"):
        scene.lidar_scan(np.eye(4), np.zeros(2), 8, 5.0, 1.0)
    with pytest.raises(ValueError, match="dirs"):
        scene.cast_rays(np.zeros((3, 3)), np.zeros((2, 3)), np.array([1.0]))
    with pytest.raises(ValueError, match="intrinsics"):
        scene.render_camera(np.eye(4), np.eye(3) * 0, 8, 8, 10.0)


@pytest.fixture(scope="module")
def exact_drive() -> SyntheticDrive:
    """The default town and drive with noise-free ranges and no dropouts."""
    cfg = SimulationConfig.model_validate(
        {"lidar": {"range_noise_m": 0.0, "dropout_probability": 0.0}}
    )
    return SyntheticDrive(cfg)


class Projected:
    """One frame's LiDAR points projected into its camera, with the exact truth."""

    def __init__(self, drive: SyntheticDrive, index: int) -> None:
        sim = drive.simulate(index, rgb=False, perception=False)
        cam = drive.camera.calibration
        uv, depth = cam.project(sim.scan.points)
        inside = (
            (depth > 0)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < cam.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < cam.height)
        )
        self.index = index
        self.points = sim.scan.points[inside]
        self.instance = sim.scan.instance[inside]
        self.object = sim.scan.object[inside]
        self.u = np.floor(uv[inside, 0]).astype(int)
        self.v = np.floor(uv[inside, 1]).astype(int)
        d = depth[inside]
        # visible from the camera too: the camera's depth at the pixel is the point's depth
        self.visible = np.abs(sim.render.depth[self.v, self.u] - d) <= 0.05 + 0.01 * d
        self.classes = sim.classes
        self.instances = sim.instances
        self.pixel_ground_xy = sim.render.point[:, :, :2].astype(np.float64)


@pytest.fixture(scope="module")
def projected(exact_drive) -> list[Projected]:
    return [Projected(exact_drive, i) for i in range(0, len(exact_drive), 12)]


def test_lidar_scan_is_plausible(exact_drive):
    sim = exact_drive.simulate(0, rgb=False, perception=False)
    pts = sim.scan.points
    cfg = exact_drive.config.lidar
    assert pts.dtype == np.float32 and pts.shape[1] == 4
    assert 0 < len(pts) < cfg.beams * cfg.azimuth_steps  # sky rays give no point
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert r.max() <= cfg.max_range_m and r.min() >= cfg.min_range_m
    assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))
    # ground returns lie at z = -mount height in the LiDAR frame (flat world)
    ground = sim.scan.object == -1
    np.testing.assert_allclose(pts[ground, 2], -cfg.mount_xyz_m[2], atol=1e-4)
    # paint is brighter than asphalt
    from uplam.simulation import Material

    assert (
        pts[sim.scan.material == Material.PAINT, 3].mean()
        > pts[sim.scan.material == Material.ASPHALT, 3].mean()
    )


def test_sign_points_project_into_their_sign_pixels(projected):
    total = exact = near = 0
    for p in projected:
        rng = np.linalg.norm(p.points[:, :3], axis=1)
        on_plate = (p.instance > 0) & p.visible & (rng <= 40.0)  # the association range
        for k in np.flatnonzero(on_plate):
            u, v = p.u[k], p.v[k]
            total += 1
            exact += p.instances[v, u] == p.instance[k]
            win = p.instances[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2]
            near += bool(np.any(win == p.instance[k]))
    print(f"landmark points: {exact} of {total} in their pixel, {near} within 1 px")
    assert total > 100, f"only {total} visible landmark points in the drive"
    assert exact / total >= 0.97
    assert near == total


def test_ground_points_project_onto_their_bev_class(exact_drive, projected):
    gt = exact_drive.gt_map
    agree = total = same_cell = same_cell_agree = 0
    for p in projected:
        ground = (p.object == -1) & p.visible
        pose = exact_drive.gt_poses[p.index] @ exact_drive.lidar.T_vehicle_lidar
        pw = p.points[ground, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        rows, cols, ok = gt.window.rows_cols(pw[:, :2])
        keep = ok.copy()
        keep[ok] = gt.instances[rows[ok], cols[ok]] == 0
        u, v = p.u[ground][keep], p.v[ground][keep]
        bev = gt.classes[rows[keep], cols[keep]]
        pix = p.classes[v, u]
        agree += int(np.sum(bev == pix))
        total += int(keep.sum())
        # where the pixel center's ray lands in the same cell, the classes must be equal
        crow, ccol, _ = gt.window.rows_cols(p.pixel_ground_xy[v, u])
        same = (crow == rows[keep]) & (ccol == cols[keep])
        same_cell += int(same.sum())
        same_cell_agree += int(np.sum(same & (bev == pix)))
    print(
        f"ground points: {agree} of {total} on their BEV class; {same_cell_agree} of "
        f"{same_cell} whose pixel center lands in the same cell"
    )
    assert total > 50_000
    assert same_cell_agree == same_cell and same_cell > 0.3 * total
    assert agree / total >= 0.97


def test_camera_labels_match_bev_ground_truth(exact_drive):
    gt = exact_drive.gt_map
    sim = exact_drive.simulate(30, rgb=False, perception=False)
    ground = (sim.render.object == -1) & np.isfinite(sim.render.depth)
    rows, cols, ok = gt.window.rows_cols(sim.render.point[ground][:, :2].astype(np.float64))
    keep = ok.copy()
    keep[ok] = gt.instances[rows[ok], cols[ok]] == 0
    np.testing.assert_array_equal(sim.classes[ground][keep], gt.classes[rows[keep], cols[keep]])
    sky = ~np.isfinite(sim.render.depth)
    assert np.all(sim.classes[sky] == VOID_ID) and np.all(sim.instances[sky] == 0)


def test_rgb_image_follows_materials(exact_drive):
    from uplam.simulation import Material
    from uplam.simulation.materials import SKY_COLOR

    sim = exact_drive.simulate(150)
    rgb = sim.rgb.astype(np.float64)
    assert sim.rgb.dtype == np.uint8 and sim.rgb.shape == (192, 640, 3)
    mat = sim.render.material
    sky = rgb[mat == Material.NONE]
    assert np.all(np.abs(sky.mean(axis=0) - np.array(SKY_COLOR)) < 40)
    assert sky[:, 2].mean() > sky[:, 0].mean()  # blue sky
    road = rgb[mat == Material.ASPHALT].mean()
    paint = rgb[mat == Material.PAINT].mean()
    assert paint > road + 60
    # the same frame renders the same image; sensor noise differs between frames
    again = SyntheticDrive(exact_drive.config).simulate(150).rgb
    np.testing.assert_array_equal(again, sim.rgb)


def test_shade_rgb_rejects_bad_arrays(exact_drive):
    sim = exact_drive.simulate(0, rgb=False, perception=False)
    r = sim.render
    with pytest.raises(ValueError, match="depth"):
        _core.shade_rgb(
            r.material,
            r.object,
            r.face,
            r.instance,
            r.normal,
            r.point,
            r.depth[:-1],
            np.zeros((256, 3), np.float32),
            np.zeros((0, 3), np.float32),
            np.zeros((0, 7)),
            sign_material=10,
            sign_back_color=[1, 1, 1],
            light_material=11,
            lamp_phase=0,
            lamp_radius=0.1,
            lamp_heights=[0.8, 0.5, 0.2],
            lamp_colors=[[1, 1, 1]] * 3,
            lamp_dim=0.2,
            sun=[0, 0, 1],
            ambient=0.5,
            diffuse=0.5,
            textures=[(0.1, 0.0, 1), (0.5, 0.0, 2)],
            haze_distance=100.0,
            sky_color=[1, 1, 1],
            sky_gradient=(1.0, 1.0),
            exposure=[1, 1, 1],
            pixel_noise=0.0,
            noise_seed=0,
        )


def test_plate_points_land_in_their_bev_footprint():
    """With the default 2 cm range noise, LiDAR points on a sign plate or light head fall
    into the cells of that landmark's ground-truth footprint."""
    drive = SyntheticDrive(seed=0)
    gt = drive.gt_map
    inside = total = 0
    for i in range(0, len(drive), 20):
        scan = drive.simulate(i, rgb=False, perception=False).scan
        on = scan.instance > 0
        pose = drive.gt_poses[i] @ drive.lidar.T_vehicle_lidar
        pw = scan.points[on, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        rows, cols, ok = gt.window.rows_cols(pw[:, :2])
        total += int(on.sum())
        inside += int(np.sum(gt.instances[rows[ok], cols[ok]] == scan.instance[on][ok]))
    assert total > 500
    print(f"plate points in their footprint: {inside} of {total}")
    # the footprint is the exact projection; 2 cm range noise moves a few points out
    assert inside / total >= 0.95, inside / total
