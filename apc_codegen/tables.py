"""Markdown tables of the pages apc writes (the design report, the benchmarks, sweeps and
campaigns, the mocap rig's flights, the supervisor's table): one function, so every page's
tables have the same form. Plain text: no plotting library, so the flight path's modules may
use it too."""

from __future__ import annotations

__all__ = ["markdown_table"]


def markdown_table(header: list[str], rows) -> list[str]:
    """The lines of a Markdown table: the header as given, the rule, then one line per row of
    cells (each ``str()``-ed, a ``|`` inside a cell escaped)."""
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return out
