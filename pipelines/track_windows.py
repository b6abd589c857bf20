"""How far the part track alone gets as its window grows, per protocol: the hand-built
track on the annotation's own part labels (an oracle: no learning, the labels true), as a
ratio to the measured Doppler prior on the validation subjects. It bounds what the
temporal model's track start can give with perfect labels, and it chose the temporal
configs' windows (``diff_model.config.CAUSAL_WINDOW``, ``CENTRED_WINDOW``).

Compute (``window_curve``) and render (``window_rows``) are apart.
"""

from __future__ import annotations

from pathlib import Path

from mmflow_data.markdown import table

#: Window lengths (frames, K included) scored per protocol.
CAUSAL_LENGTHS = (4, 6, 8, 10, 12)
CENTRED_LENGTHS = (6, 8, 10, 12, 16)


def window_offsets(protocol: str, frames: int) -> tuple[int, ...]:
    """The offsets besides K of a causal window (frames up to K + 1) or a centred one
    (about as many frames after K + 1 as before K) of ``frames`` frames."""
    if protocol == "causal":
        return tuple(range(-(frames - 2), 0)) + (1,)
    future = frames // 2
    past = frames - 1 - future
    return tuple(range(-past, 0)) + tuple(range(1, future + 1))


def window_curve(shards: Path, split: str = "val", parts: int = 20, max_samples: int | None = None) -> dict:
    """protocol -> [{frames, offsets, epe3d_mm, ratio_to_prior}] of the oracle part track
    on ``split``, every window scored on the same pairs as the prior."""
    # deferred: loads torch (4.3 s to import), which rendering a report from results.json does not need
    from diff_model.evaluation.evaluate import evaluate
    from diff_model.predict.baselines import DopplerPrior, PartTrack

    out = {"split": split}
    for protocol, lengths in (("causal", CAUSAL_LENGTHS), ("centred", CENTRED_LENGTHS)):
        preds = {n: PartTrack(window_offsets(protocol, n), parts) for n in lengths}
        res = evaluate(
            {**{str(n): p for n, p in preds.items()}, "doppler": DopplerPrior()},
            shards,
            split,
            progress=False,
            max_samples=max_samples,
            evenly_spaced=True,
            warmup=0,
        )
        prior = res["doppler"]["aggregate"]["epe3d_mm"]
        out[protocol] = [
            {
                "frames": n,
                "offsets": list(preds[n].window_offsets),
                "epe3d_mm": res[str(n)]["aggregate"]["epe3d_mm"],
                "ratio_to_prior": res[str(n)]["aggregate"]["epe3d_mm"] / prior,
            }
            for n in lengths
        ]
        out["pairs"] = res["doppler"]["aggregate"]["samples"]
    return out


def window_rows(curve: dict) -> list[str]:
    """The report's table of ``window_curve``."""
    md = [
        "### The part track's window (oracle labels)",
        "",
        f"The hand-built part track on the annotation's own labels, on the {curve['pairs']} pairs of the "
        f"`{curve['split']}` split (validation subjects), as a ratio to the measured Doppler prior: what the track "
        "start could give with perfect labels. The temporal configs' windows were chosen from it.",
        "",
    ]
    causal = {r["frames"]: r["ratio_to_prior"] for r in curve["causal"]}
    centred = {r["frames"]: r["ratio_to_prior"] for r in curve["centred"]}
    rows = [
        [n, *(f"{ratios[n]:.2f}" if n in ratios else "–" for ratios in (causal, centred))]
        for n in sorted(set(causal) | set(centred))
    ]
    return md + table(["frames", "causal ÷ prior", "centred ÷ prior"], rows) + [""]
