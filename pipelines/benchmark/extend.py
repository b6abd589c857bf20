"""Rows added to a published benchmark without training its other methods again:
``python -m pipelines.benchmark --extend pipelines/results/results.json --variants ...``.

A new row belongs in the published tables only when it was scored on the very same test
pairs with the very same data. Both are checked, not assumed: the data's description
must equal the published one, and the untrained baselines, scored again beside the new
rows, must give the published per-pair errors (to the 5 digits results.json keeps). A
pair on which they do not (its points changed since the published run) is left out of
every row, old and new, and the report lists it; beyond MAX_CHANGED_PAIRS_SHARE of the
pairs the extension is refused. The published rows are then taken from the per-pair
columns and every interval, per-subject ratio and paired difference is computed again
over the union, so that the earlier and the new rows share their bootstrap draws.

Pure functions on results dicts; ``run.extend_benchmark`` does the IO.
"""

from __future__ import annotations

import numpy as np

from diff_model.evaluation.metrics import aggregate
from mmflow_data.errors import UserError
from pipelines.report_blocks import results_from_columns

#: The untrained methods scored again to prove that the pairs and the data are the published ones.
CHECK_METHODS = ("zero", "doppler", "nearest")
#: How far a re-scored per-pair value may be from the published one: results.json keeps 5
#: decimals (a rounded value is within 5e-6 of the exact one, twice that for two roundings),
#: plus a share of the value for float32 arithmetic done in another order, which moved the
#: benchmark's re-scored baselines by up to 3e-5 of themselves; a pair whose points changed
#: moved by 1e-3 or more (measured on its 464 test pairs against the published run).
SAME_VALUE_TOL = 1e-5
SAME_VALUE_REL_TOL = 1e-4


def require_same_data(published: dict, data: dict, source: str) -> None:
    """UserError naming ``source`` unless ``data`` describes the data the published results were made on."""
    old, new = published.get("dataset"), data["dataset"]
    if old != new:
        raise UserError(
            f"{source}: made on other data ({old}) than this run ({new}); pass the published run's "
            "--train-subjects, --test-subjects, --frames, --test-frames and --seed"
        )


#: The most pairs whose re-scored baselines may differ from the published ones, as a share
#: of the pairs: a few pairs whose points changed are left out of every row; more means
#: that the data changed, and the whole benchmark must be run again.
MAX_CHANGED_PAIRS_SHARE = 0.02


def changed_pairs(published: dict, per_sample: dict[str, list[dict]], source: str) -> list[int]:
    """Indices of the published pairs on which a re-scored untrained method (CHECK_METHODS)
    does not give the published per-pair values; a UserError naming ``source`` when the
    pairs themselves differ or more than MAX_CHANGED_PAIRS_SHARE of them changed."""
    pairs = [[s, int(k)] for s, k in published["per_pair"]["pairs"]]
    columns = published["per_pair"]["methods"]
    changed = np.zeros(len(pairs), bool)
    for name in CHECK_METHODS:
        rows = per_sample[name]
        if [[r["sequence"], int(r["k"])] for r in rows] != pairs:
            raise UserError(f"{source}: its test pairs are not the ones this run scores ({name})")
        for metric, published_values in columns[name].items():
            got, want = np.array([r[metric] for r in rows], np.float64), np.asarray(published_values, np.float64)
            changed |= np.abs(got - want) > SAME_VALUE_TOL + SAME_VALUE_REL_TOL * np.abs(want)
    if changed.sum() > MAX_CHANGED_PAIRS_SHARE * len(pairs):
        raise UserError(
            f"{source}: the untrained baselines score {int(changed.sum())} of its {len(pairs)} test pairs otherwise "
            "than published: the data or the scoring changed since it was made; run the whole benchmark"
        )
    return [int(i) for i in np.flatnonzero(changed)]


def earlier_left_out(published: dict, per_sample: dict[str, list[dict]]) -> list[int]:
    """Indices, in the rows scored now (``per_sample``: name -> rows, the same pairs in
    each), of the pairs that an earlier extension of ``published`` left out of every row:
    they are not in its per-pair columns, so they are left out of the new rows too."""
    gone = {(s, int(k)) for e in published.get("extensions", []) for s, k in e.get("left_out_pairs") or []}
    rows = next(iter(per_sample.values()), [])
    return [i for i, r in enumerate(rows) if (r["sequence"], int(r["k"])) in gone]


def without_pairs(results: dict[str, dict], drop: list[int]) -> dict[str, dict]:
    """``results`` (name -> aggregate and per-sample rows, the same pairs in each) with the
    pairs at ``drop`` left out of every row: the per-pair means (EPE3D, Acc3D, the EPE3D
    distribution, the pair count) computed again over the rest; the point percentiles,
    the ground-truth-confidence split and the times stay as measured over every pair."""
    if not drop:
        return results
    gone = set(drop)
    out = {}
    for name, r in results.items():
        rows = [row for i, row in enumerate(r["per_sample"]) if i not in gone]
        fresh = aggregate(rows, device=r["aggregate"].get("device", "cpu"))
        out[name] = {"aggregate": {**r["aggregate"], **fresh}, "per_sample": rows}
    return out


def merged_results(published: dict, new: dict[str, dict]) -> dict[str, dict]:
    """name -> aggregate and per-sample rows: the published methods (from their columns)
    with ``new`` (``evaluate``'s results) added; a new row replaces a published one of its
    name, and the re-scored check methods keep their published rows."""
    merged = results_from_columns(published)
    merged.update({name: r for name, r in new.items() if name not in CHECK_METHODS or name not in merged})
    return merged


def merged_extensions(published: dict, entry: dict) -> list[dict]:
    """The published run's extensions with ``entry`` (its command, machine, seconds and
    variants) added; an earlier extension that trained the same variants is replaced."""
    kept = [e for e in published.get("extensions", []) if e["variants"] != entry["variants"]]
    return kept + [entry]


def merged_sections(published: dict, section: dict) -> dict:
    """A per-method section of results.json (configs, learning curves, ...) with the new
    methods' entries added or replaced."""
    return {**(published or {}), **(section or {})}
