"""Dataloader ``"synthetic"``: the synthetic town drive, generated in memory from a YAML file.

``uplam map sim.yaml --dataloader synthetic`` runs on ``SyntheticDrive`` without writing the
drive to disk first. The file is a full uplam configuration or just its ``simulation``
section; an empty file means the defaults. It is never guessed from a path (any uplam
configuration file would qualify): name it explicitly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import yaml

from uplam.config import ConfigError, UplamConfig
from uplam.config.simulation import SimulationConfig
from uplam.simulation import SyntheticDrive


def load_simulation_config(path: str | Path) -> SimulationConfig:
    """The simulation configuration in a YAML file (full configuration or section only)."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8")) or {}
    except FileNotFoundError:
        raise ConfigError(f"simulation config not found: {p}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping at the top level")
    if "simulation" in data:
        return UplamConfig.from_data(data, source=str(p)).simulation
    return SimulationConfig.from_data(data, source=str(p))


class SyntheticDataloader:
    """``SyntheticDataloader(path, seed=None)`` -> :class:`SyntheticDrive`."""

    name: ClassVar[str] = "synthetic"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return False

    def __new__(cls, path: str | Path, **options: Any) -> SyntheticDrive:  # type: ignore[misc]
        seed = options.pop("seed", None)
        if options:
            raise TypeError(f"synthetic dataloader: unknown options {sorted(options)}")
        return SyntheticDrive(load_simulation_config(path), seed=seed)
