"""Ctrl-C and SIGTERM in the CLI: one line on stderr, exit status 130 / 143, and an unfinished
run folder taken back (its files are each written atomically, so nothing half-written stays);
the same clean-up when writing the outputs fails (a full disk).

SIGTERM (``kill``, a batch system's time limit) is turned into :class:`Terminated`, a
``KeyboardInterrupt``, in the main thread: the ``finally`` blocks and the atomic writes' clean-up
then run as for Ctrl-C (without it, the process died leaving temporary files behind).
"""

from __future__ import annotations

import functools
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

import typer

from uplam._console import EXIT_INTERRUPTED
from uplam.cli.options import os_error_text
from uplam.io.results import RunFolder

F = TypeVar("F", bound=Callable[..., Any])

EXIT_TERMINATED = 143  # 128 + SIGTERM


class Terminated(KeyboardInterrupt):
    """The process received SIGTERM (raised by the handler of :func:`handle_sigterm`)."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


def handle_sigterm() -> None:
    """Make SIGTERM raise :class:`Terminated` in the main thread (the CLI's ``main``)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)


def exit_status(exc: KeyboardInterrupt) -> int:
    """130 for Ctrl-C, 143 for SIGTERM."""
    return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED


def interruptible(command: F) -> F:
    """Wrap a CLI command: an interrupt ends it with ``error: interrupted`` (plus what was
    cleaned up) and exit status 130 (Ctrl-C) or 143 (SIGTERM), without a traceback."""

    @functools.wraps(command)
    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except KeyboardInterrupt as exc:
            detail = f"; {exc.args[0]}" if exc.args else ""
            typer.echo(f"error: interrupted{detail}", err=True)
            raise typer.Exit(code=exit_status(exc)) from None

    return run  # type: ignore[return-value]


@contextmanager
def abandon_unfinished(folder: RunFolder) -> Iterator[None]:
    """An interrupt or an OS error (a full disk, no permission) inside the block takes back
    the unfinished ``folder`` (:meth:`RunFolder.abandon`). An interrupt goes on with a note of
    what was done; an OS error ends the command with one ``error:`` line and exit status 1."""
    try:
        yield
    except KeyboardInterrupt as exc:
        raise type(exc)(folder.abandon()) from None
    except OSError as exc:
        note = folder.abandon()
        typer.echo(f"error: {os_error_text(exc)}; {note}", err=True)
        raise typer.Exit(code=1) from None
