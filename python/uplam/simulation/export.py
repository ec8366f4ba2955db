"""Write a synthetic drive as an uplam-drive folder, optionally with several processes.

Frames are independent and deterministic (each has its own seeded streams), so worker
processes can each build the same drive from the configuration and write a contiguous share
of the frames; the files are byte-identical to a single-process write. The parent writes
the timestamps, poses, ground truth and, last, meta.json. Workers are started with "spawn"
(never fork a process that holds Rust thread pools) and each gets an equal share of the
CPU cores for its Rust ray casting.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

from uplam.config.simulation import SimulationConfig
from uplam.datasets.folder import (
    WrittenFrames,
    finish_drive,
    prepare_drive_folder,
    write_frames,
)
from uplam.simulation.drive import SyntheticDrive

POLL_S = 0.2


def _write_share(
    config: dict[str, Any],
    folder: str,
    indices: Sequence[int],
    perception: bool,
    labels: bool,
    done: Any,
    rayon_threads: int,
) -> dict[int, float]:
    # set before the first Rust call of this process, which starts rayon's thread pool
    os.environ["RAYON_NUM_THREADS"] = str(rayon_threads)
    drive = SyntheticDrive(SimulationConfig.model_validate(config))
    written = write_frames(
        drive,
        Path(folder),
        indices,
        perception=perception,
        labels=labels,
        progress=done.put,
    )
    return written.timestamps


def write_synthetic_drive(
    config: SimulationConfig,
    out: str | Path,
    *,
    workers: int = 1,
    perception: bool = True,
    labels: bool = True,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
    drive: SyntheticDrive | None = None,
) -> Path:
    """Generate the drive of ``config`` and write it to ``out`` (docs/dataset-format.md).

    workers: processes generating frames (1: this process only). progress(i) is called once
    per written frame, in completion order. ``drive`` may pass an already built
    ``SyntheticDrive(config)`` for the metadata. Returns the folder.
    """
    drive = drive or SyntheticDrive(config)
    folder = prepare_drive_folder(out, overwrite=overwrite)
    source = {"generator": "uplam.simulation", "config": config.model_dump(mode="json")}
    n = len(drive)
    workers = max(1, min(int(workers), n))
    if workers == 1:
        written = write_frames(
            drive, folder, range(n), perception=perception, labels=labels, progress=progress
        )
        finish_drive(folder, drive, written, source=source)
        return folder

    bounds = [round(k * n / workers) for k in range(workers + 1)]
    shares = [list(range(bounds[k], bounds[k + 1])) for k in range(workers)]
    threads = max(1, (os.cpu_count() or 1) // workers)
    ctx = multiprocessing.get_context("spawn")
    with ctx.Manager() as manager, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        done = manager.Queue()
        futures: list[Future[dict[int, float]]] = [
            pool.submit(
                _write_share,
                config.model_dump(mode="json"),
                str(folder),
                share,
                perception,
                labels,
                done,
                threads,
            )
            for share in shares
        ]
        reported = 0
        while reported < n:
            try:
                index = done.get(timeout=POLL_S)
            except queue.Empty:
                failed = [f for f in futures if f.done() and f.exception() is not None]
                if failed:
                    raise RuntimeError("a simulation worker failed") from failed[0].exception()
                if all(f.done() for f in futures):
                    break
                continue
            reported += 1
            if progress is not None:
                progress(int(index))
        timestamps: dict[int, float] = {}
        for f in futures:
            timestamps.update(f.result())
    written = WrittenFrames(
        timestamps=timestamps,
        calibration=drive.calibration,
        images=True,
        perception=perception,
        labels=labels,
    )
    finish_drive(folder, drive, written, source=source)
    return folder
