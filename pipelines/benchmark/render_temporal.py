"""The benchmark report's temporal section: each DiFF-T beside its track start, against
the two-frame DiFF, its targets, the part track's window and where the sampler stops."""

from __future__ import annotations

from pathlib import Path

from diff_model.config import ODE_END_WORDS, ORACLE_LABELS, PART_MEAN_FLOW, PART_MEAN_TRACK
from diff_model.evaluation.intervals import paired_against, subject_means
from mmflow_data.markdown import table
from pipelines.report_blocks import ci

from .plan import END_TIMES
from .render_segmentation import segmentation_rows

#: What temporal DiFF is held to, per protocol: EPE3D as a ratio to the measured Doppler
#: prior's, a fifth below what DiFF-T with the hand-built track reached, so that a model
#: meets them only by improving on that; and its ratio to its own track start, whose paired
#: interval must lie below 1 too, so that the flow network adds to its start.
TEMPORAL_TARGETS = {"causal": 0.35, "centred": 0.28}
START_RATIO_TARGET = 0.90


def temporal_rows(
    honest: dict, intervals: dict | None, segmentation: dict, figure: Path | None = None, pair_rows: list[str] = ()
) -> list[str]:
    """The temporal section: each protocol's temporal DiFF beside its track start with
    predicted labels, the ratios to the prior with their intervals and targets, the
    ``pair_rows`` (``temporal_pair_rows``), and the segmentation heads' part labels
    (``segmentation_rows``, with the confusion ``figure``)."""
    names = [n for n in honest if n.startswith(("DiFF-T", "part track"))]
    if not names:
        return []
    prior = honest["doppler"]
    md = [
        "## Temporal DiFF",
        "",
        "The same test pairs as every row above. *Causal* sees frames up to K + 1 (online use); *centred* also "
        "frames after K + 1 (offline annotation: its latency is in its name). The track rows are DiFF-T's start "
        "state alone: the measured Doppler prior plus the tangential velocity of each point's part, fitted over "
        "the window with the labels DiFF-T's segmentation head predicts.",
        "",
    ]
    rows = []
    for n in names:
        m = honest[n]
        ratio = m["epe3d_mm"] / prior["epe3d_mm"]
        interval = ((intervals or {}).get("methods", {}).get(n, {}).get("ratio_to_prior") or {}).get("ci95")
        kind = "centred" if "centred" in n else "causal"
        target = TEMPORAL_TARGETS[kind] if n.startswith("DiFF-T") else None
        rows.append(
            [
                n,
                f"{m['epe3d_mm']:.2f}",
                f"{ratio:.2f}" + (f" [{interval[0]:.2f}, {interval[1]:.2f}]" if interval else ""),
                f"{m['acc3d_strict']:.2f} (prior {prior['acc3d_strict']:.2f})",
                target_words(ratio, target) if target else "–",
            ]
        )
    header = ["Method", "EPE3D (mm)", "÷ Doppler prior [95 % interval]", "Acc3D Strict (%)", "target ÷ prior"]
    md += table(header, rows) + [""] + list(pair_rows)
    md += segmentation_rows(segmentation, figure)
    return md + [""]


def target_words(ratio: float, target: float) -> str:
    """Whether ``ratio`` meets ``target``, the ratio to three places: a two-place ratio in the
    table can round onto the target it misses."""
    return f"{ratio:.3f} ≤ {target:.2f}: met" if ratio <= target else f"{ratio:.3f} > {target:.2f}: **not met**"


def own_track(name: str) -> str:
    """The track-start row of a DiFF-T row (an eval-only row's track is its source's)."""
    model = name.split(ODE_END_WORDS)[0]
    return "part track with predicted labels (no flow network), " + model[len("DiFF-T, ") :]


def temporal_models(per_sample: dict) -> list[str]:
    """The DiFF-T rows (no oracle) whose track start was scored beside them."""
    return [n for n in per_sample if n.startswith("DiFF-T") and "oracle" not in n and own_track(n) in per_sample]


def start_target_words(r: dict) -> str:
    """Whether a ratio to the own start (``paired_against``'s dict) meets START_RATIO_TARGET."""
    if r["value"] <= START_RATIO_TARGET and r["ci95"][1] >= 1.0:
        return f"{r['value']:.3f} ≤ {START_RATIO_TARGET:.2f}, interval reaches 1: **not met**"
    return target_words(r["value"], START_RATIO_TARGET)


def temporal_pair_rows(results: dict) -> list[str]:
    """Each temporal DiFF against the two-frame DiFF and against its own track start
    (predicted labels), as EPE3D ratios with their paired intervals over test subjects:
    what the window and the flow network each add, and the start's target."""
    per_sample = {name: r["per_sample"] for name, r in results.items()}
    rows = []
    for name in (n for n in per_sample if n.startswith("DiFF-T") and "oracle" not in n):
        for other, words in (("DiFF", "the two-frame DiFF"), (own_track(name), "its own track start")):
            if other in per_sample:
                r = paired_against(per_sample, name, other, ratio=True)
                rows.append([name, words, ci(r), start_target_words(r) if other != "DiFF" else "–"])
    if not rows:
        return []
    return table(["Model", "against", "EPE3D ratio [paired 95 % interval]", "target"], rows) + [""]


def start_subject_rows(results: dict, ids: dict[str, str] | None = None) -> list[str]:
    """Each temporal DiFF over its own track start on each test subject's pairs (mean EPE3D
    over mean EPE3D), and on how many subjects it ends below its start: whether the flow
    network helps every person a little or helps some and harms others. Columns are named
    by the rows' ids (``ids``: label -> id) where given."""
    per_sample = {name: r["per_sample"] for name, r in results.items()}
    models = temporal_models(per_sample)
    if not models:
        return []
    means, subjects, _ = subject_means({n: per_sample[n] for m in models for n in (m, own_track(m))})
    ratios = {n: means[n] / means[own_track(n)] for n in models}
    rows = [[s, *(f"{ratios[n][j]:.2f}" for n in models)] for j, s in enumerate(subjects)]
    rows.append(["below its start on", *(f"{int((ratios[n] < 1).sum())} of {len(subjects)}" for n in models)])
    return [
        "Each temporal DiFF over its own track start, per test subject (the subject's mean EPE3D over the "
        "start's on its pairs):",
        "",
        *table(["subject", *((ids or {}).get(n, n) for n in models)], rows),
        "",
    ]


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


def rigid_track_rows(curve: dict) -> list[str]:
    """The report's table of ``probes.rigid_track_curve``: the part track with each part's
    rotation from the Doppler, per ridge, against the track without it and a perfect one."""
    protocols = [p for p in ("causal", "centred") if p in curve]
    rows = [["no rotation (the part track)", *(f"{curve[p]['translation']['ratio_to_prior']:.3f}" for p in protocols)]]
    for i, r in enumerate(curve[protocols[0]]["ridges"]):
        rows.append(
            [
                f"rotation, ridge {r['ridge_m2']:g} m²",
                *(f"{curve[p]['ridges'][i]['ratio_to_prior']:.3f}" for p in protocols),
            ]
        )
    perfect = curve["perfect_translation"]["ratio_to_prior"]
    return [
        "### Each part's rotation from the Doppler (oracle labels)",
        "",
        f"The part track on the annotation's own labels with each part's twist fitted to frame K's measured "
        f"Doppler (`diff_model.model.rigid`; the track's velocity as the prior on the translation, a ridge on the "
        f"rotation), on the {curve['pairs']} pairs of the `{curve['split']}` split, as a ratio to the measured "
        f"Doppler prior. The same track with a perfect per-part translation scores {perfect:.3f}: what the "
        "track's translation leaves is set beside what the rotation buys.",
        "",
        *table(["part track", *(f"{p} ÷ prior" for p in protocols)], rows),
        "",
    ]


#: What the benchmark's end-time curves choose, as its report says.
END_TIMES_CHOOSE = (
    "The temporal configs' end time is chosen from this table, never from the test split; the eval-only rows named "
    "'..., ODE to t = tau' score a fixed early stop beside it."
)


def end_time_table(curves: dict) -> list[str]:
    """The end-time curves (``probes.end_time_curves``) as a Markdown table: one column per
    model, one row per end time, and each model's t = 1 over its start when the curves have it."""
    names = [n for n in curves if n != "split"]
    rows = [
        [f"{t:g}" + (" (track start alone)" if t == 0 else " (the paper's S_1)" if t == 1 else "")]
        + [f"{curves[n][i]['ratio_to_prior']:.3f}" for n in names]
        for i, t in enumerate(END_TIMES)
    ]
    if all(curves[n][-1].get("over_start") for n in names):  # results made before the intervals have none
        rows.append(["t = 1 ÷ track start [paired 95 %]", *(ci(curves[n][-1]["over_start"]) for n in names)])
    return table(["ODE end time", *names], rows)


def end_time_rows(curves: dict, chooses: str = END_TIMES_CHOOSE) -> list[str]:
    """The curves as a Markdown section (``end_time_table``); ``chooses``: the sentence on what the curves choose."""
    if not [n for n in curves if n != "split"]:
        return []
    return [
        "### Where the sampler stops (ODE end time)",
        "",
        f"Each DiFF-T's EPE3D on the `{curves['split']}` split (validation subjects) as a ratio to the measured "
        "Doppler prior, with the Euler integration stopped at t = tau: S_tau keeps a share 1 - tau of the track "
        f"start. {chooses}",
        "",
        *end_time_table(curves),
        "",
    ]


def twin_table(twins: list[dict]) -> list[str]:
    """Each run over its twin (``probes.twin_ratios``) as a Markdown table: its start over the
    twin's start and its end over the twin's end, with their paired intervals."""
    rows = [[t["run"], t["twin"], ci(t["start"]), ci(t["end"])] for t in twins]
    return table(["run", "over its twin", "start ÷ twin's start [paired 95 %]", "t = 1 ÷ twin's t = 1"], rows)


def twin_rows(twins: list[dict]) -> list[str]:
    """The runs over their twins (``twin_table``) as a Markdown section, none without twins."""
    if not twins:
        return []
    return [
        "### Each run over its twin",
        "",
        "Each run beside the run it differs from by one setting (`--twin RUN=TWIN`), on the same pairs: below 1 is "
        "better, and an interval that holds 1 is no difference the subjects show.",
        "",
        *twin_table(twins),
        "",
    ]


def translation_bound_rows(aggregates: dict) -> list[str]:
    """How far a per-part translation can go (``PART_MEAN_FLOW``: each part's mean
    annotated flow), the part track's start with that translation (``PART_MEAN_TRACK``)
    and each part track on the annotation's labels, as ratios to the measured Doppler
    prior: a track's distance above the perfect track is its own tangential translation's
    error; the bound is what no translation expresses (rotation, non-rigid motion)."""
    bound = aggregates.get(PART_MEAN_FLOW)
    if bound is None:
        return []
    named = [("per-part mean annotated flow (the bound)", bound)]
    if PART_MEAN_TRACK in aggregates:
        named.append(
            ("measured prior + the tangential share of that flow (a perfect track)", aggregates[PART_MEAN_TRACK])
        )
    tracks = [n for n in aggregates if n.startswith(("part track", "rigid part track")) and n.endswith(ORACLE_LABELS)]
    named += [(n.removesuffix(" " + ORACLE_LABELS), aggregates[n]) for n in tracks]
    prior = aggregates["doppler"]["epe3d_mm"]
    rows = [[label, f"{m['epe3d_mm']:.2f}", f"{m['epe3d_mm'] / prior:.2f}"] for label, m in named]
    return [
        "How far a per-part translation can go: each return given its annotated part's mean annotated flow in "
        "frame K (an oracle, reading the ground truth's labels and flow), beside each part track on the same "
        "labels. The bound's error is what no per-part translation expresses (each part's rotation and non-rigid "
        "motion). A perfect track keeps each return's measured radial motion and adds the tangential share of "
        "that mean flow, as the part track does with its own estimate: a track's error above it is its own "
        "tangential translation's. A rigid part track adds each part's rotation, fitted to frame K's Doppler "
        "(`diff_model.model.rigid`, its ridge chosen on the validation subjects).",
        "",
        *table(["per-part motion, annotation labels", "EPE3D (mm)", "÷ Doppler prior"], rows),
        "",
    ]
