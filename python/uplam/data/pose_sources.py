"""Where the poses of a drive come from, named by a spec string ``kind[:argument]``.

``POSE_SOURCES`` maps a kind to a ``"module:function"`` string, imported only when used. Each
function is called as ``function(dataset, argument, run_dir)`` and returns ``(N, 4, 4)``
float64 poses world <- vehicle, one per frame of the dataset. ``run_dir`` is the run folder
(or None), for sources that write files (e.g. an odometry trajectory). A function that also
takes a keyword ``progress`` (bool) gets the caller's choice of progress bars.

Built in:

- ``dataset``: the dataset's reference poses: ``dataset.gt_poses`` when it has them, else
  every frame's ``pose_world_vehicle`` (this reads every frame once).
- ``file:PATH``: a text file with one pose per line, 12 numbers (the first three rows of the
  4x4 matrix, row-major, as KITTI's pose files) or 16 numbers (the full matrix); or a ``.npy``
  file holding an (N, 4, 4) array. The poses must be world <- vehicle of the dataset's frames
  (KITTI's own files hold camera poses: convert them first).
- ``kiss-icp[:key=value,...]``: LiDAR odometry with KISS-ICP (extra ``uplam[kiss-icp]``),
  cached in the run folder; odometry, not ground truth
  (:mod:`uplam.odometry.kiss_icp_odometry`).

Other packages add kinds to a copy of the table passed to :func:`resolve_poses`, or the
project registers them here (e.g. ``kiss-icp``).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from uplam._validation import decimal_numbers
from uplam.data.dataset import Dataset, gt_poses
from uplam.references import import_reference

PoseSource = Callable[[Dataset, str, "Path | None"], np.ndarray]

POSE_SOURCES: dict[str, str] = {
    "dataset": "uplam.data.pose_sources:dataset_poses",
    "file": "uplam.data.pose_sources:file_poses",
    "kiss-icp": "uplam.odometry.kiss_icp_odometry:kiss_icp_poses",
}


def parse_pose_spec(spec: str) -> tuple[str, str]:
    """``"file:/a/b.txt"`` -> ``("file", "/a/b.txt")``; ``"dataset"`` -> ``("dataset", "")``."""
    kind, _, argument = spec.strip().partition(":")
    if not kind:
        raise ValueError(f"pose spec {spec!r}: expected kind[:argument], e.g. dataset or file:PATH")
    return kind, argument


def check_poses(poses: np.ndarray, n: int, source: str) -> np.ndarray:
    """(n, 4, 4) float64 finite rigid transforms, or ValueError naming ``source``."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.shape != (n, 4, 4):
        raise ValueError(f"{source}: expected {n} poses of shape (4, 4), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=(1, 2)))[0])
        raise ValueError(f"{source}: pose {bad} contains NaN or inf")
    if n:
        last = np.abs(arr[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
        rot = arr[:, :3, :3]
        ortho = np.abs(rot @ np.swapaxes(rot, 1, 2) - np.eye(3)).max(axis=(1, 2))
        not_rigid = np.flatnonzero((last > 1e-9) | (ortho > 1e-5) | (np.linalg.det(rot) < 0))
        if not_rigid.size:
            raise ValueError(f"{source}: pose {int(not_rigid[0])} is not a rigid transform")
    return np.ascontiguousarray(arr)


def load_pose_file(path: str | Path) -> np.ndarray:
    """(N, 4, 4) float64 from a KITTI-style text file (12 or 16 numbers a line) or a .npy."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"pose file not found: {p}")
    if p.suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except ValueError as exc:
            raise ValueError(f"{p}: not a numeric .npy array ({exc})") from exc
        if arr.ndim != 3 or arr.shape[1:] != (4, 4):
            raise ValueError(f"{p}: expected an (N, 4, 4) array, got shape {arr.shape}")
        return arr.astype(np.float64)
    rows = []
    for lineno, line in enumerate(p.read_text(encoding="utf-8").splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        try:
            values = decimal_numbers(text.replace(",", " ").split())
        except ValueError as exc:
            raise ValueError(f"{p}:{lineno}: expected numbers, got {text[:60]!r} ({exc})") from None
        if len(values) == 12:
            values += [0.0, 0.0, 0.0, 1.0]
        elif len(values) != 16:
            raise ValueError(f"{p}:{lineno}: expected 12 or 16 numbers, got {len(values)}")
        rows.append(values)
    return np.array(rows, dtype=np.float64).reshape(-1, 4, 4)


def dataset_poses(dataset: Dataset, argument: str, run_dir: Path | None) -> np.ndarray:
    """The dataset's reference poses (``gt_poses``, else each frame's pose)."""
    if argument:
        raise ValueError("pose spec 'dataset' takes no argument")
    poses = gt_poses(dataset)
    if poses is None:
        frames = []
        for i in range(len(dataset)):
            pose = dataset[i].pose_world_vehicle
            if pose is None:
                raise ValueError(
                    f"the dataset has no gt_poses and frame {i} has no pose_world_vehicle; "
                    "choose another pose source (e.g. --poses file:PATH)"
                )
            frames.append(pose)
        poses = np.array(frames, dtype=np.float64).reshape(-1, 4, 4)
    return check_poses(poses, len(dataset), "dataset poses")


def file_poses(dataset: Dataset, argument: str, run_dir: Path | None) -> np.ndarray:
    """Poses read from ``argument`` (see :func:`load_pose_file`), one per dataset frame."""
    if not argument:
        raise ValueError("pose spec 'file' needs a path: file:PATH")
    return check_poses(load_pose_file(argument), len(dataset), f"pose file {argument}")


def resolve_poses(
    spec: str,
    dataset: Dataset,
    run_dir: Path | None = None,
    sources: Mapping[str, str | PoseSource] | None = None,
    *,
    progress: bool = True,
) -> np.ndarray:
    """(N, 4, 4) float64 poses world <- vehicle of ``dataset`` from the source ``spec`` names.

    ``progress`` is passed on to sources that take it (e.g. the bar of KISS-ICP's pass)."""
    table = dict(POSE_SOURCES if sources is None else sources)
    kind, argument = parse_pose_spec(spec)
    try:
        fn = table[kind]
    except KeyError:
        raise ValueError(
            f"pose spec {spec!r}: unknown kind {kind!r}; known: {', '.join(table)}"
        ) from None
    if isinstance(fn, str):
        try:
            fn = import_reference(fn)
        except ImportError as exc:
            raise ImportError(
                f"pose source {kind!r} could not be imported ({exc}); is its extra installed?"
            ) from exc
    call: Callable[..., np.ndarray] = fn  # the keyword is optional for a source
    if "progress" in inspect.signature(fn).parameters:
        poses = call(dataset, argument, run_dir, progress=progress)
    else:
        poses = call(dataset, argument, run_dir)
    return check_poses(poses, len(dataset), f"pose source {kind!r}")
