"""The particle filters' logged notes, collected while a command runs."""

from __future__ import annotations

import logging


class FilterNotes(logging.Handler):
    """The particle filters' logged warnings (a lost-track figure, empty local maps, ...)
    while a command runs (``uplam localize``, ``uplam demo``), so that it prints them in its own
    format, once for all seeds, and records them. While it is attached to the
    ``uplam.localization`` logger, that logger's records do not propagate (to the command's
    own root handler, or Python's last-resort one): each note is printed once, by the
    command."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []
        # the kind of each message (``ParticleFilter`` notes: "low_overlap", "empty_local_map",
        # ...; "" for other records)
        self.kinds: list[str] = []
        self._propagate = True

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())
        self.kinds.append(str(getattr(record, "filter_note", "")))

    def __enter__(self) -> FilterNotes:
        log = logging.getLogger("uplam.localization")
        self._propagate = log.propagate
        log.propagate = False
        log.addHandler(self)
        return self

    def __exit__(self, *exc: object) -> None:
        log = logging.getLogger("uplam.localization")
        log.removeHandler(self)
        log.propagate = self._propagate

    def lines(self, seeds: int, skip: tuple[str, ...] = ()) -> list[str]:
        """The distinct messages in order, each with how many of the seeds' filters gave it;
        messages of the kinds ``skip`` left out."""
        counts: dict[str, int] = {}
        for text, kind in zip(self.messages, self.kinds, strict=True):
            if kind in skip:
                continue
            counts[text] = counts.get(text, 0) + 1
        return [
            text if seeds == 1 else f"{text} ({n} of the {seeds} seeds' filters)"
            for text, n in counts.items()
        ]
