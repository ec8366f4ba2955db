"""What the tasks of a distributed build compute: partial maps, and blocks of merged tiles.

- :func:`build_partial`: one :class:`~uplam.distributed.drives.Partition` (a chunk of frames
  of one drive) -> a :class:`PartialMap`, built with :class:`uplam.mapping.MapBuilder` (the
  Rust grid). Its cells are grouped by *block* (``block_tiles`` x ``block_tiles`` tiles, block
  coordinates ``(floor(tx / B), floor(ty / B))``), so a block's rows are one slice.
- :func:`select_block`: the cells of one block of one partial map, landmark ids renamed
  (:class:`~uplam.distributed.landmarks.LandmarkRemap`); :func:`merge_pieces`: pieces of the
  same block -> one :class:`CellBlock`, merged by the Rust grid (sums and counts add, latest
  by its total order, instance = smallest id). The blocks of a build are reduced
  independently: a tree reduction keyed by block.

Everything here is a plain function of numpy arrays and documented dataclasses, so the same
code runs in-process or on Dask workers; nothing here imports dask.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uplam import _core
from uplam.config import UplamConfig
from uplam.distributed.drives import Partition
from uplam.distributed.landmarks import LandmarkRemap, PartitionLandmarks, TrackState
from uplam.mapping.builder import MapBuilder
from uplam.mapping.landmarks import LandmarkData
from uplam.mapping.panoptic_map import RAW_FIELDS, RawCells


@dataclass(frozen=True)
class GridSpec:
    """The grid every piece of a build shares: meters per cell, cells per tile edge, K,
    tiles per block edge."""

    resolution: float
    tile_size: int
    num_classes: int
    block_tiles: int

    @classmethod
    def from_config(cls, config: UplamConfig) -> GridSpec:
        return cls(
            float(config.mapping.resolution_m),
            int(config.mapping.tile_size_cells),
            config.taxonomy().num_classes,
            int(config.distributed.block_tiles),
        )

    @property
    def block_cells(self) -> int:
        """Cells per block edge."""
        return self.tile_size * self.block_tiles


def empty_raw(k: int) -> RawCells:
    return RawCells(
        ix=np.zeros(0, np.int64),
        iy=np.zeros(0, np.int64),
        counts=np.zeros(0, np.uint32),
        evidence=np.zeros((0, k), np.uint64),
        log_odds=np.zeros((0, k), np.int64),
        latest_alpha=np.zeros((0, k), np.float32),
        latest_timestamp=np.zeros(0, np.float64),
        instances=np.zeros(0, np.int32),
    )


def take_rows(raw: RawCells, rows: np.ndarray | slice) -> RawCells:
    """The cells ``rows`` of ``raw`` (contiguous copies)."""
    return RawCells(**{n: np.ascontiguousarray(getattr(raw, n)[rows]) for n in RAW_FIELDS})


def group_by_block(raw: RawCells, grid: GridSpec) -> tuple[RawCells, np.ndarray, np.ndarray]:
    """Cells reordered by block (blocks sorted by (by, bx), cells by (iy, ix) within), the
    block coordinates (B, 2) int64 (bx, by) and row offsets (B + 1,) int64."""
    span = grid.block_cells
    bx = np.floor_divide(raw.ix, span)
    by = np.floor_divide(raw.iy, span)
    order = np.lexsort((raw.ix, raw.iy, bx, by))
    if order.size == 0:
        return raw, np.zeros((0, 2), np.int64), np.zeros(1, np.int64)
    bx, by = bx[order], by[order]
    starts = np.flatnonzero(np.r_[True, (np.diff(bx) != 0) | (np.diff(by) != 0)])
    blocks = np.stack([bx[starts], by[starts]], axis=1).astype(np.int64)
    offsets = np.r_[starts, order.size].astype(np.int64)
    return take_rows(raw, order), blocks, offsets


@dataclass(frozen=True, eq=False)
class PartialMap:
    """The map of one partition, grouped by block.

    partition, drive, start, stop: what was built; raw: the cells (see
    :class:`uplam.mapping.RawCells`), grouped by block; blocks: (B, 2) int64 block coordinates
    (bx, by); offsets: (B + 1,) int64, block b's cells are rows ``offsets[b]:offsets[b + 1]``;
    tile_bounds: (tx_min, ty_min, tx_max, ty_max) of the observed tiles or None; landmarks:
    the partition's own landmark table (ids from 1); track_entry / track_exit: the tracker
    state after the first / last frame with associated points (None: no such frame), to
    continue the tracks across partitions; reports: per-frame columns (see
    :func:`report_columns`); counters: their totals; warnings: what the drive's loader found
    about its input while the partition read it (e.g. ``FolderDataset.perception_warnings``:
    probabilities stored as logits), one line each.
    """

    partition: int
    drive: int
    start: int
    stop: int
    raw: RawCells
    blocks: np.ndarray
    offsets: np.ndarray
    tile_bounds: tuple[int, int, int, int] | None
    landmarks: LandmarkData
    track_entry: TrackState | None
    track_exit: TrackState | None
    reports: dict[str, np.ndarray]
    counters: dict[str, int]
    warnings: tuple[str, ...] = ()

    @property
    def num_cells(self) -> int:
        return len(self.raw)

    def block_rows(self, block: tuple[int, int]) -> RawCells:
        """The cells of ``block`` (empty when the partition did not observe it)."""
        hit = np.flatnonzero((self.blocks[:, 0] == block[0]) & (self.blocks[:, 1] == block[1]))
        if hit.size == 0:
            return take_rows(self.raw, slice(0, 0))
        b = int(hit[0])
        return take_rows(self.raw, slice(int(self.offsets[b]), int(self.offsets[b + 1])))

    def landmark_part(self) -> PartitionLandmarks:
        """What the landmark fold needs of this partition."""
        return PartitionLandmarks(self.drive, self.landmarks, self.track_entry, self.track_exit)

    def summary(self) -> PartialSummary:
        """Everything but the cells: what the client gathers to plan the merge."""
        return PartialSummary(
            partition=self.partition,
            drive=self.drive,
            start=self.start,
            stop=self.stop,
            num_cells=self.num_cells,
            blocks=self.blocks,
            tile_bounds=self.tile_bounds,
            landmarks=self.landmarks,
            track_entry=self.track_entry,
            track_exit=self.track_exit,
            reports=self.reports,
            counters=self.counters,
            warnings=self.warnings,
        )


@dataclass(frozen=True, eq=False)
class PartialSummary:
    """A :class:`PartialMap` without its cells (the fields of the same names)."""

    partition: int
    drive: int
    start: int
    stop: int
    num_cells: int
    blocks: np.ndarray
    tile_bounds: tuple[int, int, int, int] | None
    landmarks: LandmarkData
    track_entry: TrackState | None
    track_exit: TrackState | None
    reports: dict[str, np.ndarray]
    counters: dict[str, int]
    warnings: tuple[str, ...] = ()

    def landmark_part(self) -> PartitionLandmarks:
        """What the landmark fold needs of this partition."""
        return PartitionLandmarks(self.drive, self.landmarks, self.track_entry, self.track_exit)


def report_columns(reports: Sequence[Any], drive: int) -> dict[str, np.ndarray]:
    """Per-frame reports (:class:`uplam.mapping.FrameReport`) as columns: ``drive``, ``index``
    (int64), ``timestamp`` (float64) and every counter (int64), one row per frame; compact
    enough for the client to hold millions of frames."""
    rows = [r.to_dict() for r in reports]
    names = ["drive", *(rows[0] if rows else ["index", "timestamp"])]
    out: dict[str, np.ndarray] = {}
    for name in names:
        if name == "drive":
            out[name] = np.full(len(rows), drive, np.int64)
        elif name == "timestamp":
            out[name] = np.array([r[name] for r in rows], np.float64)
        else:
            out[name] = np.array([r[name] for r in rows], np.int64)
    return out


def build_partial(partition: Partition, config: Mapping[str, Any]) -> PartialMap:
    """Open the partition's drive, integrate its frames, return the partial map.

    config: ``UplamConfig.model_dump(mode="json")`` (a plain dict crosses process borders).
    Poses: the partition's ``poses`` when given, else the dataset's ``gt_poses``, else each
    frame's ``pose_world_vehicle`` (the rule of ``uplam map``). Map timestamps: the frames'
    plus the drive's ``time_origin_s`` as resolved on the client (the same for every chunk).
    """
    from uplam.data.dataset import gt_poses, perception_warnings
    from uplam.perception.providers import resolve_perception

    cfg = UplamConfig.from_data(dict(config), source="config")
    grid = GridSpec.from_config(cfg)
    dataset = partition.source.open()
    provider = resolve_perception(partition.source.perception, partition.source.device)
    table = gt_poses(dataset) if partition.poses is None else None
    builder = MapBuilder(cfg, time_origin_s=partition.source.time_origin_s)
    entry = None
    for i in range(partition.start, partition.stop):
        frame = dataset[i]
        if partition.poses is not None:
            pose = partition.poses[i - partition.start]
        elif table is not None:
            pose = table[i]
        else:
            pose = frame.pose_world_vehicle
        if pose is None:
            raise ValueError(
                f"{partition.source.path}: frame {i} has no pose_world_vehicle and the dataset "
                "no gt_poses; give poses (--poses file:PATH)"
            )
        report = builder.integrate(frame, provider(frame), pose)
        # the tracker moves exactly on frames with associated points
        if entry is None and report.association.associated > 0:
            entry = TrackState(*builder.tracker.previous)
    exit_state = TrackState(*builder.tracker.previous) if entry is not None else None
    m = builder.map
    raw, blocks, offsets = group_by_block(m.raw_cells(), grid)
    bounds = None
    if len(raw):
        tx = np.floor_divide(raw.ix, grid.tile_size)
        ty = np.floor_divide(raw.iy, grid.tile_size)
        bounds = (int(tx.min()), int(ty.min()), int(tx.max()), int(ty.max()))
    reports = report_columns(builder.reports, partition.drive)
    return PartialMap(
        partition=partition.index,
        drive=partition.drive,
        start=partition.start,
        stop=partition.stop,
        raw=raw,
        blocks=blocks,
        offsets=offsets,
        tile_bounds=bounds,
        landmarks=m.landmark_data,
        track_entry=entry,
        track_exit=exit_state,
        reports=reports,
        counters=builder.counters.to_dict(),
        warnings=tuple(perception_warnings(dataset)),
    )


def summarize(partial: PartialMap | DriveFailure) -> PartialSummary | DriveFailure:
    """:meth:`PartialMap.summary` as a function (a task of its own); a failure as it is."""
    if isinstance(partial, DriveFailure):
        return partial
    return partial.summary()


@dataclass(frozen=True)
class DriveFailure:
    """A partition whose drive could not be read: partition, drive (indices of the job),
    path (the drive's), reason (the error's type and text)."""

    partition: int
    drive: int
    path: str
    reason: str


def drive_read_errors() -> tuple[type[BaseException], ...]:
    """The errors that mean a drive's data cannot be read (what ``skip_bad_drives`` skips):
    OSError (a missing, unreadable or vanished file), ValueError (malformed data; the drive
    folder's :class:`~uplam.datasets.folder.DriveFormatError` is one, so is a frame without a
    pose), EOFError and zipfile.BadZipFile (truncated NPZ/ZIP members). Programming errors
    (TypeError, AttributeError, ...), MemoryError and KeyboardInterrupt are not among them."""
    import zipfile

    return (OSError, ValueError, EOFError, zipfile.BadZipFile)


def build_partial_or_failure(
    partition: Partition, config: Mapping[str, Any]
) -> PartialMap | DriveFailure:
    """:func:`build_partial`, or a :class:`DriveFailure` when reading the drive raised one
    of :func:`drive_read_errors`. OSError other than a missing file is tried again up to
    ``distributed.retries`` times first (as Dask re-runs a task that raised), so a transient
    I/O error does not drop a drive; malformed data is not retried."""
    retries = int(dict(config).get("distributed", {}).get("retries", 0))
    errors = drive_read_errors()
    for attempt in range(retries + 1):
        try:
            return build_partial(partition, config)
        except errors as exc:
            transient = isinstance(exc, OSError) and not isinstance(exc, FileNotFoundError)
            if transient and attempt < retries:
                continue
            return DriveFailure(
                partition.index,
                partition.drive,
                partition.source.path,
                str(exc) or type(exc).__name__,
            )
    raise AssertionError("unreachable")  # pragma: no cover


@dataclass(frozen=True, eq=False)
class CellBlock:
    """Merged cells of one block: block (bx, by) and its cells sorted by (iy, ix)."""

    block: tuple[int, int]
    raw: RawCells


def merge_raw(grid: GridSpec, pieces: Sequence[RawCells]) -> RawCells:
    """The cells of the union of ``pieces`` (disjoint frame sets), merged by the Rust grid;
    sorted by (iy, ix). Every piece is validated as a map file is."""
    pieces = [p for p in pieces if len(p)]
    if not pieces:
        return empty_raw(grid.num_classes)

    def to_grid(raw: RawCells) -> _core.PanopticGrid:
        return _core.PanopticGrid.from_raw(
            grid.resolution,
            grid.tile_size,
            grid.num_classes,
            # arrays that crossed a network may be misaligned views of a message buffer
            *(np.require(getattr(raw, n), requirements=["C", "A"]) for n in RAW_FIELDS),
        )

    acc = to_grid(pieces[0])
    none = np.zeros(0, np.int32)
    for p in pieces[1:]:
        acc.merge_from(to_grid(p), none, none)
    out = acc.raw()
    return RawCells(**{n: out[n] for n in RAW_FIELDS})


def select_block(partial: PartialMap, block: tuple[int, int], remap: LandmarkRemap) -> CellBlock:
    """The cells of ``block`` in ``partial`` with their landmark ids renamed by ``remap``
    (runs where the partial map is, so only the block's rows travel)."""
    rows = partial.block_rows(block)
    fields = {n: getattr(rows, n) for n in RAW_FIELDS}
    fields["instances"] = remap.apply(rows.instances)
    return CellBlock((int(block[0]), int(block[1])), RawCells(**fields))


def merge_pieces(grid: GridSpec, block: tuple[int, int], pieces: Sequence[CellBlock]) -> CellBlock:
    """Merge pieces of the same block (from disjoint frame sets) into one."""
    for piece in pieces:
        if tuple(piece.block) != tuple(block):
            raise ValueError(f"pieces: block {piece.block} given to the merge of block {block}")
    return CellBlock((int(block[0]), int(block[1])), merge_raw(grid, [p.raw for p in pieces]))


# partial maps on disk ----------------------------------------------------------------------
# When a build writes a tile store, each partition task writes its partial map to a scratch
# file next to the store and returns only the summary, so no process ever holds more than one
# partial map or one block's pieces: the build's memory does not grow with the map.
PARTIAL_FILE_FORMAT = "uplam-partial-map"


def partial_file_name(partition: int) -> str:
    return f"partial-{partition:07d}.npz"


def write_partial_file(partial: PartialMap, path: str | Path) -> Path:
    """Write ``partial``'s cells, one group of members per block (``b{i}/{field}.npy``, block
    i of ``blocks.npy``), as a ZIP (deflate level 1: about half the 112 bytes per cell of the
    raw arrays, for ~15% of the time of building the partition); atomic (temporary file +
    rename)."""
    import json
    import zipfile

    from uplam.io.atomic import atomic_write

    target = Path(path)
    header = {"format": PARTIAL_FILE_FORMAT, "version": 1, "partition": partial.partition}
    with (
        atomic_write(target) as handle,
        zipfile.ZipFile(handle, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf,
    ):
        zf.writestr("header.json", json.dumps(header))

        def put(name: str, arr: np.ndarray) -> None:
            with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.ascontiguousarray(arr), allow_pickle=False)

        put("blocks", partial.blocks)
        for b in range(partial.blocks.shape[0]):
            rows = slice(int(partial.offsets[b]), int(partial.offsets[b + 1]))
            for name in RAW_FIELDS:
                put(f"b{b}/{name}", getattr(partial.raw, name)[rows])
    return target


def read_partial_block(path: str | Path, block: tuple[int, int]) -> RawCells:
    """The cells of ``block`` in a partial map file (reads only that block's members)."""
    import zipfile

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: partial map file is missing (scratch folder removed?)")
    try:
        with np.load(p, allow_pickle=False) as npz:
            blocks = npz["blocks"]
            hit = np.flatnonzero((blocks[:, 0] == block[0]) & (blocks[:, 1] == block[1]))
            if hit.size == 0:
                raise ValueError(f"{p}: block {tuple(block)} is not in this partial map")
            b = int(hit[0])
            return RawCells(**{name: npz[f"b{b}/{name}"] for name in RAW_FIELDS})
    except (zipfile.BadZipFile, KeyError, OSError, EOFError) as exc:
        raise ValueError(f"{p}: corrupt or truncated partial map file ({exc})") from exc


def build_partial_file(
    partition: Partition, config: Mapping[str, Any], scratch: str, skip_bad: bool = False
) -> PartialSummary | DriveFailure:
    """:func:`build_partial`, the cells written to ``scratch/partial-NNNNNNN.npz``; returns
    the summary (a rerun after a lost worker rewrites the same file). With ``skip_bad``, as
    :func:`build_partial_or_failure` (a drive that cannot be read gives a
    :class:`DriveFailure` and no file)."""
    partial = build_partial_or_failure(partition, config) if skip_bad else None
    if isinstance(partial, DriveFailure):
        return partial
    if partial is None:
        partial = build_partial(partition, config)
    write_partial_file(partial, Path(scratch) / partial_file_name(partition.index))
    return partial.summary()


def select_block_file(path: str, block: tuple[int, int], remap: LandmarkRemap) -> CellBlock:
    """:func:`select_block` from a partial map file."""
    rows = read_partial_block(path, block)
    fields = {n: getattr(rows, n) for n in RAW_FIELDS}
    fields["instances"] = remap.apply(rows.instances)
    return CellBlock((int(block[0]), int(block[1])), RawCells(**fields))
