"""Markdown tables, the one way every report and CLI table is written: ``| a | b |`` lines
under a ``|---|---|`` rule (``---:`` for a right-aligned column). Cells arrive formatted;
the numbers' formats stay with the code that knows their units."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

#: The rule under a header cell, by alignment: left (Markdown's default) or right.
RULES = {"left": "---", "right": "---:"}


def table_row(cells: Iterable[object]) -> str:
    """One table line: ``| c1 | c2 | ... |`` with each cell as ``str``."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def table(header: Sequence[str], rows: Iterable[Iterable[object]], align: Sequence[str] = ()) -> list[str]:
    """The lines of a table: the header, its rule and one line per row. ``align``: one of
    ``RULES`` per column (left where not given)."""
    rule = "|" + "".join(RULES[align[i] if i < len(align) else "left"] + "|" for i in range(len(header)))
    return [table_row(header), rule, *(table_row(r) for r in rows)]
