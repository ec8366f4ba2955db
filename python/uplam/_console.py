"""Entry point of the ``uplam`` console script and of ``python -m uplam``.

It imports the commands itself (about 0.2 s of imports), so that a Ctrl-C meanwhile ends like
one during a command: ``error: interrupted``, exit status 130, no traceback. This module
imports nothing of the package beyond ``uplam/__init__``.
"""

from __future__ import annotations

import sys

EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report it


def main() -> None:
    """Run the ``uplam`` command line."""
    try:
        from uplam.cli.app import main as run
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted\n")
        raise SystemExit(EXIT_INTERRUPTED) from None
    run()
