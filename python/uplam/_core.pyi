"""Type stubs of the compiled extension ``uplam._core`` (Rust, PyO3).

All array arguments must be C-contiguous numpy arrays of the stated dtype and shape; anything
else raises ShapeError (a ValueError) naming the argument. Integer arguments take Python or
numpy integers within their type's range (counts and seeds >= 0); a bool, a float or a value
out of range raises InvalidParameterError (a ValueError) naming the argument. The GIL is
released during work.
"""

from typing import final

import numpy as np
import numpy.typing as npt
from typing_extensions import Self

__all__ = [
    "ALPHA_MAX",
    "EVIDENCE_FRAC_BITS",
    "GRID_VOID_ID",
    "LOG_ODDS_FRAC_BITS",
    "LOG_ODDS_MAX",
    "MAX_CELL_COUNT",
    "InvalidParameterError",
    "PanopticGrid",
    "ShapeError",
    "SimScene",
    "UplamError",
    "__version__",
    "cell_indices",
    "checked_rigid_pose",
    "evidential_logits",
    "gaussian_blur",
    "group_evidence",
    "group_probabilities",
    "kld_required_particles",
    "kld_sample_size",
    "pack_global_labels",
    "pcg64_uniform",
    "project_points",
    "resample",
    "score_particles",
    "shade_rgb",
    "transform_points_se2",
]

__version__: str

class UplamError(ValueError): ...
class ShapeError(UplamError): ...
class InvalidParameterError(UplamError): ...

def transform_points_se2(
    points: npt.NDArray[np.float64], pose: tuple[float, float, float]
) -> npt.NDArray[np.float64]:
    """(N, 2) float64 points -> (N, 2) float64, target <- source by (x, y, yaw)."""

def checked_rigid_pose(pose: npt.NDArray[np.float64], name: str) -> npt.NDArray[np.float64]:
    """A new (4, 4) float64 copy of a rigid transform given as a C-contiguous (4, 4) float64
    array (finite, R R^T within 1e-5 of I, det R > 0, last row within 1e-9 of [0, 0, 0, 1],
    then set exactly); ValueError naming ``name``."""

def project_points(
    points: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    t_cam_lidar: npt.NDArray[np.float64],
    intrinsics: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(N, C >= 3) C-contiguous float32 or float64 LiDAR points -> (uv (N, 2), depth (N,))
    float64: K (R p + t), divided by the depth; NaN pixels where depth <= 0."""

def group_probabilities(
    logits: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    group: npt.NDArray[np.int32],
    num_classes: int,
) -> npt.NDArray[np.float64]:
    """(H, W, C) C-contiguous finite logits -> (H, W, K + 1) float64: the softmax over the C
    channels summed per class (``group[c]``, -1 = void), void = clamp(1 - sum, 0, 1) last."""

def group_evidence(
    logits: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    group: npt.NDArray[np.int32],
    num_classes: int,
) -> npt.NDArray[np.float64]:
    """(H, W, C) C-contiguous finite logits -> (H, W, K + 1) float64: softplus summed per
    class, the void channels' sum last."""

def cell_indices(points: npt.NDArray[np.float64], resolution: float) -> npt.NDArray[np.int64]:
    """(N, 2) float64 meters -> (N, 2) int64 floor(points / resolution)."""

# --- simulation (rust/python/src/simulation.rs) ---------------------------------------------

@final
class SimScene:
    """A static scene for ray casting (the synthetic town): flat ground z = 0 whose material
    per BEV cell is ``ground_materials`` ((ny, nx) uint8, row = iy - iy0, column = ix - ix0,
    cells of ``resolution`` m, ``ground_origin`` = (ix0, iy0)), ``outside_material`` beyond;
    boxes (M, 7) float64 [cx, cy, half_x, half_y, yaw, z0, z1] rotated by yaw about z;
    cylinders (P, 5) float64 [cx, cy, radius, z0, z1]; per primitive a material (uint8),
    object index (int32 >= 0) and ground-truth instance id (int32, 0 = none).

    Every cast returns a dict of arrays: ``t`` float64 (inf = nothing hit), ``material``
    uint8 (255 = nothing), ``object`` int32 (-1 = ground or nothing), ``instance`` int32,
    ``face`` uint8, ``cos_incidence`` float32, and for cameras and ray batches ``normal``
    and ``point`` (..., 3) float32 in the world frame.
    """

    def __new__(
        cls,
        boxes: npt.NDArray[np.float64],
        box_material: npt.NDArray[np.uint8],
        box_object: npt.NDArray[np.int32],
        box_instance: npt.NDArray[np.int32],
        cylinders: npt.NDArray[np.float64],
        cylinder_material: npt.NDArray[np.uint8],
        cylinder_object: npt.NDArray[np.int32],
        cylinder_instance: npt.NDArray[np.int32],
        ground_materials: npt.NDArray[np.uint8],
        ground_origin: tuple[int, int],
        resolution: float,
        outside_material: int,
    ) -> Self: ...
    @property
    def num_primitives(self) -> int: ...
    @property
    def num_boxes(self) -> int: ...
    def lidar_scan(
        self,
        pose_world_lidar: npt.NDArray[np.float64],
        elevations: npt.NDArray[np.float64],
        azimuth_steps: int,
        min_range: float,
        max_range: float,
    ) -> dict[str, np.ndarray]:
        """One revolution, arrays of shape (beams, azimuth_steps); t is the range (m)."""
    def render_camera(
        self,
        pose_world_camera: npt.NDArray[np.float64],
        intrinsics: npt.NDArray[np.float64],
        width: int,
        height: int,
        max_depth: float,
    ) -> dict[str, np.ndarray]:
        """One ray per pixel center, arrays of shape (height, width); t is the depth (m)."""
    def cast_rays(
        self,
        origins: npt.NDArray[np.float64],
        dirs: npt.NDArray[np.float64],
        t_max: npt.NDArray[np.float64],
    ) -> dict[str, np.ndarray]:
        """(N, 3) origins and directions (world), t_max (N,) or (1,); arrays of shape (N,)."""

def gaussian_blur(
    image: npt.NDArray[np.float32], sigma: float, truncate: float = 4.0
) -> npt.NDArray[np.float32]:
    """(H, W, C) float32 blurred over H and W (edge-clamped, like scipy's mode="nearest")."""

def evidential_logits(
    scores: npt.NDArray[np.float32],
    distance: npt.NDArray[np.float32],
    noise: npt.NDArray[np.float32],
    presence: npt.NDArray[np.float32],
    noise_factor: int,
    miscalibration: npt.NDArray[np.float32],
    miscalibration_factor: int,
    score_noise: float,
    noise_distance: float,
    min_uncertainty: float,
    max_uncertainty: float,
    sharpness: float,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.uint8]]:
    """The simulated perception's last step: (logits (H, W, K), alpha (H, W, K), argmax
    over the K + 1 channels (H, W)); see uplam.simulation.perception."""

def shade_rgb(
    material: npt.NDArray[np.uint8],
    object: npt.NDArray[np.int32],
    face: npt.NDArray[np.uint8],
    instance: npt.NDArray[np.int32],
    normal: npt.NDArray[np.float32],
    point: npt.NDArray[np.float32],
    depth: npt.NDArray[np.float64],
    material_colors: npt.NDArray[np.float32],
    object_colors: npt.NDArray[np.float32],
    landmark_boxes: npt.NDArray[np.float64],
    *,
    sign_material: int,
    sign_back_color: list[float],
    light_material: int,
    lamp_phase: int,
    lamp_radius: float,
    lamp_heights: list[float],
    lamp_colors: list[list[float]],
    lamp_dim: float,
    sun: list[float],
    ambient: float,
    diffuse: float,
    textures: list[tuple[float, float, int]],
    haze_distance: float,
    sky_color: list[float],
    sky_gradient: tuple[float, float],
    exposure: list[float],
    pixel_noise: float,
    noise_seed: int,
) -> npt.NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB image of a camera render; see uplam.simulation.camera."""

# --- localization (uplam.localization) -----------------------------------------------------

def score_particles(
    particles: npt.NDArray[np.float64],
    global_labels: npt.NDArray[np.uint8],
    global_instances: npt.NDArray[np.int32] | None,
    flagged: bool,
    window: tuple[int, int, float],
    local_xy: npt.NDArray[np.float64],
    local_classes: npt.NDArray[np.uint8],
    local_uncertainty: npt.NDArray[np.float32],
    local_instances: npt.NDArray[np.int32],
    num_classes: int,
    metric: str,
    regularizer: float | None,
    use_uncertainty: bool,
    uncertainty_eps: float,
    use_instances: bool,
    instance_mean: str = "matched",
) -> tuple[
    npt.NDArray[np.float64],
    npt.NDArray[np.float64],
    npt.NDArray[np.float64],
    npt.NDArray[np.uint32],
    npt.NDArray[np.uint32],
]:
    """(P, 3) particles vs a (ny, nx) global raster and M local cells -> per particle
    (ln w, class score, mIoU_L, compared cells, matched instances). window: (ix0, iy0, res)."""

def pack_global_labels(
    classes: npt.NDArray[np.uint8], instances: npt.NDArray[np.int32], num_classes: int
) -> npt.NDArray[np.uint8]:
    """(ny, nx) labels with bit 7 set on informative cells that have an instance id."""

def resample(
    weights: npt.NDArray[np.float64], n: int, method: str, seed: int
) -> npt.NDArray[np.int64]:
    """n parent indices (ascending) drawn from (P,) weights by method, seeded PCG64."""

def kld_sample_size(
    particles: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64],
    bin_xy: float,
    bin_yaw: float,
    epsilon: float,
    z: float,
    min_particles: int,
    max_particles: int,
    seed: int,
) -> tuple[int, int]:
    """(particles to draw, occupied bins) by Fox's KLD bound on a sequential draw."""

def kld_required_particles(k: int, epsilon: float, z: float) -> float:
    """Fox's n(k), rounded up."""

def pcg64_uniform(seed: int, n: int) -> npt.NDArray[np.float64]:
    """n uniforms in [0, 1) from the core's PCG64 seeded with seed."""

# --- mapping (uplam-core grid; wrapped by uplam.mapping) -----------------------------------

GRID_VOID_ID: int
EVIDENCE_FRAC_BITS: int
LOG_ODDS_FRAC_BITS: int
ALPHA_MAX: float
LOG_ODDS_MAX: float
MAX_CELL_COUNT: int

@final
class PanopticGrid:
    """Sparse tiled BEV grid; evidential, log-odds-softmax and latest aggregators in one pass."""

    def __new__(cls, resolution: float, tile_size: int, num_classes: int) -> Self: ...
    @property
    def resolution(self) -> float: ...
    @property
    def tile_size(self) -> int: ...
    @property
    def num_classes(self) -> int: ...
    @property
    def num_cells(self) -> int: ...
    @property
    def num_tiles(self) -> int: ...
    @property
    def memory_bytes(self) -> int: ...
    def timestamps(self) -> npt.NDArray[np.float64]: ...
    def copy(self) -> PanopticGrid: ...
    def integrate(
        self,
        points: npt.NDArray[np.float32],
        pose_world_lidar: npt.NDArray[np.float64],
        alpha: npt.NDArray[np.float32],
        log_odds: npt.NDArray[np.float32],
        instances: npt.NDArray[np.int32] | None,
        timestamp: float,
    ) -> dict[str, int]:
        """(N, 3) points, (4, 4) pose, (N, K) alpha and log(q / (1 - q)), (N,) ids -> counts."""
    def remap_instances(
        self, remap_from: npt.NDArray[np.int32], remap_to: npt.NDArray[np.int32]
    ) -> None: ...
    def merge_from(
        self,
        other: PanopticGrid,
        remap_from: npt.NDArray[np.int32],
        remap_to: npt.NDArray[np.int32],
    ) -> None: ...
    def bounds(self) -> tuple[int, int, int, int] | None: ...
    def dense(
        self, method: str, ix0: int, iy0: int, nx: int, ny: int, with_probabilities: bool
    ) -> tuple[
        npt.NDArray[np.float32] | None,
        npt.NDArray[np.uint8],
        npt.NDArray[np.float32],
        npt.NDArray[np.uint32],
        npt.NDArray[np.int32],
    ]: ...
    def sparse(
        self, method: str, with_probabilities: bool
    ) -> tuple[
        npt.NDArray[np.int64],
        npt.NDArray[np.int64],
        npt.NDArray[np.float32] | None,
        npt.NDArray[np.uint8],
        npt.NDArray[np.float32],
        npt.NDArray[np.uint32],
        npt.NDArray[np.int32],
    ]: ...
    def raw(self) -> dict[str, npt.NDArray[np.generic]]: ...
    @staticmethod
    def from_raw(
        resolution: float,
        tile_size: int,
        num_classes: int,
        ix: npt.NDArray[np.int64],
        iy: npt.NDArray[np.int64],
        counts: npt.NDArray[np.uint32],
        evidence: npt.NDArray[np.uint64],
        log_odds: npt.NDArray[np.int64],
        latest_alpha: npt.NDArray[np.float32],
        latest_timestamp: npt.NDArray[np.float64],
        instances: npt.NDArray[np.int32],
    ) -> PanopticGrid: ...
