"""Small array checks shared by the data model: every message names the argument."""

from __future__ import annotations

import operator
import re
from collections.abc import Sequence

import numpy as np

from uplam import _core


def as_array(
    value: object,
    name: str,
    shape: Sequence[int | None],
    dtype: np.dtype | type,
    *,
    shape_text: str | None = None,
    copy: bool = False,
) -> np.ndarray:
    """Return ``value`` as a C-contiguous array of ``dtype``, checked against ``shape``.

    ``None`` in ``shape`` accepts any size on that axis. Numeric values are cast to ``dtype``
    (e.g. float64 points become float32); a non-numeric value, a wrong shape or a cast that
    would change values (a fraction or NaN into integers, an integer outside the target's
    range, a finite value beyond float32) raises ``ValueError`` naming ``name``.
    """
    text = shape_text or "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
    try:
        source = np.asarray(value)
        _check_lossless_cast(source, np.dtype(dtype), name)  # before the cast: no NaN warnings
        arr = np.array(source, dtype=dtype, copy=True) if copy else np.asarray(source, dtype=dtype)
    except LossyCastError:
        raise
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected an array of shape {text} ({exc})") from exc
    if arr.ndim != len(shape) or any(
        s is not None and s != g for s, g in zip(shape, arr.shape, strict=True)
    ):
        raise ValueError(f"{name}: expected shape {text}, got {arr.shape}")
    return np.ascontiguousarray(arr)


# A plain decimal number as text files of poses and calibrations write it; Python's float()
# takes more (nan, inf, 1_0, non-ASCII digits), none of which such a file means.
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def decimal_numbers(tokens: Sequence[str]) -> list[float]:
    """The finite plain decimal numbers ``tokens`` spell; ValueError naming the first that is
    not one (``nan``, ``inf``, ``1_0``, ``1e999``, words)."""
    out = []
    for token in tokens:
        value = float(token) if _DECIMAL.fullmatch(token) else float("nan")
        if not np.isfinite(value):
            raise ValueError(f"not a finite decimal number: {token!r}")
        out.append(value)
    return out


class LossyCastError(ValueError):
    """A cast to the expected dtype would change values."""


def _check_lossless_cast(source: np.ndarray, target: np.dtype, name: str) -> None:
    """Raise ValueError when casting ``source`` to ``target`` would change a value."""
    if target.kind in "biufc" and _holds_text(source):
        # numpy casts text to numbers as it parses it ('7' -> 7) and any non-empty text to True
        raise LossyCastError(f"{name}: expected numbers, got {source.dtype.name} values")
    if source.dtype == target or source.size == 0 or source.dtype.kind not in "biuf":
        return  # nothing to cast, or left to numpy (which raises for other non-numeric input)
    if target.kind in "iu":
        if source.dtype.kind == "f" and (
            not np.all(np.isfinite(source)) or not np.all(source == np.round(source))
        ):
            raise LossyCastError(f"{name}: expected integer values, got NaN, inf or fractions")
        info = np.iinfo(target)
        low, high = source.min(), source.max()
        if low < info.min or high > info.max:
            raise LossyCastError(
                f"{name}: values {low}..{high} do not fit {target.name} ({info.min}..{info.max})"
            )
    elif target.kind == "b" and source.dtype.kind != "b":
        if not np.all((source == 0) | (source == 1)):
            raise LossyCastError(f"{name}: expected booleans (0 or 1)")
    elif (
        target.kind == "f" and source.dtype.kind == "f" and target.itemsize < source.dtype.itemsize
    ):
        with np.errstate(over="ignore"):
            overflow = np.isfinite(source) & ~np.isfinite(source.astype(target))
        if np.any(overflow):
            raise LossyCastError(f"{name}: finite values beyond the {target.name} range")


def _holds_text(source: np.ndarray) -> bool:
    """Strings, bytes, raw records or dates, or an object array holding any of them."""
    if source.dtype.kind in "USVMm":
        return True
    if source.dtype.kind == "O":
        return any(isinstance(v, str | bytes) for v in source.flat)
    return False


def as_pose(value: object, name: str) -> np.ndarray:
    """A (4, 4) float64 rigid transform with a finite, orthonormal rotation block (``R R^T``
    within 1e-5 of the identity, det R > 0; the last row within 1e-9 of [0, 0, 0, 1], which
    comes back exact, as the compiled core requires). Always a new array."""
    # the check is the compiled core's (one rule for both layers); a numpy array that needs no
    # conversion skips as_array, whose dozen numpy calls cost up to 0.1 ms with cold caches
    # (once per frame of map building)
    if not (
        type(value) is np.ndarray
        and value.dtype == np.float64
        and value.shape == (4, 4)
        and value.flags.c_contiguous
    ):
        value = as_array(value, name, (4, 4), np.float64)
    return _core.checked_rigid_pose(value, name)


def as_integer(value: object, name: str, *, minimum: int | None = None) -> int:
    """An int (or numpy integer, or an integral float such as 5.0) >= ``minimum``; a bool,
    a string or a fraction raises ValueError naming the argument."""
    if isinstance(value, bool | np.bool_) or not isinstance(
        value, int | float | np.integer | np.floating
    ):
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    if isinstance(value, float | np.floating) and not float(value).is_integer():
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    out = int(value)
    if minimum is not None and out < minimum:
        raise ValueError(f"{name}: must be >= {minimum}, got {out}")
    return out


def as_seed(value: object, name: str) -> np.random.Generator:
    """A ``numpy.random.Generator`` as given, or one seeded with an integer >= 0."""
    if isinstance(value, np.random.Generator):
        return value
    if isinstance(value, float | np.floating):
        raise ValueError(f"{name}: expected an integer seed or a numpy Generator, got {value!r}")
    return np.random.default_rng(as_integer(value, name, minimum=0))


def sequence_index(index: object, length: int, what: str) -> int:
    """``index`` (negative counts from the end, as for a list) as a position in
    ``0 .. length - 1``; IndexError beyond, TypeError for a non-integer as lists raise."""
    i = operator.index(index)  # type: ignore[arg-type]
    position = i + length if i < 0 else i
    if not 0 <= position < length:
        raise IndexError(f"frame index {i} out of range for {what} of {length} frames")
    return position


def readonly(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr
