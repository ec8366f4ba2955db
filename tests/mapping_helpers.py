"""Plain NumPy / Python references for the mapping tests, scene builders and a test loader.

The references are written independently of ``uplam.mapping`` (per-point loops, dicts) and
in float64; only the evaluation order of the LiDAR -> world transform is shared with the
implementation (``((r0 px + r1 py) + r2 pz) + t``) so that both assign the same cells.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from uplam.data import Calibration, CameraCalibration, Frame, PerceptionImage
from uplam.geometry import se3_from_se2

LOG_ODDS_MAX = 16384.0


def plain_log_odds(per, row, col):
    """log(q / (1 - q)) of the pixel's softmax q, straight from the definition in float64
    (logits: the kept ones, else softplus^-1(alpha - 1))."""
    if per.logits is not None:
        o = per.logits[row, col].astype(np.float64)
    else:
        o = np.log(np.expm1(per.alpha[row, col].astype(np.float64) - 1.0))
    q = np.exp(o - o.max())
    q = q / q.sum()
    return np.log(q / (1.0 - q))


# camera z forward = lidar x; camera x right = -lidar y; camera y down = -lidar z
LIDAR_TO_CAM = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=float)


def camera(name: str, yaw: float = 0.0, w: int = 40, h: int = 30, f: float = 20.0):
    """A pinhole camera looking along the LiDAR's yaw direction."""
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    turn = se3_from_se2(0.0, 0.0, yaw)  # lidar <- camera-rig
    T = LIDAR_TO_CAM @ np.linalg.inv(turn)
    return CameraCalibration(name, K, w, h, T)


def random_perception(rng, cam: CameraCalibration, k: int = 4, void_fraction: float = 0.2):
    logits = rng.normal(0.0, 2.0, size=(cam.height, cam.width, k)).astype(np.float32)
    instance = np.where(rng.random((cam.height, cam.width)) < 0.2, rng.integers(1, 4), 0)
    valid = rng.random((cam.height, cam.width)) >= void_fraction
    return PerceptionImage.from_logits(logits, instance.astype(np.int32), valid=valid)


def random_points(rng, n: int, spread: float = 30.0, bad_fraction: float = 0.05):
    pts = rng.uniform(-spread, spread, size=(n, 4)).astype(np.float32)
    pts[:, 2] = rng.uniform(-3, 3, n)
    bad = rng.random(n) < bad_fraction
    pts[bad, rng.integers(0, 3)] = rng.choice([np.nan, np.inf, -np.inf])
    return pts


def transform_rows(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.asarray(pts, np.float64)
    return np.stack(
        [
            ((pose[i, 0] * p[:, 0] + pose[i, 1] * p[:, 1]) + pose[i, 2] * p[:, 2]) + pose[i, 3]
            for i in range(3)
        ],
        axis=1,
    )


# association --------------------------------------------------------------------------------
def reference_associate(points, perception, calibration, max_range):
    """Per-point loop of SPEC 2. Returns (kept rows, per-row (alpha, u, l, log-odds, cam),
    counts)."""
    names = [n for n in calibration.cameras if n in perception]
    counts = dict(non_finite=0, out_of_range=0, behind_cameras=0, outside_images=0, void=0)
    kept, values = [], []
    uncertainty = {n: perception[n].uncertainty for n in names}
    for i, p in enumerate(np.asarray(points, np.float64)[:, :3]):
        if not np.all(np.isfinite(p)):
            counts["non_finite"] += 1
            continue
        if math.sqrt(p[0] ** 2 + p[1] ** 2 + p[2] ** 2) > max_range:
            counts["out_of_range"] += 1
            continue
        front = inside = False
        best = None
        for ci, name in enumerate(names):
            cam = calibration.cameras[name]
            c = cam.T_cam_lidar[:3, :3] @ p + cam.T_cam_lidar[:3, 3]
            x = cam.intrinsics @ c
            if x[2] <= 0:
                continue
            front = True
            u, v = x[0] / x[2], x[1] / x[2]
            if not (0 <= u < cam.width and 0 <= v < cam.height):
                continue
            inside = True
            row, col = math.floor(v), math.floor(u)
            per = perception[name]
            if not per.valid[row, col]:
                continue
            unc = float(uncertainty[name][row, col])
            if best is None or unc < best[0]:
                best = (unc, ci, name, row, col)
        if best is None:
            key = "void" if inside else ("outside_images" if front else "behind_cameras")
            counts[key] += 1
            continue
        unc, ci, name, row, col = best
        per = perception[name]
        kept.append(i)
        values.append(
            (per.alpha[row, col], unc, per.instance[row, col], plain_log_odds(per, row, col), ci)
        )
    counts["total"] = len(points)
    counts["associated"] = len(kept)
    return kept, values, counts


# aggregation --------------------------------------------------------------------------------
def _replaces(ts_a, alpha_a, ts_b, alpha_b):
    if ts_a != ts_b:
        return ts_a > ts_b
    s_a = sum(float(x) for x in alpha_a)
    s_b = sum(float(x) for x in alpha_b)
    if s_a != s_b:
        return s_a > s_b
    return tuple(alpha_a.view(np.uint32)) > tuple(alpha_b.view(np.uint32))


def reference_aggregate(frames, resolution):
    """frames: list of (points (N,3), pose_world_lidar, alpha (N,K), log-odds (N,K), timestamp).

    Returns {(ix, iy): dict(count, ev (K,), lo (K,), latest_alpha, latest_ts)} in float64.
    """
    cells: dict = {}
    for pts, pose, alpha, log_odds, ts in frames:
        world = transform_rows(pose, pts)
        for j in range(pts.shape[0]):
            if not np.all(np.isfinite(world[j])):
                continue
            key = (math.floor(world[j, 0] / resolution), math.floor(world[j, 1] / resolution))
            a = alpha[j].astype(np.float32)
            lo = np.clip(log_odds[j].astype(np.float64), -LOG_ODDS_MAX, LOG_ODDS_MAX)
            c = cells.get(key)
            if c is None:
                cells[key] = dict(
                    count=1, ev=a.astype(np.float64), lo=lo, latest_alpha=a, latest_ts=ts
                )
                continue
            c["count"] += 1
            c["ev"] = c["ev"] + a
            c["lo"] = c["lo"] + lo
            if _replaces(ts, a, c["latest_ts"], c["latest_alpha"]):
                c["latest_alpha"], c["latest_ts"] = a, ts
    return cells


def entropy_uncertainty(p):
    p = np.asarray(p, np.float64)
    nz = p[p > 0]
    return float(-(nz * np.log(nz)).sum() / math.log(p.size))


def reference_outputs(cell, method):
    """(probabilities, class, uncertainty) of one reference cell."""
    if method == "evidential":
        p = cell["ev"] / cell["ev"].sum()
        return p, int(np.argmax(cell["ev"])), entropy_uncertainty(p)
    if method == "log-odds-softmax":
        e = np.exp(cell["lo"] - cell["lo"].max())
        p = e / e.sum()
        return p, int(np.argmax(cell["lo"])), entropy_uncertainty(p)
    a = cell["latest_alpha"].astype(np.float64)
    return a / a.sum(), int(np.argmax(a)), a.size / a.sum()


# landmarks ----------------------------------------------------------------------------------
def reference_instances(camera, instance, labels, points_lidar, points_world, things, mad, min_n):
    """Dict-based grouping and MAD filtering. Returns [(key, class, center, kept rows)]."""
    groups: dict = {}
    for j in range(len(instance)):
        if instance[j] > 0 and labels[j] in things:
            groups.setdefault((int(camera[j]), int(instance[j])), []).append(j)
    out = []
    for key in sorted(groups):
        rows = groups[key]
        votes: dict = {}
        for j in rows:
            votes[int(labels[j])] = votes.get(int(labels[j]), 0) + 1
        cls = min(votes, key=lambda c: (-votes[c], c))
        r = [math.sqrt(sum(float(v) ** 2 for v in points_lidar[j])) for j in rows]
        med = float(np.median(r))
        dev = float(np.median([abs(x - med) for x in r]))
        kept = [j for j, x in zip(rows, r, strict=True) if abs(x - med) <= mad * dev]
        if len(kept) < min_n:
            continue
        center = np.mean([points_world[j] for j in kept], axis=0)
        out.append((key, cls, center, kept))
    return out


def reference_track(frames_of_instances, radius):
    """frames: list of [(class, center)]; closest-pair-first one-to-one matching."""
    next_id, prev, all_ids = 1, [], []
    for current in frames_of_instances:
        ids = [0] * len(current)
        free_cur = set(range(len(current)))
        free_prev = set(range(len(prev)))
        while True:
            best = None
            for i in sorted(free_cur):
                for j in sorted(free_prev):
                    if current[i][0] != prev[j][0]:
                        continue
                    d = float(np.linalg.norm(np.asarray(current[i][1]) - prev[j][1]))
                    if d <= radius and (best is None or d < best[0]):
                        best = (d, i, j)
            if best is None:
                break
            _, i, j = best
            ids[i] = prev[j][2]
            free_cur.discard(i)
            free_prev.discard(j)
        for i in range(len(current)):
            if ids[i] == 0:
                ids[i] = next_id
                next_id += 1
        prev = [(c[0], np.asarray(c[1]), ids[i]) for i, c in enumerate(current)]
        all_ids.append(ids)
    return all_ids


# scenes and a test dataloader -------------------------------------------------------------
def sign_scene(rng, n_ground=3000, sign_at=(12.0, 1.0, 1.5), n_sign=60, n_outliers=8, k=4):
    """One forward camera; the image shows drivable road below the horizon, a sign (class 2,
    instance 5) around the projection of ``sign_at``; LiDAR points on the ground plus a sign
    cluster and a few far points behind the sign (outliers)."""
    cam = camera("front", w=64, h=48, f=32.0)
    calib = Calibration({"front": cam}, se3_from_se2(0.5, 0.0, 0.0, z=1.7))
    logits = np.full((cam.height, cam.width, k), -3.0, np.float32)
    logits[cam.height // 2 :, :, 0] = 4.0  # drivable below the horizon
    instance = np.zeros((cam.height, cam.width), np.int32)
    uv, _ = cam.project(np.array([sign_at]))
    u, v = int(uv[0, 0]), int(uv[0, 1])
    logits[v - 3 : v + 4, u - 3 : u + 4, :] = -3.0
    logits[v - 3 : v + 4, u - 3 : u + 4, 2] = 5.0
    instance[v - 3 : v + 4, u - 3 : u + 4] = 5
    valid = np.ones_like(instance, bool)
    valid[: cam.height // 2 - 6] = False  # sky: void
    valid[v - 3 : v + 4, u - 3 : u + 4] = True
    per = PerceptionImage.from_logits(logits, instance, valid=valid)
    ground = np.c_[
        rng.uniform(2, 35, n_ground), rng.uniform(-15, 15, n_ground), np.full(n_ground, -1.7)
    ]
    sign = np.asarray(sign_at) + rng.normal(0, 0.03, size=(n_sign, 3))
    far = np.asarray(sign_at) * rng.uniform(2.0, 2.5, size=(n_outliers, 1))
    pts = np.vstack([ground, sign, far]).astype(np.float32)
    return calib, per, pts


class TinyDriveLoader:
    """In-memory drive for CLI tests: a vehicle driving along +x, one sign ahead."""

    name = "tiny-drive"

    def __init__(self, path: Path, frames: int = 4) -> None:
        self.path = Path(path)
        rng = np.random.default_rng(7)
        self._scenes = [sign_scene(rng) for _ in range(frames)]
        self.gt_poses = np.stack([se3_from_se2(0.3 * i, 0.0, 0.0) for i in range(frames)])

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (Path(path) / "tiny-drive.marker").exists()

    def __len__(self) -> int:
        return len(self._scenes)

    def __getitem__(self, index: int) -> Frame:
        calib, per, pts = self._scenes[index]
        pts = pts.copy()
        pts[::97] = np.nan
        return Frame(index, 0.1 * index, pts, calib, perception={"front": per})


def save_sign_map(path: Path) -> Path:
    """A small map of three frames of :func:`sign_scene` (seed 0) saved at ``path``."""
    from uplam.mapping import MapBuilder

    rng = np.random.default_rng(0)
    builder = MapBuilder()
    for i in range(3):
        calib, per, pts = sign_scene(rng)
        frame = Frame(i, 0.1 * i, pts, calib, perception={"front": per})
        builder.integrate(frame, None, se3_from_se2(0.2 * i, 0.1, 0.05))
    return builder.map.save(path)
