"""Pydantic configuration models (YAML in and out, dotted command-line overrides)."""

from pathlib import Path

from uplam.config.base import ConfigError, ConfigModel
from uplam.config.localization import InjectionConfig, KldConfig, MotionNoiseConfig
from uplam.config.models import (
    AssociationConfig,
    ClassSpec,
    EvaluationConfig,
    LandmarkConfig,
    LocalizationConfig,
    MappingConfig,
    OdometryConfig,
    RunConfig,
    UplamConfig,
)


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> UplamConfig:
    """Defaults, then the YAML file at ``path`` (if any), then ``section.key=value`` overrides."""
    config = UplamConfig.from_yaml(path) if path is not None else UplamConfig()
    return config.with_overrides(overrides) if overrides else config


__all__ = [
    "AssociationConfig",
    "ClassSpec",
    "ConfigError",
    "ConfigModel",
    "EvaluationConfig",
    "InjectionConfig",
    "KldConfig",
    "LandmarkConfig",
    "LocalizationConfig",
    "MappingConfig",
    "MotionNoiseConfig",
    "OdometryConfig",
    "RunConfig",
    "UplamConfig",
    "load_config",
]
