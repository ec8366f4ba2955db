"""Atomic file writes and run folders."""

from uplam.io.atomic import atomic_write, atomic_write_bytes, atomic_write_text
from uplam.io.results import (
    OutputFolderError,
    RunFolder,
    check_output_dir,
    create_run_dir,
    discard_run_dir,
    first_missing_folder,
    prepare_output_dir,
)

__all__ = [
    "OutputFolderError",
    "RunFolder",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output_dir",
    "create_run_dir",
    "discard_run_dir",
    "first_missing_folder",
    "prepare_output_dir",
]
