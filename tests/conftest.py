"""Shared fixtures: the read-only ../shared folder (data, weights) next to the repository."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest
from hypothesis import settings
from hypothesis.database import DirectoryBasedExampleDatabase

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = (REPO_ROOT / ".." / "shared").resolve()


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """../shared, or skip when this checkout has none (e.g. a plain clone elsewhere)."""
    if not SHARED.is_dir():
        pytest.skip(f"../shared is absent ({SHARED}); the real KITTI data and weights live there")
    return SHARED


# Hypothesis keeps its example database in the repository whatever the working directory
# (by default it writes .hypothesis/ into the cwd), and prints a failing example's blob so
# that a CI failure can be replayed with @reproduce_failure.
settings.register_profile(
    "uplam",
    database=DirectoryBasedExampleDatabase(REPO_ROOT / ".hypothesis" / "examples"),
    print_blob=True,
)
settings.load_profile("uplam")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark what a test needs, so that ``-m "not shared"`` / ``-m "not torch"`` select
    truthfully: ``shared`` for tests that read ../shared, ``torch`` for tests in modules
    that import torch."""
    for item in items:
        if "shared_dir" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.shared)
        module = getattr(item, "module", None)
        if isinstance(getattr(module, "torch", None), ModuleType):
            item.add_marker(pytest.mark.torch)


@pytest.fixture(scope="session", autouse=True)
def _dask_scratch_in_tmp_path(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Dask workers' scratch space (``dask-scratch-space``, lock files) in pytest's temporary
    folder instead of the system one, where it would outlive the run."""
    try:
        import dask
    except ImportError:
        yield
        return
    with dask.config.set({"temporary-directory": str(tmp_path_factory.mktemp("dask"))}):
        yield
