"""Opening input files that users share: only regular files, and only up to a size limit.

A path that users hand over (a drive folder, a map file, a tile store, a config, a checkpoint)
may name a FIFO (``open`` waits for a writer forever), a device such as ``/dev/zero`` (a read
never ends) or a sparse file of gigabytes (a whole-file read exhausts memory). The functions
here open with ``O_NONBLOCK`` (a FIFO opens at once instead of waiting), ``fstat`` the open
descriptor (what is checked is what is read), refuse anything but a regular file, and refuse a
file above the caller's limit before reading a byte of it. Symbolic links to regular files
are followed as before.

Errors: a non-regular file or one above the limit raises ``error(message)`` (the caller's
error type, or a callable that builds one) with a message naming the file; a folder raises
:class:`IsADirectoryError` and a missing file :class:`FileNotFoundError`, like ``open``, so
that callers keep their own wording for those; other ``OSError`` s pass through unchanged.
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

# reads past the size fstat reported (a file still being appended to, a procfs file that
# reports 0 bytes) go in chunks of this size, so that a large limit never allocates itself
_CHUNK_BYTES = 16 * 2**20

ErrorFactory = Callable[[str], Exception]


def file_kind(mode: int) -> str:
    """What a ``st_mode`` describes, as the words of an error message ("a FIFO", ...)."""
    kinds = (
        (stat.S_ISREG, "a regular file"),
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    )
    return next((name for test, name in kinds if test(mode)), "a special file")


def format_bytes(size: int) -> str:
    """``size`` bytes for a message: exact below 1 MiB, else in binary units (MiB, GiB)."""
    if size < 2**20:
        return f"{size:,} bytes"
    unit, scale = next(u for u in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)) if size >= u[1])
    return f"{size / scale:.1f} {unit}"


def _check_mode(path: Path, st: os.stat_result, error: ErrorFactory) -> None:
    if stat.S_ISREG(st.st_mode):
        return
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
    raise error(f"{path}: not a regular file ({file_kind(st.st_mode)})")


def _check_size(path: Path, size: int, max_bytes: int, what: str, error: ErrorFactory) -> None:
    if size > max_bytes:
        raise error(
            f"{path}: {format_bytes(size)}, more than a {what} can hold (at most "
            f"{format_bytes(max_bytes)}); not a {what}, or a sparse or damaged file"
        )


def check_regular(path: str | Path, error: ErrorFactory = ValueError) -> os.stat_result:
    """``stat`` of ``path`` (symbolic links followed) when it is a regular file; raises
    ``error`` for a FIFO, device or socket, ``IsADirectoryError`` for a folder and
    ``FileNotFoundError`` when it is missing. Opens nothing."""
    p = Path(path)
    st = os.stat(p)
    _check_mode(p, st, error)
    return st


def open_regular(
    path: str | Path, max_bytes: int, what: str, error: ErrorFactory = ValueError
) -> BinaryIO:
    """``path`` opened for binary reading, after checking that it is a regular file of at most
    ``max_bytes`` bytes (``what`` names the kind of file in the message, e.g. "config file").

    Raises ``error`` for anything else (see the module docstring). The returned file is
    positioned at 0; reading it to its end reads at most what ``fstat`` reported, plus what
    a writer appends meanwhile (:func:`read_regular_bytes` bounds that too).
    """
    p = Path(path)
    # a device's open can act (a tape rewinds, a watchdog arms): look before opening
    check_regular(p, error)

    # O_NONBLOCK: a FIFO swapped in after the stat opens at once instead of waiting for a
    # writer; on a regular file the flag changes nothing
    def opener(name: str | bytes, flags: int) -> int:
        return os.open(name, flags | getattr(os, "O_NONBLOCK", 0))

    handle = open(p, "rb", opener=opener)  # noqa: SIM115 (returned to the caller)
    try:
        st = os.fstat(handle.fileno())
        _check_mode(p, st, error)
        _check_size(p, st.st_size, max_bytes, what, error)
    except BaseException:
        handle.close()
        raise
    return handle


def read_regular_bytes(
    path: str | Path, max_bytes: int, what: str, error: ErrorFactory = ValueError
) -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes`` of them (see
    :func:`open_regular`); a file that grows past the limit while it is read raises
    ``error`` too."""
    p = Path(path)
    with open_regular(p, max_bytes, what, error) as handle:
        size = os.fstat(handle.fileno()).st_size
        # one read of the reported size (+1 to see whether more follows) in the usual case
        parts = [handle.read(min(size, max_bytes) + 1)]
        total = len(parts[0])
        while total <= max_bytes and len(parts[-1]) > 0 and total > size:
            parts.append(handle.read(min(_CHUNK_BYTES, max_bytes + 1 - total)))
            total += len(parts[-1])
        if total > max_bytes:
            _check_size(p, total, max_bytes, what, error)
    return b"".join(parts) if len(parts) > 1 else parts[0]


def read_regular_text(
    path: str | Path,
    max_bytes: int,
    what: str,
    error: ErrorFactory = ValueError,
    encoding: str = "utf-8",
) -> str:
    """The text of the regular file ``path`` (at most ``max_bytes`` bytes, see
    :func:`read_regular_bytes`), decoded with ``encoding`` (``UnicodeDecodeError`` passes
    through). Line endings are kept as they are (what ``newline=""`` gives, e.g. for csv)."""
    return read_regular_bytes(path, max_bytes, what, error).decode(encoding)


def read_text_or_pipe(
    path: str | Path,
    max_bytes: int,
    what: str,
    error: ErrorFactory = ValueError,
    encoding: str = "utf-8",
) -> str:
    """The text of ``path`` when it is a regular file (:func:`read_regular_text`) or a pipe
    (``--config <(...)``, process substitution: read in blocking mode, as ``cat`` would, up
    to ``max_bytes``); devices and other special files raise ``error`` as there. For the
    files a user names on the command line (a config, a drive list), not for files inside
    shared data, where a FIFO would only make a reader wait."""
    p = Path(path)
    st = os.stat(p)
    if not stat.S_ISFIFO(st.st_mode):
        return read_regular_text(p, max_bytes, what, error, encoding)
    with open(p, "rb") as handle:
        data = handle.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise error(f"{p}: more than {format_bytes(max_bytes)} from a pipe; not a {what}")
    return data.decode(encoding)
