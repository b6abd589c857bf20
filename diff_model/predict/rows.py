"""What a results row is, as fields, and the stable id rendered from them: a reader of a
results file finds a row by its id (``Row.id``), whatever its display label says."""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Row:
    """One scored method as fields. ``method``: what predicts ('diff', 'diff-t', 'flot',
    'part-track', 'rigid-part-track', or an untrained baseline's name); ``variant``: the
    trained run it uses (a benchmark variant's name; '' for an untrained row); ``protocol``
    and ``window_frames``: 'two-frame', 'causal' or 'centred' (``diff_model.config.protocol``)
    and the frames seen, K and K + 1 included; ``end_time``: where its sampler stops (1: S_1); ``start_only``:
    the model's start state alone, no flow network; ``samples``: starts averaged;
    ``oracle``: what it takes from the ground truth at test time ('' for nothing)."""

    method: str
    variant: str = ""
    protocol: str = "two-frame"
    window_frames: int = 2
    end_time: float = 1.0
    start_only: bool = False
    samples: int = 1
    oracle: str = ""

    @property
    def id(self) -> str:
        """'<variant or method>[/<protocol>-<frames>][/t_end=T][/start][/samples=K][/oracle=O]', lower
        case, spaces as '-': e.g. 'diff-t-centred-16-frames/t_end=0.25/oracle=labels'; the window
        is spelled out only for a row without a variant (a variant's name holds its window)."""
        parts = [slug(self.variant or self.method)]
        if self.protocol != "two-frame" and not self.variant:
            parts.append(f"{self.protocol}-{self.window_frames}")
        if self.end_time != 1.0:
            parts.append(f"t_end={self.end_time:g}")
        if self.start_only:
            parts.append("start")
        if self.samples != 1:
            parts.append(f"samples={self.samples}")
        if self.oracle:
            parts.append(f"oracle={slug(self.oracle)}")
        return "/".join(parts)


def slug(text: str) -> str:
    """``text`` in lower case with every run of other characters than letters, digits, '.', '_'
    and '+' as one '-': 'DiFF w/o Doppler prior' -> 'diff-w-o-doppler-prior'."""
    return re.sub(r"[^a-z0-9._+]+", "-", text.lower()).strip("-")


def rows_table(rows: dict[str, Row]) -> dict[str, dict]:
    """label -> Row as results files keep it: id -> its fields and its display label. Two
    labels with one id are a ValueError: a reader by id would find either."""
    table: dict[str, dict] = {}
    for label, row in rows.items():
        if row.id in table and table[row.id]["label"] != label:
            raise ValueError(f"rows {table[row.id]['label']!r} and {label!r} share the id {row.id!r}")
        table[row.id] = {"label": label, **asdict(row)}
    return table


def row_label(results: dict, row_id: str) -> str:
    """The display label of the row ``row_id`` in a results file's ``rows`` table; a KeyError
    naming the id and the ids it holds when it has no such row."""
    rows = results.get("rows", {})
    if row_id not in rows:
        raise KeyError(f"no row {row_id!r} in the results (rows: {', '.join(sorted(rows)) or 'none'})")
    return rows[row_id]["label"]
