"""Fleet-scale map building: many drives, partitioned over workers, merged tile by tile.

The build, for drives ``D1 .. Dn`` and a cluster (or this process):

1. every drive is cut into partitions of ``distributed.chunk_frames`` consecutive frames
   (:func:`~uplam.distributed.drives.plan_partitions`); one task per partition opens its
   drive, builds a partial map with the Rust grid and keeps it on its worker;
2. the client gathers only the partial maps' summaries (blocks touched, landmark tables,
   per-frame reports) and folds the landmark tables in partition order
   (:func:`~uplam.distributed.landmarks.merge_landmark_tables`), which fixes every partial
   map's renaming of landmark ids;
3. per block of ``block_tiles`` x ``block_tiles`` tiles: one task per partial map that
   observed it cuts out the block's cells (renamed ids), then a tree of merge tasks of
   fan-in ``merge_fan_in`` reduces them; the root writes the block into the tile store
   (or hands it back when the build keeps the map in memory);
4. the client writes the tile index and landmarks and marks the store complete.

Deterministic: the cells are bit-identical to those of one ``MapBuilder`` per drive merged in
order (fixed-point sums; any partitioning, any number of workers), and so is the landmark table
(tracks continued across chunk borders; within a drive ids by first appearance, across drives
by ``PanopticMap.merge``'s rule; point sums up to float64 rounding), then consolidated as
:meth:`uplam.mapping.MapBuilder.final_map` does when ``landmarks.consolidate`` is on. The
instance layer keeps, per cell, the smallest id among the landmarks hitting it, decided per
partial map before renaming: in a cell hit by two landmarks it can name the other one than a
single-process build does.
"""

from __future__ import annotations

import hashlib
import heapq
import os
import shutil
import time
import uuid
import warnings
from collections.abc import Sequence
from contextlib import AbstractContextManager, nullcontext, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from uplam.config import UplamConfig
from uplam.data.registry import DataloaderRegistry
from uplam.distributed.drives import (
    DriveSpec,
    Partition,
    ResolvedDrive,
    plan_partitions,
    share_world_frame,
)
from uplam.distributed.executor import DaskExecutor, LocalExecutor, connect
from uplam.distributed.landmarks import LandmarkRemap, merge_landmark_tables
from uplam.distributed.partial import (
    CellBlock,
    DriveFailure,
    GridSpec,
    PartialSummary,
    build_partial,
    build_partial_file,
    build_partial_or_failure,
    empty_raw,
    merge_pieces,
    partial_file_name,
    select_block,
    select_block_file,
    summarize,
)
from uplam.mapping.landmarks import LandmarkData, consolidate_landmarks
from uplam.mapping.panoptic_map import RAW_FIELDS, PanopticMap, RawCells


@dataclass(frozen=True)
class SkippedDrive:
    """A drive left out of the map by ``skip_bad_drives``: drive (its index in the drives
    given to :func:`build_map`), path (as given), reason (the error's text)."""

    drive: int
    path: str
    reason: str


class ClockOverlapWarning(UserWarning):
    """Drives of one build whose map times (frame timestamps plus ``time_origin_s``)
    overlap: they are not on one clock, so "latest" does not keep the later drive."""


@dataclass(frozen=True, eq=False)
class BuildResult:
    """What :func:`build_map` produced.

    store: the tile store (when a store path was given), else None; map: the map in memory
    (when no store path was given), else None; landmarks: the merged landmark data; reports:
    per-frame columns (``drive``: the index in the drives given, ``index``, ``timestamp`` and
    the counters of :class:`uplam.mapping.FrameReport`; (F,) arrays, drives and frames in
    order); counters: their totals;
    partitions, blocks, workers: the size of the job; timings_s: seconds per stage; skipped:
    the drives left out (``skip_bad_drives``), in drive order; warnings: one line each: each
    drive's loader findings about its input (``DRIVE: ...``, e.g. probabilities stored as
    logits), then drives whose map times overlap (:class:`ClockOverlapWarning`, also issued
    as a warning).
    """

    store: Any
    map: PanopticMap | None
    landmarks: LandmarkData
    reports: dict[str, np.ndarray]
    counters: dict[str, int]
    partitions: int
    blocks: int
    workers: int
    timings_s: dict[str, float] = field(default_factory=dict)
    skipped: tuple[SkippedDrive, ...] = ()
    warnings: tuple[str, ...] = ()

    def open_map(self) -> PanopticMap:
        """The whole map in memory (from the store when there is one)."""
        if self.map is not None:
            return self.map
        return self.store.load()


def _sum_counters(summaries: Sequence[PartialSummary]) -> dict[str, int]:
    total: dict[str, int] = {}
    for s in summaries:
        for key, value in s.counters.items():
            total[key] = total.get(key, 0) + int(value)
    return total


def _union_bounds(summaries: Sequence[PartialSummary]) -> tuple[int, int, int, int] | None:
    b = [s.tile_bounds for s in summaries if s.tile_bounds is not None]
    if not b:
        return None
    return (min(x[0] for x in b), min(x[1] for x in b), max(x[2] for x in b), max(x[3] for x in b))


def _chunks(items: list[Any], size: int) -> list[list[Any]]:
    return [items[i : i + size] for i in range(0, len(items), size)]


def build_map(
    drives: Sequence[DriveSpec | str | Path],
    config: UplamConfig | None = None,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    client: Any = None,
    store: str | Path | None = None,
    overwrite: bool = False,
    registry: DataloaderRegistry | None = None,
    progress: bool = False,
    partials_dir: str | Path | None = None,
    skip_bad_drives: bool | None = None,
) -> BuildResult:
    """Build one map from ``drives`` (see the module docstring).

    drives: :class:`DriveSpec` (or paths, opened with the guessed dataloader); config: grid,
    landmarks and the ``distributed`` section (chunking, blocks, fan-in, retries,
    compression); scheduler: None (in this process, no dask needed), ``"local"`` (a
    LocalCluster of ``workers`` processes) or a scheduler address; client: an existing
    ``distributed.Client`` instead of ``scheduler``; store: a folder for the tile store
    (needed for maps larger than memory; None keeps the map in memory); overwrite: replace an
    existing store. A build that fails or is interrupted (KeyboardInterrupt) removes the
    unfinished store it created at a path that did not exist before (a store it overwrote
    stays, incomplete, and is refused on open). Raises ValueError / FileNotFoundError /
    ImportError on bad input before any task runs.

    partials_dir: an existing folder for the partial maps' files (``.partials-<run id>``
    inside it, removed at the end), so that memory does not grow with the number of
    partitions; every worker must see it at the same path. Default: beside the store when
    there is one, else the partial maps stay in memory (this process's, or the workers').
    skip_bad_drives (default: ``distributed.skip_bad_drives``): a drive that cannot be
    opened (:class:`~uplam.datasets.folder.DriveFormatError`, OSError) or whose partition
    raises one of :func:`~uplam.distributed.partial.drive_read_errors` is left out, all its
    partitions with it, and listed in ``BuildResult.skipped``: the map is that of the other
    drives, bit for bit. When every drive is left out, ValueError (:func:`failed_part_way`).
    """
    cfg = config if config is not None else UplamConfig()
    specs = [d if isinstance(d, DriveSpec) else DriveSpec(str(d)) for d in drives]
    if not specs:
        raise ValueError("drives: give at least one drive")
    if client is not None and scheduler is not None:
        raise ValueError("give either client or scheduler, not both")
    if store is not None:
        from uplam.distributed.store import _zarr

        _zarr()
        if Path(store).exists() and not overwrite:
            raise FileExistsError(f"{store}: already exists (pass overwrite=True to replace it)")
    dist = cfg.distributed
    skip = dist.skip_bad_drives if skip_bad_drives is None else bool(skip_bad_drives)
    scratch_parent = None
    if partials_dir is not None:
        scratch_parent = Path(partials_dir).expanduser().resolve()
        if not scratch_parent.is_dir():
            raise FileNotFoundError(f"partials_dir: {partials_dir} is not an existing folder")
    # one registry for the whole build (the default one scans the installed entry points)
    reg = registry if registry is not None else DataloaderRegistry.default()
    kept, skipped = _resolve_drives(specs, reg, cfg, skip)
    if not kept:
        error = ValueError(_all_failed(skipped))
        _mark_part_way(error)
        raise error
    resolved = share_world_frame([d for _, d in kept])
    _refuse_overlapping_frames(resolved)
    context: AbstractContextManager[Any]
    if client is not None:
        context = nullcontext(DaskExecutor(client, dist.retries))
    elif scheduler is not None:
        context = connect(scheduler, workers, dist.retries)
    else:
        context = nullcontext(LocalExecutor())
    # partial maps go to files beside the store, so memory does not grow with the map
    where = None if store is None else Path(store).expanduser().resolve()
    existed = where is not None and (where.exists() or where.is_symlink())
    job: _Job | None = None
    scratch: Path | None = None
    try:
        with context as executor:
            partitions = plan_partitions(resolved, dist.chunk_frames)
            job = _Job(
                executor,
                cfg,
                partitions,
                progress,
                skip_bad=skip,
                drive_ids=[i for i, _ in kept],
                given_paths=[spec.path for spec in specs],
                skipped=skipped,
            )
            try:
                # named per build: never a user's folder, never another build's scratch
                if scratch_parent is not None:
                    scratch = scratch_parent / f".partials-{job.run_id}"
                elif where is not None:
                    scratch = where.with_name(f"{where.name}.partials-{job.run_id}")
                if scratch is not None:
                    scratch.mkdir(parents=True)
                return job.run(where, scratch, overwrite)
            except Exception as exc:
                _mark_part_way(exc)
                raise
    except BaseException:
        # a store this build created (the path did not exist) but did not finish is removed,
        # after the cluster's workers are gone (a local cluster) or the client is closed
        if where is not None and job is not None and job.unfinished_store and not existed:
            shutil.rmtree(where, ignore_errors=True)
        raise
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


_PART_WAY = "uplam_failed_part_way"


def _mark_part_way(exc: BaseException) -> None:
    """Note on ``exc`` that it came from the build's tasks, after its inputs were accepted."""
    with suppress(AttributeError, TypeError):  # an exception type without a __dict__
        setattr(exc, _PART_WAY, True)


def failed_part_way(exc: BaseException) -> bool:
    """Whether :func:`build_map` raised ``exc`` while its tasks ran (a frame it could not
    read, a full disk), not while checking its inputs: the CLI's exit status 1, not 2."""
    return bool(getattr(exc, _PART_WAY, False))


def _resolve_drives(
    specs: list[DriveSpec], registry: DataloaderRegistry, cfg: UplamConfig, skip: bool
) -> tuple[list[tuple[int, ResolvedDrive]], tuple[SkippedDrive, ...]]:
    """The drives resolved, with their indices; with ``skip``, a drive that cannot be opened
    (a malformed drive folder, a missing or unreadable file) is listed as skipped instead of
    refusing the build (a loader that cannot be guessed, other classes than the
    configuration's or bad options are refused in any case)."""
    from uplam.datasets.folder import DriveFormatError

    kept: list[tuple[int, ResolvedDrive]] = []
    skipped: list[SkippedDrive] = []
    taxonomy = cfg.taxonomy()
    for i, spec in enumerate(specs):
        try:
            kept.append((i, spec.resolved(registry, taxonomy)))
        except (DriveFormatError, OSError) as exc:
            if not skip:
                raise
            skipped.append(SkippedDrive(i, spec.path, str(exc) or type(exc).__name__))
    return kept, tuple(skipped)


def _all_failed(skipped: Sequence[SkippedDrive]) -> str:
    first = skipped[0]
    return (
        f"every drive was skipped ({len(skipped)}, none could be read); the first: "
        f"{first.path}: {first.reason}"
    )


# what says which recording a drive folder holds: files read whole, and the folder of its
# scans, whose first file's first bytes are read (two drives of one car with timestamps from
# 0 can share meta.json and timestamps.txt; their scans differ)
_RECORDING_FILES = (
    (("meta.json", "timestamps.txt"), "lidar"),
    (("velodyne_points/timestamps.txt", "oxts/timestamps.txt"), "velodyne_points/data"),
)
_SCAN_BYTES = 1 << 16


def _identities(path: str) -> list[object]:
    """Keys that name a drive beside its resolved path: (st_dev, st_ino) of the path and, for
    a folder, of its ``meta.json`` (the same drive through a bind mount, or a folder of hard
    links to another's files), and a digest of the files that say which recording it holds
    (a copy of an uplam drive or of a KITTI raw drive: the same calibration, timestamps and
    first scan)."""
    out: list[object] = []
    for p in (path, os.path.join(path, "meta.json")):
        try:
            st = os.stat(p)
        except OSError:
            continue
        out.append((st.st_dev, st.st_ino))
    for names, scans in _RECORDING_FILES:
        files = [os.path.join(path, n) for n in names]
        if not all(os.path.isfile(f) for f in files):
            continue
        digest = hashlib.sha256()
        try:
            for f in files:
                with open(f, "rb") as fh:
                    digest.update(hashlib.sha256(fh.read()).digest())
            first = min(os.listdir(os.path.join(path, scans)))
            with open(os.path.join(path, scans, first), "rb") as fh:
                digest.update(hashlib.sha256(fh.read(_SCAN_BYTES)).digest())
        except (OSError, ValueError):  # no scan folder, an empty one, an unreadable file
            continue
        out.append(("recording", names, digest.hexdigest()))
        break
    return out


def _refuse_overlapping_frames(drives: list[ResolvedDrive]) -> None:
    """A frame given twice would be counted twice: refuse drives whose frame ranges of one
    drive overlap (the same drive cut into disjoint ranges is fine). The same drive is the
    same resolved path (symbolic links followed), the same folder or file (device and inode)
    or the same ``meta.json`` (a folder of hard links to another's files)."""
    seen: dict[object, list[tuple[int, int, str]]] = {}
    for d in drives:
        keys: list[object] = [d.path, *_identities(d.path)]
        for key in keys:
            for start, stop, path in seen.get(key, []):
                if d.start < stop and start < d.stop:
                    alias = "" if path == d.path else f" (the same drive as {path})"
                    raise ValueError(
                        f"drives: {d.path} frames {d.start}..{d.stop} overlap frames "
                        f"{start}..{stop} given before{alias} (they would be counted twice)"
                    )
        for key in dict.fromkeys(keys):
            seen.setdefault(key, []).append((d.start, d.stop, d.path))


class _Job:
    """One build: submits the tasks of the module docstring's steps 1-4 to ``executor``."""

    def __init__(
        self,
        executor: Any,
        cfg: UplamConfig,
        partitions: list[Partition],
        progress: bool,
        *,
        skip_bad: bool,
        drive_ids: list[int],
        given_paths: list[str],
        skipped: tuple[SkippedDrive, ...],
    ) -> None:
        self.executor = executor
        self.skip_bad = skip_bad
        # the index, among the drives given, of each drive of the job (some may be skipped)
        self.drive_ids = drive_ids
        self.given_paths = given_paths
        self.skipped = skipped
        self.cfg = cfg
        self.cfg_data = cfg.model_dump(mode="json")
        self.grid = GridSpec.from_config(cfg)
        self.partitions = partitions
        self.progress = progress
        self.run_id = uuid.uuid4().hex[:8]
        # True from the tile store's creation until it is complete (see build_map's cleanup)
        self.unfinished_store = False
        self.timings: dict[str, float] = {}

    def key(self, kind: str, *parts: object) -> str:
        """A task key unique to this build, readable on the Dask dashboard."""
        return "-".join(["uplam", kind, self.run_id, *map(str, parts)])

    def build_partials(
        self, scratch: Path | None
    ) -> tuple[list[Any], list[PartialSummary | DriveFailure]]:
        """Step 1: a handle per partition for the block cuts (a file path when the partial
        maps go to ``scratch``, else the future holding the map) and the summaries."""
        ex = self.executor
        show = self.progress and isinstance(ex, LocalExecutor)
        parts = tqdm(self.partitions, desc="partials", unit="part", disable=not show)
        if scratch is not None:
            handles: list[Any] = [
                str(scratch / partial_file_name(p.index)) for p in self.partitions
            ]
            summaries = [
                ex.submit(
                    build_partial_file,
                    p,
                    self.cfg_data,
                    str(scratch),
                    self.skip_bad,
                    key=self.key("partial", p.index),
                )
                for p in parts
            ]
        else:
            build = build_partial_or_failure if self.skip_bad else build_partial
            handles = [
                ex.submit(build, p, self.cfg_data, key=self.key("partial", p.index)) for p in parts
            ]
            summaries = [
                ex.submit(summarize, h, key=self.key("summary", i)) for i, h in enumerate(handles)
            ]
        return handles, ex.gather(summaries, desc="partials", progress=self.progress)

    def reduce_block(
        self,
        block: tuple[int, int],
        sources: list[tuple[Any, LandmarkRemap]],
        from_files: bool,
        target: Any,
    ) -> Any:
        """Step 3 for one block: cut it out of every partial map, merge the pieces in a tree
        of fan-in ``merge_fan_in``; the root writes the block (``target``) or returns it."""
        from uplam.distributed import store as tile_store

        ex, tag = self.executor, f"{block[0]}_{block[1]}"
        select = select_block_file if from_files else select_block
        level = [
            ex.submit(select, handle, block, remap, key=self.key("select", tag, i))
            for i, (handle, remap) in enumerate(sources)
        ]
        fan, depth = self.cfg.distributed.merge_fan_in, 0
        while len(level) > fan:
            level = [
                ex.submit(
                    merge_pieces, self.grid, block, group, key=self.key("merge", tag, depth, j)
                )
                for j, group in enumerate(_chunks(level, fan))
            ]
            depth += 1
        if target is not None:
            return ex.submit(
                tile_store.merge_and_write, target, block, level, key=self.key("write", tag)
            )
        return ex.submit(merge_pieces, self.grid, block, level, key=self.key("root", tag))

    def run(self, store: Path | None, scratch: Path | None, overwrite: bool) -> BuildResult:
        from uplam.distributed import store as tile_store

        cfg, t0 = self.cfg, time.perf_counter()
        handles, gathered = self.build_partials(scratch)
        summaries = self.leave_out_failed(gathered)
        self.timings["partials"] = time.perf_counter() - t0
        notes = []
        # the loaders' findings about each drive's input, from its first partition that has
        # any: every partition reads the drive anew and checks the first file it reads, so
        # the others repeat them with other file names
        reported: set[int] = set()
        for s in sorted(summaries, key=lambda s: (s.drive, s.start)):
            if s.warnings and s.drive not in reported:
                reported.add(s.drive)
                path = self.given_paths[self.drive_ids[s.drive]]
                notes += [f"{path}: {line}" for line in s.warnings]
        overlap = self.clock_overlap(summaries)
        if overlap is not None:
            # stacklevel: the caller of build_map
            warnings.warn(overlap, ClockOverlapWarning, stacklevel=3)
            notes.append(overlap)

        t1 = time.perf_counter()
        landmarks, remaps = merge_landmark_tables(
            [s.landmark_part() for s in summaries], cfg.landmarks.track_radius_m
        )
        if cfg.landmarks.consolidate:
            # as MapBuilder.final_map: one landmark per object, tracks broken by misses re-joined
            landmarks, old, new = consolidate_landmarks(landmarks, cfg.landmarks.track_radius_m)
            remaps = [r.then(LandmarkRemap(old, new)) for r in remaps]
        # per block, the partial maps observing it: (partition index, row of the summaries)
        touching: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for row, s in enumerate(summaries):
            for bx, by in s.blocks:
                touching.setdefault((int(bx), int(by)), []).append((s.partition, row))
        blocks = sorted(touching, key=lambda b: (b[1], b[0]))
        target = None
        if store is not None:
            target = tile_store.create_store(
                store,
                self.grid,
                cfg.taxonomy(),
                _union_bounds(summaries),
                track_radius_m=cfg.landmarks.track_radius_m,
                compression_level=cfg.distributed.compression_level,
                overwrite=overwrite,
            )
            self.unfinished_store = True
        roots = [
            self.reduce_block(
                block,
                [(handles[i], remaps[row]) for i, row in touching[block]],
                scratch is not None,
                target,
            )
            for block in blocks
        ]
        results = self.executor.gather(roots, desc="blocks", progress=self.progress)
        # the partial maps (in this process, or futures pinning them on the workers) are not
        # needed once every block is merged: let them go before the map is assembled
        del handles, roots
        self.timings["merge"] = time.perf_counter() - t1

        t2 = time.perf_counter()
        opened = in_memory = None
        if target is not None:
            opened = tile_store.finalize_store(target, results, landmarks)
            self.unfinished_store = False
        else:
            in_memory = _assemble(results, self.grid, cfg, landmarks)
        self.timings["finalize"] = time.perf_counter() - t2
        with_rows = [s.reports for s in summaries if s.reports["drive"].size]
        reports = {
            name: np.concatenate([r[name] for r in with_rows]) for name in (with_rows or [{}])[0]
        }
        if "drive" in reports:
            # the drives' indices among those given (the job's differ when some were skipped)
            reports["drive"] = np.asarray(self.drive_ids, np.int64)[reports["drive"]]
        return BuildResult(
            store=opened,
            map=in_memory,
            landmarks=landmarks,
            reports=reports,
            counters=_sum_counters(summaries),
            partitions=len(self.partitions),
            blocks=len(blocks),
            workers=self.executor.workers,
            timings_s=self.timings,
            skipped=self.skipped,
            warnings=tuple(notes),
        )

    def clock_overlap(self, summaries: Sequence[PartialSummary]) -> str | None:
        """The warning's text when the map-time ranges (timestamps plus ``time_origin_s``) of
        two drives overlap and one of them states no origin, else None. The chunks of one
        drive are one range: they share the drive's clock, so their times legitimately
        interleave."""
        sources = {p.index: p.source for p in self.partitions}
        ranges: dict[int, tuple[float, float]] = {}
        boxes: dict[int, tuple[int, int, int, int]] = {}
        unclocked: set[int] = set()
        for s in summaries:
            stamps = s.reports["timestamp"]
            if not stamps.size or s.tile_bounds is None:
                continue  # no observed cell: nothing "latest" could get wrong
            origin = sources[s.partition].time_origin_s
            if origin is None:
                unclocked.add(s.drive)
            shift = 0.0 if origin is None else origin
            lo, hi = float(stamps.min()) + shift, float(stamps.max()) + shift
            old = ranges.get(s.drive)
            ranges[s.drive] = (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))
            box = boxes.get(s.drive)
            t = s.tile_bounds
            boxes[s.drive] = t if box is None else _box_union(box, t)
        # drives that all state where their clocks start and still overlap were recorded at
        # the same time (two cars): "latest" is then right, and a warning would be noise;
        # drives whose observed tiles lie apart (other towns) share no cell to get wrong
        drives = overlapping(ranges, boxes)
        without = sum(d in unclocked for d in drives)
        if not without:
            return None
        shown = ", ".join(
            f"{self.given_paths[self.drive_ids[d]]} {ranges[d][0]:.3f}..{ranges[d][1]:.3f} s"
            for d in drives[:4]
        )
        more = f" and {len(drives) - 4} more" if len(drives) > 4 else ""
        return (
            f"drives over one area with overlapping map times ({shown}{more}): "
            f'"latest" keeps per cell the larger time, not the later drive\'s, as {without} of '
            "them state no clock start (time_origin_s; docs/scaling.md)"
        )

    def leave_out_failed(
        self, gathered: list[PartialSummary | DriveFailure]
    ) -> list[PartialSummary]:
        """The summaries of the drives of which every partition was built; the others'
        drives are added to ``skipped`` (one entry per drive, the reason of its first failed
        partition). Raises ValueError when no drive is left."""
        failed: dict[int, DriveFailure] = {}
        for s in gathered:
            if isinstance(s, DriveFailure):
                failed.setdefault(s.drive, s)
        if not failed:
            return [s for s in gathered if not isinstance(s, DriveFailure)]
        ids = self.drive_ids
        new = [SkippedDrive(ids[d], self.given_paths[ids[d]], f.reason) for d, f in failed.items()]
        self.skipped = tuple(sorted([*self.skipped, *new], key=lambda s: s.drive))
        kept = [s for s in gathered if not isinstance(s, DriveFailure) and s.drive not in failed]
        if not kept:
            raise ValueError(_all_failed(self.skipped))
        return kept


def _box_union(
    a: tuple[int, int, int, int], b: tuple[int, int, int, int]
) -> tuple[int, int, int, int]:
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


def overlapping(
    ranges: dict[int, tuple[float, float]],
    boxes: dict[int, tuple[int, int, int, int]] | None = None,
) -> list[int]:
    """The keys of the closed intervals ``(lo, hi)`` that overlap another one, sorted. With
    ``boxes`` (per key (x0, y0, x1, y1), inclusive; keys without one never overlap) a pair
    counts only when its boxes intersect too."""
    if boxes is not None:
        return _overlapping_in_time_and_area(ranges, boxes)
    # O(n log n): a sweep in order of ``lo``, each interval marked at most once
    order = sorted(ranges, key=lambda k: ranges[k])
    marked: set[int] = set()
    ends: list[tuple[float, int]] = []  # heap of (hi, key) of the intervals begun so far
    unmarked: list[int] = []  # begun, not yet marked, possibly still open
    for key in order:
        lo, hi = ranges[key]
        while ends and ends[0][0] < lo:
            heapq.heappop(ends)
        if ends:
            marked.add(key)
            marked.update(k for k in unmarked if ranges[k][1] >= lo)
            unmarked = []
        heapq.heappush(ends, (hi, key))
        if key not in marked:
            unmarked.append(key)
    return sorted(marked)


def _overlapping_in_time_and_area(
    ranges: dict[int, tuple[float, float]], boxes: dict[int, tuple[int, int, int, int]]
) -> list[int]:
    """:func:`overlapping` with boxes: in order of ``lo``, each key against the earlier keys
    whose intervals are still open, vectorized (a quadratic worst case when all intervals
    overlap, e.g. 10,000 drives whose clocks all start at 0: 1.3 s on 2 busy cores)."""
    keys = sorted((k for k in ranges if k in boxes), key=lambda k: ranges[k])
    if len(keys) < 2:
        return []
    lo = np.array([ranges[k][0] for k in keys])
    hi = np.array([ranges[k][1] for k in keys])
    box = np.array([boxes[k] for k in keys], dtype=np.int64)
    marked = np.zeros(len(keys), dtype=bool)
    for i in range(1, len(keys)):
        earlier = np.flatnonzero(hi[:i] >= lo[i])  # lo[j] <= lo[i] by the order
        if not earlier.size:
            continue
        b = box[earlier]
        hit = earlier[
            (b[:, 0] <= box[i, 2])
            & (box[i, 0] <= b[:, 2])
            & (b[:, 1] <= box[i, 3])
            & (box[i, 1] <= b[:, 3])
        ]
        if hit.size:
            marked[i] = True
            marked[hit] = True
    return sorted(k for k, m in zip(keys, marked, strict=True) if m)


def _assemble(
    blocks: Sequence[CellBlock], grid: GridSpec, cfg: UplamConfig, landmarks: LandmarkData
) -> PanopticMap:
    """One in-memory map from merged blocks (cells of different blocks never overlap)."""
    if blocks:
        raw = RawCells(
            **{n: np.concatenate([getattr(b.raw, n) for b in blocks]) for n in RAW_FIELDS}
        )
    else:
        raw = empty_raw(grid.num_classes)
    return PanopticMap.from_raw_cells(
        raw,
        cfg.taxonomy(),
        grid.resolution,
        grid.tile_size,
        landmarks,
        track_radius_m=cfg.landmarks.track_radius_m,
    )
