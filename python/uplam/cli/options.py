"""Command-line options that every command shares, so they read and behave the same everywhere."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

ConfigFileOption = Annotated[
    Path | None,
    typer.Option("--config", "-c", help="YAML configuration file, loaded over the defaults."),
]
"""``--config/-c FILE``: a YAML file of :class:`uplam.config.UplamConfig` values."""

OverridesOption = Annotated[
    list[str] | None,
    typer.Option(
        "--set", help="Override a value: section.key=value (repeatable; applied after --config)."
    ),
]
"""``--set section.key=value``, repeatable, applied after ``--config``."""

DeviceOption = Annotated[
    str, typer.Option("--device", help="Device for network perception (cpu, cuda).")
]
"""``--device cpu|cuda`` for the perception network of ``--perception checkpoint:...``."""


def check_device_name(device: str) -> None:
    """Raise ValueError unless ``device`` is ``cpu``, ``cuda`` or ``cuda:N`` (checked before
    the work, also where the perception turns out to need no device)."""
    kind, _, index = device.partition(":")
    if kind not in ("cpu", "cuda") or (index and (kind != "cuda" or not index.isdigit())):
        raise ValueError(f"--device: expected cpu, cuda or cuda:N, got {device!r}")


def error_text(exc: BaseException) -> str:
    """The message of ``exc`` for an ``error:`` line (a KeyError's str() adds quotes)."""
    if isinstance(exc, KeyError) and exc.args:
        return str(exc.args[0])
    return str(exc)


def os_error_text(exc: OSError) -> str:
    """An OS error (a full disk, no permission) as ``PATH: reason``, or the reason alone."""
    where = f"{exc.filename}: " if exc.filename else ""
    return f"{where}{exc.strerror or exc}"


def refused(exc: BaseException) -> typer.Exit:
    """Print ``exc`` as the ``error:`` line of input a command refuses before the work and
    return the exit (status 2) to raise; an unusable output folder is named as ``--out``."""
    from uplam.io import OutputFolderError

    prefix = "--out: " if isinstance(exc, OutputFolderError) else ""
    typer.echo(f"error: {prefix}{error_text(exc)}", err=True)
    return typer.Exit(code=2)
