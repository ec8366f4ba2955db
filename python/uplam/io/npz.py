"""Reading ``.npz`` archives (numpy's ZIP of ``.npy`` members) that may be corrupt.

A damaged archive fails in many ways below numpy: ``zlib.error`` for a flipped bit in a
deflated member, ``NotImplementedError`` for a garbled compression method, a tokenizer error
for a garbled ``.npy`` header, ``MemoryError`` for a header that declares a huge shape.
:func:`read_npz` turns each of them into one :class:`NpzError` naming the file, reads only the
members asked for, refuses bytes after a member's array, and never unpickles. zipfile checks
each member's CRC-32 as the read reaches the member's end.

A shared archive may also be a bomb: a ``.npy`` header declaring a huge shape over a few bytes,
or a huge array of zeros that deflates a thousandfold. Each member's ``.npy`` header is parsed
first and checked against the size the ZIP directory gives and against what the caller expects
(:class:`MemberSpec`: shape, dtype, byte budget); only then is the array allocated and decoded.
"""

from __future__ import annotations

import math
import tokenize
import zipfile
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, BinaryIO

import numpy as np

from uplam.io.files import ErrorFactory, open_regular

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


# the largest archive opened: far above any drive file or map (a 4 GB map file is legal); it
# stops a sparse or endless file, not a big map
NPZ_MAX_BYTES = 64 * 2**30


class NpzError(ValueError):
    """An ``.npz`` archive is missing, not a ZIP file, or has an unreadable member."""


@dataclass(frozen=True)
class MemberSpec:
    """What a caller expects of one member, checked on its ``.npy`` header before decoding.

    shape: the dimensions, None for a free one (the whole field None: any shape); kinds: the
    accepted ``dtype.kind`` letters (e.g. ``"f"``, ``"biu"``; None: any); dtype: the exact
    dtype string (e.g. ``"<i8"``; None: any); max_bytes: the most bytes the decoded array may
    take (None: no budget beyond the shape).
    """

    shape: tuple[int | None, ...] | None = None
    kinds: str | None = None
    dtype: str | None = None
    max_bytes: int | None = None

    def describe(self) -> str:
        """The expected shape as text, ``N`` for a free dimension."""
        if self.shape is None:
            return "any shape"
        dims = ["N" if d is None else str(d) for d in self.shape]
        return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


# the most bytes of a member's array read at a time
READ_PIECE_BYTES = 16 << 20
_KIND_NAMES = {"b": "bool", "i": "signed integer", "u": "unsigned integer", "f": "float"}


def _kinds_text(kinds: str) -> str:
    """``"fi"`` -> ``"a float or signed integer array"``."""
    names = [_KIND_NAMES.get(k, repr(k)) for k in kinds]
    text = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]
    return f"a {text} array"


class _Counted:
    """A read-only stream that counts the bytes read (the ``.npy`` header's length)."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.stream = stream
        self.count = 0

    def read(self, size: int = -1) -> bytes:
        data = self.stream.read(size)
        self.count += len(data)
        return data


def _check_member(
    p: Path, name: str, shape: tuple[int, ...], dtype: np.dtype, spec: MemberSpec | None
) -> int:
    """The decoded bytes of a member whose header declares ``shape`` and ``dtype``; NpzError
    when that is not what ``spec`` expects."""
    where = f"{p}: member {name}"
    if dtype.hasobject:
        # numpy would unpickle such an array; a shared file may run code that way
        raise NpzError(f"{where} holds Python objects (dtype {dtype}), which are never unpickled")
    if any(d < 0 for d in shape):
        raise NpzError(f"{where} has a negative dimension in its header shape {shape}")
    if spec is not None:
        if spec.dtype is not None and dtype.str != spec.dtype:
            raise NpzError(f"{where}: expected dtype {spec.dtype}, got {dtype.str} (.npy header)")
        if spec.kinds is not None and dtype.kind not in spec.kinds:
            raise NpzError(
                f"{where}: expected {_kinds_text(spec.kinds)}, got {dtype} (.npy header)"
            )
        if spec.shape is not None and (
            len(shape) != len(spec.shape)
            or any(
                want is not None and want != got
                for want, got in zip(spec.shape, shape, strict=True)
            )
        ):
            raise NpzError(f"{where}: expected shape {spec.describe()}, got {shape} (.npy header)")
    nbytes = math.prod(shape) * dtype.itemsize
    if spec is not None and spec.max_bytes is not None and nbytes > spec.max_bytes:
        raise NpzError(
            f"{where} declares shape {shape} of {dtype} ({nbytes} bytes decoded), more than "
            f"the {spec.max_bytes} bytes expected; refused before decoding"
        )
    return nbytes


def _read_member(
    p: Path, zf: zipfile.ZipFile, info: zipfile.ZipInfo, name: str, spec: MemberSpec | None
) -> np.ndarray:
    """Decode one ``.npy`` member: header first, checked, then exactly the bytes it declares."""
    with zf.open(info) as member:
        counted = _Counted(member)
        version = np.lib.format.read_magic(counted)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(counted)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(counted)
        else:
            raise NpzError(f"{p}: member {name} is .npy format version {version}, not 1.0 or 2.0")
        nbytes = _check_member(p, name, shape, dtype, spec)
        # the ZIP directory's size bounds what zipfile yields: a header claiming more is a
        # truncated member, and is refused before numpy allocates the claimed shape
        size = counted.count + nbytes
        if size > info.file_size:
            raise NpzError(
                f"{p}: member {name} declares shape {shape} of {dtype} ({nbytes} bytes) but "
                f"holds {info.file_size - counted.count}: truncated or corrupt"
            )
        if size < info.file_size:
            raise NpzError(f"{p}: member {name} has bytes after its array")
        flat = np.empty(math.prod(shape), dtype=dtype)
        raw = flat.view(np.uint8) if nbytes else np.zeros(0, np.uint8)
        filled = 0
        while filled < nbytes:
            # in pieces of at most 16 MiB: the array is the only full-size buffer
            piece = member.read(min(nbytes - filled, READ_PIECE_BYTES))
            if not piece:
                raise EOFError(f"member {name} ends after {filled} of {nbytes} array bytes")
            raw[filled : filled + len(piece)] = np.frombuffer(piece, np.uint8)
            filled += len(piece)
        # nothing may follow the array (this read also reaches the member's end, where
        # zipfile checks the CRC-32)
        if member.read(1):
            raise NpzError(f"{p}: member {name} has bytes after its array")
    if fortran:
        return flat.reshape(shape[::-1]).transpose()
    return flat.reshape(shape)


def open_archive(
    path: Path,
    error: ErrorFactory,
    *,
    what: str = ".npz archive",
    max_bytes: int = NPZ_MAX_BYTES,
    missing: str = "file is missing",
) -> BinaryIO:
    """``path`` opened for reading when it is a regular file of at most ``max_bytes`` bytes
    (:func:`uplam.io.files.open_regular`: no FIFO, device or folder); else ``error`` naming
    the file and the reason (``missing`` for a file that is not there)."""
    try:
        return open_regular(path, max_bytes, what, error)
    except FileNotFoundError:
        raise error(f"{path}: {missing}") from None
    except OSError as exc:
        raise error(f"{path}: cannot be read ({exc.strerror or exc})") from None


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
    expect: Mapping[str, MemberSpec] | None = None,
) -> dict[str, np.ndarray]:
    """The members ``names`` of the archive at ``path`` that it has (all when None).

    min_bytes: member -> the bytes its expected shape needs; a member (read or not) whose
    uncompressed size in the ZIP directory is smaller is refused before anything is decoded.
    expect: member -> what its ``.npy`` header must declare (:class:`MemberSpec`), checked
    before the member's array is allocated; members without an entry get only the checks
    every member gets (no objects, the header's size within the ZIP directory's).
    """
    p = Path(path)
    handle = open_archive(p, NpzError)
    try:
        if not zipfile.is_zipfile(handle):
            # np.load would try it as a pickle and suggest allow_pickle=True
            raise NpzError(f"{p}: not a readable .npz archive (not a ZIP file)")
        with zipfile.ZipFile(handle) as zf:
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
                spec = None if expect is None else expect.get(name)
                out[name] = _read_member(p, zf, members[name], name, spec)
            return out
    except NpzError:
        raise
    except NPZ_READ_ERRORS as exc:
        raise NpzError(
            f"{p}: not a readable .npz archive, truncated or corrupt ({type(exc).__name__}: {exc})"
        ) from exc
    finally:
        handle.close()
