"""uplam: uncertainty-aware panoptic BEV mapping and particle-filter localization (uPLAM).

Public names are imported on first access (PEP 562), so ``import uplam`` stays fast, the CLI
can report a broken compiled extension clearly, and a missing optional extra fails only where
it is used.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

try:
    __version__ = version("uplam")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+unknown"

# public name -> module that defines it
_LAZY_ATTRIBUTES: dict[str, str] = {
    "PAPER_TAXONOMY": "uplam.classes",
    "VOID_ID": "uplam.classes",
    "ClassTaxonomy": "uplam.classes",
    "SemanticClass": "uplam.classes",
    "Calibration": "uplam.data",
    "CameraCalibration": "uplam.data",
    "Dataset": "uplam.data",
    "Frame": "uplam.data",
    "GroundTruthMap": "uplam.data",
    "LandmarkTable": "uplam.data",
    "PerceptionImage": "uplam.data",
    "DataloaderRegistry": "uplam.data.registry",
    "GridWindow": "uplam.geometry",
    "UplamConfig": "uplam.config",
    "load_config": "uplam.config",
    "SyntheticDrive": "uplam.simulation",
    "FolderDataset": "uplam.datasets.folder",
    "GlobalMap": "uplam.localization",
    "LocalMap": "uplam.localization",
    "Localizer": "uplam.localization",
    "ParticleFilter": "uplam.localization",
    "simulate_odometry": "uplam.localization",
    "AugmentedPoints": "uplam.mapping",
    "MapBuilder": "uplam.mapping",
    "MapLayers": "uplam.mapping",
    "PanopticMap": "uplam.mapping",
    "SparseCells": "uplam.mapping",
    "associate": "uplam.mapping",
    "build_local_map": "uplam.mapping",
    "DriveSpec": "uplam.distributed",
    "TileStore": "uplam.distributed",
    "EvidentialSegmenter": "uplam.perception.inference",
}

# optional dependencies -> the extra that installs them
_EXTRA_OF_MODULE = {
    "torch": "torch",
    "safetensors": "torch",
    "dask": "dask",
    "distributed": "dask",
    "zarr": "dask",
}

if TYPE_CHECKING:
    from uplam.classes import PAPER_TAXONOMY, VOID_ID, ClassTaxonomy, SemanticClass
    from uplam.config import UplamConfig, load_config
    from uplam.data import (
        Calibration,
        CameraCalibration,
        Dataset,
        Frame,
        GroundTruthMap,
        LandmarkTable,
        PerceptionImage,
    )
    from uplam.data.registry import DataloaderRegistry
    from uplam.datasets.folder import FolderDataset
    from uplam.distributed import DriveSpec, TileStore
    from uplam.geometry import GridWindow
    from uplam.localization import (
        GlobalMap,
        Localizer,
        LocalMap,
        ParticleFilter,
        simulate_odometry,
    )
    from uplam.mapping import (
        AugmentedPoints,
        MapBuilder,
        MapLayers,
        PanopticMap,
        SparseCells,
        associate,
        build_local_map,
    )
    from uplam.perception.inference import EvidentialSegmenter
    from uplam.simulation import SyntheticDrive

__all__ = [
    "PAPER_TAXONOMY",
    "VOID_ID",
    "AugmentedPoints",
    "Calibration",
    "CameraCalibration",
    "ClassTaxonomy",
    "DataloaderRegistry",
    "Dataset",
    "DriveSpec",
    "EvidentialSegmenter",
    "FolderDataset",
    "Frame",
    "GlobalMap",
    "GridWindow",
    "GroundTruthMap",
    "LandmarkTable",
    "LocalMap",
    "Localizer",
    "MapBuilder",
    "MapLayers",
    "PanopticMap",
    "ParticleFilter",
    "PerceptionImage",
    "SemanticClass",
    "SparseCells",
    "SyntheticDrive",
    "TileStore",
    "UplamConfig",
    "__version__",
    "associate",
    "build_local_map",
    "load_config",
    "simulate_odometry",
]


def __getattr__(name: str) -> Any:
    module_name = _LAZY_ATTRIBUTES.get(name)
    if module_name is None:
        raise AttributeError(f"module 'uplam' has no attribute {name!r}")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        extra = _EXTRA_OF_MODULE.get((exc.name or "").partition(".")[0])
        if extra is None:
            raise
        raise ModuleNotFoundError(
            f"uplam.{name} needs the {extra} extra ({exc}); pip install 'uplam[{extra}]'",
            name=exc.name,
        ) from exc
    value = getattr(module, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
