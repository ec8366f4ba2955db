"""Reading ``.npz`` archives (numpy's ZIP of ``.npy`` members) that may be corrupt.

A damaged archive fails in many ways below numpy: ``zlib.error`` for a flipped bit in a
deflated member, ``NotImplementedError`` for a garbled compression method, a tokenizer error
for a garbled ``.npy`` header, ``MemoryError`` for a header that declares a huge shape.
:func:`read_npz` turns each of them into one :class:`NpzError` naming the file, reads only the
members asked for, refuses bytes after a member's array, and never unpickles. zipfile checks
each member's CRC-32 as the read reaches the member's end.
"""

from __future__ import annotations

import tokenize
import zipfile
import zlib
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

# what reading a damaged archive or member raises (numpy, zipfile, zlib)
NPZ_READ_ERRORS: tuple[type[BaseException], ...] = (
    zipfile.BadZipFile,
    zlib.error,
    OSError,
    EOFError,
    ValueError,
    NotImplementedError,
    MemoryError,
    SyntaxError,
    tokenize.TokenError,
    RecursionError,
)


class NpzError(ValueError):
    """An ``.npz`` archive is missing, not a ZIP file, or has an unreadable member."""


def check_readable(path: Path, error: type[Exception]) -> None:
    """Raise ``error`` naming ``path`` and the reason when the file cannot be opened (no
    permission, a folder): ``zipfile.is_zipfile`` would report such a file as no ZIP file."""
    try:
        with open(path, "rb"):
            pass
    except OSError as exc:
        raise error(f"{path}: cannot be read ({exc.strerror or exc})") from None


def read_npz(
    path: str | Path,
    names: Iterable[str] | None = None,
    *,
    min_bytes: Mapping[str, int] | None = None,
) -> dict[str, np.ndarray]:
    """The members ``names`` of the archive at ``path`` that it has (all when None).

    min_bytes: member -> the bytes its expected shape needs; a member whose uncompressed size
    in the ZIP directory is smaller is refused before numpy allocates its declared shape.
    """
    p = Path(path)
    if not p.is_file():
        raise NpzError(f"{p}: file is missing")
    check_readable(p, NpzError)
    try:
        if not zipfile.is_zipfile(p):
            # np.load would try it as a pickle and suggest allow_pickle=True
            raise NpzError(f"{p}: not a readable .npz archive (not a ZIP file)")
        with zipfile.ZipFile(p) as zf:
            members = {
                info.filename.removesuffix(".npy"): info
                for info in zf.infolist()
                if info.filename.endswith(".npy")
            }
            for name, needed in (min_bytes or {}).items():
                if name in members and members[name].file_size < needed:
                    raise NpzError(
                        f"{p}: member {name} holds {members[name].file_size} bytes, its shape "
                        f"needs {needed}: truncated or corrupt"
                    )
            wanted = list(members) if names is None else [n for n in names if n in members]
            out = {}
            for name in wanted:
                with zf.open(members[name]) as member:
                    out[name] = np.lib.format.read_array(member, allow_pickle=False)
                    # nothing may follow the array (a member of another length than its
                    # header says is damaged)
                    if member.read(1):
                        raise NpzError(f"{p}: member {name} has bytes after its array")
            return out
    except NpzError:
        raise
    except NPZ_READ_ERRORS as exc:
        raise NpzError(
            f"{p}: not a readable .npz archive, truncated or corrupt ({type(exc).__name__}: {exc})"
        ) from exc
