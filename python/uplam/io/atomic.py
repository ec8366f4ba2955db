"""Atomic writes: write a temporary file in the target folder, fsync, then rename over.

A crash or an error mid-write leaves the previous file intact and no partial file behind.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


@contextlib.contextmanager
def atomic_write(path: str | Path) -> Iterator[BinaryIO]:
    """Open a binary temporary file that replaces ``path`` when the block exits cleanly.

    As a plain ``open(path, "wb")`` would: a symbolic link is followed (the file it points to
    is replaced, the link stays), an existing file keeps its permissions, a new one gets
    0666 less the umask."""
    target = Path(path)
    if target.is_dir():
        raise IsADirectoryError(f"{target}: is a folder, expected a file path")
    if target.is_symlink():
        target = target.resolve()
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        existing: int | None = target.stat().st_mode & 0o7777
    except FileNotFoundError:
        existing = None
    fd, tmp = _create_temporary(target)
    try:
        if existing is not None:
            os.chmod(fd, existing)
        with os.fdopen(fd, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _create_temporary(target: Path) -> tuple[int, Path]:
    """A new file beside ``target``, opened for writing, with mode 0666 less the umask.

    The kernel applies the umask at creation: reading it needs ``os.umask``, which sets the
    process-wide mask for a moment, so files that other threads create meanwhile got 0666.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
    flags |= getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = target.parent / f".{target.name}.{secrets.token_hex(6)}.tmp"
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{target.parent}: no free name for a temporary file")


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_write(path) as handle:
        handle.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))
