"""The configuration of every stage, with the defaults of SPEC.md.

Units are in the field names (``_m`` meters, ``_rad`` radians, ``_s`` seconds). Each stage reads
its own section; ``UplamConfig`` is the whole file ``uplam config dump`` writes.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, NonNegativeInt, field_validator, model_validator

from uplam.classes import PAPER_TAXONOMY, ClassTaxonomy
from uplam.config.base import ConfigModel
from uplam.config.demo import DemoConfig
from uplam.config.distributed import DistributedConfig
from uplam.config.localization import InjectionConfig, KldConfig, MotionNoiseConfig
from uplam.config.simulation import SimulationConfig
from uplam.config.training import TrainingConfig


class ClassSpec(ConfigModel):
    """One class of the taxonomy; ids follow the list order."""

    name: str
    color: tuple[int, int, int]
    is_thing: bool = False


def _paper_classes() -> list[ClassSpec]:
    return [
        ClassSpec(name=c.name, color=c.color, is_thing=c.is_thing) for c in PAPER_TAXONOMY.classes
    ]


class AssociationConfig(ConfigModel):
    """LiDAR-camera association (SPEC 2)."""

    max_range_m: float = Field(40.0, gt=0, description="keep points with |p| <= this range")


class RosExportConfig(ConfigModel):
    """How ``uplam map`` writes its ROS map_server occupancy map (docs/map-format.md)."""

    free_classes: list[str] | None = Field(
        None, description="classes exported free (254); None: the stuff classes"
    )
    occupied_classes: list[str] | None = Field(
        None, description="classes exported occupied (0); None: the thing classes"
    )
    max_uncertainty: float | None = Field(
        None, ge=0, le=1, description="cells of a higher u~ are exported unknown (205)"
    )


class MappingConfig(ConfigModel):
    """BEV grid and aggregation (SPEC 3)."""

    resolution_m: float = Field(0.10, gt=0, description="cell edge length")
    tile_size_cells: int = Field(64, ge=8, le=1024, description="cells per tile edge")
    method: Literal["evidential", "log-odds-softmax", "latest"] = "evidential"
    ros_export: RosExportConfig = Field(default_factory=RosExportConfig)


class LandmarkConfig(ConfigModel):
    """Landmark extraction and tracking (SPEC 3)."""

    mad_factor: float = Field(1.5, gt=0, description="reject |range - median| > factor * MAD")
    min_points: int = Field(10, ge=1, description="drop instances with fewer points left")
    track_radius_m: float = Field(0.5, gt=0, description="same-class association radius")
    consolidate: bool = Field(
        True,
        description="after building, landmarks of one class within track_radius_m are one "
        "(re-joins tracks broken by missed detections)",
    )


class LocalizationConfig(ConfigModel):
    """Particle filter (SPEC 4)."""

    num_particles: int = Field(100, ge=1)
    weight_metric: Literal["miou", "cosine", "accuracy"] = "miou"
    use_regularizer: bool = Field(True, description="w = exp(r * metric) instead of the metric")
    regularizer_r: float = Field(10.0, gt=0)
    use_uncertainty: bool = Field(True, description="weight cells by 1 / u~ of the local map")
    use_instances: bool = Field(True, description="add exp(r * mIoU_L) for landmark instances")
    instance_mean: Literal["matched", "observed"] = Field(
        "matched",
        description="mIoU_L over matched local instances (SPEC 4) or all observed ones",
    )
    uncertainty_eps: float = Field(1e-3, gt=0, description="clamp u~ below before 1 / u~")
    min_overlap: float = Field(
        0.0, ge=0, le=1, description="score 0 below this share of compared local cells"
    )
    low_overlap_fraction: float = Field(
        0.5,
        ge=0,
        le=1,
        description="count updates whose weighted mean share of compared local cells is below "
        "this (FilterStats.low_overlap_updates, a lost-track signal; 0 counts none; scores "
        "unchanged)",
    )
    top_fraction: float = Field(0.2, gt=0, le=1, description="estimate from the best particles")
    resampling: Literal["systematic", "multinomial", "stratified", "residual"] = "systematic"
    resample_ess_fraction: float = Field(
        1.0, ge=0, le=1, description="resample when ESS <= fraction * N (1.0: every step)"
    )
    init_sigma_xy_m: float = Field(1.0, ge=0)
    init_sigma_yaw_rad: float = Field(0.05, ge=0)
    seed: int = Field(0, ge=0)
    init_mode: Literal["gaussian", "uniform"] = Field(
        "gaussian", description="around the initial pose, or uniform on the map (global)"
    )
    init_offset: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0),
        description="(dx m, dy m, dyaw rad) added to the initial pose in its own frame",
    )
    motion: MotionNoiseConfig = Field(default_factory=MotionNoiseConfig)
    degenerate_policy: Literal["keep", "spread"] = Field(
        "keep", description="when no particle has a usable weight: keep them, or spread them"
    )
    spread_sigma_xy_m: float = Field(0.25, ge=0, description="extra noise of 'spread'")
    spread_sigma_yaw_rad: float = Field(0.02, ge=0, description="extra noise of 'spread'")
    kld: KldConfig = Field(default_factory=KldConfig)
    injection: InjectionConfig = Field(default_factory=InjectionConfig)

    @field_validator("init_offset")
    @classmethod
    def _yaw_offset_in_radians(
        cls, value: tuple[float, float, float]
    ) -> tuple[float, float, float]:
        # beyond pi an offset equals a smaller one of the other sign: no one writes that in
        # radians, but 5 meant as degrees is 5 rad here (the localization then fails silently)
        yaw = value[2]
        if abs(yaw) > math.pi:
            raise ValueError(
                f"init_offset: the yaw offset (third value) is in radians, |dyaw| <= pi; got "
                f"{yaw:g} (in degrees? {yaw:g} deg = {math.radians(yaw):.4f} rad)"
            )
        return value


class OdometryConfig(ConfigModel):
    """Simulated odometry (SPEC 5): each velocity gets noise with sigma = factor * |v|."""

    relative_sigma: float = Field(0.25, ge=0)
    seed: int = Field(0, ge=0)


class EvaluationConfig(ConfigModel):
    """Metrics (SPEC 5)."""

    uece_bins: int = Field(10, ge=1, description="equal-width bins of u~ on [0, 1]")
    pq_match_iou: float = Field(0.5, gt=0, lt=1, description="instance match needs IoU > this")
    seeds: list[NonNegativeInt] = Field(
        default_factory=lambda: [0, 1, 2], min_length=1, description="localization seeds"
    )


class RunConfig(ConfigModel):
    """Where results go."""

    results_dir: str = "results"


class UplamConfig(ConfigModel):
    """The complete configuration; every field has a default."""

    classes: list[ClassSpec] = Field(default_factory=_paper_classes, min_length=1)
    association: AssociationConfig = Field(default_factory=AssociationConfig)
    mapping: MappingConfig = Field(default_factory=MappingConfig)
    landmarks: LandmarkConfig = Field(default_factory=LandmarkConfig)
    localization: LocalizationConfig = Field(default_factory=LocalizationConfig)
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    evaluation: EvaluationConfig = Field(default_factory=EvaluationConfig)
    run: RunConfig = Field(default_factory=RunConfig)
    distributed: DistributedConfig = Field(default_factory=DistributedConfig)
    simulation: SimulationConfig = Field(default_factory=SimulationConfig)
    demo: DemoConfig = Field(default_factory=DemoConfig)
    training: TrainingConfig = Field(default_factory=TrainingConfig)

    @field_validator("classes")
    @classmethod
    def _valid_taxonomy(cls, value: list[ClassSpec]) -> list[ClassSpec]:
        ClassTaxonomy.from_specs((c.name, c.color, c.is_thing) for c in value)
        return value

    @model_validator(mode="after")
    def _ros_export_names_known_classes(self) -> UplamConfig:
        ros = self.mapping.ros_export
        names = [c.name for c in self.classes]
        for field in ("free_classes", "occupied_classes"):
            unknown = [n for n in getattr(ros, field) or [] if n not in names]
            if unknown:
                raise ValueError(
                    f"mapping.ros_export.{field}: unknown class {unknown[0]!r} "
                    f"(classes: {', '.join(names)})"
                )
        if set(ros.free_classes or []) & set(ros.occupied_classes or []):
            raise ValueError("mapping.ros_export: free_classes and occupied_classes overlap")
        return self

    def taxonomy(self) -> ClassTaxonomy:
        return ClassTaxonomy.from_specs((c.name, c.color, c.is_thing) for c in self.classes)
