"""The tile store: a panoptic map on disk as a Zarr (v3) group, one chunk per tile.

A map too large for memory is written block by block (by the workers that merged the blocks)
and read window by window; a window reads only the chunks of the tiles it touches. The layout
(format ``uplam-tile-store``, version 2) is described in docs/scaling.md:

- six cell arrays over the bounding box of the observed tiles, ``(NY, NX)`` or
  ``(NY, NX, K)``, chunks of one tile (``T x T`` cells): ``counts`` uint32, ``evidence``
  uint64, ``log_odds`` int64, ``latest_alpha`` float32, ``latest_timestamp`` float64,
  ``instances`` int32 (the fields of :class:`uplam.mapping.RawCells`); array row =
  ``iy - ty0 * T``, column = ``ix - tx0 * T`` with ``(tx0, ty0)`` the ``origin_tile``;
  unobserved cells hold 0 (``count == 0``), chunks of unobserved tiles are not written;
- ``tiles/coords`` (n, 2) int64 (tx, ty) sorted by (ty, tx), ``tiles/num_cells`` (n,) int64
  and ``tiles/checksums`` (n, 6) uint32: CRC-32 of each cell array's tile block (values in C
  order, little endian), so a missing, stale or corrupt chunk is detected on read;
- ``landmarks/*``: the landmark table as in a map file;
- the group attribute ``uplam``: format, version, grid, taxonomy, quantization, origin and
  shape in tiles, totals, the observed bounds and ``complete``.

Writes: every chunk is written atomically (a temporary file renamed over it, as Zarr's local
store writes; :func:`write_block` encodes and writes the observed tiles' chunks itself, the
bytes Zarr writes); the index, the landmarks and finally ``complete: true`` are written after
every block, so a store whose build did not finish is refused on open rather than read half-empty.

Memory: a block task stacks, and a read decodes, at most ``PASS_EDGE_CELLS`` ^ 2 (512 x 512)
cells (one tile where tiles are larger) of one cell array at a time, so the dense buffers
follow that bound and the observed cells, not ``block_tiles`` x the tile size; the
:class:`TileStore` cache of class layers is bounded in bytes (``cache_mib``).
"""

from __future__ import annotations

import math
import sys
import threading
import uuid
import zlib
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uplam import __version__
from uplam._validation import as_integer
from uplam.classes import VOID_ID, ClassTaxonomy
from uplam.data.landmarks import LandmarkTable
from uplam.distributed.partial import (
    CellBlock,
    GridSpec,
    empty_raw,
    group_by_block,
    merge_pieces,
)
from uplam.geometry.grid import GridWindow
from uplam.io.files import read_regular_bytes
from uplam.mapping.landmarks import LandmarkData
from uplam.mapping.map_file import OLD_VERSION_REASON, quantization
from uplam.mapping.panoptic_map import (
    RAW_FIELDS,
    MapLayers,
    PanopticMap,
    RawCells,
    check_method,
)
from uplam.mapping.quantization import (
    ALPHA_MAX,
    EVIDENCE_FRAC_BITS,
    LOG_ODDS_FRAC_BITS,
    LOG_ODDS_MAX,
    MAX_CELL_COUNT,
)

STORE_FORMAT = "uplam-tile-store"
STORE_FORMAT_VERSION = 2
ATTRIBUTE = "uplam"
INDEX_CHUNK_ROWS = 1 << 16
# Cells a side of the tiles that a block task stacks, or a read decodes, at a time (one tile
# where tiles are larger; see tiles_per_pass): bounds the dense working memory by
# cells, not by tiles (at most 512^2 cells, 8 MiB for the evidence array with K = 4).
PASS_EDGE_CELLS = 512
# TileStore's tile cache of class layers: 1024 tiles of 64 x 64 cells at 5 bytes per cell
DEFAULT_CACHE_MIB = 20.0
# a chunk file read is refused above twice its decoded bytes plus this (Blosc's header is 16)
CHUNK_MAX_BYTES_EXTRA = 1 << 16

# cell array -> (dtype, has a class axis); order = the columns of tiles/checksums
CELL_ARRAYS: dict[str, tuple[str, bool]] = {
    "counts": ("<u4", False),
    "evidence": ("<u8", True),
    "log_odds": ("<i8", True),
    "latest_alpha": ("<f4", True),
    "latest_timestamp": ("<f8", False),
    "instances": ("<i4", False),
}
LANDMARK_ARRAYS: dict[str, tuple[str, int]] = {
    "ids": ("<i8", 1),
    "class_ids": ("|u1", 1),
    "point_sums": ("<f8", 3),
    "num_points": ("<i8", 1),
    "observations": ("<i8", 1),
    "centers": ("<f8", 3),
}


class TileStoreError(ValueError):
    """A tile store is missing, incomplete, corrupt, of another format or an unknown version."""


def _zarr() -> Any:
    try:
        import zarr
    except ImportError as exc:
        if sys.version_info < (3, 11):
            raise ImportError(
                "the tile store needs zarr (>= 3.1.3), which needs Python >= 3.11 (this is "
                f"Python {sys.version_info.major}.{sys.version_info.minor})"
            ) from exc
        raise ImportError(
            "the tile store needs zarr (>= 3.1.3): pip install 'uplam[dask]'"
        ) from exc
    return zarr


def tile_checksum(values: np.ndarray) -> int:
    """CRC-32 of an array's values in C order, little endian."""
    arr = np.ascontiguousarray(values, dtype=values.dtype.newbyteorder("<"))
    return zlib.crc32(arr.view(np.uint8).reshape(-1).data)


@dataclass(frozen=True)
class StoreTarget:
    """Where and how blocks are written (small; sent to every writing task).

    path: the store folder; grid: the shared grid; origin_tile: (tx0, ty0) of array row and
    column 0; shape_tiles: (ntx, nty) tiles the arrays cover.
    """

    path: str
    grid: GridSpec
    origin_tile: tuple[int, int]
    shape_tiles: tuple[int, int]

    @property
    def origin_cell(self) -> tuple[int, int]:
        t = self.grid.tile_size
        return (self.origin_tile[0] * t, self.origin_tile[1] * t)


@dataclass(frozen=True, eq=False)
class BlockStats:
    """What writing one block put into the store.

    tiles: (n, 2) int64 (tx, ty) sorted by (ty, tx); num_cells: (n,) int64 observed cells per
    tile; checksums: (n, 6) uint32 (columns in the order of ``CELL_ARRAYS``); bounds:
    inclusive (ix_min, iy_min, ix_max, iy_max) of the block's observed cells, or None.
    """

    block: tuple[int, int]
    tiles: np.ndarray
    num_cells: np.ndarray
    checksums: np.ndarray
    bounds: tuple[int, int, int, int] | None


def _codecs(level: int) -> list[Any]:
    from zarr.codecs import BloscCodec

    return [BloscCodec(cname="zstd", clevel=int(level), shuffle="shuffle")]


def _header(
    grid: GridSpec,
    taxonomy: ClassTaxonomy,
    origin: tuple[int, int],
    shape: tuple[int, int],
    track_radius_m: float,
) -> dict[str, Any]:
    return {
        "format": STORE_FORMAT,
        "version": STORE_FORMAT_VERSION,
        "created_by": f"uplam {__version__}",
        "resolution_m": grid.resolution,
        "tile_size_cells": grid.tile_size,
        "num_classes": grid.num_classes,
        "taxonomy": taxonomy.to_records(with_ids=True),
        "quantization": quantization(),
        "latest_order": "timestamp, then larger S = sum(alpha), then alpha bit pattern",
        "instance_rule": "smallest landmark id among the landmarks whose points hit the cell",
        "landmarks": {"track_radius_m": float(track_radius_m)},
        "origin_tile": list(origin),
        "shape_tiles": list(shape),
        "checksum": "crc32 of each cell array's tile block, C order, little endian",
        "complete": False,
    }


def create_store(
    path: str | Path,
    grid: GridSpec,
    taxonomy: ClassTaxonomy,
    tile_bounds: tuple[int, int, int, int] | None,
    *,
    track_radius_m: float = 0.5,
    compression_level: int = 5,
    overwrite: bool = False,
) -> StoreTarget:
    """Create an empty, incomplete store whose arrays cover ``tile_bounds`` (inclusive
    (tx_min, ty_min, tx_max, ty_max); None for an empty map). Refuses an existing path unless
    ``overwrite``."""
    zarr = _zarr()
    p = Path(path).expanduser().resolve()  # workers may run in another folder
    if p.exists() and not overwrite:
        raise FileExistsError(f"{p}: already exists (pass overwrite=True to replace it)")
    if grid.num_classes != taxonomy.num_classes:
        raise ValueError(
            f"taxonomy: {taxonomy.num_classes} classes, the grid has {grid.num_classes}"
        )
    if tile_bounds is None:
        origin, shape = (0, 0), (0, 0)
    else:
        tx0, ty0, tx1, ty1 = (int(v) for v in tile_bounds)
        if tx1 < tx0 or ty1 < ty0:
            raise ValueError(f"tile_bounds: empty range {tile_bounds}")
        origin, shape = (tx0, ty0), (tx1 - tx0 + 1, ty1 - ty0 + 1)
    t, k = grid.tile_size, grid.num_classes
    group = zarr.open_group(str(p), mode="w")
    codecs = _codecs(compression_level)
    for name, (dtype, per_class) in CELL_ARRAYS.items():
        dims = (shape[1] * t, shape[0] * t) + ((k,) if per_class else ())
        chunks = (t, t) + ((k,) if per_class else ())
        group.create_array(
            name,
            shape=dims,
            chunks=chunks,
            dtype=dtype,
            fill_value=0,
            compressors=codecs,
            config={"write_empty_chunks": False},
        )
    group.attrs.update({ATTRIBUTE: _header(grid, taxonomy, origin, shape, track_radius_m)})
    return StoreTarget(str(p), grid, origin, shape)


def _block_region(target: StoreTarget, block: tuple[int, int]) -> tuple[int, int, int, int]:
    """Array rows r0:r1 and columns c0:c1 of a block, clipped to the arrays."""
    b, t = target.grid.block_tiles, target.grid.tile_size
    tx0, ty0 = target.origin_tile
    ntx, nty = target.shape_tiles
    c0 = max(block[0] * b - tx0, 0)
    c1 = min((block[0] + 1) * b - tx0, ntx)
    r0 = max(block[1] * b - ty0, 0)
    r1 = min((block[1] + 1) * b - ty0, nty)
    return r0 * t, r1 * t, c0 * t, c1 * t


def tiles_per_pass(tile_size: int, edge_cells: int | None = None) -> int:
    """Tiles per edge of the dense rectangle that a block task writes, or a read decodes, at a
    time: as many as fit in ``edge_cells`` (default :data:`PASS_EDGE_CELLS`) cells, at least
    one. 8 for the default tiles of 64 x 64 cells (a whole default block), 1 from 512 cells up.
    """
    edge = PASS_EDGE_CELLS if edge_cells is None else int(edge_cells)
    return max(1, edge // int(tile_size))


def _chunk_writer(group: Any, arr: Any) -> tuple[Path, Any] | None:
    """Where and how to write ``arr``'s chunk files without zarr's write path: the folder
    (see :func:`_chunk_dir`) and the Blosc compressor zarr's codec would use (the same
    settings, typesize included), or None (zarr writes them).

    zarr spends about 0.3 ms per chunk of a selection on its own (its empty-chunk test and a
    thread hop per chunk, written or not) and 2 ms per call; encoding and writing a tile's
    chunk takes 0.1 to 0.3 ms.
    """
    folder = _chunk_dir(group, arr)
    if folder is None:
        return None
    import numcodecs
    from numcodecs import Blosc
    from packaging.version import Version

    codec = arr.metadata.codecs[1]
    shuffle = {"noshuffle": 0, "shuffle": 1, "bitshuffle": 2}.get(str(codec.shuffle.value))
    if shuffle is None:
        return None
    # as zarr's BloscCodec._blosc_codec (zarr 3.1), which encodes the chunk's bytes as uint8
    config: dict[str, Any] = {
        "cname": str(codec.cname.value),
        "clevel": int(codec.clevel),
        "shuffle": shuffle,
        "blocksize": int(codec.blocksize),
    }
    if Version(numcodecs.__version__) >= Version("0.16.0"):
        config["typesize"] = int(codec.typesize)
    return folder, Blosc(**config)


def _write_chunk(path: Path, data: bytes) -> None:
    """Write one chunk file atomically, as zarr's local store does (a temporary file in the
    same folder, then renamed over the chunk)."""
    tmp = path.with_suffix(f".{uuid.uuid4().hex}.partial")
    try:
        with tmp.open("wb") as f:
            f.write(data)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_block(target: StoreTarget, block: CellBlock) -> BlockStats:
    """Write the tiles of one merged block (whole chunks; chunks of tiles without cells are
    not written) and return their index entries and checksums.

    Only the tiles that hold cells are touched: the cost follows the observed tiles, not the
    block's area. They are stacked at most :func:`tiles_per_pass` ^ 2 tiles (at most
    ``PASS_EDGE_CELLS`` ^ 2 cells, or one tile where tiles are larger) and one cell array at
    a time, so the dense buffer is at most one array over that many tiles, whatever
    ``block_tiles`` and the tile size. A tile's chunk whose values are all 0 (e.g.
    ``instances`` away from landmarks) is not written, as zarr's ``write_empty_chunks=False``
    does. On a local store (every store :func:`create_store` makes) the chunks are encoded
    with the array's own Blosc settings and written here, each atomically as zarr writes
    them, the same bytes: zarr's write path cost about 0.33 ms per chunk of a selection,
    written or not, so a block of 8 x 8 tiles holding one cell took 100 ms (5 ms now);
    elsewhere zarr writes each tile."""
    zarr = _zarr()
    grid = target.grid
    t, k = grid.tile_size, grid.num_classes
    raw = block.raw
    r0, r1, c0, c1 = _block_region(target, block.block)
    ox, oy = target.origin_cell
    rows, cols = raw.iy - oy, raw.ix - ox
    if len(raw) and (rows.min() < r0 or rows.max() >= r1 or cols.min() < c0 or cols.max() >= c1):
        raise ValueError(f"block {block.block}: cells outside the block or the store's arrays")
    if len(raw) == 0:
        empty = np.zeros((0, 2), np.int64)
        return BlockStats(
            block.block, empty, np.zeros(0, np.int64), np.zeros((0, 6), np.uint32), None
        )
    group = zarr.open_group(target.path, mode="r+")
    arrays = {name: group[name] for name in CELL_ARRAYS}
    writers = {name: _chunk_writer(group, arr) for name, arr in arrays.items()}
    # tiles by (row, column) of the arrays: sorted by (ty, tx), as the index
    ntx = target.shape_tiles[0]
    key = (rows // t) * ntx + cols // t
    order = np.argsort(key, kind="stable")  # (iy, ix) order within a tile is kept
    key = key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], key.size]
    tile_rc = np.stack([key[starts] % ntx, key[starts] // ntx], axis=1)  # (column, row)
    counts = (ends - starts).astype(np.int64)
    sums = np.zeros((starts.size, len(CELL_ARRAYS)), np.uint32)
    rr, cc = rows[order] % t, cols[order] % t
    tile_of = np.repeat(np.arange(starts.size), counts)  # per sorted cell
    per_group = tiles_per_pass(t) ** 2  # observed tiles stacked at a time
    made: set[Path] = set()
    for g0 in range(0, starts.size, per_group):
        g1 = min(g0 + per_group, starts.size)
        cells = slice(int(starts[g0]), int(ends[g1 - 1]))
        picked = order[cells]
        for j, (name, (dtype, per_class)) in enumerate(CELL_ARRAYS.items()):
            shape = (t, t) + ((k,) if per_class else ())
            dense = np.zeros((g1 - g0, *shape), dtype=np.dtype(dtype))
            dense[tile_of[cells] - g0, rr[cells], cc[cells]] = getattr(raw, name)[picked]
            filled = np.asarray(dense.reshape(g1 - g0, -1).view(np.uint8).any(axis=1))
            extra = (0,) * (len(shape) - 2)  # the class axis is one chunk
            arr, writer = arrays[name], writers[name]
            for i in range(g1 - g0):
                tc, tr = int(tile_rc[g0 + i, 0]), int(tile_rc[g0 + i, 1])
                sums[g0 + i, j] = tile_checksum(dense[i])
                if writer is None:
                    arr[tr * t : (tr + 1) * t, tc * t : (tc + 1) * t] = dense[i]
                    continue
                folder, codec = writer
                path = folder / arr.metadata.encode_chunk_key((tr, tc, *extra))
                if not filled[i]:  # all bits 0: an empty chunk to zarr, not written
                    path.unlink(missing_ok=True)
                    continue
                if path.parent not in made:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    made.add(path.parent)
                _write_chunk(path, codec.encode(dense[i].view(np.uint8).reshape(-1)))
            del dense
    tiles = (tile_rc + np.asarray(target.origin_tile)).astype(np.int64)
    bounds = (int(raw.ix.min()), int(raw.iy.min()), int(raw.ix.max()), int(raw.iy.max()))
    return BlockStats(block.block, tiles, counts, sums, bounds)


def _write_table(group: Any, name: str, values: np.ndarray) -> None:
    chunks = (INDEX_CHUNK_ROWS, *values.shape[1:])
    arr = group.create_array(
        name, shape=values.shape, chunks=chunks, dtype=values.dtype, fill_value=0, overwrite=True
    )
    if values.size:
        arr[...] = values


def finalize_store(
    target: StoreTarget, stats: Sequence[BlockStats], landmarks: LandmarkData
) -> TileStore:
    """Write the tile index and the landmarks, then mark the store complete; returns it open.

    Every instance id in the cells must be in ``landmarks`` (checked when tiles are read).
    """
    zarr = _zarr()
    group = zarr.open_group(target.path, mode="r+")
    header = dict(group.attrs[ATTRIBUTE])
    tiles = [s.tiles for s in stats if s.tiles.size]
    coords = np.concatenate(tiles) if tiles else np.zeros((0, 2), np.int64)
    num = np.concatenate([s.num_cells for s in stats]) if stats else np.zeros(0, np.int64)
    sums = (
        np.concatenate([s.checksums for s in stats])
        if stats
        else np.zeros((0, len(CELL_ARRAYS)), np.uint32)
    )
    order = np.lexsort((coords[:, 0], coords[:, 1])) if coords.size else np.zeros(0, np.int64)
    coords, num, sums = coords[order], num[order], sums[order]
    if coords.shape[0] > 1 and np.any(np.all(np.diff(coords, axis=0) == 0, axis=1)):
        raise ValueError("stats: a tile was written by two blocks")
    _write_table(group, "tiles/coords", coords.astype(np.int64))
    _write_table(group, "tiles/num_cells", num.astype(np.int64))
    _write_table(group, "tiles/checksums", sums.astype(np.uint32))
    for name, values in {
        "ids": landmarks.ids,
        "class_ids": landmarks.class_ids,
        "point_sums": landmarks.point_sums,
        "num_points": landmarks.num_points,
        "observations": landmarks.observations,
        "centers": landmarks.centers.reshape(-1, 3),
    }.items():
        _write_table(group, f"landmarks/{name}", np.ascontiguousarray(values))
    bounds = [s.bounds for s in stats if s.bounds is not None]
    header.update(
        num_cells=int(num.sum()),
        num_tiles=int(coords.shape[0]),
        num_landmarks=len(landmarks),
        bounds=None
        if not bounds
        else [
            min(b[0] for b in bounds),
            min(b[1] for b in bounds),
            max(b[2] for b in bounds),
            max(b[3] for b in bounds),
        ],
        complete=True,
    )
    group.attrs.update({ATTRIBUTE: header})
    return TileStore(target.path)


def write_map(
    panoptic_map: PanopticMap,
    path: str | Path,
    *,
    block_tiles: int = 8,
    compression_level: int = 5,
    overwrite: bool = False,
) -> TileStore:
    """Write an in-memory map as a tile store (in this process, block by block)."""
    grid = GridSpec(
        panoptic_map.resolution, panoptic_map.tile_size, panoptic_map.num_classes, block_tiles
    )
    raw, blocks, offsets = group_by_block(panoptic_map.raw_cells(), grid)
    bounds = None
    if len(raw):
        tx = np.floor_divide(raw.ix, grid.tile_size)
        ty = np.floor_divide(raw.iy, grid.tile_size)
        bounds = (int(tx.min()), int(ty.min()), int(tx.max()), int(ty.max()))
    target = create_store(
        path,
        grid,
        panoptic_map.taxonomy,
        bounds,
        track_radius_m=panoptic_map.track_radius_m,
        compression_level=compression_level,
        overwrite=overwrite,
    )
    stats = []
    for b in range(blocks.shape[0]):
        rows = slice(int(offsets[b]), int(offsets[b + 1]))
        cells = RawCells(**{n: getattr(raw, n)[rows] for n in RAW_FIELDS})
        stats.append(write_block(target, CellBlock((int(blocks[b, 0]), int(blocks[b, 1])), cells)))
    return finalize_store(target, stats, panoptic_map.landmark_data)


# Per aggregator: the array whose argmax over the classes is a cell's class, and the arrays a
# class layer reads (the observed cells, that array, the values checked with it, the ids).
_CLASS_SOURCE: dict[str, str] = {
    "evidential": "evidence",
    "log-odds-softmax": "log_odds",
    "latest": "latest_alpha",
}
_CLASS_ARRAYS: dict[str, tuple[str, ...]] = {
    "evidential": ("counts", "evidence", "instances"),
    "log-odds-softmax": ("counts", "log_odds", "instances"),
    "latest": ("counts", "latest_alpha", "latest_timestamp", "instances"),
}


def _layer_bytes(layers: tuple[np.ndarray, np.ndarray]) -> int:
    return int(layers[0].nbytes + layers[1].nbytes)


def _invalid_values(cells: dict[str, np.ndarray]) -> str | None:
    """Why ``PanopticGrid.from_raw`` would refuse these observed cells (only the arrays
    ``cells`` holds are checked), or None: counts above ``MAX_CELL_COUNT``; evidence sums out
    of ``[n, n * ALPHA_MAX]`` alpha, log-odds sums beyond ``n * LOG_ODDS_MAX`` (``n``
    measurements); latest alpha outside ``[1, ALPHA_MAX]`` or not finite; timestamps not
    finite; negative landmark ids."""
    n = cells["counts"].astype(np.uint64)[:, None]
    if np.any(n > MAX_CELL_COUNT):
        return f"counts: a count above {MAX_CELL_COUNT}"
    if "evidence" in cells:
        # whole quanta: alpha 1 and ALPHA_MAX (2^20) are exact in 2^-EVIDENCE_FRAC_BITS
        unit = np.uint64(1 << EVIDENCE_FRAC_BITS)
        ev = cells["evidence"]
        if np.any(ev < n * unit) or np.any(ev > n * (unit * np.uint64(int(ALPHA_MAX)))):
            return "evidence: a sum impossible for the cell's measurement count"
    if "log_odds" in cells:
        # n * 2^38 < 2^62 fits int64; comparing both signs also refuses -2^63
        bound = n.astype(np.int64) * np.int64(int(LOG_ODDS_MAX) << LOG_ODDS_FRAC_BITS)
        lo = cells["log_odds"]
        if np.any(lo > bound) or np.any(lo < -bound):
            return "log_odds: a sum beyond what the cell's measurements can give"
    if "latest_alpha" in cells:
        alpha = cells["latest_alpha"]
        if not np.all((alpha >= 1.0) & (alpha <= ALPHA_MAX)):  # NaN fails both
            return f"latest_alpha: an alpha outside [1, {ALPHA_MAX}]"
    if "latest_timestamp" in cells and not np.all(np.isfinite(cells["latest_timestamp"])):
        return "latest_timestamp: a timestamp that is not finite"
    if "instances" in cells and np.any(cells["instances"] < 0):
        return "instances: a negative landmark id"
    return None


def _chunk_dir(group: Any, arr: Any) -> Path | None:
    """The folder of ``arr``'s chunk files when its chunks can be decoded without zarr's
    read path: a local store, fill value 0 and the codecs :func:`create_store` writes
    (little-endian bytes, then Blosc); None otherwise (zarr then reads them).

    zarr spends about 0.3 ms per chunk of a selection (and as much per absent chunk) where
    reading and decoding a tile's chunk takes 0.07 ms; a window reads hundreds of chunks.
    """
    from zarr.codecs import BloscCodec, BytesCodec
    from zarr.storage import LocalStore

    meta = arr.metadata
    codecs = tuple(getattr(meta, "codecs", ()))
    if (
        not isinstance(group.store, LocalStore)
        or len(codecs) != 2
        or not isinstance(codecs[0], BytesCodec)
        or getattr(codecs[0].endian, "value", None) != "little"
        or not isinstance(codecs[1], BloscCodec)
        or meta.fill_value != 0
    ):
        return None
    return Path(group.store.root) / arr.path


# Blosc's frame header (c-blosc 1 and the start of a Blosc 2 chunk): version, compressor
# version, flags, type size, then uncompressed bytes, block size and frame bytes (uint32 LE)
BLOSC_HEADER_BYTES = 16


def _decode_chunk(
    data: bytes, dtype: np.dtype, shape: tuple[int, ...], decompress: Any
) -> np.ndarray:
    """Decode one Blosc chunk file into a ``shape`` array of ``dtype``; ValueError when its
    frame header declares another size, checked before anything is decompressed (a frame
    of a few kB may declare gigabytes)."""
    expected = math.prod(shape) * dtype.itemsize
    if len(data) < BLOSC_HEADER_BYTES:
        raise ValueError(f"{len(data)} bytes, shorter than a Blosc header")
    nbytes = int.from_bytes(data[4:8], "little")
    cbytes = int.from_bytes(data[12:16], "little")
    if nbytes != expected:
        raise ValueError(
            f"its Blosc header declares {nbytes} bytes decompressed, a chunk of {shape} "
            f"{dtype} holds {expected}; refused before decompressing"
        )
    if cbytes != len(data):
        raise ValueError(f"its Blosc header declares {cbytes} bytes, the file holds {len(data)}")
    block = np.empty(shape, dtype)
    # into a buffer of exactly the expected size: Blosc refuses a frame that needs more
    decompress(data, block)
    return block


class TileStore:
    """A complete tile store, opened for reading (see the module docstring).

    Opening reads the header, the tile index and the landmark table (not the cells);
    :meth:`raw_cells`, :meth:`load` and :meth:`layers` read the tiles a window touches.
    Anything wrong raises :class:`TileStoreError` naming the path and the reason.

    :meth:`class_layers` keeps the class and instance layers of the tiles it read, the least
    recently used dropped first, within ``cache_mib`` MiB (5 bytes per cell of a tile: 20 KiB
    per tile of 64 x 64 cells, so the default 20 MiB holds 1024 such tiles, 4 of 1024 x 1024
    cells), and at most ``cached_tiles`` tiles where that is given (None: the budget alone);
    overlapping windows then read and check each tile once. 0 (either) keeps none.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        cache_mib: float = DEFAULT_CACHE_MIB,
        cached_tiles: int | None = None,
    ) -> None:
        zarr = _zarr()
        # absolute: the store stays the one opened if the working directory changes (a
        # relative root read another folder's chunks, reported as corrupt)
        self.path = Path(path).absolute()
        self._cached_tiles = (
            None if cached_tiles is None else as_integer(cached_tiles, "cached_tiles", minimum=0)
        )
        budget = float(cache_mib) if isinstance(cache_mib, (int, float)) else float("nan")
        if isinstance(cache_mib, bool) or not (np.isfinite(budget) and budget >= 0):
            raise ValueError(f"cache_mib: expected a finite number >= 0, got {cache_mib!r}")
        self._cache_budget = int(budget * (1 << 20))
        self._cache_bytes = 0
        # (method, tile index) -> (T, T) classes and instances, least recently used first
        self._class_cache: OrderedDict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = (
            OrderedDict()
        )
        # the cache's lookups and updates take turns (threads may share a store); reads don't
        self._cache_lock = threading.Lock()
        if not self.path.is_dir():
            raise TileStoreError(f"{self.path}: no such tile store")
        try:
            self._group = zarr.open_group(str(self.path), mode="r")
            header = self._group.attrs[ATTRIBUTE]
        except KeyError:
            raise TileStoreError(f"{self.path}: not a uplam tile store") from None
        except Exception as exc:  # zarr raises several types for unreadable metadata
            raise TileStoreError(f"{self.path}: not a readable Zarr group ({exc})") from exc
        self._header = self._check_header(header)
        self._read_index()
        self._read_landmarks()

    # header and index -----------------------------------------------------------------------
    def _fail(self, reason: str) -> TileStoreError:
        return TileStoreError(f"{self.path}: {reason}")

    def _check_header(self, header: Any) -> dict[str, Any]:
        if not isinstance(header, dict) or header.get("format") != STORE_FORMAT:
            raise self._fail(f"not a {STORE_FORMAT}")
        version = header.get("version")
        if not isinstance(version, int) or version < 1:
            raise self._fail(f"invalid format version {version!r}")
        if version > STORE_FORMAT_VERSION:
            raise self._fail(
                f"format version {version} was written by a newer uplam; this uplam "
                f"({__version__}) reads versions up to {STORE_FORMAT_VERSION}"
            )
        if version < STORE_FORMAT_VERSION:
            raise self._fail(OLD_VERSION_REASON.replace("the map", "the store"))
        if header.get("complete") is not True:
            raise self._fail("incomplete: the build that wrote it did not finish")
        if header.get("quantization") != quantization():
            raise self._fail(f"quantization {header.get('quantization')} differs from this uplam's")
        try:
            self._taxonomy = ClassTaxonomy.from_records(header["taxonomy"])
            self._grid = GridSpec(
                float(header["resolution_m"]),
                int(header["tile_size_cells"]),
                int(header["num_classes"]),
                1,
            )
            self._origin = (int(header["origin_tile"][0]), int(header["origin_tile"][1]))
            self._shape = (int(header["shape_tiles"][0]), int(header["shape_tiles"][1]))
            self._num_cells = int(header["num_cells"])
            self._num_tiles = int(header["num_tiles"])
            self._num_landmarks = int(header["num_landmarks"])
            self._radius = float(header["landmarks"]["track_radius_m"])
            b = header["bounds"]
            self._bounds = None if b is None else tuple(int(v) for v in b)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise self._fail(f"malformed header ({exc!r})") from exc
        if self._taxonomy.num_classes != self._grid.num_classes:
            raise self._fail("taxonomy and num_classes disagree")
        t, k = self._grid.tile_size, self._grid.num_classes
        # the counts bound what reading the index allocates: refused here when they disagree
        sx, sy = self._shape
        if (
            min(sx, sy, self._num_tiles, self._num_cells, self._num_landmarks) < 0
            or self._num_tiles > sx * sy
            or not self._num_tiles <= self._num_cells <= self._num_tiles * t * t
        ):
            raise self._fail(
                f"header counts disagree: {self._num_cells} cells in {self._num_tiles} tiles "
                f"of {t} x {t} cells in a {sx} x {sy} tile array"
            )
        self._cell_arrays: dict[str, Any] = {}
        self._chunk_dirs: dict[str, Path | None] = {}
        for name, (dtype, per_class) in CELL_ARRAYS.items():
            arr = self._array(name)
            want = (self._shape[1] * t, self._shape[0] * t) + ((k,) if per_class else ())
            chunks = (t, t) + ((k,) if per_class else ())
            if arr.dtype != np.dtype(dtype) or arr.shape != want or arr.chunks != chunks:
                raise self._fail(
                    f"array {name} is {arr.dtype} {arr.shape} in chunks {arr.chunks}, expected "
                    f"{np.dtype(dtype)} {want} in chunks {chunks}"
                )
            # opening an array reads its metadata file: once, not per window
            self._cell_arrays[name] = arr
            self._chunk_dirs[name] = _chunk_dir(self._group, arr)
        return dict(header)

    def _array(self, name: str) -> Any:
        try:
            return self._group[name]
        except KeyError:
            raise self._fail(f"array {name} is missing") from None
        except Exception as exc:
            raise self._fail(f"array {name} is unreadable ({exc})") from exc

    def _table(self, name: str, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
        arr = self._array(name)
        if arr.dtype != np.dtype(dtype) or tuple(arr.shape) != shape:
            raise self._fail(f"array {name} is {arr.dtype} {arr.shape}, expected {dtype} {shape}")
        try:
            return np.asarray(arr[...])
        except Exception as exc:
            raise self._fail(f"array {name} is corrupt ({exc})") from exc

    def _read_index(self) -> None:
        n = self._num_tiles
        self._tiles = self._table("tiles/coords", "<i8", (n, 2))
        self._tile_cells = self._table("tiles/num_cells", "<i8", (n,))
        self._checksums = self._table("tiles/checksums", "<u4", (n, len(CELL_ARRAYS)))
        if n:
            rel = self._tiles - np.asarray(self._origin)
            if rel.min() < 0 or np.any(rel.max(axis=0) >= np.asarray(self._shape)):
                raise self._fail("tiles/coords lie outside the arrays")
            key = rel[:, 1] * self._shape[0] + rel[:, 0]
            if np.any(np.diff(key) <= 0):
                raise self._fail("tiles/coords are not unique and sorted by (ty, tx)")
        if np.any(self._tile_cells <= 0) or int(self._tile_cells.sum()) != self._num_cells:
            raise self._fail("tiles/num_cells disagree with the header's num_cells")

    def _read_landmarks(self) -> None:
        n = self._num_landmarks
        arrays = {}
        for name, (dtype, width) in LANDMARK_ARRAYS.items():
            shape = (n,) if width == 1 else (n, width)
            arrays[name] = self._table(f"landmarks/{name}", dtype, shape)
        centers = arrays.pop("centers")
        try:
            self._landmarks = LandmarkData(**arrays)
        except ValueError as exc:
            raise self._fail(f"invalid landmarks ({exc})") from exc
        if n and not np.allclose(self._landmarks.centers, centers, rtol=1e-9, atol=1e-9):
            raise self._fail("landmarks/centers disagree with point_sums / num_points")
        if n and int(self._landmarks.class_ids.max()) >= self._grid.num_classes:
            raise self._fail("landmarks/class_ids: class id beyond the taxonomy")

    # properties -----------------------------------------------------------------------------
    @property
    def resolution(self) -> float:
        """Cell edge, meters."""
        return self._grid.resolution

    @property
    def tile_size(self) -> int:
        """Tile edge, cells (= chunk edge)."""
        return self._grid.tile_size

    @property
    def taxonomy(self) -> ClassTaxonomy:
        return self._taxonomy

    @property
    def num_classes(self) -> int:
        return self._grid.num_classes

    @property
    def num_cells(self) -> int:
        """Observed cells."""
        return self._num_cells

    @property
    def num_tiles(self) -> int:
        """Tiles with at least one observed cell (= chunks per cell array)."""
        return self._num_tiles

    @property
    def header(self) -> dict[str, Any]:
        """The ``uplam`` group attribute."""
        return dict(self._header)

    @property
    def tiles(self) -> np.ndarray:
        """(n, 2) int64 (tx, ty) of the stored tiles, sorted by (ty, tx)."""
        return self._tiles.copy()

    @property
    def landmark_data(self) -> LandmarkData:
        return self._landmarks

    @property
    def landmarks(self) -> LandmarkTable:
        """Landmark table: id, class, center (world, meters), observations (frames)."""
        return self._landmarks.table()

    @property
    def disk_bytes(self) -> int:
        """Bytes of all files of the store."""
        return sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())

    def window(self) -> GridWindow:
        """The bounding box of the observed cells (0 x 0 at the origin when empty)."""
        if self._bounds is None:
            return GridWindow(0, 0, 0, 0, self.resolution)
        x0, y0, x1, y1 = self._bounds
        return GridWindow(x0, y0, x1 - x0 + 1, y1 - y0 + 1, self.resolution)

    def __repr__(self) -> str:
        return (
            f"TileStore({self.path}, {self.num_cells} cells in {self.num_tiles} tiles, "
            f"{len(self._landmarks)} landmarks, {self.resolution} m)"
        )

    # reading --------------------------------------------------------------------------------
    def _check_window(self, window: GridWindow | None) -> GridWindow:
        if window is None:
            return self.window()
        if not isinstance(window, GridWindow):
            raise ValueError("window: expected a GridWindow")
        if not np.isclose(window.resolution, self.resolution, rtol=1e-9, atol=0.0):
            raise ValueError(
                f"window: resolution {window.resolution} m differs from the store's "
                f"{self.resolution} m"
            )
        return window

    def tiles_in(self, window: GridWindow | None = None) -> np.ndarray:
        """Indices into :attr:`tiles` of the stored tiles that ``window`` touches."""
        w = self._check_window(window)
        if w.nx == 0 or w.ny == 0 or self._num_tiles == 0:
            return np.zeros(0, np.int64)
        t = self.tile_size
        lo = (w.ix0 // t, w.iy0 // t)
        hi = ((w.ix0 + w.nx - 1) // t, (w.iy0 + w.ny - 1) // t)
        c = self._tiles
        inside = (c[:, 0] >= lo[0]) & (c[:, 0] <= hi[0]) & (c[:, 1] >= lo[1]) & (c[:, 1] <= hi[1])
        return np.flatnonzero(inside)

    def raw_cells(
        self, window: GridWindow | None = None, *, group_tiles: int | None = None
    ) -> RawCells:
        """The raw cells of every stored tile that ``window`` touches (whole tiles; default:
        all), sorted by (iy, ix). Every tile is checked against its checksum. Tiles are
        decoded ``group_tiles`` x ``group_tiles`` at a time (default :func:`tiles_per_pass`:
        at most 512 x 512 cells, one tile where tiles are larger), so the dense buffers follow
        that group, not the window; chunks are decoded here, one file per tile and array, or
        where this module cannot decode them (see :func:`_chunk_dir`) read by zarr one group
        per call. Memory otherwise follows the observed cells (about 3 x 112 bytes each for
        K = 4 while they are gathered and sorted)."""
        t = self.tile_size
        pieces: list[dict[str, np.ndarray]] = []
        for group, rel in self._groups(self.tiles_in(window), group_tiles):
            observed, cells = self._observed_cells(group, rel, tuple(CELL_ARRAYS))
            tile, rr, cc = np.nonzero(observed)
            cells["ix"] = (rel[tile, 0] + self._origin[0]) * t + cc
            cells["iy"] = (rel[tile, 1] + self._origin[1]) * t + rr
            pieces.append(cells)
        if not pieces:
            return empty_raw(self.num_classes)
        out = {n: np.concatenate([p[n] for p in pieces]) for n in RAW_FIELDS}
        self._check_ids(out["instances"])
        order = np.lexsort((out["ix"], out["iy"]))
        return RawCells(**{n: np.ascontiguousarray(out[n][order]) for n in RAW_FIELDS})

    def observed_per_row(self, *, group_tiles: int | None = None) -> np.ndarray:
        """``(num_tiles, T)`` int32: the observed cells (count > 0) of each row of each stored
        tile, tiles in the order of :attr:`tiles` and rows by increasing ``iy``. Reads only
        the ``counts`` array, every chunk once (``group_tiles`` x ``group_tiles`` tiles at a
        time; default :func:`tiles_per_pass`), each checked against its checksum and the
        tile's cell count."""
        out = np.zeros((self._num_tiles, self.tile_size), np.int32)
        for group, rel in self._groups(np.arange(self._num_tiles), group_tiles):
            counts = self._read_group(group, rel, ("counts",))["counts"]
            out[group] = np.count_nonzero(counts, axis=2)
        return out

    def class_layers(
        self, method: str, window: GridWindow, *, group_tiles: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(classes, instances)`` of ``method`` over ``window``, ``(ny, nx)`` uint8 (``VOID_ID``
        unobserved) and int32: what :meth:`layers` gives, reading only the arrays that the
        aggregator's class needs (e.g. 40 of the 96 bytes per cell of the evidential map);
        those arrays' chunks are checked against their checksums, their values as a map
        checks them. Tiles are read ``group_tiles`` x ``group_tiles`` at a time (default
        :func:`tiles_per_pass`); the layers read go through the tile cache (see the class)."""
        check_method(method)
        w = self._check_window(window)
        picked = self.tiles_in(w)
        layers: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        with self._cache_lock:
            for idx in (int(v) for v in picked):
                hit = self._class_cache.get((method, idx))
                if hit is not None:
                    self._class_cache.move_to_end((method, idx))
                    layers[idx] = hit
        missing = np.array([v for v in picked if int(v) not in layers], np.int64)
        fresh = {}
        for group, tile_classes, tile_instances in self._class_tiles(method, missing, group_tiles):
            for i, idx in enumerate(int(v) for v in group):
                # copies: a kept tile must not hold its whole group's arrays
                fresh[idx] = (tile_classes[i].copy(), tile_instances[i].copy())
        layers.update(fresh)
        with self._cache_lock:
            for idx, tile_layers in fresh.items():
                key = (method, idx)
                old = self._class_cache.pop(key, None)  # another thread may have read it too
                if old is not None:
                    self._cache_bytes -= _layer_bytes(old)
                self._class_cache[key] = tile_layers
                self._cache_bytes += _layer_bytes(tile_layers)
            self._evict()
        classes = np.full(w.shape, VOID_ID, np.uint8)
        instances = np.zeros(w.shape, np.int32)
        t = self.tile_size
        for idx, (tile_classes, tile_instances) in layers.items():
            tx, ty = (int(v) * t for v in self._tiles[idx])
            # the tile's cells inside the window (tiles are disjoint; unobserved: VOID)
            x0, x1 = max(tx, w.ix0), min(tx + t, w.ix0 + w.nx)
            y0, y1 = max(ty, w.iy0), min(ty + t, w.iy0 + w.ny)
            out = (slice(y0 - w.iy0, y1 - w.iy0), slice(x0 - w.ix0, x1 - w.ix0))
            tile = (slice(y0 - ty, y1 - ty), slice(x0 - tx, x1 - tx))
            classes[out] = tile_classes[tile]
            instances[out] = tile_instances[tile]
        return classes, instances

    def _class_tiles(
        self, method: str, picked: np.ndarray, group_tiles: int | None
    ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per group of the tiles ``picked``: their indices and ``(n, T, T)`` class (uint8,
        ``VOID_ID`` unobserved) and instance (int32) layers."""
        source = _CLASS_SOURCE[method]
        for group, rel in self._groups(picked, group_tiles):
            observed, cells = self._observed_cells(group, rel, _CLASS_ARRAYS[method])
            reason = _invalid_values(cells)
            if reason is not None:
                raise self._fail(f"invalid cell values ({reason})")
            self._check_ids(cells["instances"])
            classes = np.full(observed.shape, VOID_ID, np.uint8)
            # the map's class (uplam-core grid::aggregate): the argmax of the integer sums or
            # of the latest alpha, the first maximum (smallest class id) on ties, as np.argmax;
            # no PanopticMap is built, which took most of a window's time
            classes[observed] = np.argmax(cells[source], axis=-1)
            instances = np.zeros(observed.shape, np.int32)
            instances[observed] = cells["instances"]
            yield group, classes, instances

    def _evict(self) -> None:
        """Drop the least recently used tiles until the cache holds at most ``cache_mib`` MiB
        (and ``cached_tiles`` tiles where that is set); the caller holds the lock."""
        while self._class_cache and (
            self._cache_bytes > self._cache_budget
            or (self._cached_tiles is not None and len(self._class_cache) > self._cached_tiles)
        ):
            _, dropped = self._class_cache.popitem(last=False)
            self._cache_bytes -= _layer_bytes(dropped)

    @property
    def cache_bytes(self) -> int:
        """Bytes of the class and instance layers in the tile cache (at most ``cache_mib``
        MiB)."""
        with self._cache_lock:
            return self._cache_bytes

    def _check_ids(self, instances: np.ndarray) -> None:
        """Refuse landmark ids that the landmark table lacks."""
        used = np.unique(instances[instances > 0])
        if used.size and not np.all(np.isin(used, self._landmarks.ids)):
            raise self._fail("instances hold landmark ids missing from the landmark table")

    def _groups(
        self, picked: np.ndarray, group_tiles: int | None
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The tiles ``picked`` in groups of ``group_tiles`` x ``group_tiles`` tiles (None:
        :func:`tiles_per_pass`): their indices and array-relative tile coords (n, 2) (tx,
        ty)."""
        if group_tiles is None:
            group_tiles = tiles_per_pass(self.tile_size)
        group_tiles = as_integer(group_tiles, "group_tiles", minimum=1)
        if picked.size == 0:
            return
        rel = self._tiles[picked] - np.asarray(self._origin)
        groups = rel // group_tiles
        order = np.lexsort((groups[:, 0], groups[:, 1]))
        picked, rel, groups = picked[order], rel[order], groups[order]
        starts = np.flatnonzero(np.r_[True, np.any(np.diff(groups, axis=0) != 0, axis=1)])
        ends = np.r_[starts[1:], picked.size]
        for s, e in zip(starts, ends, strict=True):
            yield picked[s:e], rel[s:e]

    def _observed_cells(
        self, picked: np.ndarray, rel: np.ndarray, arrays: tuple[str, ...]
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The ``(n, T, T)`` mask of the observed cells of the tiles ``picked`` and the values
        of ``arrays`` (``counts`` first) at those cells, each array's blocks read, checked and
        dropped before the next: the dense buffers are one array of one group at a time."""
        counts = self._read_group(picked, rel, ("counts",))["counts"]
        observed = counts > 0
        cells = {"counts": counts[observed]}
        del counts
        for name in arrays:
            if name != "counts":
                cells[name] = self._read_group(picked, rel, (name,))[name][observed]
        return observed, cells

    def _read_group(
        self, picked: np.ndarray, rel: np.ndarray, arrays: tuple[str, ...]
    ) -> dict[str, np.ndarray]:
        """The blocks of ``arrays`` of the tiles ``picked`` (array-relative tile coords
        ``rel``), stacked: ``(n, T, T)`` or ``(n, T, T, K)``; every tile's blocks are checked
        against their checksums and (where ``arrays`` holds ``counts``) its cell count."""
        columns = {name: j for j, name in enumerate(CELL_ARRAYS)}
        stacked = {}
        # one array at a time, stacked as soon as it is checked: the decoded blocks of one
        # array and the stacked arrays, not every array twice
        for name in sorted(arrays, key=columns.__getitem__):
            blocks = self._tile_blocks(name, picked, rel)
            for i, idx in enumerate(picked):
                if tile_checksum(blocks[i]) != int(self._checksums[idx, columns[name]]):
                    tx, ty = (int(v) for v in self._tiles[idx])
                    raise self._fail(
                        f"tile ({tx}, {ty}), array {name}: chunk missing or corrupt "
                        "(checksum mismatch)"
                    )
            stacked[name] = np.stack(blocks)
            del blocks
        stacked = {name: stacked[name] for name in arrays}
        if "counts" not in stacked:
            return stacked
        found = np.count_nonzero(stacked["counts"], axis=(1, 2))
        wrong = np.flatnonzero(found != self._tile_cells[picked])
        if wrong.size:
            idx = int(picked[wrong[0]])
            raise self._fail(
                f"tile {tuple(int(v) for v in self._tiles[idx])}: {int(found[wrong[0]])} "
                f"observed cells, the index says {int(self._tile_cells[idx])}"
            )
        return stacked

    def _tile_blocks(self, name: str, picked: np.ndarray, rel: np.ndarray) -> list[np.ndarray]:
        """The ``(T, T)`` or ``(T, T, K)`` block of array ``name`` of every tile ``picked``
        (array-relative tile coords ``rel``): decoded chunk files where :func:`_chunk_dir`
        allows, else one zarr read of their bounding rectangle."""
        t = self.tile_size
        arr = self._cell_arrays[name]
        folder = self._chunk_dirs[name]
        tx0, ty0 = self._origin
        if folder is not None:
            from numcodecs.blosc import decompress

            dtype = np.dtype(CELL_ARRAYS[name][0])
            shape = tuple(arr.chunks)
            extra = (0,) * (len(shape) - 2)  # the class axis is one chunk
            # Blosc adds a 16-byte header (and stores incompressible blocks as they are): a
            # chunk file beyond twice its decoded bytes is damaged, or a sparse or special file
            limit = 2 * dtype.itemsize * int(np.prod(shape)) + CHUNK_MAX_BYTES_EXTRA
            out = []
            for idx, (cx, cy) in zip(picked, rel, strict=True):
                key = arr.metadata.encode_chunk_key((int(cy), int(cx), *extra))
                try:
                    # a regular file only: a FIFO would block, /dev/zero be read forever
                    data = read_regular_bytes(folder / key, limit, "tile chunk", ValueError)
                except FileNotFoundError:
                    # an all-zero chunk is not written: zarr reads it as the fill value
                    out.append(np.zeros(shape, dtype))
                    continue
                except (OSError, ValueError) as exc:
                    # ValueError: not a regular file, or too large (read_regular_bytes)
                    tx, ty = (int(v) for v in self._tiles[idx])
                    raise self._fail(
                        f"array {name}: chunk of tile ({tx}, {ty}) is unreadable ({exc})"
                    ) from exc
                try:
                    block = _decode_chunk(data, dtype, shape, decompress)
                except Exception as exc:  # blosc raises several types for a damaged frame
                    tx, ty = (int(v) for v in self._tiles[idx])
                    raise self._fail(
                        f"array {name}: chunk of tile ({tx}, {ty}) cannot be decoded, corrupt "
                        f"({exc})"
                    ) from exc
                out.append(block)
            return out
        c0, r0 = int(rel[:, 0].min()), int(rel[:, 1].min())
        c1, r1 = int(rel[:, 0].max()) + 1, int(rel[:, 1].max()) + 1
        try:
            dense = np.asarray(arr[r0 * t : r1 * t, c0 * t : c1 * t])
        except Exception as exc:
            raise self._fail(
                f"array {name}: chunks of tiles tx {c0 + tx0}..{c1 - 1 + tx0}, ty "
                f"{r0 + ty0}..{r1 - 1 + ty0} cannot be decoded, corrupt ({exc})"
            ) from exc
        return [
            dense[(cy - r0) * t : (cy - r0 + 1) * t, (cx - c0) * t : (cx - c0 + 1) * t]
            for cx, cy in ((int(a), int(b)) for a, b in rel)
        ]

    def load(self, window: GridWindow | None = None) -> PanopticMap:
        """A :class:`PanopticMap` of the stored tiles ``window`` touches (default: all) with
        the whole landmark table."""
        return self._map_of(self.raw_cells(window))

    def _map_of(self, raw: RawCells) -> PanopticMap:
        """A map of the store's raw cells with its taxonomy, grid and landmark table."""
        try:
            return PanopticMap.from_raw_cells(
                raw,
                self._taxonomy,
                self.resolution,
                self.tile_size,
                self._landmarks,
                track_radius_m=self._radius,
            )
        except ValueError as exc:
            raise self._fail(f"invalid cell values ({exc})") from exc

    def layers(
        self,
        method: str = "evidential",
        window: GridWindow | None = None,
        *,
        probabilities: bool = True,
    ) -> MapLayers:
        """Dense layers of ``method`` over ``window`` (default: :meth:`window`), reading only
        the tiles it touches (see :meth:`PanopticMap.layers`)."""
        w = self._check_window(window)
        return self.load(w).layers(method, w, probabilities=probabilities)


def merge_and_write(
    target: StoreTarget, block: tuple[int, int], pieces: Sequence[CellBlock]
) -> BlockStats:
    """The root of a block's reduction: merge the last pieces and write the block."""
    return write_block(target, merge_pieces(target.grid, block, pieces))
