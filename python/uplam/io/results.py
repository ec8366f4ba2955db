"""Run folders: ``results/<timestamp>/`` plus a ``latest`` link to the newest run."""

from __future__ import annotations

import contextlib
import os
from datetime import datetime
from pathlib import Path


class OutputFolderError(ValueError):
    """An output folder cannot be created or used (a file is in the way, no permission)."""


def prepare_output_dir(path: str | Path) -> Path:
    """Create the output folder ``path`` (and its parents) if needed; raises
    :class:`OutputFolderError` naming it when a file is in the way or it cannot be created."""
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputFolderError(f"{folder}: exists and is not a folder") from None
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise OutputFolderError(f"{folder}: cannot create this folder ({reason})") from None
    return folder


def create_run_dir(root: str | Path = "results", now: datetime | None = None) -> Path:
    """Create ``root/<YYYY-MM-DD_HH-MM-SS>`` (suffixed ``_1``, ``_2`` on a clash) and point
    ``root/latest`` at it. Returns the new folder."""
    base = Path(root)
    base.mkdir(parents=True, exist_ok=True)
    stamp = (now or datetime.now()).strftime("%Y-%m-%d_%H-%M-%S")
    run = base / stamp
    n = 0
    while True:
        try:
            run.mkdir()
            break
        except FileExistsError:
            n += 1
            run = base / f"{stamp}_{n}"
    update_latest_link(base, run)
    return run


def update_latest_link(root: Path, run: Path) -> None:
    """Atomically repoint ``root/latest`` (a relative symlink) at ``run``."""
    link = root / "latest"
    tmp = root / f".latest.{os.getpid()}.tmp"
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    try:
        tmp.symlink_to(run.name, target_is_directory=True)
        os.replace(tmp, link)
    except OSError:
        # File systems without symlinks get a text file naming the run instead.
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        if link.is_symlink() or link.is_file():
            link.unlink()
        if not link.exists():
            link.write_text(run.name + "\n", encoding="utf-8")
