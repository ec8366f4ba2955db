"""Small simulation configurations shared by the tests/test_simulation_*.py files."""

from __future__ import annotations

from pathlib import Path

from uplam.config.simulation import SimulationConfig


def small_config(seed: int = 0, frames: int = 6, **camera: int) -> SimulationConfig:
    """A 3 x 2 town with short blocks and a short drive: a few seconds to generate."""
    cam = {"width": 320, "height": 96, "focal_px": 180.0, **camera}
    return SimulationConfig.model_validate(
        {
            "seed": seed,
            "town": {"grid_x": 3, "grid_y": 2, "block_size_m": 60.0, "margin_m": 15.0},
            "drive": {"num_frames": frames},
            "lidar": {"beams": 32, "azimuth_steps": 512},
            "camera": cam,
        }
    )


def write_small_drive(out: Path) -> Path:
    """A 2-frame drive folder of a small seed-3 town at ``out`` (for the file-format tests)."""
    from uplam.datasets.folder import write_drive
    from uplam.simulation import SyntheticDrive

    write_drive(SyntheticDrive(small_config(seed=3, frames=2)), out, source={"generator": "test"})
    return out
