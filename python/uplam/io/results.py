"""Run folders: ``results/<timestamp>/`` plus a ``latest`` link to the newest run."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from uplam.io.atomic import atomic_write_text


class OutputFolderError(ValueError):
    """An output folder cannot be created or used (a file is in the way, no permission)."""


def output_path(path: str | Path) -> Path:
    """``path`` with a leading ``~`` expanded (``--out=~/runs`` reaches no shell expansion;
    a folder literally named ``~`` is never what was meant)."""
    return Path(path).expanduser()


def _not_a_writable_folder(folder: Path) -> str | None:
    """Why the existing ``folder`` cannot take output files (None: it can)."""
    if folder.is_symlink() and not folder.exists():
        return "a broken symbolic link"
    if not folder.is_dir():
        return "exists and is not a folder"
    if not os.access(folder, os.W_OK | os.X_OK):
        return "no permission to write in this folder"
    return None


def prepare_output_dir(path: str | Path) -> Path:
    """Create the output folder ``path`` (and its parents) if needed; raises
    :class:`OutputFolderError` naming it when a file is in the way, it cannot be created or
    it cannot be written in."""
    folder = output_path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        why = _not_a_writable_folder(folder) or "exists and is not a folder"
        raise OutputFolderError(f"{folder}: {why}") from None
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise OutputFolderError(f"{folder}: cannot create this folder ({reason})") from None
    problem = _not_a_writable_folder(folder)
    if problem is not None:
        raise OutputFolderError(f"{folder}: {problem}")
    return folder


def check_output_dir(path: str | Path) -> Path:
    """Check, without creating anything, that ``path`` is a folder that can be written in or
    can be created as one; raises :class:`OutputFolderError` naming it otherwise (checked
    before a long run)."""
    folder = output_path(path)
    if folder.exists() or folder.is_symlink():
        why = _not_a_writable_folder(folder)
        if why is not None:
            raise OutputFolderError(f"{folder}: {why}")
        return folder
    parent = folder.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputFolderError(f"{folder}: cannot create this folder ({parent} is not a folder)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputFolderError(f"{folder}: cannot create this folder (no permission in {parent})")
    return folder


def first_missing_folder(path: str | Path) -> Path | None:
    """The outermost of ``path`` and its parents that does not exist yet (None: it exists):
    what creating ``path`` would add, for :func:`discard_run_dir` to take back."""
    missing = None
    for folder in (Path(path), *Path(path).parents):
        if folder.exists():
            break
        missing = folder
    return missing


def discard_run_dir(run: Path, up_to: Path | None = None) -> None:
    """Undo :func:`create_run_dir` (or the creation of an output folder) for a command that
    failed before writing anything: remove the empty folder, and its empty parents up to
    ``up_to`` (see :func:`first_missing_folder`), and point ``latest`` back at the newest
    remaining run (or remove it)."""
    if not run.is_dir() or any(run.iterdir()):
        return
    run.rmdir()
    if up_to is not None and up_to != run and up_to in run.parents:
        for parent in run.parents:
            if any(parent.iterdir()):
                break
            parent.rmdir()
            if parent == up_to:
                break
    root, link = run.parent, run.parent / "latest"
    if not link.is_symlink() or os.readlink(link) != run.name:
        return
    runs = {
        key: d
        for d in root.iterdir()
        if d.is_dir() and not d.is_symlink() and (key := _run_key(d.name)) is not None
    }
    if runs:
        update_latest_link(root, runs[max(runs)])
    else:
        link.unlink()


def _run_key(name: str) -> tuple[str, int] | None:
    """(timestamp, clash suffix) of a run folder name, None for other names."""
    stamp, sep, rest = name[:19], name[19:20], name[20:]
    try:
        datetime.strptime(stamp, "%Y-%m-%d_%H-%M-%S")
    except ValueError:
        return None
    if not sep:
        return (stamp, 0)
    return (stamp, int(rest)) if sep == "_" and rest.isdigit() else None


def create_run_dir(
    root: str | Path = "results", now: datetime | None = None, *, link_latest: bool = True
) -> Path:
    """Create ``root/<YYYY-MM-DD_HH-MM-SS>`` (suffixed ``_1``, ``_2`` on a clash) and point
    ``root/latest`` at it (with ``link_latest=False`` the caller does so once the run is
    complete: :meth:`RunFolder.complete`). Returns the new folder; raises
    :class:`OutputFolderError` when ``root`` cannot be a folder."""
    base = prepare_output_dir(root)
    stamp = (now or datetime.now()).strftime("%Y-%m-%d_%H-%M-%S")
    run = base / stamp
    n = 0
    while True:
        try:
            run.mkdir()
            break
        except FileExistsError:
            n += 1
            run = base / f"{stamp}_{n}"
    if link_latest:
        update_latest_link(base, run)
    return run


def update_latest_link(root: Path, run: Path) -> None:
    """Atomically repoint ``root/latest`` (a relative symlink) at ``run``."""
    link = root / "latest"
    tmp = root / f".latest.{os.getpid()}.tmp"
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    try:
        tmp.symlink_to(run.name, target_is_directory=True)
        os.replace(tmp, link)
    except OSError:
        # File systems without symlinks get a text file naming the run instead.
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        if link.is_symlink():
            link.unlink()
        if not link.exists() or link.is_file():
            atomic_write_text(link, run.name + "\n")


def follow_latest(path: str | Path) -> Path:
    """``path``, or the run folder it names when it is the text file that stands for
    ``latest`` where symbolic links cannot be made (:func:`update_latest_link`)."""
    p = Path(path).expanduser()
    if p.name != "latest" or p.is_symlink() or not p.is_file():
        return p
    try:
        if p.stat().st_size > 4096:
            return p
        name = p.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError):
        return p
    # a run folder's own name (a timestamp, no path separator), beside the file
    target = p.parent / name
    return target if _run_key(name) is not None and target.is_dir() else p


@dataclass(frozen=True)
class RunStart:
    """When a command began (UTC wall time, and a monotonic clock for the elapsed time):
    taken when the command starts, as its run folder may be opened only when its results
    are there (``uplam demo``, ``uplam localize``)."""

    utc: datetime = field(default_factory=lambda: datetime.now(timezone.utc))
    monotonic: float = field(default_factory=time.monotonic)


RUN_RECORD = "run.json"
"""The file of a complete run folder that says what produced it (:func:`run_record`)."""


def run_record(folder: RunFolder) -> dict[str, object]:
    """What produced a run folder, for someone who finds it months later: the command line,
    the uplam and compiled-core versions, Python and the platform, the thread settings that
    can change results (docs/perception-network.md), and when it ran (UTC, ISO 8601)."""
    from uplam import __version__

    try:
        from uplam import _core

        core: str | None = str(_core.__version__)
    except ImportError:  # the record of a run must not fail on a broken extension
        core = None
    finished = datetime.now(timezone.utc)
    return {
        "command": [Path(sys.argv[0]).name, *sys.argv[1:]] if sys.argv else [],
        "uplam_version": __version__,
        "core_version": core,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "threads": {
            name: os.environ.get(name)
            for name in ("RAYON_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
        },
        "started_utc": folder.started.utc.isoformat(timespec="seconds"),
        "finished_utc": finished.isoformat(timespec="seconds"),
        "elapsed_s": round(time.monotonic() - folder.started.monotonic, 3),
    }


@dataclass(frozen=True)
class RunFolder:
    """The output folder of one command run and what the command created for it, so that a
    failed or interrupted run can take it back.

    A new ``results/<timestamp>/`` folder becomes ``results/latest`` only when the run is
    complete (:meth:`complete`), so ``latest`` never names an unfinished run."""

    path: Path
    created_from: Path | None  # outermost folder this run created; None: ``path`` existed
    new_run: bool = False  # a results/<timestamp>/ folder, linked as latest when complete
    started: RunStart = field(default_factory=RunStart)  # when the command began

    @classmethod
    def open(
        cls, out: str | Path | None, results_root: str | Path, started: RunStart | None = None
    ) -> RunFolder:
        """``out`` itself (created with its parents if needed), or a new
        ``results_root/<timestamp>/`` without ``out``; raises :class:`OutputFolderError`.
        ``started``: when the command began (default: now), for :data:`RUN_RECORD`."""
        start = RunStart() if started is None else started
        if out is None:
            run = create_run_dir(results_root, link_latest=False)
            return cls(run, run, new_run=True, started=start)
        created_from = first_missing_folder(output_path(out))
        return cls(prepare_output_dir(out), created_from, started=start)

    def begin_writing(self, *markers: str) -> None:
        """Before the first output file: remove ``markers``, the files an earlier run in this
        folder wrote last to say it was complete (``summary.json``, ``metrics.json``), so that
        a run stopped while it replaces the other files leaves no summary of files it did not
        write. Each file itself is replaced atomically."""
        for name in (*markers, RUN_RECORD):
            (self.path / name).unlink(missing_ok=True)

    def complete(self) -> None:
        """The run wrote everything: :data:`RUN_RECORD` (what produced the folder) is
        written, and a new run folder becomes ``latest``."""
        atomic_write_text(self.path / RUN_RECORD, json.dumps(run_record(self), indent=2) + "\n")
        if self.new_run:
            update_latest_link(self.path.parent, self.path)

    def abandon(self) -> str:
        """After an interrupt or a failure: remove the folders this run created, with what it
        wrote so far (an unfinished run); a folder that existed before keeps its files.
        Returns what was done, for the message."""
        if self.created_from is None:
            return f"{self.path} keeps the files written so far (no summary of this run)"
        shutil.rmtree(self.created_from, ignore_errors=True)
        return f"removed the unfinished {self.path}"
