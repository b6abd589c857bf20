"""Intervals over test subjects: the bootstrap resamples whole subjects, pairs stay paired."""

import numpy as np
import pytest

from diff_model.evaluation import intervals as iv


def _per_sample(rng, subjects=5, pairs=7, shift=0.0):
    rows = {"doppler": [], "DiFF": [], "zero": []}
    for j in range(subjects):
        hard = rng.uniform(2, 12)  # a subject's own difficulty, shared by every method
        for k in range(pairs - j % 3):
            base = hard + rng.normal(scale=0.3)
            for name, scale in (("doppler", 1.0), ("DiFF", 0.7 + shift), ("zero", 1.4)):
                rows[name].append(
                    {
                        "sequence": f"test/lab1/sequence_{j}",
                        "k": k,
                        "epe3d_mm": base * scale,
                        "acc3d_strict": 100 - base * scale,
                        "acc3d_relax": 100.0,
                    }
                )
    return rows


def test_bootstrap_equals_brute_force_resampling_of_subjects():
    rng = np.random.default_rng(3)
    rows = _per_sample(rng)["DiFF"]
    values = np.array([r["epe3d_mm"] for r in rows])
    subjects = [r["sequence"] for r in rows]
    got = iv.mean_interval(values, subjects, resamples=300, seed=11)
    names = sorted(set(subjects))
    draws = np.random.default_rng(11).integers(0, len(names), size=(300, len(names)))
    brute = [np.concatenate([values[[s == names[j] for s in subjects]] for j in d]).mean() for d in draws]
    assert got == pytest.approx(list(np.percentile(brute, [2.5, 97.5])), rel=1e-12)


def test_paired_interval_comes_from_paired_differences():
    rng = np.random.default_rng(4)
    rows = _per_sample(rng)
    a = np.array([r["epe3d_mm"] for r in rows["DiFF"]])
    b = np.array([r["epe3d_mm"] for r in rows["doppler"]])
    subjects = [r["sequence"] for r in rows["DiFF"]]
    paired = iv.paired_difference_interval(a, b, subjects, resamples=400, seed=5)
    assert paired == pytest.approx(iv.mean_interval(a - b, subjects, resamples=400, seed=5), rel=1e-12)
    lo_a, hi_a = iv.mean_interval(a, subjects, resamples=400, seed=5)
    lo_b, hi_b = iv.mean_interval(b, subjects, resamples=400, seed=5)
    assert paired[1] - paired[0] < 0.5 * ((hi_a - lo_a) + (hi_b - lo_b))  # subjects' difficulty cancels
    assert paired[1] < 0  # DiFF is better than the prior on every subject here


def test_paired_ratio_against_is_the_ratio_of_means_from_the_same_draws():
    rows = _per_sample(np.random.default_rng(7))
    got = iv.paired_against(rows, "DiFF", "doppler", ratio=True)
    a = np.array([r["epe3d_mm"] for r in rows["DiFF"]])
    b = np.array([r["epe3d_mm"] for r in rows["doppler"]])
    subjects = [r["sequence"] for r in rows["DiFF"]]
    assert got["value"] == pytest.approx(a.mean() / b.mean())
    assert got["ci95"] == pytest.approx(iv.paired_ratio_interval(a, b, subjects), rel=1e-12)
    # brute force: whole subjects drawn with the module's seed, both means over the same draw
    names = sorted(set(subjects))
    draws = np.random.default_rng(iv.BOOTSTRAP_SEED).integers(0, len(names), size=(iv.BOOTSTRAP_RESAMPLES, len(names)))
    pick = [np.concatenate([np.flatnonzero([s == names[j] for s in subjects]) for j in d]) for d in draws]
    brute = [a[i].mean() / b[i].mean() for i in pick]
    assert got["ci95"] == pytest.approx(list(np.percentile(brute, [2.5, 97.5])), rel=1e-12)
    assert got["ci95"][1] < 0.75  # DiFF is 0.7x the prior on every pair here: the ratio's interval is tight


def test_method_intervals_and_the_per_subject_table():
    rng = np.random.default_rng(5)
    rows = _per_sample(rng)
    out = iv.method_intervals(rows)
    d = out["methods"]["DiFF"]
    lo, hi = d["ratio_to_prior"]["ci95"]
    assert lo <= d["ratio_to_prior"]["value"] <= hi and hi < 1 and out["subjects"] == 5
    assert "ratio_to_prior" not in out["methods"]["doppler"]
    table = iv.per_subject_table(rows)
    assert [t["subject"] for t in table] == sorted({r["sequence"] for r in rows["DiFF"]})
    first = [r for r in rows["DiFF"] if r["sequence"] == table[0]["subject"]]
    prior = [r for r in rows["doppler"] if r["sequence"] == table[0]["subject"]]
    assert table[0]["pairs"] == len(first)
    assert table[0]["ratio_to_prior"]["DiFF"] == pytest.approx(
        np.mean([r["epe3d_mm"] for r in first]) / np.mean([r["epe3d_mm"] for r in prior])
    )
    assert 1.3 < table[0]["prior_over_zero"] ** -1 < 1.5


def test_methods_on_other_pairs_are_refused():
    rows = _per_sample(np.random.default_rng(6))
    rows["DiFF"] = rows["DiFF"][1:]
    with pytest.raises(ValueError, match="other pairs"):
        iv.method_intervals(rows)
