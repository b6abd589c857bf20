"""Intervals over test subjects: how far a mean over the tested people could move had
other people of the same kind been tested.

A result's pairs come from a few subjects (sequences), and pairs of one subject are
correlated, so the bootstrap resamples *whole subjects* with replacement: draw J subject
indices from J, take every pair of every drawn subject (a subject drawn twice counts
twice), and recompute the statistic. With per-subject sums S_j and pair counts n_j, and
w_j the number of times subject j was drawn, a resampled mean is

    mean* = sum_j w_j S_j / sum_j w_j n_j.

Every method is resampled with the *same* draws (one seed), so a difference or ratio of
two methods on the same pairs gets its own, paired interval: much tighter than the two
separate intervals, since a subject who is hard for one method is hard for the other.
The interval is the percentile one: the 2.5th and 97.5th percentiles of the resampled
statistic for a 95 % level.
"""

from __future__ import annotations

import numpy as np

from diff_model.evaluation.metrics import VS_TRUTH

#: Resamples of the bootstrap: enough that the 2.5th / 97.5th percentiles move by less
#: than 1 % of their width between seeds on the benchmark's 16 subjects.
BOOTSTRAP_RESAMPLES = 2000
#: The fixed seed, so that a report's intervals are reproducible.
BOOTSTRAP_SEED = 0
#: The interval's coverage.
LEVEL = 0.95
#: The training log's key of each epoch's validation metrics per pair ({"model": rows,
#: "doppler": rows}, rows as ``evaluate`` gives them).
VAL_PER_PAIR = "val_per_pair"


def subject_draws(n_subjects: int, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """(resamples, n_subjects) subject indices drawn with replacement."""
    if n_subjects < 1:
        raise ValueError("no subjects to resample")
    return np.random.default_rng(seed).integers(0, n_subjects, size=(resamples, n_subjects))


def draw_weights(draws: np.ndarray, n_subjects: int) -> np.ndarray:
    """(resamples, n_subjects) how often each subject was drawn in each resample."""
    w = np.zeros((len(draws), n_subjects))
    np.add.at(w, (np.arange(len(draws))[:, None], draws), 1.0)
    return w


def subject_index(subjects) -> tuple[np.ndarray, list]:
    """Each pair's subject as an index 0..J-1 (in sorted order), and the sorted subjects."""
    names = sorted(set(subjects))
    pos = {s: i for i, s in enumerate(names)}
    return np.array([pos[s] for s in subjects], np.int64), names


def resampled_means(values, subjects, draws: np.ndarray) -> np.ndarray:
    """(resamples,) the mean of ``values`` (one per pair) over every pair of the drawn
    subjects of each resample (the module's formula)."""
    idx, names = subject_index(subjects)
    v = np.asarray(values, np.float64)
    sums = np.bincount(idx, weights=v, minlength=len(names))
    counts = np.bincount(idx, minlength=len(names)).astype(np.float64)
    w = draw_weights(draws, len(names))
    return (w @ sums) / (w @ counts)


def percentile_interval(stat: np.ndarray, level: float = LEVEL) -> list[float]:
    lo, hi = np.percentile(stat, [50 * (1 - level), 50 * (1 + level)])
    return [float(lo), float(hi)]


def mean_interval(values, subjects, resamples=BOOTSTRAP_RESAMPLES, seed=BOOTSTRAP_SEED) -> list[float]:
    """The interval of the mean of ``values`` (per pair) over test subjects."""
    draws = subject_draws(len(set(subjects)), resamples, seed)
    return percentile_interval(resampled_means(values, subjects, draws))


def paired_difference_interval(a, b, subjects, resamples=BOOTSTRAP_RESAMPLES, seed=BOOTSTRAP_SEED) -> list[float]:
    """The interval of mean(a) - mean(b), ``a`` and ``b`` scored on the same pairs: the
    bootstrap of the per-pair differences."""
    draws = subject_draws(len(set(subjects)), resamples, seed)
    return percentile_interval(resampled_means(np.asarray(a, float) - np.asarray(b, float), subjects, draws))


def paired_ratio_interval(a, b, subjects, resamples=BOOTSTRAP_RESAMPLES, seed=BOOTSTRAP_SEED) -> list[float]:
    """The interval of mean(a) / mean(b) on the same pairs, both means from the same draws."""
    draws = subject_draws(len(set(subjects)), resamples, seed)
    return percentile_interval(resampled_means(a, subjects, draws) / resampled_means(b, subjects, draws))


def check_same_pairs(per_sample: dict[str, list[dict]]) -> list[tuple[str, int]]:
    """The (sequence, K) pairs every method was scored on; ValueError when they differ."""
    pairs = None
    for name, rows in per_sample.items():
        mine = [(r["sequence"], int(r["k"])) for r in rows]
        if pairs is None:
            pairs = mine
        elif mine != pairs:
            raise ValueError(f"{name} was scored on other pairs than the first method: intervals need the same pairs")
    return pairs or []


#: The per-pair metrics that get intervals.
METRICS = ("epe3d_mm", "acc3d_strict", "acc3d_relax")


def method_intervals(per_sample: dict[str, list[dict]], prior: str = "doppler") -> dict:
    """For every method: each metric's mean with its 95 % interval over test subjects,
    and, against ``prior`` (a method scored on the same pairs), the paired EPE3D ratio
    and difference (mm) and the paired Acc3D Strict difference, each with its interval."""
    pairs = check_same_pairs(per_sample)
    subjects = [s for s, _ in pairs]
    draws = subject_draws(len(set(subjects)))
    col = {name: {m: np.array([r[m] for r in rows], np.float64) for m in METRICS} for name, rows in per_sample.items()}
    boot = {name: {m: resampled_means(v, subjects, draws) for m, v in c.items()} for name, c in col.items()}
    out = {
        "subjects": len(set(subjects)),
        "pairs": len(pairs),
        "resamples": len(draws),
        "seed": BOOTSTRAP_SEED,
        "level": LEVEL,
        "methods": {},
    }
    for name, c in col.items():
        entry = {m: {"mean": float(v.mean()), "ci95": percentile_interval(boot[name][m])} for m, v in c.items()}
        if prior in col and name != prior:
            p, pb = col[prior], boot[prior]
            entry["ratio_to_prior"] = {
                "value": float(c["epe3d_mm"].mean() / p["epe3d_mm"].mean()),
                "ci95": percentile_interval(boot[name]["epe3d_mm"] / pb["epe3d_mm"]),
            }
            entry["epe_minus_prior_mm"] = {
                "value": float((c["epe3d_mm"] - p["epe3d_mm"]).mean()),
                "ci95": percentile_interval(boot[name]["epe3d_mm"] - pb["epe3d_mm"]),
            }
            entry["strict_minus_prior"] = {
                "value": float((c["acc3d_strict"] - p["acc3d_strict"]).mean()),
                "ci95": percentile_interval(boot[name]["acc3d_strict"] - pb["acc3d_strict"]),
            }
        out["methods"][name] = entry
    return out


def paired_against(
    per_sample: dict[str, list[dict]], a: str, b: str, metric: str = "epe3d_mm", ratio: bool = False
) -> dict:
    """mean(a) - mean(b) of ``metric`` on the same pairs (``ratio``: mean(a) / mean(b)),
    with its paired interval."""
    pairs = check_same_pairs({a: per_sample[a], b: per_sample[b]})
    va = np.array([r[metric] for r in per_sample[a]], np.float64)
    vb = np.array([r[metric] for r in per_sample[b]], np.float64)
    subjects = [s for s, _ in pairs]
    if ratio:
        return {"value": float(va.mean() / vb.mean()), "ci95": paired_ratio_interval(va, vb, subjects)}
    return {"value": float((va - vb).mean()), "ci95": paired_difference_interval(va, vb, subjects)}


def subject_means(
    per_sample: dict[str, list[dict]], metric: str = "epe3d_mm"
) -> tuple[dict[str, np.ndarray], list, np.ndarray]:
    """Each method's mean ``metric`` over each subject's pairs, (J,) in the sorted subjects'
    order, those subjects and their pair counts (J,); ValueError when the methods were scored
    on other pairs."""
    idx, names = subject_index([s for s, _ in check_same_pairs(per_sample)])
    counts = np.bincount(idx, minlength=len(names))
    means = {
        n: np.bincount(idx, weights=[r[metric] for r in rows], minlength=len(names)) / counts
        for n, rows in per_sample.items()
    }
    return means, names, counts


def per_subject_table(per_sample: dict[str, list[dict]], prior: str = "doppler", zero: str = "zero") -> list[dict]:
    """One row per test subject: its pairs, the prior's and zero flow's mean EPE3D, the
    prior's error / zero flow's (low: the subject moves along the line of sight, where
    Doppler sees), and every other method's EPE3D ratio to the prior on that subject."""
    mean, names, counts = subject_means(per_sample)
    rows = []
    for j, subject in enumerate(names):
        row = {"subject": subject, "pairs": int(counts[j])}
        if prior in mean:
            row["prior_epe3d_mm"] = float(mean[prior][j])
            if zero in mean:
                row["prior_over_zero"] = float(mean[prior][j] / mean[zero][j])
            row["ratio_to_prior"] = {n: float(m[j] / mean[prior][j]) for n, m in mean.items() if n not in (prior, zero)}
        rows.append(row)
    return rows


def curve_intervals(log: list[dict]) -> list[dict]:
    """Per epoch of a training log: the validation EPE3D ratio to the Doppler prior on the
    same pairs with its interval over validation subjects, and how much lower the last
    epoch's EPE3D is (mm, paired interval): when that interval holds 0, the epochs after
    this one did not pay beyond the subjects' spread."""
    rows = [e for e in log if e.get(VAL_PER_PAIR) and "doppler" in e[VAL_PER_PAIR]]
    if not rows:
        return []
    final = rows[-1][VAL_PER_PAIR]["model"]
    out = []
    for e in rows:
        pp = e[VAL_PER_PAIR]
        ratio = method_intervals({"model": pp["model"], "doppler": pp["doppler"]})["methods"]["model"]
        gain = paired_against({"this": pp["model"], "final": final}, "this", "final")
        out.append({"epoch": e["epoch"], "ratio_to_prior": ratio["ratio_to_prior"], "final_gain_mm": gain})
    return out


def flattened(log: list[dict], patience: int, window: int = 1) -> bool:
    """Whether a training log's validation curve has flattened at its last epoch: the mean
    per-pair validation EPE3D of the last ``window`` epochs is lower than that of the
    ``window`` epochs ending ``patience`` epochs earlier by an amount whose paired 95 %
    interval over validation subjects reaches 0 or below (or it is higher). ``window`` 1
    compares the last epoch with epoch last - ``patience``; a wider window averages out
    the epoch-to-epoch noise of a short validation set. False before ``patience`` +
    ``window`` validated epochs, and always for ``patience`` 0."""
    rows = [e[VAL_PER_PAIR]["model"] for e in log if e.get(VAL_PER_PAIR)]
    if patience < 1 or len(rows) < patience + window:
        return False
    now = epoch_mean(rows[len(rows) - window :])
    before = epoch_mean(rows[len(rows) - window - patience : len(rows) - patience])
    return paired_against({"before": before, "now": now}, "before", "now")["ci95"][0] <= 0.0


def epoch_mean(epochs: list[list[dict]]) -> list[dict]:
    """Per pair, the mean ``epe3d_mm`` over several epochs' per-pair rows (the same pairs)."""
    check_same_pairs({str(j): rows for j, rows in enumerate(epochs)})
    return [
        {"sequence": r["sequence"], "k": r["k"], "epe3d_mm": float(np.mean([e[i]["epe3d_mm"] for e in epochs]))}
        for i, r in enumerate(epochs[0])
    ]


def per_pair_columns(per_sample: dict[str, list[dict]], digits: int = 5) -> dict:
    """The pairs and each method's per-pair METRICS as columns, rounded: what a
    results.json keeps so that its intervals and tables can be recomputed from it."""
    pairs = check_same_pairs(per_sample)
    return {
        "pairs": [[s, k] for s, k in pairs],
        "methods": {
            n: {m: [round(float(r[m]), digits) for r in rows] for m in _scored_metrics(rows)}
            for n, rows in per_sample.items()
        },
    }


def _scored_metrics(rows: list[dict]) -> list[str]:
    """METRICS, and their scores against the synthetic truth where every row has them."""
    truth = [m + VS_TRUTH for m in METRICS]
    return [*METRICS, *(truth if rows and all(all(t in r for t in truth) for r in rows) else [])]
