"""``pipelines.fidelity.trained``: the paired comparison of two runs' models against the truth, exactly."""

import pytest

from pipelines.fidelity.trained import compare


def run(rules: str, scale: float) -> dict:
    """A run whose DiFF errs ``scale`` x a fixed error on every pair, against the annotation and the truth."""
    rows = lambda e: [  # noqa: E731
        {"sequence": f"s{i % 4}", "k": i, "epe3d_mm": e * (1 + i % 3), "epe3d_mm_vs_truth": e * (2 + i % 3)}
        for i in range(12)
    ]
    return {"rules": rules, "per_sample": {"DiFF": rows(scale), "doppler": rows(2.0)}}


def test_the_comparison_pairs_the_two_runs_models_on_the_same_pairs():
    got = compare(run("flow surface, labels surface", 0.5), run("flow rigid, labels bone", 1.0))
    assert (got["pairs"], got["subjects"]) == (12, 4)
    assert got["a_over_b_vs_truth"]["value"] == pytest.approx(0.5)
    assert got["a_over_b_vs_truth"]["ci95"] == pytest.approx([0.5, 0.5])  # the same ratio on every pair
    a = got["runs"]["a"]
    assert a["truth"]["ratio_to_prior"] == pytest.approx(0.25) and a["annotation"]["diff_epe3d_mm"] == pytest.approx(
        1.0
    )
    other = run("flow rigid, labels bone", 1.0)
    other["per_sample"]["DiFF"] = other["per_sample"]["DiFF"][:-1]
    with pytest.raises(ValueError):
        compare(run("a", 0.5), other)
