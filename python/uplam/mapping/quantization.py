"""The fixed-point constants of the grid's sums (uplam-core ``grid::quantize``).

Every measurement's contribution is rounded to an integer number of quanta before cells add
them, so maps built from any partition of a drive merge into exactly the same sums. These
constants are part of the map file and tile store formats (docs/map-format.md).
"""

from __future__ import annotations

from uplam import _core

EVIDENCE_FRAC_BITS: int = int(_core.EVIDENCE_FRAC_BITS)
"""Fractional bits of the evidence sums (one unit of alpha = 2^20 quanta)."""
LOG_ODDS_FRAC_BITS: int = int(_core.LOG_ODDS_FRAC_BITS)
"""Fractional bits of the log-odds sums (one unit = 2^24 quanta)."""
ALPHA_MAX: float = float(_core.ALPHA_MAX)
"""alpha above this (2^20) is clamped before it is added."""
LOG_ODDS_MAX: float = float(_core.LOG_ODDS_MAX)
"""A measurement's log-odds log(q / (1 - q)) are clamped to [-2^14, 2^14] before they are added."""
MAX_CELL_COUNT: int = int(_core.MAX_CELL_COUNT)
"""Measurements a cell accepts (2^24 - 1); further ones are counted as saturated."""
