"""LiDAR-camera association (SPEC 2): attach each LiDAR point to the perception of its pixel.

For a point p (LiDAR frame) and a camera with intrinsics K and extrinsics T = T_cam_lidar:
``x = K T p``, pixel ``(x0 / x2, x1 / x2)``; the pixel (col, row) = floor of that (pixel (0, 0)
covers [0, 1) x [0, 1)). A point is kept when it is finite, its range ``|p|`` (LiDAR frame) is
<= ``max_range_m``, it lies in front of (depth x2 > 0) and inside at least one camera image, and
at least one such pixel is valid (not void). It then carries that pixel's perception vector
``(alpha_1..alpha_K, u, l)`` and the log-odds ``log(q / (1 - q))`` of the softmax probabilities
q of the same logits (for the log-odds baseline), computed in float64 from the logits so that
confident pixels keep their value (clamped to +-``LOG_ODDS_MAX`` = 16384).

Several cameras: among the cameras whose image holds the point at a valid pixel, the one with
the lowest u = K / S wins; equal u: the camera listed first in the calibration. Void pixels
carry no information and never compete.

Every dropped point is counted in exactly one category, checked in this order: ``non_finite``
(NaN/inf coordinate), ``out_of_range`` (range > max_range_m), ``behind_cameras`` (depth <= 0
for every camera), ``outside_images`` (in front of some camera but inside no image), ``void``
(inside some image, but only on invalid pixels: void, or NaN/inf perception, which
:meth:`PerceptionImage.from_logits` marks invalid). ``total = associated + all dropped``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from uplam._validation import as_array, readonly
from uplam.data.calibration import Calibration
from uplam.data.perception_image import PerceptionImage, softmax_log_odds
from uplam.mapping.quantization import LOG_ODDS_MAX


@dataclass(frozen=True)
class AssociationCounts:
    """How many points of a scan were kept and why the others were dropped."""

    total: int = 0
    non_finite: int = 0
    out_of_range: int = 0
    behind_cameras: int = 0
    outside_images: int = 0
    void: int = 0
    associated: int = 0

    @property
    def dropped(self) -> int:
        return self.total - self.associated

    @property
    def in_front(self) -> int:
        """Finite points within range and in front of at least one camera."""
        return self.total - self.non_finite - self.out_of_range - self.behind_cameras

    @property
    def in_image(self) -> int:
        """Points inside at least one camera image (associated or void)."""
        return self.void + self.associated

    @property
    def in_image_share(self) -> float | None:
        """in_image / in_front, in [0, 1] (None when no point is in front of a camera): low
        when the intrinsics or the image size are wrong (a good drive: about 0.24)."""
        return self.in_image / self.in_front if self.in_front else None

    @property
    def not_void_share(self) -> float | None:
        """associated / in_image, in [0, 1] (None when no point is inside an image)."""
        return self.associated / self.in_image if self.in_image else None

    def __add__(self, other: AssociationCounts) -> AssociationCounts:
        return AssociationCounts(
            **{f.name: getattr(self, f.name) + getattr(other, f.name) for f in fields(self)}
        )

    def to_dict(self) -> dict[str, int]:
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True, eq=False)
class AugmentedPoints:
    """Associated LiDAR points: the paper's augmented points in R^(3 + K + 2).

    points: (M, 3) float32 x, y, z in the LiDAR frame (meters).
    alpha: (M, K) float32 Dirichlet parameters of the chosen pixel.
    uncertainty: (M,) float32 u = K / S of that pixel (it chose the camera). The map does not
        read it: ``MapBuilder.integrate_points`` uses ``alpha`` alone and every aggregator
        recomputes its uncertainty from its own cell state (``latest``: u = K / S of the
        stored alpha), so a value changed here changes no map.
    instance: (M,) int32 instance id l of that pixel (0 = none; ids are per camera image).
    log_odds: (M, K) float32 ``log(q / (1 - q))`` of the softmax probabilities q of that
        pixel's logits, clamped to +-``LOG_ODDS_MAX`` (:func:`pixel_log_odds`).
    camera: (M,) int16 index into ``cameras`` of the chosen camera.
    source_index: (M,) int64 row of each point in the input scan (increasing).
    cameras: camera names, in calibration order.
    counts: what happened to the scan's points.
    non_finite_pixels: pixels of the perception images (all cameras together) that held
        NaN or inf and were invalid for that reason (:attr:`PerceptionImage.non_finite_pixels`);
        pixels, not points.
    """

    points: np.ndarray
    alpha: np.ndarray
    uncertainty: np.ndarray
    instance: np.ndarray
    log_odds: np.ndarray
    camera: np.ndarray
    source_index: np.ndarray
    cameras: tuple[str, ...]
    counts: AssociationCounts
    non_finite_pixels: int = 0

    def __post_init__(self) -> None:
        pts = as_array(self.points, "points", (None, 3), np.float32, shape_text="(M, 3)")
        m = pts.shape[0]
        alpha = np.asarray(self.alpha)
        if alpha.ndim != 2 or alpha.shape[0] != m:
            raise ValueError(f"alpha: expected shape ({m}, K), got {alpha.shape}")
        k = alpha.shape[1]
        expected = {
            "points": ((m, 3), np.float32),
            "alpha": ((m, k), np.float32),
            "uncertainty": ((m,), np.float32),
            "instance": ((m,), np.int32),
            "log_odds": ((m, k), np.float32),
            "camera": ((m,), np.int16),
            "source_index": ((m,), np.int64),
        }
        for name, (shape, dtype) in expected.items():
            arr = as_array(getattr(self, name), name, shape, dtype)
            # a read-only view: the caller's own array stays writable
            object.__setattr__(self, name, readonly(arr.view()))
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if not isinstance(self.counts, AssociationCounts):
            raise ValueError("counts: expected AssociationCounts")
        bad = self.non_finite_pixels
        if isinstance(bad, bool) or not isinstance(bad, int | np.integer) or bad < 0:
            raise ValueError(f"non_finite_pixels: expected an integer >= 0, got {bad!r}")
        object.__setattr__(self, "non_finite_pixels", int(bad))
        # read here, where association has just written the ids: map building asks for it
        # once per frame, when the array has long left the cache
        object.__setattr__(self, "_has_instances", bool(np.any(self.instance > 0)))

    @property
    def has_instances(self) -> bool:
        """Whether some point carries an instance id (> 0)."""
        return self._has_instances  # type: ignore[attr-defined]

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_classes(self) -> int:
        return int(self.alpha.shape[1])

    def perception_vectors(self) -> np.ndarray:
        """(M, K + 2) float32: alpha_1..alpha_K, u, l."""
        return np.concatenate(
            [self.alpha, self.uncertainty[:, None], self.instance[:, None].astype(np.float32)],
            axis=1,
        )

    def as_array(self) -> np.ndarray:
        """(M, 3 + K + 2) float32: x, y, z, alpha_1..alpha_K, u, l."""
        return np.concatenate([self.points, self.perception_vectors()], axis=1)

    @classmethod
    def empty(
        cls,
        num_classes: int,
        cameras: tuple[str, ...] = (),
        counts: AssociationCounts | None = None,
    ) -> AugmentedPoints:
        k = int(num_classes)
        return cls(
            points=np.zeros((0, 3), np.float32),
            alpha=np.zeros((0, k), np.float32),
            uncertainty=np.zeros(0, np.float32),
            instance=np.zeros(0, np.int32),
            log_odds=np.zeros((0, k), np.float32),
            camera=np.zeros(0, np.int16),
            source_index=np.zeros(0, np.int64),
            cameras=cameras,
            counts=counts or AssociationCounts(),
        )


def pixel_log_odds(per: PerceptionImage, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``log(q / (1 - q))`` at the given pixels, (M, K) float32, clamped to +-``LOG_ODDS_MAX``:
    ``per.softmax_log_odds()[rows, cols]`` without computing the whole image."""
    lo = softmax_log_odds(per.logits_or_recovered(rows, cols))
    return np.clip(lo, -LOG_ODDS_MAX, LOG_ODDS_MAX).astype(np.float32)


def _check_perception(
    perception: Mapping[str, PerceptionImage], calibration: Calibration
) -> tuple[list[str], int]:
    if not isinstance(calibration, Calibration):
        raise ValueError("calibration: expected a Calibration")
    if not perception:
        raise ValueError("perception: no camera images given (need at least one camera)")
    k: int | None = None
    for name, per in perception.items():
        if name not in calibration.cameras:
            known = ", ".join(calibration.cameras) or "none"
            raise ValueError(f"perception[{name!r}]: no camera of that name (known: {known})")
        if not isinstance(per, PerceptionImage):
            raise ValueError(f"perception[{name!r}]: expected a PerceptionImage")
        cam = calibration.cameras[name]
        if (per.height, per.width) != (cam.height, cam.width):
            raise ValueError(
                f"perception[{name!r}]: expected image size ({cam.height}, {cam.width}), "
                f"got ({per.height}, {per.width})"
            )
        if k is None:
            k = per.num_classes
        elif per.num_classes != k:
            raise ValueError(
                f"perception[{name!r}]: {per.num_classes} classes, other cameras have {k}"
            )
    # calibration order makes the tie-break between cameras independent of dict order
    names = [n for n in calibration.cameras if n in perception]
    return names, int(k or 0)


def associate(
    points_lidar: np.ndarray,
    perception: Mapping[str, PerceptionImage],
    calibration: Calibration,
    max_range_m: float = 40.0,
) -> AugmentedPoints:
    """Attach per-pixel perception to LiDAR points (see the module docstring).

    points_lidar: (N, 3+) LiDAR frame, meters (extra columns such as intensity are ignored);
    perception: camera name -> PerceptionImage (cameras of ``calibration``);
    max_range_m: keep points with range |p| <= this.
    """
    raw = np.asarray(points_lidar)
    if raw.ndim != 2 or raw.shape[1] < 3:
        raise ValueError(f"points_lidar: expected shape (N, 3+), got {raw.shape}")
    try:
        xyz = raw[:, :3].astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"points_lidar: expected numbers ({exc})") from exc
    if not (np.isfinite(max_range_m) and max_range_m > 0):
        raise ValueError(f"max_range_m: must be a finite number > 0, got {max_range_m}")
    names, k = _check_perception(perception, calibration)
    n = xyz.shape[0]

    finite = np.isfinite(xyz).all(axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        rng = np.sqrt((xyz * xyz).sum(axis=1))
    in_range = finite & (rng <= max_range_m)
    cand = np.flatnonzero(in_range)

    in_front = np.zeros(cand.size, bool)
    inside_any = np.zeros(cand.size, bool)
    best_u = np.full(cand.size, np.inf, np.float32)
    best_cam = np.full(cand.size, -1, np.int16)
    best_row = np.zeros(cand.size, np.int64)
    best_col = np.zeros(cand.size, np.int64)
    best_alpha = np.empty((cand.size, k), np.float32)
    for ci, name in enumerate(names):
        cam = calibration.cameras[name]
        per = perception[name]
        uv, depth = cam.project(xyz[cand])
        front = depth > 0
        in_front |= front
        with np.errstate(invalid="ignore"):
            inside = (
                front
                & (uv[:, 0] >= 0)
                & (uv[:, 0] < cam.width)
                & (uv[:, 1] >= 0)
                & (uv[:, 1] < cam.height)
            )
        inside_any |= inside
        idx = np.flatnonzero(inside)
        cols = np.floor(uv[idx, 0]).astype(np.int64)
        rows = np.floor(uv[idx, 1]).astype(np.int64)
        valid = per.valid[rows, cols]
        idx, rows, cols = idx[valid], rows[valid], cols[valid]
        pixel_alpha = per.alpha_at(rows, cols)
        strength = pixel_alpha.sum(axis=1, dtype=np.float32)
        u = (np.float32(per.num_classes) / strength).astype(np.float32)
        better = u < best_u[idx]
        idx, rows, cols, u = idx[better], rows[better], cols[better], u[better]
        best_u[idx] = u
        best_alpha[idx] = pixel_alpha[better]
        best_cam[idx] = ci
        best_row[idx] = rows
        best_col[idx] = cols

    chosen = best_cam >= 0
    counts = AssociationCounts(
        total=n,
        non_finite=int(n - finite.sum()),
        out_of_range=int(finite.sum() - in_range.sum()),
        behind_cameras=int((~in_front).sum()),
        outside_images=int((in_front & ~inside_any).sum()),
        void=int((inside_any & ~chosen).sum()),
        associated=int(chosen.sum()),
    )
    sel = np.flatnonzero(chosen)
    m = sel.size
    alpha = best_alpha[sel]
    log_odds = np.empty((m, k), np.float32)
    instance = np.empty(m, np.int32)
    for ci, name in enumerate(names):
        mine = np.flatnonzero(best_cam[sel] == ci)
        if mine.size == 0:
            continue
        per = perception[name]
        rows, cols = best_row[sel[mine]], best_col[sel[mine]]
        log_odds[mine] = pixel_log_odds(per, rows, cols)
        instance[mine] = per.instance[rows, cols]
    source = cand[sel]
    return AugmentedPoints(
        points=np.ascontiguousarray(xyz[source], dtype=np.float32)
        if raw.dtype != np.float32
        else np.ascontiguousarray(raw[source, :3]),
        alpha=alpha,
        uncertainty=best_u[sel].copy(),
        instance=instance,
        log_odds=log_odds,
        camera=best_cam[sel].copy(),
        source_index=source.astype(np.int64),
        cameras=tuple(names),
        counts=counts,
        non_finite_pixels=sum(perception[name].non_finite_pixels for name in names),
    )
