"""Where the tasks of a build run: in this process, or on a Dask cluster.

Both executors take the same calls, so one orchestration (:mod:`uplam.distributed.build`)
drives both. ``submit`` returns a handle that later ``submit`` calls accept as arguments
(also inside lists and tuples); ``gather`` turns handles into results. Dask is imported only
by :class:`DaskExecutor` and :func:`connect`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from tqdm import tqdm

# Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536 (freed memory goes back to
# the OS at once) and one BLAS/OpenMP thread. Setting any trim threshold also freezes glibc's
# mmap threshold at 128 KiB, so every multi-MB NumPy temporary of a frame is mmap'ed and
# page-faulted anew: per-frame work ran 1.5-2x slower in a worker than in a plain process
# here. Both thresholds at 64 MiB remove that and still return large frees to the OS. They
# act only when set before the worker process starts (Dask's pre-spawn-environ).
MALLOC_THRESHOLD = str(64 << 20)


def worker_env(workers: int) -> dict[str, str]:
    """Environment of the worker processes of a local cluster of ``workers`` processes: the
    malloc thresholds above, and the Rust core's thread pool and the BLAS/OpenMP pools
    each get an equal share of the CPUs (one worker uses the whole machine, N workers do not
    oversubscribe it)."""
    share = str(max(1, (os.cpu_count() or 1) // max(1, workers)))
    threads = {
        name: share
        for name in (
            "RAYON_NUM_THREADS",
            "OMP_NUM_THREADS",
            "OPENBLAS_NUM_THREADS",
            "MKL_NUM_THREADS",
        )
    }
    return {
        "MALLOC_TRIM_THRESHOLD_": MALLOC_THRESHOLD,
        "MALLOC_MMAP_THRESHOLD_": MALLOC_THRESHOLD,
        **threads,
    }


def local_cluster(workers: int) -> Any:
    """A ``distributed.LocalCluster`` of ``workers`` processes, one thread each, with
    :func:`worker_env` set before the processes start, the workers' statistical profiler off
    (its 10 ms stack samples compete for the GIL with the CPU-bound tasks), quiet logs and a
    dashboard on a free port. (Dask puts pre-spawn variables into this process's environment
    too.)"""
    import dask

    distributed = _import_distributed()
    with dask.config.set(
        {
            "distributed.nanny.pre-spawn-environ": worker_env(workers),
            "distributed.worker.profile.enabled": False,
        }
    ):
        return distributed.LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=logging.WARNING,
        )


class LocalExecutor:
    """Runs every task at once, in this process (no dask needed)."""

    name = "in-process"
    workers = 1

    def submit(self, fn: Callable[..., Any], *args: Any, key: str) -> Any:
        return fn(*args)

    def gather(self, handles: Sequence[Any], desc: str = "", progress: bool = False) -> list[Any]:
        return list(handles)


class DaskExecutor:
    """Submits tasks to a ``distributed.Client``.

    retries: re-runs of a task that raised; a task whose worker died (killed, out of memory,
    lost) is rescheduled by the scheduler itself, and results lost with the worker are
    recomputed from their inputs (``distributed.scheduler.allowed-failures`` bounds how
    often one task may take a worker down, 3 by default).
    """

    name = "dask"

    def __init__(self, client: Any, retries: int = 2) -> None:
        self.client = client
        self.retries = int(retries)

    @property
    def workers(self) -> int:
        return len(self.client.nthreads())

    def submit(self, fn: Callable[..., Any], *args: Any, key: str) -> Any:
        return self.client.submit(fn, *args, key=key, retries=self.retries, pure=False)

    def gather(self, handles: Sequence[Any], desc: str = "", progress: bool = False) -> list[Any]:
        from distributed import as_completed

        futures = list(handles)
        if progress and futures:
            with tqdm(total=len(futures), desc=desc, unit="task", dynamic_ncols=True) as bar:
                for _ in as_completed(futures):
                    bar.update(1)
        return list(self.client.gather(futures))


def _import_distributed() -> Any:
    try:
        import distributed
    except ImportError as exc:
        raise ImportError(
            "distributed map building needs dask.distributed: pip install 'uplam[dask]'"
        ) from exc
    return distributed


@contextmanager
def connect(scheduler: str, workers: int | None = None, retries: int = 2) -> Iterator[DaskExecutor]:
    """A :class:`DaskExecutor` for ``scheduler``: ``"local"`` starts a LocalCluster of
    ``workers`` processes (default: the CPU count) with one thread each, closed on exit; any
    other value is a scheduler address (``tcp://host:8786``) and ``workers``, if given, is
    how many workers to wait for."""
    distributed = _import_distributed()
    if workers is not None and workers < 1:
        raise ValueError(f"workers: must be >= 1, got {workers}")
    if scheduler == "local":
        n = workers if workers is not None else (os.cpu_count() or 1)
        cluster = local_cluster(n)
        client = distributed.Client(cluster)
        try:
            yield DaskExecutor(client, retries)
        finally:
            client.close()
            cluster.close()
        return
    if not scheduler or ("://" not in scheduler and ":" not in scheduler):
        raise ValueError(
            f"scheduler: expected 'local' or an address such as tcp://host:8786, got {scheduler!r}"
        )
    try:
        client = distributed.Client(scheduler, timeout="30s")
    except OSError as exc:
        raise OSError(f"scheduler {scheduler}: cannot connect ({exc})") from exc
    try:
        if workers is not None:
            client.wait_for_workers(workers, timeout=600)
        yield DaskExecutor(client, retries)
    finally:
        client.close()
