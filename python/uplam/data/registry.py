"""Find dataloaders by name, or guess one from a path (as kiss-icp does).

A dataloader is a class with a ``name`` class attribute, a ``detect(path) -> bool`` class
method and a constructor ``Loader(path, **options) -> Dataset``. Built-in loaders are listed in
``BUILTIN_DATALOADERS`` as ``"module:Class"`` strings and imported only when used, so a loader
that needs an optional extra fails only when it is chosen. Third-party packages add loaders
through the ``uplam.dataloaders`` entry-point group, or a program calls
:meth:`DataloaderRegistry.register`.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

from uplam.data.dataset import Dataset
from uplam.references import import_reference

ENTRY_POINT_GROUP = "uplam.dataloaders"

# name -> "module:Class", in guessing priority order (most specific layout first).
BUILTIN_DATALOADERS: dict[str, str] = {
    "synthetic-folder": "uplam.datasets.folder:FolderDataset",
    "synthetic": "uplam.datasets.synthetic:SyntheticDataloader",
    "kitti": "uplam.datasets.kitti:KittiRawDataset",
}


@runtime_checkable
class Dataloader(Protocol):
    """What a registered loader class provides."""

    name: ClassVar[str]

    @classmethod
    def detect(cls, path: Path) -> bool: ...

    def __call__(self, path: Path, **options: Any) -> Dataset: ...


LoaderRef = str | type | Callable[..., Dataset]


class DataloaderRegistry:
    """Name -> dataloader class, resolved lazily."""

    def __init__(self, loaders: dict[str, LoaderRef] | None = None) -> None:
        self._loaders: dict[str, LoaderRef] = dict(loaders or {})

    @classmethod
    def default(cls) -> DataloaderRegistry:
        """Built-in loaders followed by those of installed plugins."""
        registry = cls(dict(BUILTIN_DATALOADERS))
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            registry._loaders.setdefault(ep.name, ep.value)
        return registry

    def register(self, name: str, loader: LoaderRef) -> None:
        """Add or replace a loader (a class or a ``"module:Class"`` string)."""
        if not name or not name.replace("-", "_").replace("_", "a").isalnum():
            raise ValueError(f"name: expected letters, digits, '-' or '_', got {name!r}")
        self._loaders[name] = loader

    def names(self) -> list[str]:
        return list(self._loaders)

    def get(self, name: str) -> Any:
        """The loader class registered as ``name``."""
        try:
            ref = self._loaders[name]
        except KeyError:
            known = ", ".join(self._loaders) or "none"
            raise KeyError(f"unknown dataloader {name!r}; available: {known}") from None
        if isinstance(ref, str):
            try:
                ref = import_reference(ref)
            except ImportError as exc:
                raise ImportError(
                    f"dataloader {name!r} could not be imported ({exc}); "
                    "is its optional extra installed?"
                ) from exc
            self._loaders[name] = ref
        return ref

    def guess(self, path: str | Path) -> str:
        """The name of the first loader whose ``detect`` accepts ``path``."""
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"dataset path does not exist: {p}")
        for name in self._loaders:
            try:
                loader = self.get(name)
            except ImportError:
                continue
            detect = getattr(loader, "detect", None)
            if detect is not None and detect(p):
                return name
        raise ValueError(
            f"could not guess a dataloader for {p}; pass one by name "
            f"(available: {', '.join(self._loaders) or 'none'})"
        )

    def open(self, path: str | Path, name: str | None = None, **options: Any) -> Dataset:
        """Open ``path`` (a leading ``~`` expanded) with the named loader, or the guessed one."""
        path = Path(path).expanduser()
        loader = self.get(name if name is not None else self.guess(path))
        return loader(path, **options)
