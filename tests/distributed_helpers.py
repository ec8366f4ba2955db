"""A small deterministic drive for the distributed tests: frames generated from (seed, index)
with precomputed perception and poses, opened by path + options as workers do.

The vehicle drives along +x (0.6 m per frame) past signs and lights 4 m apart on both sides
of the road; every frame sees the ones 3 to 20 m ahead. Optional faults, each guarded by a
marker file so they happen once per test: ``kill_once`` (the process exits while reading
frame ``fault_at``, as a worker killed by the OS) and ``fail_once`` (reading frame
``fault_at`` raises OSError, as a transient I/O error); ``broken_at`` (reading that frame
always raises DriveFormatError, as a truncated file) and ``broken_open`` (opening the drive
raises DriveFormatError, as a malformed meta.json). ``ground_points`` sets the scan size
(the benchmark uses larger scans); frames in ``empty_frames`` have no points (a sensor
drop-out: tracks go on), frames in ``bare_frames`` show no landmark (tracks end).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mapping_helpers import camera
from uplam.data import Calibration, Frame, PerceptionImage
from uplam.datasets.folder import DriveFormatError
from uplam.geometry import se3_from_se2

MARKER = "fleet-drive.marker"
K = 4
LIDAR_HEIGHT = 1.7


def landmarks_world(seed: int, count: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """(L, 3) centers (world) and (L,) classes (2 sign, 3 light), fixed by ``seed``."""
    rng = np.random.default_rng([seed, 999])
    x = 6.0 + 4.0 * np.arange(count) + rng.uniform(-0.5, 0.5, count)
    y = np.where(np.arange(count) % 2 == 0, 3.0, -3.0) + rng.uniform(-0.3, 0.3, count)
    z = rng.uniform(2.0, 2.4, count)
    classes = np.where(np.arange(count) % 3 == 2, 3, 2)
    return np.stack([x, y, z], axis=1), classes


class FleetDriveLoader:
    """Test dataloader (see the module docstring)."""

    name = "fleet-drive"

    def __init__(
        self,
        path: Path,
        frames: int = 24,
        seed: int = 0,
        x0: float = 0.0,
        y0: float = 0.0,
        t0: float = 0.0,
        kill_once: str | None = None,
        fail_once: str | None = None,
        fault_at: int = 0,
        ground_points: int = 1500,
        empty_frames: tuple[int, ...] = (),
        bare_frames: tuple[int, ...] = (),
        broken_at: int | None = None,
        broken_open: bool = False,
    ) -> None:
        self.path = Path(path)
        if broken_open:
            raise DriveFormatError(f"{self.path}/meta.json: not valid JSON (test fault)")
        self.broken_at = broken_at
        self.frames = int(frames)
        self.seed = int(seed)
        self.t0 = float(t0)
        self.kill_once = kill_once
        self.fail_once = fail_once
        self.fault_at = int(fault_at)
        self.ground_points = int(ground_points)
        self.empty_frames = frozenset(int(i) for i in empty_frames)
        self.bare_frames = frozenset(int(i) for i in bare_frames)
        self.gt_poses = np.stack(
            [
                se3_from_se2(x0 + 0.6 * i, y0 + 0.05 * np.sin(i), 0.02 * np.sin(0.3 * i))
                for i in range(frames)
            ]
        )
        self._landmarks, self._classes = landmarks_world(0)
        cam = camera("front", w=80, h=60, f=40.0)
        self._calib = Calibration({"front": cam}, se3_from_se2(0.0, 0.0, 0.0, z=LIDAR_HEIGHT))

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (Path(path) / MARKER).exists()

    def __len__(self) -> int:
        return self.frames

    def _fault(self, index: int) -> None:
        if index == self.broken_at:
            raise DriveFormatError(f"{self.path}/lidar/{index:06d}.bin: truncated (test fault)")
        if index != self.fault_at:
            return
        for marker, kill in ((self.kill_once, True), (self.fail_once, False)):
            if marker is None or Path(marker).exists():
                continue
            Path(marker).touch()
            if kill:
                os._exit(3)
            raise OSError(f"transient read error at frame {index} (test fault)")

    def __getitem__(self, index: int) -> Frame:
        if not 0 <= index < self.frames:
            raise IndexError(index)
        self._fault(index)
        rng = np.random.default_rng([self.seed, index])
        cam = self._calib.cameras["front"]
        h, w = cam.height, cam.width
        pose = self.gt_poses[index]
        logits = rng.normal(0.0, 1.0, size=(h, w, K)).astype(np.float32)
        logits[h // 2 :, :, 0] += 3.0  # road below the horizon
        logits[h // 2 :, w // 2 - 4 : w // 2 + 4, 1] += 4.5  # a marking ahead
        instance = np.zeros((h, w), np.int32)
        valid = np.ones((h, w), bool)
        valid[: h // 2 - 8] = False  # sky: void
        # landmarks in view: painted into the image, LiDAR points on them
        world_lidar = pose @ self._calib.T_vehicle_lidar
        lidar_world = np.linalg.inv(world_lidar)
        pts = [self._ground(rng, self.ground_points)]
        label = 0
        for center, cls in zip(self._landmarks, self._classes, strict=True):
            if index in self.bare_frames:
                break
            local = lidar_world[:3, :3] @ center + lidar_world[:3, 3]
            if not 3.0 < local[0] < 20.0:
                continue
            uv, depth = cam.project(local[None, :])
            u, v = int(np.floor(uv[0, 0])), int(np.floor(uv[0, 1]))
            if not (3 <= u < w - 3 and 3 <= v < h - 3) or depth[0] <= 0:
                continue
            label += 1
            box = (slice(v - 3, v + 4), slice(u - 3, u + 4))
            logits[box] = rng.normal(-2.0, 0.3, size=(7, 7, K)).astype(np.float32)
            logits[(*box, cls)] = 5.0 + rng.normal(0.0, 0.3, size=(7, 7)).astype(np.float32)
            instance[box] = label
            valid[box] = True
            cluster = local + rng.normal(0.0, 0.03, size=(40, 3))
            outliers = local * rng.uniform(1.6, 1.9, size=(3, 1))
            pts += [cluster, outliers]
        points = np.vstack(pts).astype(np.float32)
        points[::53] = np.nan
        if index in self.empty_frames:
            points = points[:0]
        per = PerceptionImage.from_logits(logits, instance, valid=valid)
        return Frame(
            index,
            self.t0 + 0.1 * index,
            points,
            self._calib,
            perception={"front": per},
            pose_world_vehicle=pose,
        )

    @staticmethod
    def _ground(rng: np.random.Generator, n: int = 1500) -> np.ndarray:
        return np.c_[
            rng.uniform(2.0, 18.0, n), rng.uniform(-8.0, 8.0, n), np.full(n, -LIDAR_HEIGHT)
        ]


def make_drive(root: Path, name: str = "drive") -> Path:
    """A folder the loader detects."""
    path = root / name
    path.mkdir(parents=True, exist_ok=True)
    (path / MARKER).touch()
    return path


LOADER = "distributed_helpers:FleetDriveLoader"


# references ---------------------------------------------------------------------------------
def reference_map(datasets, config):
    """Single-process reference: one MapBuilder per drive over all its frames, the drives'
    maps merged in order with PanopticMap.merge, landmarks then consolidated (as
    MapBuilder.final_map) unless the config turns that off."""
    from uplam.mapping import MapBuilder

    merged = None
    for ds in datasets:
        builder = MapBuilder(config)
        for i in range(len(ds)):
            builder.integrate(ds[i])
        merged = builder.map if merged is None else merged.merge(builder.map)
    if merged is not None and (config is None or config.landmarks.consolidate):
        merged = merged.consolidate_landmarks()
    return merged


def match_landmarks(a, b, tol=1e-9):
    """{id in a: id in b} pairing landmarks of the same class, centers within ``tol`` m (relative
    to 1 m), the same observations and point counts; AssertionError when the sets differ."""
    assert len(a) == len(b), f"{len(a)} landmarks vs {len(b)}"
    pairs = {}
    for i in range(len(a)):
        d = np.abs(b.centers - a.centers[i]).max(axis=1)
        j = int(np.argmin(d))
        assert d[j] <= tol * max(1.0, float(np.abs(a.centers[i]).max())), (i, d[j])
        assert b.class_ids[j] == a.class_ids[i]
        assert b.observations[j] == a.observations[i]
        assert b.num_points[j] == a.num_points[i]
        pairs[int(a.ids[i])] = int(b.ids[j])
    assert len(set(pairs.values())) == len(pairs)
    return pairs


def assert_same_map(reference, got, same_ids=False):
    """Cells bit-exact (instances after pairing the landmarks), derived layers within 1e-6,
    the same landmark set (and the same ids when ``same_ids``)."""
    pairs = match_landmarks(reference.landmark_data, got.landmark_data)
    if same_ids:
        assert all(k == v for k, v in pairs.items()), pairs
    ra, rb = reference.raw_cells(), got.raw_cells()
    for name in ("ix", "iy", "counts", "evidence", "log_odds", "latest_alpha", "latest_timestamp"):
        np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name), err_msg=name)
    renamed = np.array([pairs.get(int(v), 0) if v else 0 for v in ra.instances], np.int32)
    np.testing.assert_array_equal(renamed, rb.instances)
    for method in ("evidential", "log-odds-softmax", "latest"):
        la, lb = reference.layers(method), got.layers(method, reference.window())
        np.testing.assert_allclose(lb.probabilities, la.probabilities, atol=1e-6, rtol=0)
        np.testing.assert_allclose(lb.uncertainty, la.uncertainty, atol=1e-6, rtol=0)
        np.testing.assert_array_equal(lb.classes, la.classes)
        np.testing.assert_array_equal(lb.counts, la.counts)


def sign_landmarks(ids):
    """A landmark table of signs (class 2) with these ids, one point and observation each."""
    from uplam.mapping.landmarks import LandmarkData

    n = len(ids)
    return LandmarkData(
        ids=np.asarray(ids, np.int64),
        class_ids=np.full(n, 2, np.uint8),
        point_sums=np.ones((n, 3)),
        num_points=np.ones(n, np.int64),
        observations=np.ones(n, np.int64),
    )
