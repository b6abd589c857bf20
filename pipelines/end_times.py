"""Where the sampler should stop on the path, per temporal model: its validation EPE3D as
the ODE end time tau runs from the track start alone (tau = 0) to the paper's S_1
(tau = 1). On the rectified path S_tau keeps a share 1 - tau of the start, so a tau below
1 trusts a start that the network's own end misses (``flow_matching.euler``). The
benchmark's eval-only variants take their tau from this curve, on validation subjects.

Compute (``end_time_curves``) and render (``end_time_rows``) are apart.
"""

from __future__ import annotations

from pathlib import Path

from mmflow_data.markdown import table

#: End times scored (0 is the track start alone, without the flow network).
END_TIMES = (0.0, 0.25, 0.5, 0.75, 1.0)


def end_time_curves(models: dict, shards: Path, split: str = "val") -> dict:
    """name -> [{end_time, epe3d_mm, ratio_to_prior}] for each temporal model of ``models``
    (name -> (model, cfg)) on ``split``, every end time scored on the same pairs as the
    measured Doppler prior."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.evaluation.evaluate import evaluate
    from diff_model.predict.baselines import DopplerPrior
    from diff_model.predict.predictors import TemporalPredictor

    out = {"split": split}
    for name, (model, cfg) in models.items():
        preds = {
            str(t): TemporalPredictor(model, cfg, steps=0) if t == 0 else TemporalPredictor(model, cfg, end_time=t)
            for t in END_TIMES
        }
        scored = evaluate({**preds, "doppler": DopplerPrior()}, shards, split, progress=False)
        epe = {n: r["aggregate"]["epe3d_mm"] for n, r in scored.items()}
        out[name] = [
            {"end_time": t, "epe3d_mm": epe[str(t)], "ratio_to_prior": epe[str(t)] / epe["doppler"]} for t in END_TIMES
        ]
    return out


def end_time_rows(curves: dict) -> list[str]:
    """The curves as a Markdown section: one column per model, one row per end time."""
    names = [n for n in curves if n != "split"]
    if not names:
        return []
    rows = [
        [f"{t:g}" + (" (track start alone)" if t == 0 else " (the paper's S_1)" if t == 1 else "")]
        + [f"{curves[n][i]['ratio_to_prior']:.3f}" for n in names]
        for i, t in enumerate(END_TIMES)
    ]
    return [
        "### Where the sampler stops (ODE end time)",
        "",
        f"Each DiFF-T's EPE3D on the `{curves['split']}` split (validation subjects) as a ratio to the measured "
        "Doppler prior, with the Euler integration stopped at t = tau: S_tau keeps a share 1 - tau of the track "
        "start. The eval-only rows named '..., ODE to t = tau' take their tau from here, never from the test split.",
        "",
        *table(["ODE end time", *names], rows),
        "",
    ]
