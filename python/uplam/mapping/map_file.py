"""Map files: one ZIP archive (``.npz``-compatible) with a JSON header and ``.npy`` arrays.

Layout (format ``uplam-panoptic-map``, version 1; full description in docs/map-format.md):

- ``header.json``: format, version, grid (resolution, tile size), taxonomy, quantization,
  landmark settings, and for every array its dtype and shape.
- ``tiles/coords.npy`` (T, 2) int64 tile coordinates (tx, ty), sorted by (ty, tx);
  ``tiles/offsets.npy`` (T + 1,) int64: the cells of tile t are rows offsets[t]:offsets[t+1].
- ``cells/*.npy``: the raw cell state (see :class:`RawCells`) grouped by tile, rows within a
  tile sorted by (iy, ix) — one contiguous block per tile, ready for a chunked store.
- ``landmarks/*.npy``: ids, class ids, point sums, point counts, observations, centers.

Arrays are read without pickle, each member's ``.npy`` header checked against the JSON
header's counts before its array is allocated, small arrays (the tile index) first. Writing is
atomic (temporary file + rename): an interrupted save leaves the previous file intact. Reading
checks format, version, dtypes, shapes and every cell value and raises :class:`MapFormatError`
on anything wrong, including a truncated or corrupt archive.
"""

from __future__ import annotations

import json
import math
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from uplam import __version__
from uplam.classes import ClassTaxonomy
from uplam.io.atomic import atomic_write
from uplam.io.npz import (
    NPZ_READ_ERRORS,
    MemberSpec,
    NpzError,
    open_archive,
    read_npz,
)
from uplam.mapping.landmarks import LandmarkData
from uplam.mapping.panoptic_map import RAW_FIELDS, PanopticMap, RawCells
from uplam.mapping.quantization import (
    ALPHA_MAX,
    EVIDENCE_FRAC_BITS,
    LOG_ODDS_FRAC_BITS,
    LOG_ODDS_MAX,
    MAX_CELL_COUNT,
)

MAP_FORMAT = "uplam-panoptic-map"
MAP_FORMAT_VERSION = 2
HEADER_NAME = "header.json"
# the compiled grid's largest tile edge (cells)
MAX_TILE_SIZE = 1024
# a header is a few kB (arrays, taxonomy, options); a bigger one is refused unread
MAX_HEADER_BYTES = 16 << 20
OLD_VERSION_REASON = (
    "format version 1 holds log-odds sums of float32 softmax probabilities, capped at 16.6 per "
    "measurement (version 2 sums the log-odds computed from the logits); rebuild the map "
    "from its drive with this uplam"
)


class MapFormatError(ValueError):
    """A map file is missing, truncated, corrupt, of another format or an unknown version."""


def quantization() -> dict[str, Any]:
    """The fixed-point parameters a map file (or tile store) was written with."""
    return {
        "evidence_frac_bits": EVIDENCE_FRAC_BITS,
        "alpha_max": ALPHA_MAX,
        "log_odds_frac_bits": LOG_ODDS_FRAC_BITS,
        "log_odds_max": LOG_ODDS_MAX,
        "max_cell_count": MAX_CELL_COUNT,
    }


def _tile_order(raw: RawCells, tile_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row permutation grouping cells by tile, tile coordinates and offsets."""
    tx = np.floor_divide(raw.ix, tile_size)
    ty = np.floor_divide(raw.iy, tile_size)
    order = np.lexsort((raw.ix, raw.iy, tx, ty))
    tx, ty = tx[order], ty[order]
    if order.size == 0:
        return order, np.zeros((0, 2), np.int64), np.zeros(1, np.int64)
    starts = np.flatnonzero(np.r_[True, (np.diff(tx) != 0) | (np.diff(ty) != 0)])
    coords = np.stack([tx[starts], ty[starts]], axis=1).astype(np.int64)
    offsets = np.r_[starts, order.size].astype(np.int64)
    return order, coords, offsets


def map_arrays(panoptic_map: PanopticMap) -> dict[str, np.ndarray]:
    """Every array of the file of ``panoptic_map``, by member name (without ``.npy``)."""
    raw = panoptic_map.raw_cells()
    order, coords, offsets = _tile_order(raw, panoptic_map.tile_size)
    arrays: dict[str, np.ndarray] = {"tiles/coords": coords, "tiles/offsets": offsets}
    for name in RAW_FIELDS:
        arrays[f"cells/{name}"] = np.ascontiguousarray(getattr(raw, name)[order])
    lm = panoptic_map.landmark_data
    arrays.update(
        {
            "landmarks/ids": lm.ids,
            "landmarks/class_ids": lm.class_ids,
            "landmarks/point_sums": lm.point_sums,
            "landmarks/num_points": lm.num_points,
            "landmarks/observations": lm.observations,
            "landmarks/centers": lm.centers.reshape(-1, 3),
        }
    )
    return arrays


def map_header(panoptic_map: PanopticMap, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    tax = panoptic_map.taxonomy
    return {
        "format": MAP_FORMAT,
        "version": MAP_FORMAT_VERSION,
        "created_by": f"uplam {__version__}",
        "resolution_m": panoptic_map.resolution,
        "tile_size_cells": panoptic_map.tile_size,
        "num_classes": tax.num_classes,
        "taxonomy": tax.to_records(with_ids=True),
        "quantization": quantization(),
        "latest_order": "timestamp, then larger S = sum(alpha), then alpha bit pattern",
        "instance_rule": "smallest landmark id among the landmarks whose points hit the cell",
        "landmarks": {"track_radius_m": panoptic_map.track_radius_m},
        "num_cells": panoptic_map.num_cells,
        "num_tiles": int(arrays["tiles/coords"].shape[0]),
        "num_landmarks": int(arrays["landmarks/ids"].shape[0]),
        "arrays": {
            name: {"dtype": arr.dtype.str, "shape": list(arr.shape)} for name, arr in arrays.items()
        },
    }


def save_map(panoptic_map: PanopticMap, path: str | Path) -> Path:
    """Write ``panoptic_map`` to ``path`` atomically (see the module docstring)."""
    target = Path(path)
    arrays = map_arrays(panoptic_map)
    header = map_header(panoptic_map, arrays)
    with (
        atomic_write(target) as handle,
        zipfile.ZipFile(handle, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf,
    ):
        # a fixed entry time (as numpy's members have), so that the same map gives the same bytes
        entry = zipfile.ZipInfo(HEADER_NAME, date_time=(1980, 1, 1, 0, 0, 0))
        zf.writestr(entry, json.dumps(header, indent=2), compress_type=zipfile.ZIP_DEFLATED)
        for name, arr in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.ascontiguousarray(arr), allow_pickle=False)
    return target


def read_header(path: str | Path) -> dict[str, Any]:
    """The JSON header of a map file (checks that it is a map file of a known version).

    Only a regular file (symbolic links followed) of at most
    :data:`~uplam.io.npz.NPZ_MAX_BYTES` (64 GiB) is opened: a FIFO, device or folder raises
    :class:`MapFormatError` naming what it is."""
    p = Path(path)
    # a regular file only: a FIFO would block the open, a device would be read forever
    handle = open_archive(p, MapFormatError, what="map file", missing="no such map file")
    try:
        with zipfile.ZipFile(handle) as zf:
            size = zf.getinfo(HEADER_NAME).file_size
            if size > MAX_HEADER_BYTES:
                raise MapFormatError(
                    f"{p}: {HEADER_NAME} holds {size} bytes; a map header is a few kB "
                    f"(at most {MAX_HEADER_BYTES} are read)"
                )
            raw = zf.read(HEADER_NAME)
    except KeyError:
        raise MapFormatError(f"{p}: not a uplam map file (no {HEADER_NAME})") from None
    except MapFormatError:
        raise
    except NPZ_READ_ERRORS as exc:
        raise MapFormatError(f"{p}: not a readable map file, truncated or corrupt ({exc})") from exc
    finally:
        handle.close()
    try:
        header = json.loads(raw.decode("utf-8"))
    except RecursionError:
        raise MapFormatError(f"{p}: {HEADER_NAME} is not valid JSON (nested too deeply)") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MapFormatError(f"{p}: {HEADER_NAME} is not valid JSON ({exc})") from exc
    except ValueError:
        # int(): a literal of more than sys.get_int_max_str_digits() digits
        raise MapFormatError(
            f"{p}: {HEADER_NAME} is not valid JSON (an integer of more than "
            f"{sys.get_int_max_str_digits()} digits)"
        ) from None
    if not isinstance(header, dict) or header.get("format") != MAP_FORMAT:
        raise MapFormatError(f"{p}: not a {MAP_FORMAT} file")
    version = header.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise MapFormatError(f"{p}: invalid format version {version!r}")
    if version > MAP_FORMAT_VERSION:
        raise MapFormatError(
            f"{p}: format version {version} was written by a newer uplam; this uplam "
            f"({__version__}) reads versions up to {MAP_FORMAT_VERSION}"
        )
    if version < MAP_FORMAT_VERSION:
        raise MapFormatError(f"{p}: {OLD_VERSION_REASON}")
    return header


def _require(header: dict[str, Any], key: str, kind: type | tuple[type, ...], p: Path) -> Any:
    value = header.get(key)
    if not isinstance(value, kind) or isinstance(value, bool):
        raise MapFormatError(f"{p}: header field {key!r} is missing or malformed")
    return value


def load_map(path: str | Path) -> PanopticMap:
    """Read a map file written by :func:`save_map`; raises :class:`MapFormatError`."""
    p = Path(path)
    header = read_header(p)
    resolution = float(_require(header, "resolution_m", (int, float), p))
    tile_size = int(_require(header, "tile_size_cells", int, p))
    if not 1 <= tile_size <= MAX_TILE_SIZE:
        raise MapFormatError(f"{p}: tile_size_cells must be 1..{MAX_TILE_SIZE}, got {tile_size}")
    k = int(_require(header, "num_classes", int, p))
    landmark_options = header.get("landmarks", {})
    radius = (
        landmark_options.get("track_radius_m", 0.5) if isinstance(landmark_options, dict) else None
    )
    if (
        not isinstance(radius, int | float)
        or isinstance(radius, bool)
        or not math.isfinite(float(radius))
        or radius <= 0
    ):
        raise MapFormatError(f"{p}: header field landmarks.track_radius_m must be a number > 0")
    if header.get("quantization") != quantization():
        raise MapFormatError(
            f"{p}: quantization {header.get('quantization')} differs from this uplam's "
            f"{quantization()}"
        )
    try:
        taxonomy = ClassTaxonomy.from_records(header["taxonomy"])
    except (KeyError, TypeError, ValueError) as exc:
        raise MapFormatError(f"{p}: malformed taxonomy in the header ({exc})") from exc
    if taxonomy.num_classes != k:
        raise MapFormatError(f"{p}: taxonomy has {taxonomy.num_classes} classes, header says {k}")
    specs = header.get("arrays")
    if not isinstance(specs, dict):
        raise MapFormatError(f"{p}: header lists no arrays")
    m = int(_require(header, "num_cells", int, p))
    n_tiles = int(_require(header, "num_tiles", int, p))
    n_lm = int(_require(header, "num_landmarks", int, p))
    expected: dict[str, tuple[str, tuple[int, ...]]] = {
        "tiles/coords": ("<i8", (n_tiles, 2)),
        "tiles/offsets": ("<i8", (n_tiles + 1,)),
        "cells/ix": ("<i8", (m,)),
        "cells/iy": ("<i8", (m,)),
        "cells/counts": ("<u4", (m,)),
        "cells/evidence": ("<u8", (m, k)),
        "cells/log_odds": ("<i8", (m, k)),
        "cells/latest_alpha": ("<f4", (m, k)),
        "cells/latest_timestamp": ("<f8", (m,)),
        "cells/instances": ("<i4", (m,)),
        "landmarks/ids": ("<i8", (n_lm,)),
        "landmarks/class_ids": ("|u1", (n_lm,)),
        "landmarks/point_sums": ("<f8", (n_lm, 3)),
        "landmarks/num_points": ("<i8", (n_lm,)),
        "landmarks/observations": ("<i8", (n_lm,)),
        "landmarks/centers": ("<f8", (n_lm, 3)),
    }
    for name, (dtype, shape) in expected.items():
        if specs.get(name) != {"dtype": dtype, "shape": list(shape)}:
            raise MapFormatError(
                f"{p}: header lists array {name} as {specs.get(name)!r}, expected "
                f"{{'dtype': {dtype!r}, 'shape': {list(shape)}}}"
            )
    # every tile holds at least one cell (and at most tile_size^2, checked on tiles/offsets
    # before the cell arrays are decoded)
    if not 0 <= n_tiles <= m or n_lm < 0:
        raise MapFormatError(
            f"{p}: header says {m} cells in {n_tiles} tiles and {n_lm} landmarks (each tile "
            "holds at least one cell; no count is negative)"
        )
    needed = {
        name: np.dtype(dtype).itemsize * math.prod(shape)
        for name, (dtype, shape) in expected.items()
    }
    # each member's .npy header must declare exactly what the JSON header lists (so its decoded
    # size is the budget the header's counts give), and the arrays are decoded small first:
    # the tile index, then the cell coordinates, then the K-wide cell arrays, each stage
    # checked before the next is allocated
    specs_of = {
        name: MemberSpec(shape=shape, dtype=dtype, max_bytes=needed[name])
        for name, (dtype, shape) in expected.items()
    }
    stages = (
        ("tiles/coords", "tiles/offsets"),
        ("cells/ix", "cells/iy"),
        tuple(
            name
            for name in expected
            if not name.startswith("tiles/") and name not in ("cells/ix", "cells/iy")
        ),
    )
    arrays: dict[str, np.ndarray] = {}
    for number, stage in enumerate(stages):
        try:
            # the ZIP directory's sizes of all members are checked with the first stage
            arrays.update(
                read_npz(p, stage, min_bytes=needed if number == 0 else None, expect=specs_of)
            )
        except NpzError as exc:
            raise MapFormatError(str(exc)) from exc
        missing = [name for name in stage if name not in arrays]
        if missing:
            raise MapFormatError(f"{p}: array {missing[0]} is missing")
        if number == 0:
            _check_tile_index(p, arrays["tiles/coords"], arrays["tiles/offsets"], tile_size, m)
        elif number == 1:
            _check_cell_tiles(p, arrays, tile_size)

    raw = RawCells(**{name: arrays[f"cells/{name}"] for name in RAW_FIELDS})
    try:
        landmarks = LandmarkData(
            ids=arrays["landmarks/ids"],
            class_ids=arrays["landmarks/class_ids"],
            point_sums=arrays["landmarks/point_sums"],
            num_points=arrays["landmarks/num_points"],
            observations=arrays["landmarks/observations"],
        )
        if n_lm and not np.allclose(
            landmarks.centers, arrays["landmarks/centers"], rtol=1e-9, atol=1e-9
        ):
            raise ValueError("landmarks/centers: disagree with point_sums / num_points")
        if n_lm and int(landmarks.class_ids.max()) >= k:
            raise ValueError("landmarks/class_ids: class id beyond the taxonomy")
        stuff = [c for c in np.unique(landmarks.class_ids) if int(c) not in taxonomy.thing_ids]
        if stuff:
            raise ValueError(f"landmarks/class_ids: class {stuff[0]} is not a thing class")
        return PanopticMap.from_raw_cells(
            raw, taxonomy, resolution, tile_size, landmarks, track_radius_m=float(radius)
        )
    except ValueError as exc:
        raise MapFormatError(f"{p}: invalid content ({exc})") from exc


def _check_tile_index(
    p: Path, coords: np.ndarray, offsets: np.ndarray, tile_size: int, m: int
) -> None:
    """The tile index partitions the ``m`` cells into tiles of at most tile_size^2 cells,
    sorted by (ty, tx) without repeats (checked before the cell arrays are decoded)."""
    sizes = np.diff(offsets)
    if offsets[0] != 0 or offsets[-1] != m or (m > 0 and np.any(sizes <= 0)):
        raise MapFormatError(f"{p}: tiles/offsets do not partition the {m} cells")
    if np.any(sizes > tile_size**2):
        raise MapFormatError(
            f"{p}: tiles/offsets give a tile more than {tile_size} x {tile_size} cells"
        )
    tx, ty = coords[:, 0], coords[:, 1]
    if np.any((ty[1:] < ty[:-1]) | ((ty[1:] == ty[:-1]) & (tx[1:] <= tx[:-1]))):
        raise MapFormatError(f"{p}: tiles/coords are not sorted by (ty, tx) without repeats")


def _check_cell_tiles(p: Path, arrays: dict[str, np.ndarray], tile_size: int) -> None:
    """Every cell lies in the tile tiles/offsets assigns it to, sorted by (iy, ix) within it."""
    offsets, coords = arrays["tiles/offsets"], arrays["tiles/coords"]
    if offsets[-1] == 0:
        return
    tile_of_row = np.repeat(np.arange(coords.shape[0]), np.diff(offsets))
    ix, iy = arrays["cells/ix"], arrays["cells/iy"]
    if not (
        np.array_equal(np.floor_divide(ix, tile_size), coords[tile_of_row, 0])
        and np.array_equal(np.floor_divide(iy, tile_size), coords[tile_of_row, 1])
    ):
        raise MapFormatError(f"{p}: cells are not in the tiles tiles/offsets assigns them to")
    same_tile = tile_of_row[1:] == tile_of_row[:-1]
    later = (iy[1:] > iy[:-1]) | ((iy[1:] == iy[:-1]) & (ix[1:] > ix[:-1]))
    if np.any(same_tile & ~later):
        raise MapFormatError(f"{p}: cells of a tile are not sorted by (iy, ix) without repeats")
